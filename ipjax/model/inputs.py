"""Checks on the images the geometric pathway takes, with errors a user can act on."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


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
