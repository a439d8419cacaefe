"""One-GPU check of the full-size I-Perceive model (run in one short command on a GPU host):

    python -m benchmarks.gpu_iperceive            # ~5 minutes on one H100

1. Forward latency and peak memory for 1..5 observed frames at 518x392, bf16 compute, random weights
   (the paper's runtime table: 0.78-3.82 s and 16-20 GB on an RTX 4090, VLM included; this is the
   geometric pathway with precomputed KV, so expect less).
2. Train-step MFU at 4 frames, batch 1, full remat: XLA's FLOPs of the step / step time / the
   device's bf16 dense peak (`--peak-tflops`, default 989 for H100 SXM).
Writes benchmarks/results/gpu_iperceive.json.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from benchmarks.common import machine, table, write_json


def main() -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--peak-tflops", type=float, default=989.0)
  parser.add_argument("--reps", type=int, default=5)
  args = parser.parse_args()
  import jax
  import jax.numpy as jnp
  from ipjax.flops import xla_flops
  from ipjax.model.config import IPerceiveConfig
  from ipjax.model.init import create
  from ipjax.model.iperceive import IPerceive
  cfg = IPerceiveConfig()
  model = create(lambda r: IPerceive(cfg, dtype=jnp.bfloat16, attention_impl="auto", rngs=r))
  rng = np.random.default_rng(0)
  L, kvh, hd, ti, tt = len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim, 192, 64

  def inputs(s: int, b: int = 1):
    kv = {"image_k": jnp.asarray(rng.normal(size=(b, L, s, ti, kvh, hd)), jnp.bfloat16),
          "image_v": jnp.asarray(rng.normal(size=(b, L, s, ti, kvh, hd)), jnp.bfloat16),
          "image_valid": jnp.ones((b, s, ti), bool), "image_grid": jnp.tile(jnp.asarray([12, 16]), (b, s, 1)),
          "text_k": jnp.asarray(rng.normal(size=(b, L, tt, kvh, hd)), jnp.bfloat16),
          "text_v": jnp.asarray(rng.normal(size=(b, L, tt, kvh, hd)), jnp.bfloat16),
          "text_valid": jnp.ones((b, tt), bool)}
    return jnp.asarray(rng.random((b, s, 392, 518, 3), dtype=np.float32)), jnp.ones((b, s), bool), kv

  fwd = jax.jit(lambda m, x, f, kv: m(x, f, kv)["target_pose_enc"])
  rows = []
  for s in range(1, 6):
    x, f, kv = inputs(s)
    compiled = fwd.lower(model, x, f, kv).compile()
    compiled(model, x, f, kv).block_until_ready()
    times = []
    for _ in range(args.reps):
      t0 = time.perf_counter()
      compiled(model, x, f, kv).block_until_ready()
      times.append(time.perf_counter() - t0)
    stats = jax.devices()[0].memory_stats() or {}
    rows.append({"frames": s, "latency_s": f"{np.median(times):.3f}",
                 "peak_GB": f"{stats.get('peak_bytes_in_use', 0) / 1e9:.2f}"})
    print(table(rows[-1:], list(rows[-1])), flush=True)

  # Train step MFU (forward + backward of the total loss w.r.t. all parameters, full remat).
  from ipjax import losses
  train_model = create(lambda r: IPerceive(cfg, dtype=jnp.bfloat16, remat="full", rngs=r))
  x, f, kv = inputs(4)
  t1 = 5
  batch = {"pose_enc": jnp.zeros((1, t1, 9)), "pose_mask": jnp.ones((1, t1), bool),
           "depth": jnp.ones((1, t1, 392, 518)), "depth_mask": jnp.ones((1, t1, 392, 518), bool),
           "world_points": jnp.zeros((1, t1, 392, 518, 3)), "target_mask": jnp.zeros((1, t1, 392, 518), bool),
           "target_visible": jnp.ones((1, t1), bool), "target_point": jnp.full((1, t1, 2), 0.5),
           "has_target_mask": jnp.ones((1,), bool)}

  def loss(m, x, f, kv, batch):
    return losses.total_loss(m(x, f, kv), batch, losses.LossConfig(), 14)[0]

  step = jax.jit(jax.grad(loss))
  flops = xla_flops(jax.grad(loss), train_model, x, f, kv, batch)
  step(train_model, x, f, kv, batch)
  times = []
  for _ in range(args.reps):
    t0 = time.perf_counter()
    jax.block_until_ready(step(train_model, x, f, kv, batch))
    times.append(time.perf_counter() - t0)
  dt = float(np.median(times))
  mfu = flops / dt / (args.peak_tflops * 1e12)
  print(f"train step (4 frames, batch 1): {dt:.3f} s, {flops / 1e12:.2f} TFLOP, MFU {100 * mfu:.1f}%")
  print("wrote", write_json("gpu_iperceive.json", {"machine": machine(), "device": str(jax.devices()[0]),
                                                    "forward": rows, "train_step_s": dt, "train_tflop": flops / 1e12,
                                                    "mfu": mfu}))
  return 0


if __name__ == "__main__":
  sys.exit(main())
