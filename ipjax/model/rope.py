"""Rotary position embeddings: VGGT's 2D RoPE (rotate-half, base 100) and a 1D rotate-half RoPE.

2D: the head dim D is split in two halves; the first D/2 channels rotate by the row (y), the last
D/2 by the column (x). Inside each half the rotation is NeoX-style rotate-half: with n = D/4
frequencies theta_j = base^(-2j / (D/2)), the angle table is [p*theta, p*theta] and
out = x*cos + rotate_half(x)*sin, rotate_half([a, b]) = [-b, a]. In VGGT patch positions are
(row+1, col+1) and special tokens sit at (0, 0), an identity rotation.

1D: the same rotate-half over the whole head dim with theta_j = base^(-2j / D) (used for the
instruction tokens' keys in the fusion).

Tables are `[..., T, D]`: `[T, D]` broadcasts over batch and heads; `[N, T, D]` gives each batch
row its own positions.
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


def _angles(pos: Array, dim: int, base: float) -> Array:
  """`pos [...]` -> `[..., dim]` table [p*theta, p*theta], theta_j = base^(-2j/dim)."""
  inv_freq = 1.0 / (base ** (jnp.arange(0, dim, 2, dtype=jnp.float32) / dim))
  ang = pos[..., None] * inv_freq
  return jnp.concatenate([ang, ang], axis=-1)


def rope_tables(positions, head_dim: int, base: float) -> tuple[Array, Array]:
  """2D tables: cos, sin `[..., T, head_dim]` for `positions [..., T, 2]` (float positions allowed)."""
  pos = jnp.asarray(positions, jnp.float32)
  half = head_dim // 2
  angles = jnp.concatenate([_angles(pos[..., 0], half, base), _angles(pos[..., 1], half, base)], axis=-1)
  return jnp.cos(angles), jnp.sin(angles)


def rope_tables_1d(positions, head_dim: int, base: float) -> tuple[Array, Array]:
  """1D tables: cos, sin `[..., T, head_dim]` for `positions [..., T]`."""
  angles = _angles(jnp.asarray(positions, jnp.float32), head_dim, base)
  return jnp.cos(angles), jnp.sin(angles)


def rotate_half(x: Array) -> Array:
  """[..., D] -> [..., D]: (a, b) -> (-b, a) on the two halves, the rotate-half form of RoPE (VGGT, Qwen)."""
  a, b = jnp.split(x, 2, axis=-1)
  return jnp.concatenate([-b, a], axis=-1)


def _tables_for(x: Array, cos: Array, sin: Array) -> tuple[Array, Array]:
  return cos[..., None, :].astype(x.dtype), sin[..., None, :].astype(x.dtype)  # add the heads axis


def apply_rope_1d(x: Array, cos: Array, sin: Array) -> Array:
  """Rotate `x [B, T, H, D]` by 1D tables `[..., T, D]`, in x's dtype."""
  cos, sin = _tables_for(x, cos, sin)
  return x * cos + rotate_half(x) * sin


def apply_rope_2d(x: Array, cos: Array, sin: Array) -> Array:
  """Rotate `x [B, T, H, D]` by 2D tables `[..., T, D]`: rows on the first half, columns on the second."""
  cos, sin = _tables_for(x, cos, sin)
  xy, xx = jnp.split(x, 2, axis=-1)
  cy, cx = jnp.split(cos, 2, axis=-1)
  sy, sx = jnp.split(sin, 2, axis=-1)
  return jnp.concatenate([xy * cy + rotate_half(xy) * sy, xx * cx + rotate_half(xx) * sx], axis=-1)
