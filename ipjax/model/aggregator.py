"""VGGT's alternating-attention aggregator.

Each frame carries `[camera(1), registers(R), patches(h*w)]` tokens. For i in 0..depth-1, frame
block i attends within each frame (`[B*S, P, C]`), then global block i attends across all frames of
a sequence (`[B, S*P, C]`). Layer i's output is concat(frame-block-i out, global-block-i out) along
channels, `[B, S, P, 2C]`; only the layers the heads read (`cfg.kept_layers`) are kept.

The 2*depth blocks run as one `lax.scan` over stacked parameters, so compile time does not grow
with depth; the kept outputs are written into a small buffer carried through the scan.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ipjax.model.config import GeometryConfig
from ipjax.model.dino import DinoV2
from ipjax.model.inputs import check_images
from ipjax.model.layers import scan, remat_policy, stacked_blocks
from ipjax.model.rope import patch_positions, rope_tables

Array = jax.Array

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


class Aggregator(nnx.Module):
  """images `[B, S, H, W, 3]` in [0, 1] -> {layer: tokens `[B, S, P, 2C]`} for `cfg.kept_layers`."""

  def __init__(self, cfg: GeometryConfig, *, dtype=jnp.float32, attention_impl: str = "auto",
               remat: str = "none", rngs: nnx.Rngs):
    self.cfg = cfg
    self.remat = remat
    dim = cfg.embed_dim
    self.patch_embed = DinoV2(cfg, dtype=dtype, attention_impl=attention_impl, remat=remat, rngs=rngs)
    # Slot 0 is used by the first frame, slot 1 by every other frame.
    self.camera_token = nnx.Param(1e-6 * jax.random.normal(rngs.params(), (1, 2, 1, dim)))
    self.register_token = nnx.Param(1e-6 * jax.random.normal(rngs.params(), (1, 2, cfg.num_register_tokens, dim)))
    block = dict(dim=dim, num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio, qk_norm=True, eps=1e-5,
                 layerscale_init=cfg.layerscale_init, dtype=dtype, attention_impl=attention_impl)
    self.frame_blocks = stacked_blocks(cfg.depth, rngs, **block)
    self.global_blocks = stacked_blocks(cfg.depth, rngs, **block)

  def patch_tokens(self, images: Array) -> Array:
    """DINOv2 patch tokens `[B, S, h*w, C]` of images `[B, S, H, W, 3]` in [0, 1]."""
    cfg = self.cfg
    check_images(images, cfg.patch_size)
    b, s, hh, ww, _ = images.shape
    x = (images.astype(jnp.float32) - IMAGENET_MEAN) / IMAGENET_STD
    return self.patch_embed(x.reshape(b * s, hh, ww, 3)).reshape(b, s, -1, cfg.embed_dim)

  def special_tokens(self, b: int, s: int) -> Array:
    """Camera and register tokens `[B, S, 1 + R, C]`: slot 0 for frame 0, slot 1 for the others."""
    first = jnp.concatenate([self.camera_token[:, 0:1], self.register_token[:, 0:1]], axis=2)  # [1,1,1+R,C]
    rest = jnp.concatenate([self.camera_token[:, 1:2], self.register_token[:, 1:2]], axis=2)
    special = jnp.concatenate([first, jnp.broadcast_to(rest, (1, s - 1) + rest.shape[2:])], axis=1)
    return jnp.broadcast_to(special, (b,) + special.shape[1:])

  def run_blocks(self, tokens: Array, positions, frame_mask: Array | None = None,
                 between: Callable[[Array, Array], Array] | None = None) -> dict[int, Array]:
    """The alternating blocks over `tokens [B, S, P, C]` with per-frame RoPE `positions [P, 2]`.

    `between(x [B, S, P, C], layer_index) -> x` runs after each frame block, before the global block
    (the I-Perceive fusion hooks in here). Returns {layer: `[B, S, P, 2C]`} for `cfg.kept_layers`.
    """
    cfg = self.cfg
    b, s, p, c = tokens.shape
    head_dim = c // cfg.num_heads
    frame_rope = rope_tables(positions, head_dim, cfg.rope_base)
    global_rope = rope_tables(jnp.tile(jnp.asarray(positions), (s, 1)), head_dim, cfg.rope_base)
    global_mask = None if frame_mask is None else jnp.repeat(frame_mask, p, axis=1)  # [B, S*P]

    kept = cfg.kept_layers
    slots = np.full((cfg.depth,), len(kept), np.int32)  # layers that are not kept write a dummy slot
    slots[list(kept)] = np.arange(len(kept))
    buffer = jnp.zeros((len(kept) + 1, b, s, p, 2 * c), jnp.float32)

    frame_def, frame_state = nnx.split(self.frame_blocks)
    global_def, global_state = nnx.split(self.global_blocks)

    def layer(carry, xs):
      x, buf = carry
      f_state, g_state, slot, index = xs
      x = nnx.merge(frame_def, f_state)(x.reshape(b * s, p, c), frame_rope).reshape(b, s, p, c)
      if between is not None:
        x = between(x, index)
      frame_out = x
      x = nnx.merge(global_def, g_state)(x.reshape(b, s * p, c), global_rope, global_mask).reshape(b, s, p, c)
      buf = jax.lax.dynamic_update_index_in_dim(buf, jnp.concatenate([frame_out, x], -1), slot, axis=0)
      return (x, buf), None

    if self.remat != "none":
      layer = jax.checkpoint(layer, policy=remat_policy(self.remat))
    xs = (frame_state, global_state, jnp.asarray(slots), jnp.arange(cfg.depth))
    (_, buffer), _ = scan(layer, (tokens, buffer), xs)
    return {layer_idx: buffer[k] for k, layer_idx in enumerate(kept)}

  def __call__(self, images: Array, frame_mask: Array | None = None) -> dict[int, Array]:
    """VGGT's aggregator; `frame_mask [B, S]` (True = real frame) keeps padded frames out of global attention."""
    patches = self.patch_tokens(images)
    b, s = patches.shape[:2]
    tokens = jnp.concatenate([self.special_tokens(b, s), patches], axis=2)
    h, w = images.shape[2] // self.cfg.patch_size, images.shape[3] // self.cfg.patch_size
    return self.run_blocks(tokens, patch_positions(h, w, self.cfg.patch_start_idx), frame_mask)
