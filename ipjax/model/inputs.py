"""What the model takes: checks on the images the geometric pathway takes, with errors a user can act on,
and the one adapter from a loader batch (ipjax/data/pipeline.py) to the model's arguments, shared by
training and inference."""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ipjax.grids import vlm_token_positions

# The fused VLM KV under the loader's batch names (a stored `SampleKV` field with "kv_" before it, and the
# padding masks); the model reads them as they are, plus `kv_image_pos`.
KV_KEYS = ("kv_image_k", "kv_image_v", "kv_image_mask", "kv_image_grid", "kv_text_k", "kv_text_v", "kv_text_mask")


def check_images(images, patch_size: int) -> None:
  """Raise ValueError unless `images` is `[B, S, H, W, 3]` with H and W multiples of `patch_size`."""
  shape = tuple(images.shape)
  if len(shape) != 5:
    raise ValueError(f"images must be [batch, frames, height, width, 3], got shape {shape}")
  if shape[-1] != 3:
    raise ValueError(f"images must have 3 (RGB) channels last, got {shape[-1]} in shape {shape}")
  h, w = shape[2:4]
  if h % patch_size or w % patch_size:
    raise ValueError(f"image height and width must be multiples of the patch size {patch_size}, got {h}x{w}")


def stack_frames(frames: Sequence[np.ndarray]) -> np.ndarray:
  """Frames `[H, W, 3]` of one sequence -> `[S, H, W, 3]`; all frames must share one size."""
  if not frames:
    raise ValueError("no frames given")
  sizes = sorted({tuple(f.shape) for f in frames})
  if len(sizes) > 1:
    raise ValueError(f"all frames of a sequence must have the same size (resize them first), got {sizes}")
  return np.stack(frames)


def model_inputs(batch: dict, patch: int) -> tuple[jax.Array, jax.Array, dict | None]:
  """(images in [0, 1], frame_mask, kv or None) from a loader batch: the KV keys as they are, plus each
  frame's VLM token positions in the patch grid of the crop actually applied (`crop_box`)."""
  images = batch["images"]
  images = images.astype(jnp.float32) / 255.0 if images.dtype == jnp.uint8 else images
  if "kv_image_k" not in batch:
    return images, batch["frame_mask"], None
  kv = {name: batch[name] for name in KV_KEYS}
  grid = (images.shape[2] // patch, images.shape[3] // patch)
  crop = tuple(batch["crop_box"][..., i:i + 1] for i in range(4))  # each frame's crop of its stored image
  kv["kv_image_pos"], _ = vlm_token_positions(batch["kv_image_grid"], grid, kv["kv_image_k"].shape[3], crop)
  return images, batch["frame_mask"], kv
