"""fp8 KV storage (`ipjax.precompute --kv-dtype fp8`) against bf16: bytes per sample, and the change in the
fused model's outputs.

  python benchmarks/bench_kv_fp8.py [--samples 3] [--seeds 3] [--out kv_fp8.json (in benchmarks/results/)]

Part 1, storage: random KV of each shape written with `KVWriter` in both dtypes, `--samples` samples per
shard (256, precompute's --shard-size, for shapes under 1 MiB, whose size array_record's 64 KiB blocks
would otherwise dominate); bytes per sample = shard file size / samples (records, headers, framing), next
to `precompute.storage_per_sample` (the arrays alone). Shapes: the tiny stand-in (configs/pretrain.py:tiny:
2 fused layers, 2 KV heads of 32, 3 observed frames of 3 x 4 tokens, ~30 instruction tokens) and
Qwen3-VL-4B's (4 fused layers, 8 KV heads of 128; 192 tokens per 392 x 518 frame or the policy's 256-token
budget, 64 instruction tokens), and the paper's 232k pre-training samples at 3 frames each.

Part 2, outputs: a random tiny I-Perceive (`IPerceive(IPerceiveConfig.tiny())`, fusion gates drawn
N(0, 0.5^2) as the model tests do, since they start at 0) and the same geometry fusing the 4B's KV shape,
run (jitted, float32) on random frames with random KV as bf16 storage returns it and as fp8 storage
returns it (`encode_kv` / `decode_kv`). Two KV draws: N(0, 1), and "outliers" (per-channel scales
exp(N(0, 1)) as k_norm's weights give keys, and 2% of tokens x 20 as attention-sink tokens give values).
For scale: the change float32 -> bf16 KV (bf16's own rounding) and the fusion's whole effect (bf16 KV
against no KV). Each change is the worst over `--seeds` draws, the fusion's effect the smallest. Prints
tables and writes JSON, with the noise guard (benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json  # noqa: E402
from ipjax import precompute  # noqa: E402
from ipjax.data import kv_store  # noqa: E402

PAPER_SAMPLES = 232_000
# (name, fused layers, kv_heads, head_dim, frames, tokens per frame, text tokens)
SHAPES = [
    ("tiny stand-in", 2, 2, 32, 3, 12, 30),
    ("4B, 1 x 392x518", 4, 8, 128, 1, 192, 64),
    ("4B, 3 x 392x518", 4, 8, 128, 3, 192, 64),
    ("4B, 1 x 256 tok", 4, 8, 128, 1, 256, 64),
    ("4B, 3 x 256 tok", 4, 8, 128, 3, 256, 64),
    ("4B, 6 x 256 tok", 4, 8, 128, 6, 256, 64),
]
H, W = 84, 112  # 6 x 8 patches per frame for the model part
OUTPUTS = ("target_pose_enc", "pose_enc", "depth", "world_points")


def random_kv(rng: np.random.Generator, layers: int, heads: int, dim: int, frames: int, grid: tuple[int, int],
              text: int, kind: str = "normal") -> tuple[kv_store.SampleKV, dict[str, np.ndarray]]:
  """(the SampleKV, which rounds to bf16, and its float32 arrays: image [L, F, T, H, D], text [L, T, H, D]).

  `kind` "outliers": per-channel scales on the keys, a few x20 tokens in the values (module docstring)."""
  t = grid[0] * grid[1]
  shapes = {"image_k": (layers, frames, t, heads, dim), "image_v": (layers, frames, t, heads, dim),
            "text_k": (layers, text, heads, dim), "text_v": (layers, text, heads, dim)}
  arrays = {n: rng.normal(size=s).astype(np.float32) for n, s in shapes.items()}
  if kind == "outliers":
    channel = np.exp(rng.normal(size=(layers, 1, heads, dim))).astype(np.float32)  # [L, 1, H, D]
    arrays["image_k"] *= channel[:, None]
    arrays["text_k"] *= channel
    for n in ("image_v", "text_v"):
      sink = rng.random(shapes[n][:-2] + (1, 1)) < 0.02  # [..., T, 1, 1]
      arrays[n] *= np.where(sink, 20.0, 1.0).astype(np.float32)
  kv = kv_store.SampleKV(layers=tuple(range(layers)), image_grid=np.tile(grid, (frames, 1)), **arrays)
  return kv, arrays


# ------------------------------------------------------------------------------------------------- storage

def bench_storage(samples: int) -> list[dict]:
  rows = []
  rng = np.random.default_rng(0)
  for name, layers, heads, dim, frames, tokens, text in SHAPES:
    grid = (1, tokens)  # the store only needs h * w = tokens
    n = samples if precompute.storage_per_sample(frames, tokens, text, layers, heads, dim) >= 2 ** 20 else 256
    kvs = [random_kv(rng, layers, heads, dim, frames, grid, text)[0] for _ in range(n)]
    row = {"shape": name, "layers": layers, "kv_heads": heads, "head_dim": dim, "frames": frames,
           "tokens_per_frame": tokens, "text_tokens": text, "samples_per_shard": n}
    for dtype in kv_store.KV_DTYPES:
      with tempfile.TemporaryDirectory() as d:
        with kv_store.KVWriter(d, "a", image_policy="bench", kv_dtype=dtype) as w:
          for i, kv in enumerate(kvs):
            w.write(f"s{i}", kv)
        row[f"{dtype}_disk_B"] = os.path.getsize(os.path.join(d, "a.array_record")) / n
      row[f"{dtype}_arrays_B"] = precompute.storage_per_sample(frames, tokens, text, layers, heads, dim,
                                                               dtype)
    row["ratio_disk"] = row["fp8_disk_B"] / row["bf16_disk_B"]
    row["ratio_arrays"] = row["fp8_arrays_B"] / row["bf16_arrays_B"]
    rows.append(row)
  return rows


# ------------------------------------------------------------------------------------------------- outputs

def rel_l2(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def batch_kv(kvs: list, grids: np.ndarray) -> dict[str, np.ndarray]:
  """SampleKVs (or dicts of their arrays) -> the model's KV dict (the loader's `kv_*` keys) in float32, no
  padding; grids [B, F, 2]."""
  get = lambda kv, n: kv[n] if isinstance(kv, dict) else getattr(kv, n)
  out = {f"kv_{n}": np.stack([np.asarray(get(kv, n), np.float32) for kv in kvs]) for n in kv_store.ARRAYS}
  b, _, s, t = out["kv_image_k"].shape[:4]
  out["kv_image_mask"] = np.ones((b, s, t), bool)
  out["kv_image_grid"] = grids
  out["kv_text_mask"] = np.ones((b, out["kv_text_k"].shape[2]), bool)
  return out


def bench_outputs(seeds: int) -> list[dict]:
  import jax

  from ipjax.model.config import IPerceiveConfig
  from ipjax.model.init import create
  from ipjax.model.iperceive import IPerceive

  paper_kv = dict(fusion_layers=(0, 1, 2, 3), vlm_layers=(8, 15, 23, 35), vlm_kv_heads=8, vlm_head_dim=128)
  models = {  # (config, VLM token grid per frame, instruction tokens)
      "tiny (KV 2 x 16)": (IPerceiveConfig.tiny(), (3, 4), 7),
      "tiny geometry, 4B KV (8 x 128)": (IPerceiveConfig.tiny(**paper_kv), (6, 8), 64),
  }
  forward = jax.jit(lambda m, x, f, kv: m(x, f, kv))
  forward_no_kv = jax.jit(lambda m, x, f: m(x, f))
  rows = []
  for label, (cfg, grid, text) in models.items():
    model = create(lambda r, cfg=cfg: IPerceive(cfg, rngs=r), seed=0)
    gamma = model.fusion.gamma.gamma
    for kind in ("normal", "outliers"):
      worst: dict[str, float] = {}
      for seed in range(seeds):
        rng = np.random.default_rng([seed, 1])
        gamma.set_value(jax.numpy.asarray(rng.normal(size=gamma.shape).astype(np.float32) * 0.5))
        b, s = 2, 2
        images = rng.random((b, s, H, W, 3), dtype=np.float32)
        mask = np.ones((b, s), bool)
        drawn = [random_kv(rng, len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim, s, grid, text, kind)
                 for _ in range(b)]
        bf16 = [kv for kv, _ in drawn]  # SampleKV holds bf16: what bf16 storage returns, bit for bit
        fp8 = [kv_store.decode_kv(kv_store.encode_kv(f"b{i}", kv, "fp8"), f"b{i}")
               for i, kv in enumerate(bf16)]
        grids = np.stack([kv.image_grid for kv in bf16])
        outs = {}
        for name, kvs in (("f32", [a for _, a in drawn]), ("bf16", bf16), ("fp8", fp8)):
          o = forward(model, images, mask, batch_kv(kvs, grids))
          outs[name] = {k: np.asarray(o[k]) for k in OUTPUTS}
        o = forward_no_kv(model, images, mask)
        outs["none"] = {k: np.asarray(o[k]) for k in OUTPUTS}
        for k in OUTPUTS:
          ref = outs["bf16"][k]
          vals = {f"{k}_max_abs": float(np.abs(outs["fp8"][k] - ref).max()),
                  f"{k}_rel_l2": rel_l2(outs["fp8"][k], ref),
                  f"{k}_bf16_vs_f32_rel_l2": rel_l2(ref, outs["f32"][k]),
                  f"{k}_fusion_rel_l2": rel_l2(ref, outs["none"][k])}
          for key, v in vals.items():  # the fusion's effect is the yardstick: its smallest over seeds
            pick = min if key.endswith("_fusion_rel_l2") else max
            worst[key] = pick(worst.get(key, v), v)
        tp = "target_pose_enc"
        worst["tp_fraction_of_fusion"] = max(worst.get("tp_fraction_of_fusion", 0.0),
                                             float(np.linalg.norm(outs["fp8"][tp] - outs["bf16"][tp])
                                                   / np.linalg.norm(outs["bf16"][tp] - outs["none"][tp])))
      rows.append({"model": label, "kv": kind, "seeds": seeds, **worst})
  return rows


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  ap.add_argument("--samples", type=int, default=3, help="samples per shard in the storage part")
  ap.add_argument("--seeds", type=int, default=3, help="draws of images, KV and gates per model (worst kept)")
  ap.add_argument("--out", default="kv_fp8.json", help="results file name in benchmarks/results/")
  args = ap.parse_args(argv)
  guard = noise_guard({"jax": matmul_gflops("jax")})

  storage = bench_storage(args.samples)
  shown = [{**r, **{k: f"{r[k] / 2 ** 20:.3f}" for k in r if k.endswith("_B")},
            "ratio_disk": f"{r['ratio_disk']:.3f}", "ratio_arrays": f"{r['ratio_arrays']:.4f}"}
           for r in storage]
  print("storage per sample, MiB (disk: shard bytes / samples; arrays: storage_per_sample)")
  print(table(shown, ["shape", "frames", "tokens_per_frame", "text_tokens", "bf16_disk_B", "fp8_disk_B",
                      "ratio_disk", "bf16_arrays_B", "fp8_arrays_B", "ratio_arrays"]))
  paper = next(r for r in storage if r["shape"] == "4B, 3 x 256 tok")
  paper_192 = next(r for r in storage if r["shape"] == "4B, 3 x 392x518")
  totals = {}
  for label, r in (("3 x 256 tokens", paper), ("3 x 192 tokens (392x518)", paper_192)):
    for dtype in kv_store.KV_DTYPES:
      totals[f"{label}, {dtype}"] = {"bytes_per_sample": r[f"{dtype}_arrays_B"],
                                     "total_TiB": PAPER_SAMPLES * r[f"{dtype}_arrays_B"] / 2 ** 40,
                                     "total_TB": PAPER_SAMPLES * r[f"{dtype}_arrays_B"] / 1e12}
  print(f"\nthe paper's {PAPER_SAMPLES} samples (arrays only):")
  for k, v in totals.items():
    print(f"  {k}: {v['bytes_per_sample'] / 2 ** 20:.3f} MiB x {PAPER_SAMPLES} = {v['total_TiB']:.3f} TiB "
          f"({v['total_TB']:.2f} TB)")

  outputs = bench_outputs(args.seeds)
  shown = [{"model": r["model"], "kv": r["kv"],
            **{k: f"{r[k]:.2e}" for k in r if k not in ("model", "kv", "seeds")}} for r in outputs]
  print(f"\nfused model outputs, fp8 KV against bf16 KV (worst of {args.seeds} seeds)")
  print(table(shown, ["model", "kv", "target_pose_enc_max_abs", "target_pose_enc_rel_l2",
                      "target_pose_enc_bf16_vs_f32_rel_l2", "target_pose_enc_fusion_rel_l2",
                      "tp_fraction_of_fusion", "pose_enc_rel_l2", "depth_rel_l2", "world_points_rel_l2"]))
  print(guard_line(guard))
  path = write_json(args.out, {"machine": machine(), "samples": args.samples, "storage": storage,
                               "paper_samples": PAPER_SAMPLES, "paper_total": totals, "outputs": outputs,
                               "noise_guard": guard})
  print(f"\nwrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
