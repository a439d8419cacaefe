"""The semantic heads of I-Perceive: 2D grounding (heatmap, visibility, soft-argmax point) and the
target-object mask. Both read a frame's patch tokens together with its semantic tokens (brought to
the patch grid) from the last aggregator layer; the visibility logit reads the camera token.

Outputs are per frame, for the observed frames and the target frame alike.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.grids import patch_centres
from ipjax.model.layers import layer_norm

Array = jax.Array


def soft_argmax(logits: Array, patch: int) -> Array:
  """`logits [..., h, w]` -> expected (x, y) in input-image pixels of the patch centres, `[..., 2]`."""
  h, w = logits.shape[-2:]
  probs = jax.nn.softmax(logits.reshape(logits.shape[:-2] + (h * w,)).astype(jnp.float32), axis=-1)
  probs = probs.reshape(logits.shape)
  xs, ys = patch_centres(w, patch), patch_centres(h, patch)
  return jnp.stack([(probs.sum(-2) * xs).sum(-1), (probs.sum(-1) * ys).sum(-1)], axis=-1)


class GroundingHead(nnx.Module):
  """-> heatmap logits `[B, S, h, w]` (patch grid), visibility logit `[B, S]`, point `[B, S, 2]` (px)."""

  def __init__(self, dim: int, patch: int, *, rngs: nnx.Rngs):
    self.patch = patch
    self.norm = layer_norm(2 * dim, 1e-5, rngs)
    self.heatmap = nnx.Linear(2 * dim, 1, rngs=rngs)
    self.vis_norm = layer_norm(dim, 1e-5, rngs)
    self.visibility = nnx.Linear(dim, 1, rngs=rngs)

  def __call__(self, grid_features: Array, camera_token: Array) -> dict[str, Array]:
    """grid_features `[B, S, h, w, 2D]` (patch + semantic); camera_token `[B, S, D]`."""
    logits = self.heatmap(self.norm(grid_features.astype(jnp.float32)))[..., 0]
    vis = self.visibility(self.vis_norm(camera_token.astype(jnp.float32)))[..., 0]
    return {"heatmap": logits, "visibility": vis, "point": soft_argmax(logits, self.patch)}


class MaskHead(nnx.Module):
  """-> target-object mask logits `[B, S, H, W]`: each patch predicts its patch x patch pixels."""

  def __init__(self, dim: int, patch: int, *, rngs: nnx.Rngs):
    self.patch = patch
    self.norm = layer_norm(2 * dim, 1e-5, rngs)
    self.proj = nnx.Linear(2 * dim, patch * patch, rngs=rngs)

  def __call__(self, grid_features: Array) -> Array:
    b, s, h, w, _ = grid_features.shape
    p = self.patch
    x = self.proj(self.norm(grid_features.astype(jnp.float32))).reshape(b, s, h, w, p, p)
    return x.transpose(0, 1, 2, 4, 3, 5).reshape(b, s, h * p, w * p)
