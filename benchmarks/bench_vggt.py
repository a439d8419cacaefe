"""VGGT forward (aggregator + camera, depth and point heads): jitted ipjax against the PyTorch
reference, on the same weights and inputs, same CPU, same run.

    python -m benchmarks.bench_vggt                       # full-size VGGT-1B, 2x154x210, 4x252x252, 8x252x252
    python -m benchmarks.bench_vggt --size small --cases 2x154x210 --reps 3   # quick iteration

Each implementation runs in its own process (so peak memory is its own); the f32 matmul peak of
each framework is measured in the same run (the noise guard), and the ratio jax/torch is the number to
read. The `attn/sdpa` column is the global attention alone at each case's token count (forward, ipjax's
`--attention` implementation against torch's SDPA, the model's heads); benchmarks/bench_attention.py
times every implementation and the backward. Writes benchmarks/results/vggt_forward_<size>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import (add_worker_arguments, guard_line, machine, matmul_gflops, noise_guard, peak_rss_gib,
                               run_as_worker, run_worker, table, time_runs, write_json)

SMALL = dict(embed_dim=256, dino_depth=4, dino_heads=4, depth=6, num_heads=4, dpt_layers=(1, 3, 4, 5),
             camera_trunk_depth=2, camera_heads=4, dpt_features=64, dpt_out_channels=(32, 64, 128, 128))


def geometry_config(size: str, depth: int | None = None):
  from ipjax.model.config import GeometryConfig
  if size == "full":
    cfg = GeometryConfig()
  elif size == "small":
    cfg = GeometryConfig(**SMALL)
  else:
    raise ValueError(f"unknown size {size!r}")
  if depth is not None:  # same model with fewer layers (compile-time scaling)
    layers = tuple(sorted({min(i, depth - 1) for i in cfg.dpt_layers}))
    layers = (layers + (depth - 1,) * 4)[:4]
    cfg = GeometryConfig(**{**cfg.__dict__, "depth": depth, "dpt_layers": layers})
  return cfg


def images(case: tuple[int, int, int], seed: int = 0) -> np.ndarray:
  s, h, w = case
  return np.random.default_rng(seed).random((1, s, h, w, 3), dtype=np.float32)


def parse_case(text: str) -> tuple[int, int, int]:
  s, h, w = (int(v) for v in text.split("x"))
  return s, h, w


# ----------------------------------------------------------------------------- workers (one per process)

def worker_weights(size: str, path: str) -> dict:
  """Perturbed random weights of the reference, written once as safetensors for both sides."""
  import torch
  from convert.torch_vggt import VGGTReference, perturb_, save_state_dict
  torch.manual_seed(0)
  model = perturb_(VGGTReference(geometry_config(size)), seed=0)
  save_state_dict(model.state_dict(), path)
  return {"params": sum(p.numel() for p in model.parameters())}


def worker_torch(size: str, weights: str, case: str, reps: int) -> dict:
  import torch
  from convert.torch_vggt import VGGTReference, load_state_dict_file
  torch.set_num_threads(os.cpu_count())
  t0 = time.perf_counter()
  model = VGGTReference(geometry_config(size)).eval()
  model.load_state_dict(load_state_dict_file(weights), strict=True)
  load_s = time.perf_counter() - t0
  x = torch.from_numpy(images(parse_case(case))).permute(0, 1, 4, 2, 3).contiguous()
  with torch.inference_mode():
    out = {}
    def run():
      out.update(model(x))
    timing = time_runs(run, reps)
  return {**timing, "load_s": load_s, "peak_rss_gib": peak_rss_gib(),
          "pose_enc": out["pose_enc"].numpy().tolist()}


def worker_jax(size: str, weights: str, case: str, reps: int, attention: str) -> dict:
  import jax
  from ipjax.weights.vggt import TensorSource, import_vggt
  from ipjax.flops import xla_flops
  from ipjax.model.init import from_params
  from ipjax.model.vggt import VGGT
  cfg = geometry_config(size)
  t0 = time.perf_counter()
  params, _ = import_vggt(TensorSource(weights), cfg)
  model = from_params(lambda r: VGGT(cfg, attention_impl=attention, rngs=r), params)
  del params
  load_s = time.perf_counter() - t0
  x = jax.numpy.asarray(images(parse_case(case)))
  fwd = jax.jit(lambda m, x: m(x))
  t0 = time.perf_counter()
  lowered = fwd.lower(model, x)
  lower_s = time.perf_counter() - t0
  t0 = time.perf_counter()
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t0
  mem = compiled.memory_analysis()
  flops = xla_flops(lambda m, x: m(x), model, x)
  out = {}
  def run():
    out.update(jax.block_until_ready(compiled(model, x)))
  timing = time_runs(run, reps)
  return {**timing, "load_s": load_s, "lower_s": lower_s, "compile_s": compile_s, "flops": flops,
          "temp_gib": getattr(mem, "temp_size_in_bytes", 0) / 2 ** 30, "peak_rss_gib": peak_rss_gib(),
          "pose_enc": np.asarray(out["pose_enc"]).tolist()}


def worker_compile(size: str, depth: int, case: str) -> dict:
  """Trace + compile time of the forward at a given depth (abstract weights: nothing runs)."""
  import jax
  from ipjax.model.init import abstract
  from ipjax.model.vggt import VGGT
  cfg = geometry_config(size, depth)
  model = abstract(lambda r: VGGT(cfg, rngs=r))
  s, h, w = parse_case(case)
  x = jax.ShapeDtypeStruct((1, s, h, w, 3), jax.numpy.float32)
  t0 = time.perf_counter()
  lowered = jax.jit(lambda m, x: m(x)).lower(model, x)
  t1 = time.perf_counter()
  lowered.compile()
  return {"depth": depth, "lower_s": t1 - t0, "compile_s": time.perf_counter() - t1}


def worker_matmul(framework: str, n: int = 2048, reps: int = 10) -> dict:
  """f32 n^3 matmul GFLOP/s: the hardware reference the model's FLOP/s are read against."""
  return {"gflops": matmul_gflops(framework, n, reps)}


