"""A few train steps on 1 device and on data x fsdp x tensor = 2 x 2 x 2 of 8 fake CPU devices, run in a
fresh process (the device count is fixed when jax starts)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = """
import os, sys, json
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8 --xla_cpu_collective_timeout_seconds=1200"
os.environ["JAX_PLATFORMS"] = "cpu"
import jax
jax.config.update("jax_default_matmul_precision", "highest")
import numpy as np
sys.path.insert(0, {root!r})
{imports}
from ipjax import train as T
from ipjax.data.pipeline import make_loader
results = {{}}
for name, mesh in (("1x1x1", dict(data=1, fsdp=1, tensor=1)), ("2x2x2", dict(data=2, fsdp=2, tensor=2))):
  config = {config}
  config.mesh.update(mesh)
  run = T.build(config, "/tmp", devices=jax.devices()[:1] if name == "1x1x1" else jax.devices())
  state, losses = run.state, []
  with make_loader(T.data_config(config), "train", seed=0) as loader:
    for _ in range({steps}):
      state, m = run.train_step(state, run.frozen, T.device_batch(run, next(loader)))
      losses.append(float(m["total"]))
  k = {spec_key!r}
  results[name] = dict(losses=losses, spec=str(run.state_shardings["params"][k].spec),
                       params={{k: np.asarray(state["params"][k]).tolist() for k in {keys!r}}})
print(json.dumps(results))
"""


def assert_8_devices_match_1(imports: str, config: str, steps: int, keys: tuple[str, ...], spec_key: str,
                             timeout: int = 1200) -> None:
  """`config` (a Python expression after `imports`) trained `steps` steps on both meshes: the losses and the
  parameters `keys` agree to float32 reduction-order noise (rtol 1e-4), and the trainable parameter
  `spec_key` is really split over fsdp and tensor on 8 devices."""
  script = SCRIPT.format(root=ROOT, imports=imports, config=config, steps=steps, keys=tuple(keys),
                         spec_key=spec_key)
  proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT,
                        timeout=timeout)
  assert proc.returncode == 0, proc.stderr[-3000:]
  res = json.loads(proc.stdout.strip().splitlines()[-1])
  one, eight = res["1x1x1"], res["2x2x2"]
  assert "fsdp" in eight["spec"] and "tensor" in eight["spec"], eight["spec"]
  np.testing.assert_allclose(eight["losses"], one["losses"], rtol=1e-4)
  for k in one["params"]:
    np.testing.assert_allclose(np.asarray(eight["params"][k]), np.asarray(one["params"][k]), rtol=1e-4,
                               atol=1e-6, err_msg=k)
