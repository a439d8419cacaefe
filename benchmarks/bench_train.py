"""Training throughput and memory.

    python -m benchmarks.bench_train --part speed     # steps/s and MFU at the tiny and bench configs (this CPU)
    python -m benchmarks.bench_train --part memory    # full-size I-Perceive train step under fsdp=8 (compile only)

speed: the real train step (`ipjax.train.build`) on loader batches of the built-in synthetic data,
MFU = XLA's FLOPs of the step / step time / the f32 matmul peak measured in the same run (the noise
guard's, benchmarks/common.py, which both parts record).
memory: 8 fake CPU devices, mesh fsdp=8, the full-size model (VGGT-1B geometry, Qwen3-VL-4B KV
shapes), bf16 compute, full remat, one sample of 4 frames (`--frames 1,4`: each count) at 518x392 per
device; XLA's memory analysis of the compiled step (arguments = params + optimizer state + batch
shard, temporaries). This is the CPU compiler's plan: its attention materialises the score matrix,
which a GPU's fused attention (`--attention cudnn` there) does not.
Writes benchmarks/results/train_<part>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json


def speed(steps: int, peak: float) -> dict:
  """Rows per config; MFU against `peak` FLOP/s."""
  import jax
  from configs.pretrain import get_config
  from ipjax import builtin_data, train as T
  from ipjax.data.pipeline import make_loader
  from ipjax.flops import xla_flops
  rows = []
  for name, size in (("tiny", "tiny"), ("bench", "bench")):
    config = get_config("tiny")
    config.model.size = size
    if size == "bench":  # bench_vggt's SMALL geometry; the tiny data's stored KV has VLM layers 8 and 35
      config.model.geometry = {}
      config.model.iperceive = dict(fusion_layers=(0, 3), vlm_layers=(8, 35))
    builtin_data.ensure_builtin_data(config)
    run = T.build(config, "/tmp/bench_train")
    with make_loader(dict(config.data), "train", seed=0) as loader:
      batches = [T.device_batch(run, next(loader)) for _ in range(min(steps, 8))]
    abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), t)
    with jax.set_mesh(run.mesh):
      flops = xla_flops(run.train_step.__wrapped__, abstract(run.state), abstract(run.frozen), abstract(batches[0]))
    state = run.state
    t0 = time.perf_counter()
    state, m = run.train_step(state, run.frozen, batches[0])
    jax.block_until_ready(m)
    first = time.perf_counter() - t0
    times = []
    for i in range(steps):
      t0 = time.perf_counter()
      state, m = run.train_step(state, run.frozen, batches[i % len(batches)])
      jax.block_until_ready(m)
      times.append(time.perf_counter() - t0)
    dt = float(np.median(times))
    rows.append({"config": name, "params_M": f"{sum(int(np.prod(v.shape)) for v in {**run.state['params'], **run.frozen}.values()) / 1e6:.1f}",
                 "batch": config.data.batch_size, "step_s": f"{dt:.3f}", "steps/s": f"{1 / dt:.2f}",
                 "GFLOP/step": f"{flops / 1e9:.1f}", "MFU_%": f"{100 * flops / dt / peak:.1f}",
                 "first_step_s": f"{first:.1f}"})
    print(table(rows[-1:], list(rows[-1])), flush=True)
  return {"rows": rows}


MEMORY = r"""
import os, json, sys
os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
os.environ["JAX_PLATFORMS"] = "cpu"
sys.path.insert(0, {root!r})
import jax, jax.numpy as jnp
from configs.pretrain import get_config
from ipjax import builtin_data, train as T
c = get_config()
c.mesh.update(dict(data=1, fsdp=8, tensor=1))
c.data.load_kv = False
c.model.iperceive = dict(vlm_kv_heads=8, vlm_head_dim=128)
c.model.attention = {attention!r}
c.schedule.steps = 1000
run = T.build(c, "/tmp/bench_mem", abstract_only=True)
B, S, H, W, L, Ti, Tt, kvh, hd = 8, {frames}, 392, 518, 4, 192, 64, 8, 128
T1 = S + 1
sh = run.batch_sharding
spec = dict(images=((B, S, H, W, 3), jnp.uint8), frame_mask=((B, S), bool), crop_box=((B, S, 4), jnp.float32),
            extrinsics=((B, T1, 3, 4), jnp.float32), intrinsics=((B, T1, 3, 3), jnp.float32),
            pose_enc=((B, T1, 9), jnp.float32), pose_mask=((B, T1), bool), depth=((B, T1, H, W), jnp.float32),
            depth_mask=((B, T1, H, W), bool), target_mask=((B, T1, H, W), bool), target_visible=((B, T1), bool),
            target_point=((B, T1, 2), jnp.float32), has_target_mask=((B,), bool),
            kv_image_k=((B, L, S, Ti, kvh, hd), jnp.bfloat16), kv_image_v=((B, L, S, Ti, kvh, hd), jnp.bfloat16),
            kv_image_mask=((B, S, Ti), bool), kv_image_grid=((B, S, 2), jnp.int32),
            kv_text_k=((B, L, Tt, kvh, hd), jnp.bfloat16), kv_text_v=((B, L, Tt, kvh, hd), jnp.bfloat16),
            kv_text_mask=((B, Tt), bool))
batch = {{k: jax.ShapeDtypeStruct(s, d, sharding=sh) for k, (s, d) in spec.items()}}
with jax.set_mesh(run.mesh):
  compiled = run.train_step.lower(run.state, run.frozen, batch).compile()
m = compiled.memory_analysis()
gib = lambda b: b / 2 ** 30
print(json.dumps(dict(argument_gib=gib(m.argument_size_in_bytes), output_gib=gib(m.output_size_in_bytes),
                      temp_gib=gib(m.temp_size_in_bytes), alias_gib=gib(m.alias_size_in_bytes),
                      per_device_total_gib=gib(m.argument_size_in_bytes + m.temp_size_in_bytes
                                               + m.output_size_in_bytes - m.alias_size_in_bytes),
                      frames=S, attention=c.model.attention,
                      params=sum(int(__import__("numpy").prod(v.shape)) for v in {{**run.state["params"], **run.frozen}}.values()))))
"""


def memory(frames: list[int], attention: str) -> dict:
  """One compile per observed-frame count (each in its own process: 8 fake devices need a fresh jax)."""
  root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
  rows = []
  for n in frames:
    script = MEMORY.format(root=root, frames=n, attention=attention)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True)
    if proc.returncode:
      raise RuntimeError(proc.stderr[-3000:])
    rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    print(table([{k: f"{v:.2f}" if isinstance(v, float) else v for k, v in rows[-1].items()}], list(rows[-1])),
          flush=True)
  return {"rows": rows}


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--part", choices=["speed", "memory"], required=True)
  parser.add_argument("--steps", type=int, default=10)
  parser.add_argument("--frames", default="4", help="memory: observed frames per sample, comma list")
  parser.add_argument("--attention", default="auto", help="memory: attention implementation (model.attention)")
  args = parser.parse_args()
  gflops = matmul_gflops("jax")
  guard = noise_guard({"jax": gflops})
  if args.part == "speed":
    result = speed(args.steps, gflops * 1e9)
  else:
    result = memory([int(v) for v in args.frames.split(",")], args.attention)
  print(guard_line(guard))
  print("wrote", write_json(f"train_{args.part}.json", {"machine": machine(), "noise_guard": guard, **result}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
