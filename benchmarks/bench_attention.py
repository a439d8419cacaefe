"""VGGT-1B's global attention alone: each ipjax implementation against torch's
`scaled_dot_product_attention`, same inputs, same CPU, same run.

    python -m benchmarks.bench_attention                              # 2x154x210, 4x252x252, 8x252x252
    python -m benchmarks.bench_attention --cases 8x252x252 --reps 3 --impls head_major,blocked

A case SxHxW is the global attention of S frames of HxW pixels: S * ((H/14) * (W/14) + 5) tokens
(patches plus camera and register tokens), batch 1, VGGT-1B's 16 heads of 64, float32. ipjax gets
`[B, T, H, D]` (its model's layout), torch `[B, H, T, D]` (its model's). Timed: the jitted forward, and
forward + backward (all three input gradients of sum(w * out)). Each framework runs in its own process;
the f32 matmul peak of each is measured in the same run (the noise guard). Writes
benchmarks/results/attention.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile

import numpy as np

from benchmarks.bench_vggt import parse_case
from benchmarks.common import (add_worker_arguments, guard_line, machine, matmul_gflops, noise_guard, run_as_worker,
                               run_worker, table, time_runs, write_json)

DEFAULT_CASES = "2x154x210,4x252x252,8x252x252"
DEFAULT_IMPLS = "xla,head_major,chunked,blocked,auto"


def global_tokens(case: str) -> int:
  """Tokens of VGGT-1B's global attention over the frames of `case` (SxHxW)."""
  from ipjax.model.config import GeometryConfig
  cfg = GeometryConfig()
  s, h, w = parse_case(case)
  return s * ((h // cfg.patch_size) * (w // cfg.patch_size) + cfg.patch_start_idx)


def heads_and_dim(cfg=None) -> tuple[int, int]:
  """Attention heads and head dim of a geometry config (default VGGT-1B's: 16 of 64)."""
  from ipjax.model.config import GeometryConfig
  cfg = cfg or GeometryConfig()
  return cfg.num_heads, cfg.embed_dim // cfg.num_heads


def inputs(tokens: int, heads: int, head_dim: int, seed: int = 0) -> tuple[np.ndarray, ...]:
  """q, k, v and the output weights w, each `[1, tokens, heads, head_dim]` float32."""
  shape = (1, tokens, heads, head_dim)
  rng = np.random.default_rng(seed)
  return tuple(rng.standard_normal(shape, dtype=np.float32) for _ in range(4))


# ----------------------------------------------------------------------------- workers (one per process)

def worker_matmul(framework: str) -> dict:
  return {"gflops": matmul_gflops(framework)}


def worker_torch(tokens: int, heads: int, head_dim: int, reps: int, backward: bool, out_path: str) -> dict:
  """SDPA forward (no grad, as the reference model runs) and forward + backward; the output goes to
  `out_path` (.npy, `[B, T, H, D]`) for the jax worker's error check."""
  import torch
  import torch.nn.functional as F
  torch.set_num_threads(os.cpu_count())
  # [B, H, T, D]: the layout torch's model hands SDPA
  q, k, v, w = (torch.from_numpy(x).transpose(1, 2).contiguous() for x in inputs(tokens, heads, head_dim))
  with torch.no_grad():
    out = F.scaled_dot_product_attention(q, k, v)
    forward = time_runs(lambda: F.scaled_dot_product_attention(q, k, v), reps)
  np.save(out_path, out.transpose(1, 2).numpy())
  result = {"forward": forward}
  if backward:
    qg, kg, vg = (x.clone().requires_grad_() for x in (q, k, v))

    def step():
      for x in (qg, kg, vg):
        x.grad = None
      F.scaled_dot_product_attention(qg, kg, vg).backward(w)

    result["backward"] = time_runs(step, reps)
  return result


def worker_jax(tokens: int, heads: int, head_dim: int, reps: int, backward: bool, impls: list[str],
               torch_out: str) -> dict:
  """Each implementation's jitted forward and forward + backward, and its max abs error against torch."""
  import jax
  import jax.numpy as jnp
  from ipjax.model.attention import auto_choice, dot_product_attention
  q, k, v, w = (jnp.asarray(x) for x in inputs(tokens, heads, head_dim))
  want = np.load(torch_out)
  result = {"auto_choice": auto_choice(q, k), "impls": {}}
  for impl in impls:
    fwd = jax.jit(lambda q, k, v, impl=impl: dot_product_attention(q, k, v, implementation=impl))
    row = {"max_abs_err_vs_torch": float(np.abs(np.asarray(fwd(q, k, v)) - want).max()),
           "forward": time_runs(lambda: fwd(q, k, v).block_until_ready(), reps)}
    if backward:
      loss = lambda q, k, v, impl=impl: jnp.sum(w * dot_product_attention(q, k, v, implementation=impl))
      grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
      row["backward"] = time_runs(lambda: jax.block_until_ready(grad(q, k, v)), reps)
    result["impls"][impl] = row
  return result


WORKERS = {"matmul": worker_matmul, "torch": worker_torch, "jax": worker_jax}


def attention_worker(name: str, *wargs) -> dict:
  """Run WORKERS[name](*wargs) in a fresh CPU process (also used by bench_vggt's attention column)."""
  env = {"JAX_PLATFORMS": "cpu", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
  return run_worker("benchmarks.bench_attention", ["--worker", name, "--worker-args", json.dumps(wargs)], env)


# ----------------------------------------------------------------------------- driver

def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--cases", default=DEFAULT_CASES, help="comma list of SxHxW (global attention over S frames)")
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--impls", default=DEFAULT_IMPLS, help="comma list of ipjax attention implementations")
  parser.add_argument("--no-backward", action="store_true", help="time the forward only")
  add_worker_arguments(parser)
  args = parser.parse_args(argv)
  if run_as_worker(args, WORKERS):
    return 0

  backward, impls = not args.no_backward, args.impls.split(",")
  guard = noise_guard({fw: attention_worker("matmul", fw)["gflops"] for fw in ("jax", "torch")})
  results = {"machine": machine(), "noise_guard": guard, "reps": args.reps, "cases": {}}
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    for case in args.cases.split(","):
      tokens = global_tokens(case)
      out_path = os.path.join(tmp, f"torch_{tokens}.npy")
      t = attention_worker("torch", tokens, *heads_and_dim(), args.reps, backward, out_path)
      j = attention_worker("jax", tokens, *heads_and_dim(), args.reps, backward, impls, out_path)
      results["cases"][case] = {"tokens": tokens, "torch": t, "jax": j}
      rows.append({"case": case, "tokens": tokens, "impl": "torch sdpa", "fwd_s": f"{t['forward']['median_s']:.4f}",
                   **({"fwd+bwd_s": f"{t['backward']['median_s']:.4f}"} if backward else {})})
      for impl, r in j["impls"].items():
        name = f"auto ({j['auto_choice']})" if impl == "auto" else impl
        row = {"case": case, "tokens": tokens, "impl": name, "fwd_s": f"{r['forward']['median_s']:.4f}",
               "fwd/torch": f"{r['forward']['median_s'] / t['forward']['median_s']:.2f}"}
        if backward:
          row["fwd+bwd_s"] = f"{r['backward']['median_s']:.4f}"
          row["fwd+bwd/torch"] = f"{r['backward']['median_s'] / t['backward']['median_s']:.2f}"
        row["err_vs_torch"] = f"{r['max_abs_err_vs_torch']:.1e}"
        rows.append(row)
        r["forward_ratio"] = r["forward"]["median_s"] / t["forward"]["median_s"]
        if backward:
          r["backward_ratio"] = r["backward"]["median_s"] / t["backward"]["median_s"]
      print(table(rows[-len(j["impls"]) - 1:], list(rows[-1])), flush=True)
  columns = ["case", "tokens", "impl", "fwd_s", "fwd/torch"] + (["fwd+bwd_s", "fwd+bwd/torch"] if backward else []) \
      + ["err_vs_torch"]
  print()
  print(table(rows, columns))
  print(guard_line(guard))
  print("wrote", write_json("attention.json", results))
  return 0


if __name__ == "__main__":
  sys.exit(main())
