"""I-Perceive: jitted ipjax against the PyTorch reference (forward, and forward + backward of the full
training loss), same weights, inputs, CPU and run; and the size of the real model per sample.

    python -m benchmarks.bench_iperceive                          # bench config timings + full-size FLOPs
    python -m benchmarks.bench_iperceive --cases 2x154x210 --reps 5 --frames ''   # timings only
    python -m benchmarks.bench_iperceive --cases '' --frames 1,2,3,4,5              # FLOPs only

Timings use the bench config (benchmarks/bench_vggt.py's SMALL geometric model with fusion at 4 of its
6 layers and the real VLM KV shape, 8 heads x 128); each implementation runs in its own process, and
the ratios jax/torch within one run are the numbers to read (of the medians, and of the fastest runs,
which a shared machine disturbs least). The full-size part is the paper's model
(VGGT-1B geometry, fusion at 0/5/12/18) at 392x518 with 1-5 observed frames plus the target frame:
tokens, and FLOPs from XLA's cost analysis on abstract parameters (nothing is allocated or run), for
inference (camera head only) and for the training forward (every head). It is set against the paper's
runtime table (RTX 4090, which also runs Qwen3-VL-4B: its FLOPs are estimated as 2 x params x tokens).
Writes benchmarks/results/iperceive.json (`--json NAME` for another name).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

from benchmarks.bench_vggt import SMALL, parse_case
from benchmarks.common import (add_worker_arguments, guard_line, machine, matmul_gflops, noise_guard, peak_rss_gib,
                               run_as_worker, run_worker, table, time_runs, write_json)

BENCH_FUSION_LAYERS = (0, 1, 3, 4)
FULL_HW = (392, 518)  # VGGT's 4:3 input (28 x 37 patches)
FULL_TEXT_TOKENS = 64  # instruction + chat template tokens whose KV the target frame reads
PAPER_RUNTIME_S = {1: 0.78, 2: 1.42, 3: 2.13, 4: 2.90, 5: 3.82}  # paper appendix, RTX 4090
PAPER_VRAM_GB = {1: 16.07, 2: 16.92, 3: 17.84, 4: 18.79, 5: 19.74}
# Qwen3-VL-4B (its released config.json): per text token 36 layers x (attention 2560 x (4096 + 2 x 1024)
# + 4096 x 2560, SwiGLU 3 x 2560 x 9728) weights; per ViT patch 24 blocks x (4 x 1024^2 + 2 x 1024 x 4096).
VLM_TEXT_PARAMS = 36 * (2560 * (4096 + 2 * 1024) + 4096 * 2560 + 3 * 2560 * 9728)
VLM_VISION_PARAMS = 24 * (4 * 1024 ** 2 + 2 * 1024 * 4096)


def bench_config():
  from ipjax.model.config import GeometryConfig, IPerceiveConfig
  return IPerceiveConfig(geometry=GeometryConfig(**SMALL), fusion_layers=BENCH_FUSION_LAYERS)


def vlm_grid(h: int, w: int) -> tuple[int, int]:
  from ipjax.grids import VLMImagePolicy
  return VLMImagePolicy().grid(h, w)


def inputs(cfg, case: tuple[int, int, int], seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
  """images [1, S, H, W, 3], frame_mask, KV (VLM grid from the image policy, 8 padded slots each)."""
  s, h, w = case
  rng = np.random.default_rng(seed)
  gh, gw = vlm_grid(h, w)
  t_img, t_txt, n_txt = gh * gw + 8, 56, 48
  n_layers, kvh, hd = len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim
  normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
  kv = {"kv_image_k": normal(1, n_layers, s, t_img, kvh, hd), "kv_image_v": normal(1, n_layers, s, t_img, kvh, hd),
        "kv_image_mask": np.broadcast_to(np.arange(t_img) < gh * gw, (1, s, t_img)).copy(),
        "kv_image_grid": np.tile(np.asarray([gh, gw], np.int32), (1, s, 1)),
        "kv_text_k": normal(1, n_layers, t_txt, kvh, hd), "kv_text_v": normal(1, n_layers, t_txt, kvh, hd),
        "kv_text_mask": (np.arange(t_txt) < n_txt)[None]}
  return rng.random((1, s, h, w, 3), dtype=np.float32), np.ones((1, s), bool), kv


def targets(case: tuple[int, int, int], seed: int = 1) -> dict[str, np.ndarray]:
  """Supervision for every loss term over the S + 1 frames."""
  s, h, w = case
  t = s + 1
  rng = np.random.default_rng(seed)
  pose = rng.normal(size=(1, t, 9)).astype(np.float32)
  pose[..., 7:] = np.abs(pose[..., 7:]) + 0.5
  return {"pose_enc": pose, "pose_mask": np.ones((1, t), bool),
          "depth": rng.uniform(0.5, 3.0, (1, t, h, w)).astype(np.float32),
          "depth_mask": rng.random((1, t, h, w)) < 0.9,
          "world_points": rng.normal(size=(1, t, h, w, 3)).astype(np.float32),
          "target_mask": rng.random((1, t, h, w)) < 0.2, "target_visible": np.ones((1, t), bool),
          "target_point": rng.random((1, t, 2)).astype(np.float32), "has_target_mask": np.ones((1,), bool)}


# ----------------------------------------------------------------------------- workers (one per process)

def worker_weights(path: str) -> dict:
  from ipjax.weights.iperceive import METADATA_KEY, config_json
  from convert.torch_iperceive import perturbed_state_dict
  from safetensors.torch import save_file
  cfg = bench_config()
  sd = perturbed_state_dict(cfg, seed=0)
  save_file(sd, path, metadata={METADATA_KEY: config_json(cfg)})
  return {"params": int(sum(v.numel() for v in sd.values()))}


def worker_torch(weights: str, case: str, reps: int, mode: str, threads: int) -> dict:
  import torch
  from convert import torch_losses as TL
  from convert.torch_iperceive import IPerceiveReference
  torch.set_num_threads(threads)
  cfg = bench_config()
  model = IPerceiveReference.from_file(weights, cfg)
  c = parse_case(case)
  images, mask, kv = inputs(cfg, c)
  x = torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous()
  m = torch.from_numpy(mask)
  kv = {k: torch.from_numpy(v) for k, v in kv.items()}
  batch = {k: torch.from_numpy(v) for k, v in targets(c).items()}
  out: dict = {}
  if mode == "fwd":
    def run():
      with torch.inference_mode():
        out["pose"] = model(x, m, kv)["target_pose_enc"]
  else:
    model.train()
    def run():
      model.zero_grad(set_to_none=True)
      loss, _ = TL.total_loss(model(x, m, kv), batch, TL.LossConfig(), cfg.geometry.patch_size)
      loss.backward()
      out["loss"] = float(loss)
      out["fusion_grad_norm"] = float(torch.cat([p.grad.flatten() for p in model.fusion.parameters()]).norm())
  timing = time_runs(run, reps)
  result = {**timing, "peak_rss_gib": peak_rss_gib()}
  if "pose" in out:
    result["pose"] = out["pose"].numpy().tolist()
  else:
    result.update(loss=out["loss"], fusion_grad_norm=out["fusion_grad_norm"])
  return result


def worker_jax(weights: str, case: str, reps: int, mode: str, attention: str) -> dict:
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from ipjax.weights.iperceive import key_maps
  from ipjax.weights.mapping import torch_to_flax
  from ipjax.weights.vggt import TensorSource
  from ipjax import losses as L
  from ipjax.flops import xla_flops
  from ipjax.model.init import from_params
  from ipjax.model.iperceive import IPerceive
  cfg = bench_config()
  maps, abstract = key_maps(cfg)
  model = from_params(lambda r: IPerceive(cfg, attention_impl=attention, rngs=r),
                      torch_to_flax(maps, TensorSource(weights).__getitem__, abstract))
  c = parse_case(case)
  images, mask, kv = (jax.tree.map(jnp.asarray, a) for a in inputs(cfg, c))
  batch = jax.tree.map(jnp.asarray, targets(c))
  patch = cfg.geometry.patch_size
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  def forward(params, images, mask, kv):  # every head's output, as the torch reference computes them all
    out = nnx.merge(graphdef, params, rest)(images, mask, kv)
    return {k: v for k, v in out.items() if k not in ("layers", "frame_mask")}

  def loss(params, images, mask, kv, batch):
    total, _ = L.total_loss(nnx.merge(graphdef, params, rest)(images, mask, kv), batch, L.LossConfig(), patch)
    return total

  fn = forward if mode == "fwd" else jax.value_and_grad(loss)
  args = (params, images, mask, kv) if mode == "fwd" else (params, images, mask, kv, batch)
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  out: dict = {}

  def run():
    out["value"] = jax.block_until_ready(compiled(*args))

  timing = time_runs(run, reps)
  # (XLA counts the fusion's lax.cond branch at every layer, so this over-counts; worker_flops corrects it.)
  result = {**timing, "compile_s": compile_s, "xla_flops_upper_bound": xla_flops(fn, *args),
            "peak_rss_gib": peak_rss_gib()}
  if mode == "fwd":
    result["pose"] = np.asarray(out["value"]["target_pose_enc"]).tolist()
  else:
    value, grads = out["value"]
    fusion = [np.asarray(v).ravel() for v in jax.tree.leaves(grads["fusion"])]
    result.update(loss=float(value), fusion_grad_norm=float(np.linalg.norm(np.concatenate(fusion))))
  return result


def worker_flops(frames: int, heads: str) -> dict:
  """Tokens and XLA FLOPs of the full-size model for one sample of `frames` observed frames.

  XLA counts a `lax.cond` branch at every layer it sits in, so the fusion is measured on its own
  (one CrossFusion layer over the observed and target semantic tokens, as the model's hook runs it)
  and added once per fusion layer to the count of the model without KV."""
  import jax
  import jax.numpy as jnp

  from ipjax.flops import xla_flops
  from ipjax.model.config import GeometryConfig, IPerceiveConfig
  from ipjax.model.fusion import CrossFusion
  from ipjax.model.init import abstract
  from ipjax.model.iperceive import IPerceive, semantic_grid, semantic_positions
  all_heads = heads == "all"
  cfg = IPerceiveConfig(geometry=GeometryConfig(depth_head=all_heads, point_head=all_heads),
                        grounding_head=all_heads, mask_head=all_heads)
  g = cfg.geometry
  hh, ww = FULL_HW
  h, w = hh // g.patch_size, ww // g.patch_size
  ns = int(np.prod(semantic_grid(h, w, cfg.semantic_pool)))
  per_frame = g.patch_start_idx + ns + h * w
  gh, gw = vlm_grid(hh, ww)
  t_img = gh * gw
  sds = jax.ShapeDtypeStruct
  model = abstract(lambda r: IPerceive(cfg, rngs=r))
  t0 = time.perf_counter()
  base = xla_flops(lambda m, x, f: m(x, f), model, sds((1, frames, hh, ww, 3), jnp.float32),
                   sds((1, frames), bool))
  layer = abstract(lambda r: CrossFusion(g.embed_dim, cfg.vlm_kv_heads, cfg.vlm_head_dim, cfg.query_heads,
                                         rngs=r))
  kvh, hd, dim = cfg.vlm_kv_heads, cfg.vlm_head_dim, g.embed_dim

  def fuse(layer, obs, k, v, valid, k_pos, tgt, tk, tv, tvalid, t_pos):
    q_pos = jnp.asarray(semantic_positions(h, w, cfg.semantic_pool), jnp.float32)
    return layer(obs, k, v, valid, q_pos, k_pos), layer(tgt, tk, tv, tvalid, None, t_pos)

  f32 = jnp.float32
  image_kv = sds((frames, t_img, kvh, hd), f32)
  text_kv = sds((1, FULL_TEXT_TOKENS, kvh, hd), f32)
  fusion = xla_flops(fuse, layer, sds((frames, ns, dim), f32), image_kv, image_kv, sds((frames, t_img), bool),
                     sds((frames, t_img, 2), f32), sds((1, ns, dim), f32), text_kv, text_kv,
                     sds((1, FULL_TEXT_TOKENS), bool), sds((1, FULL_TEXT_TOKENS), f32))
  vlm = 2 * VLM_TEXT_PARAMS * (frames * t_img + FULL_TEXT_TOKENS) + 2 * VLM_VISION_PARAMS * frames * t_img * 4
  return {"frames": frames, "heads": heads, "tokens_per_frame": per_frame, "tokens": (frames + 1) * per_frame,
          "vlm_image_tokens": frames * t_img, "flops_without_fusion": base, "fusion_flops_per_layer": fusion,
          "flops": base + len(cfg.fusion_layers) * fusion, "vlm_flops_estimate": vlm,
          "count_s": time.perf_counter() - t0}


WORKERS = {"weights": worker_weights, "torch": worker_torch, "jax": worker_jax, "flops": worker_flops}


# ----------------------------------------------------------------------------- driver

def rel(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--cases", default="2x154x210",
                      help="bench-config cases, comma list of SxHxW ('' = skip)")
  parser.add_argument("--reps", type=int, default=5)
  parser.add_argument("--attention", default="auto", help="ipjax attention implementation")
  parser.add_argument("--threads", type=int, default=os.cpu_count(),
                      help="CPU threads of each side (1 = single-threaded XLA and torch, steadiest on a "
                      "shared machine)")
  parser.add_argument("--frames", default="1,2,3,4,5",
                      help="observed frame counts for the full-size count ('' = skip)")
  parser.add_argument("--json", default="iperceive.json", help="results file name in benchmarks/results/")
  add_worker_arguments(parser)
  args = parser.parse_args(argv)
  if run_as_worker(args, WORKERS):
    return 0

  def worker(name, *wargs):
    env = {"JAX_PLATFORMS": "cpu", "JAX_DEFAULT_MATMUL_PRECISION": "highest"}
    if args.threads == 1:  # XLA's CPU backend has no thread-count knob but this one
      env["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_cpu_multi_thread_eigen=false "
                          "intra_op_parallelism_threads=1").strip()
    argv_ = ["--worker", name, "--worker-args", json.dumps(wargs)]
    return run_worker("benchmarks.bench_iperceive", argv_, env)

  # The noise guard (benchmarks/common.py), on all cores whatever --threads says: it is read against what
  # this machine reaches alone; measured here in the driver, on the CPU the workers use.
  os.environ.setdefault("JAX_PLATFORMS", "cpu")
  guard = noise_guard({"jax": matmul_gflops("jax"), **({"torch": matmul_gflops("torch")} if args.cases else {})})
  results: dict = {"machine": machine(), "threads": args.threads, "noise_guard": guard,
                   "bench_config": {**SMALL, "fusion_layers": BENCH_FUSION_LAYERS},
                   "cases": {}, "full_size": []}
  rows = []
  if args.cases:
    with tempfile.TemporaryDirectory() as tmp:
      weights = os.path.join(tmp, "weights.safetensors")
      results["params"] = worker("weights", weights)["params"]
      for case in args.cases.split(","):
        entry = {}
        for mode in ("fwd", "fwd+bwd"):
          t = worker("torch", weights, case, args.reps, mode, args.threads)
          j = worker("jax", weights, case, args.reps, mode, args.attention)
          check = (rel(j["pose"], t["pose"]) if mode == "fwd"
                   else max(rel(j["loss"], t["loss"]), rel(j["fusion_grad_norm"], t["fusion_grad_norm"])))
          entry[mode] = {"torch": t, "jax": j, "rel_diff": check}
          rows.append({"case": case, "mode": mode, "torch_s": f"{t['median_s']:.3f}",
                       "jax_s": f"{j['median_s']:.3f}",
                       "jax/torch": f"{j['median_s'] / t['median_s']:.2f}",
                       "jax/torch_min": f"{j['min_s'] / t['min_s']:.2f}",
                       "compile_s": f"{j['compile_s']:.1f}",
                       "rss_torch": f"{t['peak_rss_gib']:.2f}", "rss_jax": f"{j['peak_rss_gib']:.2f}",
                       "rel_diff": f"{check:.1e}"})
          print(table(rows[-1:], list(rows[-1])), flush=True)
        results["cases"][case] = entry
  full_rows = []
  if args.frames:
    for n in (int(v) for v in args.frames.split(",")):
      inf, train = worker("flops", n, "camera"), worker("flops", n, "all")
      results["full_size"].append({"inference": inf, "training_forward": train,
                                   "paper_runtime_s": PAPER_RUNTIME_S.get(n),
                                   "paper_vram_gb": PAPER_VRAM_GB.get(n)})
      paper = PAPER_RUNTIME_S.get(n)
      total = inf["flops"] + inf["vlm_flops_estimate"]
      full_rows.append({
          "frames": n, "tokens": inf["tokens"], "tok/frame": inf["tokens_per_frame"],
          "TFLOP_infer": f"{inf['flops'] / 1e12:.2f}", "TFLOP_all_heads": f"{train['flops'] / 1e12:.2f}",
          "fusion_GFLOP": f"{4 * inf['fusion_flops_per_layer'] / 1e9:.1f}",
          "VLM_TFLOP_est": f"{inf['vlm_flops_estimate'] / 1e12:.2f}",
          "paper_s": f"{paper:.2f}" if paper else "", "paper_GB": f"{PAPER_VRAM_GB[n]:.2f}" if paper else "",
          "TFLOP/s_implied": f"{total / paper / 1e12:.1f}" if paper else ""})
      print(table(full_rows[-1:], list(full_rows[-1])), flush=True)
    base = results["full_size"][0]
    for r, e in zip(full_rows, results["full_size"]):
      r["flops_x"] = f"{e['inference']['flops'] / base['inference']['flops']:.2f}"
      if e["paper_runtime_s"] and base["paper_runtime_s"]:
        r["paper_x"] = f"{e['paper_runtime_s'] / base['paper_runtime_s']:.2f}"
  if rows:
    print(f"\nbench config ({results['params']:,} params, {args.threads} thread(s))")
    print(table(rows, list(rows[0])))
  if full_rows:
    print(f"\nfull size at {FULL_HW[0]}x{FULL_HW[1]}, per sample (observed frames + target); "
          f"FLOPs from XLA cost analysis, VLM by 2 x params x tokens; paper: RTX 4090, VLM included")
    print(table(full_rows, list(full_rows[0])))
  print(guard_line(guard))
  print("wrote", write_json(args.json, results))
  return 0


if __name__ == "__main__":
  sys.exit(main())
