"""Test-wide settings. Runs before any test module imports jax.

CPU only, float32 matmuls at full precision so parity tests compare like with like. Tests that need
8 devices start a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=8 (see
tests/test_train_mechanics.py) instead of changing this process.
"""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
# A persistent compilation cache: tests that build the same program again (training runs that stop
# and resume, subprocesses) compile it once. Entries are keyed by the program and the jax version.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", "/tmp/ipjax-test-jax-cache")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# Tiny configs: compiling, not running, is most of every test. LLVM's expensive optimisations are off
# (about a third less suite time, measured on 2 cores); XLA's own passes and its float semantics (no
# fast-math either way) are unchanged. Subprocesses inherit the flags; tests that need 8 devices append.
os.environ["XLA_FLAGS"] = " ".join(filter(None, [
    os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0", "--xla_llvm_disable_expensive_passes=true"]))

import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def smoke_pretrain_run(tmp_path_factory):
  """The work dir of one uninterrupted pre-training smoke run (tests/test_train.py `smoke_config`), shared:
  the reference of the resume test and the start of post-training (tests/test_posttrain.py). Read only."""
  from ipjax import train as T
  from tests.test_train import smoke_config
  workdir = str(tmp_path_factory.mktemp("smoke_pretrain") / "smoke")
  T.train(smoke_config(), workdir)
  return workdir
