"""DINOv2 ViT-L/14 with 4 registers, as VGGT's patch embedder (`aggregator.patch_embed.*`).

Token order inside DINOv2: cls + patches, then the learned position embedding is added (interpolated
to the input grid), then the register tokens are inserted after cls (registers get no position
embedding). VGGT keeps only the normalised patch tokens.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.model.config import GeometryConfig
from ipjax.model.layers import scan, layer_norm, remat_policy, stacked_blocks

Array = jax.Array


class PatchProjection(nnx.Module):
  """The 14x14 / stride-14 conv stem, computed as patchify + matmul (same numbers, faster on CPU).

  `kernel [kh, kw, 3, C]` is the conv kernel in Flax HWIO layout.
  """

  def __init__(self, patch: int, dim: int, *, dtype, rngs: nnx.Rngs):
    self.patch = patch
    self.dtype = dtype
    init = nnx.initializers.lecun_normal()
    self.kernel = nnx.Param(init(rngs.params(), (patch, patch, 3, dim), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((dim,), jnp.float32))

  def __call__(self, x: Array) -> Array:
    """x `[N, H, W, 3]` -> patch features `[N, h*w, C]`, row-major."""
    n, hh, ww, c = x.shape
    p = self.patch
    x = x.reshape(n, hh // p, p, ww // p, p, c).transpose(0, 1, 3, 2, 4, 5)
    x = x.reshape(n, (hh // p) * (ww // p), p * p * c).astype(self.dtype)
    kernel = self.kernel[...].reshape(p * p * c, -1).astype(self.dtype)
    return (x @ kernel).astype(jnp.float32) + self.bias[...]


def interpolate_pos_embed(pos_embed: Array, h: int, w: int) -> Array:
  """DINOv2's rule: the `[1, 1 + G*G, C]` table resized to an h x w patch grid.

  Skipped only when the grid already matches and the input is square; otherwise the patch part is
  resized (bicubic, antialias, size-based: torch `F.interpolate(size=(h, w), antialias=True)`) in fp32.
  """
  g2 = pos_embed.shape[1] - 1
  g = int(round(g2 ** 0.5))
  if h * w == g2 and h == w:
    return pos_embed
  cls_pe = pos_embed[:, :1]
  grid = pos_embed[0, 1:].astype(jnp.float32).reshape(g, g, -1)
  grid = jax.image.resize(grid, (h, w, grid.shape[-1]), method="bicubic", antialias=True)
  return jnp.concatenate([cls_pe, grid.reshape(1, h * w, -1).astype(pos_embed.dtype)], axis=1)


class DinoV2(nnx.Module):
  """`x [N, H, W, 3]` (ImageNet-normalised) -> normalised patch tokens `[N, h*w, C]`."""

  def __init__(self, cfg: GeometryConfig, *, dtype=jnp.float32, attention_impl: str = "auto",
               remat: str = "none", rngs: nnx.Rngs):
    dim = cfg.embed_dim
    self.patch_size = cfg.patch_size
    self.remat = remat
    self.patch_embed = PatchProjection(cfg.patch_size, dim, dtype=dtype, rngs=rngs)
    self.cls_token = nnx.Param(jnp.zeros((1, 1, dim), jnp.float32))
    self.register_tokens = nnx.Param(jnp.zeros((1, cfg.dino_registers, dim), jnp.float32))
    # Unused at inference (DINOv2's masked-image-modelling token); kept so checkpoints round-trip.
    self.mask_token = nnx.Param(jnp.zeros((1, dim), jnp.float32))
    self.pos_embed = nnx.Param(0.02 * jax.random.normal(rngs.params(), (1, 1 + cfg.patch_grid ** 2, dim)))
    self.blocks = stacked_blocks(cfg.dino_depth, rngs, dim=dim, num_heads=cfg.dino_heads,
                                 mlp_ratio=cfg.dino_mlp_ratio, qk_norm=False, eps=1e-6,
                                 layerscale_init=1.0, dtype=dtype, attention_impl=attention_impl)
    self.norm = layer_norm(dim, 1e-6, rngs)
    self.num_registers = cfg.dino_registers

  def __call__(self, x: Array) -> Array:
    n, hh, ww, _ = x.shape
    h, w = hh // self.patch_size, ww // self.patch_size
    tokens = self.patch_embed(x)  # [N, h*w, C]
    cls = jnp.broadcast_to(self.cls_token[...], (n, 1, tokens.shape[-1]))
    tokens = jnp.concatenate([cls, tokens], axis=1) + interpolate_pos_embed(self.pos_embed[...], h, w)
    regs = jnp.broadcast_to(self.register_tokens[...], (n, self.num_registers, tokens.shape[-1]))
    tokens = jnp.concatenate([tokens[:, :1], regs, tokens[:, 1:]], axis=1)

    graphdef, state = nnx.split(self.blocks)

    def body(t, layer_state):
      return nnx.merge(graphdef, layer_state)(t), None

    policy = remat_policy(self.remat)
    if self.remat != "none":
      body = jax.checkpoint(body, policy=policy)
    tokens, _ = scan(body, tokens, state)
    return self.norm(tokens)[:, 1 + self.num_registers:]
