"""Qwen3-VL's inputs and outputs around the Flax model (`ipjax.vlm.qwen3vl`), on the host and jittable.

- input preparation (numpy, static shapes for jit): `prepare_batch` turns the HF processor's arrays
  (`pixel_values`, `image_grid_thw`, `input_ids`, `attention_mask`) into what `Qwen3VL.__call__` takes:
  image patches packed per image `[I, P_max]` with a mask, rotary and position-grid indices
  (`vision_layout`), and M-RoPE positions (`mrope_position_ids`: text sequential; an image at position p
  gets (p, p + row, p + col) and the next token p + max(h, w)).
- the fusion's KV layout: `token_layouts` finds each row's frames and instruction span (the precompute
  job's `locate_tokens`), `kv_index` turns them into index arrays, `gather_kv` (jittable) slices the
  per-frame and instruction KV out of the sequence with a leading batch axis, and `sample_kv` gives
  the precompute job's per-sample `SampleKV` itself.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ipjax.vlm.qwen3vl import Qwen3VLConfig, VisionConfig

Array = jax.Array


# --------------------------------------------------------------------------------------------------
# Host-side input preparation (numpy; static shapes for jit)


def _np(x) -> np.ndarray:
  return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def vision_position_ids(h: int, w: int, merge: int) -> np.ndarray:
  """int [h*w, 2] (row, col) of one image's patches in the processor's order (2 x 2 merge blocks,
  row-major)."""
  rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  shape = (h // merge, merge, w // merge, merge)
  return np.stack([rows.reshape(shape).transpose(0, 2, 1, 3).reshape(-1),
                   cols.reshape(shape).transpose(0, 2, 1, 3).reshape(-1)], axis=-1)


def position_grid_taps(h: int, w: int, merge: int, side: int) -> tuple[np.ndarray, np.ndarray]:
  """Bilinear (align-corners) resampling of the side x side position grid to an h x w patch grid.

  Returns (index int [h*w, 4] into the flattened grid, weight float32 [h*w, 4]) in the processor's
  patch order, computed with transformers' float32 operation order.
  """
  pos = vision_position_ids(h, w, merge)

  def axis(index: np.ndarray, size: int):
    src = index.astype(np.float32) * np.float32(side - 1) / np.float32(max(size - 1, 1))
    floor = np.floor(src)
    offsets = np.arange(2, dtype=np.float32)
    taps = np.clip(floor.astype(np.int64)[:, None] + np.arange(2), 0, side - 1)
    weights = np.maximum(np.float32(1) - np.abs(src[:, None] - floor[:, None] - offsets), np.float32(0))
    return taps, weights.astype(np.float32)

  ht, hw = axis(pos[:, 0], h)
  wt, ww = axis(pos[:, 1], w)
  index = (ht[:, :, None] * side + wt[:, None, :]).reshape(-1, 4)
  weight = (hw[:, :, None] * ww[:, None, :]).reshape(-1, 4)
  return index.astype(np.int32), weight.astype(np.float32)


def vision_layout(grid_thw, cfg: VisionConfig, max_patches: int | None = None) -> dict[str, np.ndarray]:
  """Per-image packing of the processor's patches (`pixel_values` rows, images concatenated).

  grid_thw: int [I, 3] (t, h, w) in patches. max_patches: the padded per-image capacity P (default the
  largest image; pass a fixed value for static shapes across batches). Returns numpy arrays:
  patch_index int32 [I, P], patch_mask bool [I, P], rope_pos int32 [I, P, 2], interp_index int32
  [I, P, 4], interp_weight float32 [I, P, 4], token_index int32 [N_tok] (where each image's merged
  tokens sit in the flattened [I * P / 4] merger output).
  """
  grid = _np(grid_thw).astype(np.int64).reshape(-1, 3)
  merge, unit = cfg.spatial_merge_size, cfg.merge_unit
  side = int(round(cfg.num_position_embeddings ** 0.5))
  counts = grid.prod(-1)
  p = int(max_patches or counts.max())
  if counts.max() > p or p % unit:
    raise ValueError(f"max_patches {p} must be a multiple of {unit} and >= the largest image "
                     f"({counts.max()})")
  n = len(grid)
  out = dict(patch_index=np.zeros((n, p), np.int32), patch_mask=np.zeros((n, p), bool),
             rope_pos=np.zeros((n, p, 2), np.int32), interp_index=np.zeros((n, p, 4), np.int32),
             interp_weight=np.zeros((n, p, 4), np.float32))
  tokens, start = [], 0
  for i, (t, h, w) in enumerate(grid.tolist()):
    if h % merge or w % merge:
      raise ValueError(f"image {i}: grid {h}x{w} patches is not a multiple of the {merge}x{merge} merge")
    c = t * h * w
    pos = np.tile(vision_position_ids(h, w, merge), (t, 1))
    idx, wgt = position_grid_taps(h, w, merge, side)
    out["patch_index"][i, :c] = start + np.arange(c)
    out["patch_mask"][i, :c] = True
    out["rope_pos"][i, :c] = pos
    out["interp_index"][i, :c] = np.tile(idx, (t, 1))
    out["interp_weight"][i, :c] = np.tile(wgt, (t, 1))
    tokens.append(i * (p // unit) + np.arange(c // unit))
    start += c
  out["token_index"] = np.concatenate(tokens).astype(np.int32) if tokens else np.zeros((0,), np.int32)
  return out


def mrope_position_ids(input_ids, attention_mask, grid_thw, image_token_id: int, merge: int) -> np.ndarray:
  """int32 [3, B, S] M-RoPE positions (transformers' `get_rope_index` for images, on the host).

  Text tokens run sequentially on all three axes; an image's tokens starting at position p get
  (p, p + row, p + col) over its (h/merge, w/merge) grid, and the next token p + max(rows, cols).
  Padded positions (attention_mask 0) get 0. Images are taken from grid_thw in order over the batch.
  """
  ids = _np(input_ids)
  mask = np.ones_like(ids, bool) if attention_mask is None else _np(attention_mask).astype(bool)
  grids = iter(_np(grid_thw).reshape(-1, 3).tolist()) if grid_thw is not None else iter(())
  out = np.zeros((3,) + ids.shape, np.int64)
  for b in range(ids.shape[0]):
    seq = ids[b][mask[b]]
    is_img = seq == image_token_id
    pieces, cur, k = [], 0, 0
    while k < len(seq):
      e = k
      while e < len(seq) and is_img[e] == is_img[k]:
        e += 1
      if not is_img[k]:
        pieces.append(np.broadcast_to(np.arange(e - k) + cur, (3, e - k)))
        cur += e - k
      else:
        try:
          t, h, w = next(grids)
        except StopIteration:
          raise ValueError(f"batch row {b}: more image-token runs than image_grid_thw rows") from None
        gh, gw = h // merge, w // merge
        if t * gh * gw != e - k:
          raise ValueError(f"batch row {b}: {e - k} image tokens for grid {[t, h, w]} "
                           f"({t * gh * gw} expected)")
        tt, hh, ww = np.meshgrid(np.arange(t), np.arange(gh), np.arange(gw), indexing="ij")
        pos = np.stack([tt.reshape(-1), hh.reshape(-1), ww.reshape(-1)]) + cur
        pieces.append(pos)
        cur = int(pos.max()) + 1
      k = e
    if pieces:
      out[:, b, mask[b]] = np.concatenate(pieces, axis=1)
  if next(grids, None) is not None:
    raise ValueError("image_grid_thw has more rows than image-token runs in input_ids")
  return out.astype(np.int32)


def prepare_batch(processed: Mapping, cfg: Qwen3VLConfig,
                  max_patches: int | None = None) -> dict[str, np.ndarray]:
  """HF processor outputs (input_ids, attention_mask, pixel_values, image_grid_thw; torch or numpy) ->
  the numpy arrays `Qwen3VL.__call__` reads. Right padding is expected (as `hf_kv.prepare_inputs`)."""
  ids = _np(processed["input_ids"]).astype(np.int32)
  mask = _np(processed.get("attention_mask", np.ones_like(ids))).astype(np.int32)
  batch = dict(input_ids=ids, attention_mask=mask)
  grid = processed.get("image_grid_thw")
  merge = cfg.vision.spatial_merge_size
  batch["position_ids"] = mrope_position_ids(ids, mask, grid, cfg.image_token_id, merge)
  if grid is not None:
    pixel = _np(processed["pixel_values"]).astype(np.float32)
    grid = _np(grid)
    if pixel.shape != (int(grid.prod(-1).sum()), cfg.vision.patch_dim):
      raise ValueError(f"pixel_values {pixel.shape} do not match image_grid_thw (expected "
                       f"{(int(grid.prod(-1).sum()), cfg.vision.patch_dim)})")
    n_tok = int((grid.prod(-1) // cfg.vision.merge_unit).sum())
    if int((ids == cfg.image_token_id).sum()) != n_tok:
      raise ValueError(f"{int((ids == cfg.image_token_id).sum())} image tokens in input_ids, {n_tok} "
                       f"from image_grid_thw")
    batch["pixel_values"] = pixel
    batch.update(vision_layout(grid, cfg.vision, max_patches))
  return batch


# --------------------------------------------------------------------------------------------------
# The fusion's KV layout (the precompute job's slicing)


def token_layouts(batch: Mapping, grid_thw, ids, merge: int) -> list:
  """The precompute job's `hf_kv.TokenLayout` of every batch row (frames' starts and grids, the
  instruction span), found by its own `locate_tokens`. ids: `hf_kv.SpecialIds`."""
  from ipjax.vlm.prompt import locate_tokens  # the precompute job's layout code (torch-free)

  input_ids, mask = _np(batch["input_ids"]), _np(batch["attention_mask"]).astype(bool)
  grid = _np(grid_thw).reshape(-1, 3)
  out, offset = [], 0
  for b in range(input_ids.shape[0]):
    row = input_ids[b][mask[b]]
    n = int((row == ids.vision_start).sum())
    out.append(locate_tokens(row, grid[offset:offset + n], ids, merge))
    offset += n
  return out


def kv_index(layouts: Sequence, max_frames: int | None = None,
             max_text: int | None = None) -> dict[str, np.ndarray]:
  """Gather indices for `gather_kv` from `token_layouts`: image_index int32 [B, F, T_img], frame_valid
  bool [B, F], image_grid int32 [B, F, 2], text_index int32 [B, T_text], text_valid bool [B, T_text].
  All frames share one token grid (the image policy's), as in the stored KV."""
  img = [lay.image_index() for lay in layouts]
  t_img = {i.shape[1] for i in img}
  if len(t_img) > 1:
    raise ValueError(f"samples have different tokens per frame {sorted(t_img)}; use one image policy grid")
  t_img = t_img.pop()
  f = max_frames or max(i.shape[0] for i in img)
  tl = max_text or max(lay.text[1] - lay.text[0] for lay in layouts)
  b = len(layouts)
  out = dict(image_index=np.zeros((b, f, t_img), np.int32), frame_valid=np.zeros((b, f), bool),
             image_grid=np.zeros((b, f, 2), np.int32), text_index=np.zeros((b, tl), np.int32),
             text_valid=np.zeros((b, tl), bool))
  for r, (lay, idx) in enumerate(zip(layouts, img)):
    n, (t0, t1) = idx.shape[0], lay.text
    if n > f or t1 - t0 > tl:
      raise ValueError(f"batch row {r}: {n} frames / {t1 - t0} instruction tokens exceed {f} / {tl}")
    out["image_index"][r, :n] = idx
    out["frame_valid"][r, :n] = True
    out["image_grid"][r, :n] = lay.grid
    out["text_index"][r, :t1 - t0] = np.arange(t0, t1)
    out["text_valid"][r, :t1 - t0] = True
  return out


def gather_kv(out: Mapping[str, Array], index: Mapping[str, Array]) -> dict[str, Array]:
  """Per-frame and instruction KV (jittable): image_k/v `[B, L, F, T_img, kv_heads, head_dim]`, text_k/v
  `[B, L, T_text, kv_heads, head_dim]` (zero where invalid), plus the masks and grids of `index`.
  Batch row b is `ipjax.data.kv_store.SampleKV`'s layout for sample b."""
  k = jnp.moveaxis(out["k"], 1, 0)  # [B, L, S, kv, hd]
  v = jnp.moveaxis(out["v"], 1, 0)

  def take(x, idx, valid):
    flat = idx.reshape(idx.shape[0], -1)
    g = jax.vmap(lambda xb, ib: jnp.take(xb, ib, axis=1))(x, flat)  # [B, L, N, kv, hd]
    g = g.reshape(g.shape[:2] + idx.shape[1:] + g.shape[3:])
    m = valid.reshape(valid.shape[0], 1, *valid.shape[1:], *([1] * (g.ndim - valid.ndim - 1)))
    return jnp.where(m, g, 0)

  img_idx, fv = jnp.asarray(index["image_index"]), jnp.asarray(index["frame_valid"])
  txt_idx, tv = jnp.asarray(index["text_index"]), jnp.asarray(index["text_valid"])
  return dict(image_k=take(k, img_idx, fv), image_v=take(v, img_idx, fv), text_k=take(k, txt_idx, tv),
              text_v=take(v, txt_idx, tv), frame_valid=fv, text_valid=tv,
              image_grid=jnp.asarray(index["image_grid"]))


def sample_kv(out: Mapping[str, Array], layouts: Sequence, layers: Sequence[int],
              storage_bf16: bool = True) -> list:
  """The precompute job's per-sample `SampleKV` (numpy; bf16 for storage or float32)."""
  import ml_dtypes

  from ipjax.data.kv_store import SampleKV

  k, v = np.asarray(out["k"], np.float32), np.asarray(out["v"], np.float32)
  cast = (lambda a: a.astype(ml_dtypes.bfloat16)) if storage_bf16 else (lambda a: a)
  res = []
  for b, lay in enumerate(layouts):
    idx = lay.image_index()
    t0, t1 = lay.text
    res.append(SampleKV(
      layers=tuple(layers), image_k=cast(k[:, b][:, idx]), image_v=cast(v[:, b][:, idx]), image_grid=lay.grid,
      text_k=cast(k[:, b, t0:t1]), text_v=cast(v[:, b, t0:t1]), exact=not storage_bf16))
  return res