WORKERS = {"weights": worker_weights, "torch": worker_torch, "jax": worker_jax, "compile": worker_compile,
           "matmul": worker_matmul}


def attention_alone(size: str, case: str, reps: int, attention: str, tmp: str) -> dict:
  """The case's global attention alone, forward: ipjax `attention` against torch's SDPA (bench_attention)."""
  from benchmarks.bench_attention import attention_worker, global_tokens, heads_and_dim
  tokens, (heads, head_dim) = global_tokens(case), heads_and_dim(geometry_config(size))
  out_path = os.path.join(tmp, f"sdpa_{case}.npy")
  t = attention_worker("torch", tokens, heads, head_dim, reps, False, out_path)
  j = attention_worker("jax", tokens, heads, head_dim, reps, False, [attention], out_path)
  r = j["impls"][attention]
  return {"tokens": tokens, "torch_s": t["forward"]["median_s"], "jax_s": r["forward"]["median_s"],
          "ratio": r["forward"]["median_s"] / t["forward"]["median_s"], "auto_choice": j["auto_choice"],
          "max_abs_err": r["max_abs_err_vs_torch"]}


# ----------------------------------------------------------------------------- driver

def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--size", default="full", choices=["full", "small"])
  parser.add_argument("--cases", default="2x154x210,4x252x252,8x252x252", help="comma list of SxHxW")
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--attention", default="auto", help="ipjax attention implementation")
  parser.add_argument("--compile-depths", default="6,24", help="depths for the compile-time check ('' = skip)")
  add_worker_arguments(parser)
  args = parser.parse_args(argv)
  if run_as_worker(args, WORKERS):
    return 0

  def worker(name, *wargs):
    env = {"JAX_PLATFORMS": "cpu", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    return run_worker("benchmarks.bench_vggt", ["--worker", name, "--worker-args", json.dumps(wargs)], env)

  peaks = {fw: worker("matmul", fw)["gflops"] for fw in ("torch", "jax")}
  guard = noise_guard(peaks)
  rows, results = [], {"machine": machine(), "size": args.size, "matmul_gflops": peaks, "noise_guard": guard,
                       "cases": {}}
  with tempfile.TemporaryDirectory() as tmp:
    weights = os.path.join(tmp, "weights.safetensors")
    results["params"] = worker("weights", args.size, weights)["params"]
    for case in args.cases.split(","):
      t = worker("torch", args.size, weights, case, args.reps)
      j = worker("jax", args.size, weights, case, args.reps, args.attention)
      attn = attention_alone(args.size, case, args.reps, args.attention, tmp)
      pose_err = float(np.linalg.norm(np.subtract(j["pose_enc"], t["pose_enc"])) / np.linalg.norm(t["pose_enc"]))
      gflops = j["flops"] / 1e9
      row = {
          "case": case, "GFLOP": f"{gflops:.0f}", "torch_s": f"{t['median_s']:.2f}", "jax_s": f"{j['median_s']:.2f}",
          "jax/torch": f"{j['median_s'] / t['median_s']:.2f}",
          "jax_%peak": f"{100 * gflops / j['median_s'] / peaks['jax']:.0f}",
          "torch_%peak": f"{100 * gflops / t['median_s'] / peaks['torch']:.0f}",
          "compile_s": f"{j['compile_s']:.1f}", "rss_torch": f"{t['peak_rss_gib']:.2f}",
          "rss_jax": f"{j['peak_rss_gib']:.2f}", "attn/sdpa": f"{attn['ratio']:.2f}",
          "pose_rel_l2": f"{pose_err:.1e}",
      }
      rows.append(row)
      results["cases"][case] = {"torch": {k: v for k, v in t.items() if k != "pose_enc"},
                                "jax": {k: v for k, v in j.items() if k != "pose_enc"}, "pose_rel_l2": pose_err,
                                "attention_alone": attn}
      print(table([row], list(row)), flush=True)
  if args.compile_depths:
    results["compile_vs_depth"] = [worker("compile", args.size, int(d), args.cases.split(",")[0])
                                   for d in args.compile_depths.split(",")]
  print()
  print(table(rows, list(rows[0])))
  print(guard_line(guard))
  for c in results.get("compile_vs_depth", []):
    print(f"compile at depth {c['depth']}: lower {c['lower_s']:.1f} s + compile {c['compile_s']:.1f} s")
  print("wrote", write_json(f"vggt_forward_{args.size}.json", results))
  return 0


if __name__ == "__main__":
  sys.exit(main())
