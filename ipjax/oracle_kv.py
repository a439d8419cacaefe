"""Oracle VLM keys and values: KV directories whose content is known to carry the answer, for learning checks.

    python -m ipjax.oracle_kv --data data/synthetic_tiny --kv data/synthetic_tiny_kv --kind image \\
        --out data/synthetic_tiny_kv_oracle_image

A KV directory is what the geometric model reads of the VLM (README "VLM keys and values"). Replacing it
with one that states the answer separates "the VLM does not ground the instruction" from "the model
does not use grounding it is given", with the trainer and evaluator unchanged (they read any KV dir):

- `image` (perfect grounding in): every observed frame's image tokens carry one fixed key/value pair when
  the token's box of the stored frame holds a pixel of the target object, another when not. The
  instruction KV is the source's. This is what a VLM that has grounded the words in the images could
  at best hand over.
- `text` (pathway test): the instruction tokens carry the ground-truth target pose (relative to the start
  camera, translation in scene-scale units) through a fixed random linear map; the image KV is the source's.
  A model that cannot use this does not route the instruction KV to the target pose at all.

The layout (layers, heads, head size, token grids, token counts) is the source's, so both load wherever
the source does. Nothing here is used in training a real model; it measures one.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from tqdm import tqdm

from ipjax import geometry
from ipjax.data import records
from ipjax.data.kv_store import KVStore, KVWriter, SampleKV

KINDS = ("image", "text")
SEED = 1234  # the fixed codes: one oracle directory is one "VLM"


def _codes(layers: int, heads: int, dim: int, n: int) -> np.ndarray:
  """`n` fixed unit-RMS codes `[n, L, heads, dim]` (as k_norm'd keys and v_proj values are ~unit scale)."""
  return np.random.default_rng(SEED).standard_normal((n, layers, heads, dim)).astype(np.float32)


def pixel_tokens(frame_size: tuple[int, int], grid: tuple[int, int]) -> np.ndarray:
  """int [H, W]: the row-major VLM token of each pixel: token (r, c) of an h x w grid covers rows
  [r H/h, (r+1) H/h) and columns [c W/w, (c+1) W/w) of the stored frame."""
  (hh, ww), (h, w) = frame_size, grid
  rows = np.minimum(np.arange(hh) * h // hh, h - 1)
  cols = np.minimum(np.arange(ww) * w // ww, w - 1)
  return rows[:, None] * w + cols[None, :]


def token_target_marker(instance: np.ndarray, target_id: int, grid: tuple[int, int]) -> np.ndarray:
  """`instance [F, H, W]` -> `[F, h*w]` bool: True where a VLM token's box (`pixel_tokens`) holds a target
  pixel."""
  f = instance.shape[0]
  h, w = grid
  token = pixel_tokens(instance.shape[1:], grid)
  hit = np.zeros((f, h * w), bool)
  for i in range(f):
    hit[i, np.unique(token[instance[i] == target_id])] = True
  return hit


def target_pose_encoding(sample) -> np.ndarray:
  """The target camera's pose encoding `[9]` relative to the start, translation / the observed scene scale."""
  ext = geometry.relative_extrinsics(geometry.cam_to_world_to_extrinsics(sample.cam_to_world), ref_index=0)
  n_obs = len(sample.images) - 1
  depth = sample.depth[:n_obs] if sample.depth is not None else None
  scale = 1.0
  if depth is not None and (depth > 0).any():
    pts = geometry.unproject_depth(depth.astype(np.float64), ext[:n_obs], sample.intrinsics[:n_obs])
    valid = depth > 0
    scale = float(np.sqrt((pts[valid] ** 2).sum(-1)).mean())
  ext = ext.copy()
  ext[..., 3] /= scale
  hw = sample.images.shape[1:3]
  return np.asarray(geometry.extri_intri_to_pose_encoding(ext[-1:], sample.intrinsics[-1:], hw))[0]


def oracle_kv(sample, kv: SampleKV, kind: str) -> SampleKV:
  """The oracle version (module docstring) of one sample's source KV."""
  n_layers, f, t_img, heads, dim = kv.image_k.shape
  if kind == "image":
    if sample.instance is None or sample.target_object_id is None:
      raise ValueError(f"{sample.sample_id}: the image oracle needs instance masks and a target id")
    codes = _codes(n_layers, heads, dim, 4)  # k_on, k_off, v_on, v_off
    hit = token_target_marker(sample.instance[:f], sample.target_object_id, tuple(kv.image_grid[0]))
    m = hit.astype(np.float32)[None, :, :, None, None]  # [1, F, T, 1, 1]
    image_k = m * codes[0][:, None, None] + (1 - m) * codes[1][:, None, None]
    image_v = m * codes[2][:, None, None] + (1 - m) * codes[3][:, None, None]
    return SampleKV(kv.layers, image_k, image_v, kv.image_grid, kv.text_k, kv.text_v)
  if kind == "text":
    proj = _codes(n_layers, heads, dim, 18).reshape(2, 9, n_layers, heads, dim) / 3.0  # 9 numbers -> K, V
    enc = target_pose_encoding(sample).astype(np.float32)
    k = np.einsum("n,nlhd->lhd", enc, proj[0])
    v = np.einsum("n,nlhd->lhd", enc, proj[1])
    t_txt = kv.num_text_tokens
    text_k = np.broadcast_to(k[:, None], (n_layers, t_txt, heads, dim))
    text_v = np.broadcast_to(v[:, None], (n_layers, t_txt, heads, dim))
    return SampleKV(kv.layers, kv.image_k, kv.image_v, kv.image_grid, text_k, text_v)
  raise ValueError(f"unknown oracle kind {kind!r}; choose from {KINDS}")


def write_oracle(data_dir: str, kv_dir: str, kind: str, out: str, splits: tuple[str, ...] | None = None,
                 progress: bool = True) -> int:
  """Writes the oracle KV of every sample of `data_dir` whose source KV exists; returns the count."""
  if kind not in KINDS:
    raise ValueError(f"unknown oracle kind {kind!r}; choose from {KINDS}")
  source = KVStore(kv_dir)
  manifest = records.read_manifest(data_dir)
  extra = {k: v for k, v in source.manifest.items()
           if k not in ("format_version", "layers", "kv_heads", "head_dim", "image_policy")}
  extra["oracle"] = kind
  count = 0
  for split in splits or tuple(manifest["splits"]):
    reader = records.open_split(data_dir, split)
    with KVWriter(out, f"oracle-{kind}-{split}", source.manifest.get("image_policy", "unspecified"),
                  extra=extra) as writer:
      for i in tqdm(range(len(reader)), desc=f"oracle {kind} {split}", disable=not progress):
        sample = records.decode(reader[i])
        if not source.has(sample.sample_id):
          continue
        writer.write(sample.sample_id, oracle_kv(sample, source.get(sample.sample_id), kind))
        count += 1
  return count


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--data", required=True, help="a samples directory (ipjax/data/records.py)")
  p.add_argument("--kv", required=True, help="its KV directory (the layout the oracle copies)")
  p.add_argument("--kind", required=True, choices=KINDS)
  p.add_argument("--out", required=True)
  a = p.parse_args(argv)
  for path, what in ((a.data, "data"), (a.kv, "KV")):
    if not os.path.isdir(path):
      print(f"error: {what} directory {path} does not exist", file=sys.stderr)
      return 2
  if os.path.exists(os.path.join(a.out, "kv_manifest.json")):
    print(f"{a.out} exists already; nothing to do")
    return 0
  n = write_oracle(a.data, a.kv, a.kind, a.out)
  print(f"wrote the {a.kind} oracle KV of {n} samples to {a.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
