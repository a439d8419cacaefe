"""VGGT's 2D rotary position embedding (rotate-half, base 100), and the token positions it uses.

The head dim D is split in two halves: the first D/2 channels rotate by the row (y), the last D/2 by
the column (x). Inside each half the rotation is NeoX-style rotate-half: with n = D/4 frequencies
theta_j = base^(-2j / (D/2)), the angle table is [p*theta, p*theta] and
out = x*cos + rotate_half(x)*sin, rotate_half([a, b]) = [-b, a]. Patch positions are (row+1, col+1);
special tokens sit at (0, 0), an identity rotation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array


def patch_positions(h: int, w: int, num_special: int) -> np.ndarray:
  """Integer (y, x) positions `[num_special + h*w, 2]` of one frame's tokens, patches row-major."""
  ys, xs = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
  patches = np.stack([ys.reshape(-1), xs.reshape(-1)], axis=-1) + 1
  return np.concatenate([np.zeros((num_special, 2), np.int64), patches], axis=0)


def rope_tables(positions: Array | np.ndarray, head_dim: int, base: float) -> tuple[Array, Array]:
  """cos and sin tables `[T, head_dim]` for `positions [T, 2]` (float positions allowed)."""
  half = head_dim // 2
  inv_freq = 1.0 / (base ** (jnp.arange(0, half, 2, dtype=jnp.float32) / half))  # [half/2]
  pos = jnp.asarray(positions, jnp.float32)
  ang_y = pos[:, 0:1] * inv_freq  # [T, half/2]
  ang_x = pos[:, 1:2] * inv_freq
  angles = jnp.concatenate([ang_y, ang_y, ang_x, ang_x], axis=-1)  # [T, head_dim]
  return jnp.cos(angles), jnp.sin(angles)


def _rotate_half(x: Array) -> Array:
  a, b = jnp.split(x, 2, axis=-1)
  return jnp.concatenate([-b, a], axis=-1)


def apply_rope_2d(x: Array, cos: Array, sin: Array) -> Array:
  """Rotate `x [B, T, H, D]` by tables `[T, D]` (broadcast over batch and heads), in x's dtype."""
  cos = cos[:, None, :].astype(x.dtype)
  sin = sin[:, None, :].astype(x.dtype)
  xy, xx = jnp.split(x, 2, axis=-1)
  cy, cx = jnp.split(cos, 2, axis=-1)
  sy, sx = jnp.split(sin, 2, axis=-1)
  out_y = xy * cy + _rotate_half(xy) * sy
  out_x = xx * cx + _rotate_half(xx) * sx
  return jnp.concatenate([out_y, out_x], axis=-1)
