"""The persistent compilation cache of the command-line tools (`ipjax.compile_cache`) and its progress line."""

import io
import json
import os
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import pytest

from ipjax import compile_cache

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# A fresh process that parses the CLI flags, turns the cache on, compiles one small program and reports.
PROBE = """
import argparse, json, os, sys
from ipjax import compile_cache
p = argparse.ArgumentParser()
compile_cache.add_arguments(p)
a = p.parse_args(sys.argv[1:])
where = compile_cache.enable(a.compile_cache, a.no_compile_cache)
import jax, jax.numpy as jnp
jax.jit(lambda x: jnp.tanh(x) @ x.T + 3.0).lower(jnp.ones((16, 16))).compile()
hits, misses = compile_cache.lookups()
print(json.dumps({"folder": where, "jax_dir": jax.config.jax_compilation_cache_dir, "hits": hits,
                  "misses": misses}))
"""


def probe(tmp_path, *flags, **env) -> dict:
  """Run PROBE with `flags` in a clean environment: HOME under tmp_path, no cache variables unless given."""
  clean = {k: v for k, v in os.environ.items()
           if k not in ("JAX_COMPILATION_CACHE_DIR", compile_cache.ENV)}
  clean.update(HOME=str(tmp_path / "home"), JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env)
  out = subprocess.run([sys.executable, "-c", PROBE, *flags], capture_output=True, text=True, env=clean,
                       cwd=str(tmp_path), timeout=120)
  assert out.returncode == 0, out.stderr[-2000:]
  return json.loads(out.stdout.strip().splitlines()[-1])


def entries(folder) -> list[str]:
  return sorted(n for n in os.listdir(folder) if n.endswith("-cache")) if os.path.isdir(folder) else []


def test_a_second_process_loads_what_the_first_compiled(tmp_path):
  default = str(tmp_path / "home" / ".cache" / "ipjax" / "jax")  # ~/.cache/ipjax/jax
  first = probe(tmp_path)
  assert first["folder"] == default == first["jax_dir"]
  assert first["misses"] >= 1 and first["hits"] == 0
  written = entries(default)
  assert written
  second = probe(tmp_path)
  assert second["hits"] >= 1 and second["misses"] == 0  # nothing compiled again
  assert entries(default) == written


@pytest.mark.slow  # three fresh processes
def test_flags_and_environment_choose_the_folder(tmp_path):
  jax_env, own_env, flag = (str(tmp_path / n) for n in ("jax_env", "own_env", "flag"))
  # A cache the environment configured (JAX's own variable) is kept, over $IPJAX_COMPILE_CACHE.
  kept = probe(tmp_path, JAX_COMPILATION_CACHE_DIR=jax_env, IPJAX_COMPILE_CACHE=own_env)
  assert kept["folder"] == jax_env and entries(jax_env) and not os.path.exists(own_env)
  # --compile-cache DIR is asked for explicitly: it wins.
  chosen = probe(tmp_path, "--compile-cache", flag, JAX_COMPILATION_CACHE_DIR=jax_env)
  assert chosen["folder"] == flag == chosen["jax_dir"] and entries(flag)
  # --no-compile-cache: no lookups, nothing written anywhere (the default folder included).
  off = probe(tmp_path, "--no-compile-cache", IPJAX_COMPILE_CACHE=own_env)
  assert off["folder"] is None and off["hits"] == off["misses"] == 0
  assert not os.path.exists(own_env) and not os.path.exists(tmp_path / "home" / ".cache")


def test_enable_keeps_the_test_runs_cache():
  """tests/conftest.py sets JAX_COMPILATION_CACHE_DIR: enable() without a folder leaves it as it is."""
  before = jax.config.jax_compilation_cache_dir
  assert before == os.environ["JAX_COMPILATION_CACHE_DIR"]
  assert compile_cache.enable() == before == jax.config.jax_compilation_cache_dir == compile_cache.folder()


def test_every_compiling_command_has_the_flags():
  from ipjax import closed_loop, evaluate, predict
  for module in (predict, evaluate, closed_loop):
    actions = {a.dest: a for a in module.build_parser()._actions}
    assert actions["compile_cache"].default is None and actions["no_compile_cache"].default is False, module


class Terminal(io.StringIO):
  def isatty(self) -> bool:
    return True


def test_the_live_line_ticks_on_a_terminal_and_is_erased():
  stream, lines = Terminal(), []
  with compile_cache.Ticker("compiling the model (cached in /c for next time)", lines.append, stream,
                            interval=0.02):
    time.sleep(0.3)
  text = stream.getvalue()
  updates = [u for u in text.split("\r") if u]
  assert len(updates) >= 5 and text.endswith("\r\033[K") and lines == []
  assert all("compiling the model (cached in /c for next time)" in u for u in updates[:-1])
  assert updates[0].split()[1] == "0" and "s" in updates[0].split()  # the seconds so far, ticking
  assert len({u.strip()[0] for u in updates[:-1]}) > 1  # the spinner turns


def test_the_line_is_plain_in_a_log_and_absent_when_quiet():
  stream, lines = io.StringIO(), []
  with compile_cache.Ticker("compiling x", lines.append, stream, interval=0.01, every=0.05):
    time.sleep(0.3)
  assert stream.getvalue() == "" and lines and all(l.startswith("compiling x: ") for l in lines)
  assert lines[0].endswith(" s so far") and "\r" not in "".join(lines)
  quiet = Terminal()
  with compile_cache.Ticker("compiling x", None, quiet, interval=0.01):
    time.sleep(0.05)
  assert quiet.getvalue() == ""


def test_compiling_says_compiled_then_loaded():
  """A program new to the cache is compiled and written; the same program again (another jit) is loaded."""
  lines = []
  k = float(time.time_ns() % 1_000_003)  # a constant of this run: a program no earlier run cached
  before = jax.config.jax_persistent_cache_min_compile_time_secs
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # as tests/conftest.py: write every program
  try:
    for _ in range(2):
      f = jax.jit(lambda a: jnp.cos(a) * k)
      with compile_cache.Compiling("a small program", lines.append) as c:
        f.lower(jnp.ones((4, 4))).compile()
  finally:
    jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
  folder = os.environ["JAX_COMPILATION_CACHE_DIR"]
  assert lines[0].startswith(f"compiling a small program (cached in {folder} for next time")
  assert lines[1].startswith("compiled in ") and folder in lines[1]  # the test run caches every program
  assert lines[3] == f"loaded the compiled program from the compile cache {folder} in {c.seconds:.1f} s"
  assert c.loaded


@pytest.mark.parametrize("flag", [["--compile_cache", "DIR"], ["--no_compile_cache"]])
def test_train_takes_the_flags(flag, tmp_path, capsys):
  """ipjax.train (absl flags) parses them; without --config it stops before building anything."""
  from ipjax import train
  argv = [a.replace("DIR", str(tmp_path / "c")) for a in flag]
  assert train.main(argv) == 2
  assert "--config is required" in capsys.readouterr().err
