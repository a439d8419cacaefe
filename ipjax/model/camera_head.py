"""VGGT's camera head: iterative refinement of the 9-number pose encoding from camera tokens.

tok = token_norm(layer[-1][:, :, 0])                               [B, S, 2C]
for i in 0..iters-1:
  raw = stop_gradient(raw) (i > 0); e = embed_pose(empty_pose_tokens) if i == 0 else embed_pose(raw)
  shift, scale, gate = poseLN_modulation(e)                         (in that order)
  y = gate * (adaln_norm(tok) * (1 + scale) + shift) + tok
  y = trunk(y)                                                       (attention across the S frames)
  raw = raw + pose_branch(trunk_norm(y))                             (raw = delta on the first pass)
  out_i = activate(raw): T linear, quaternion linear, FoV relu
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.model.config import GeometryConfig
from ipjax.model.layers import scan, Mlp, layer_norm, remat_policy, stacked_blocks

Array = jax.Array


def activate_pose(raw: Array) -> Array:
  """`[..., 9]` raw encoding -> (t linear, quaternion linear, fov relu)."""
  return jnp.concatenate([raw[..., :7], jax.nn.relu(raw[..., 7:])], axis=-1)


class PoseModulation(nnx.Module):
  """`poseLN_modulation = Sequential(SiLU, Linear(2C, 3 * 2C))`; index 1 is the linear."""

  def __init__(self, dim: int, *, rngs: nnx.Rngs):
    self.linear = nnx.Linear(dim, 3 * dim, rngs=rngs)

  def __call__(self, x: Array) -> tuple[Array, Array, Array]:
    return tuple(jnp.split(self.linear(jax.nn.silu(x)), 3, axis=-1))


class CameraHead(nnx.Module):
  """tokens `[B, S, P, 2C]` of the last layer -> list of `iters` pose encodings `[B, S, 9]`.

  The head always computes in float32 (VGGT disables autocast for its heads).
  """

  def __init__(self, cfg: GeometryConfig, *, attention_impl: str = "auto", remat: str = "none",
               rngs: nnx.Rngs):
    dim = 2 * cfg.embed_dim
    self.iters = cfg.camera_iters
    self.remat = remat
    self.token_norm = layer_norm(dim, 1e-5, rngs)
    self.trunk_norm = layer_norm(dim, 1e-5, rngs)
    self.trunk = stacked_blocks(cfg.camera_trunk_depth, rngs, dim=dim, num_heads=cfg.camera_heads,
                                mlp_ratio=cfg.mlp_ratio, qk_norm=False, eps=1e-5,
                                layerscale_init=cfg.layerscale_init, dtype=jnp.float32,
                                attention_impl=attention_impl)
    self.empty_pose_tokens = nnx.Param(jnp.zeros((1, 1, 9), jnp.float32))
    self.embed_pose = nnx.Linear(9, dim, rngs=rngs)
    self.poseLN_modulation = PoseModulation(dim, rngs=rngs)
    self.adaln_norm = layer_norm(dim, 1e-6, rngs, use_affine=False)
    self.pose_branch = Mlp(dim, dim // 2, 9, rngs=rngs)

  def _trunk(self, y: Array, key_mask: Array | None) -> Array:
    graphdef, state = nnx.split(self.trunk)

    def body(x, layer_state):
      return nnx.merge(graphdef, layer_state)(x, None, key_mask), None

    if self.remat != "none":
      body = jax.checkpoint(body, policy=remat_policy(self.remat))
    return scan(body, y, state)[0]

  def __call__(self, last_layer: Array, frame_mask: Array | None = None) -> list[Array]:
    tok = self.token_norm(last_layer[:, :, 0].astype(jnp.float32))  # [B, S, 2C]
    normed = self.adaln_norm(tok)
    raw = None
    outputs = []
    for _ in range(self.iters):
      if raw is None:
        e = self.embed_pose(jnp.broadcast_to(self.empty_pose_tokens[...], tok.shape[:2] + (9,)))
      else:
        # As VGGT: the accumulated pose is detached before each later stage, so stage i's loss
        # reaches only stage i's refinement (and the trunk), not the earlier stages' deltas.
        raw = jax.lax.stop_gradient(raw)
        e = self.embed_pose(raw)
      shift, scale, gate = self.poseLN_modulation(e)
      y = gate * (normed * (1 + scale) + shift) + tok
      y = self._trunk(y, frame_mask)
      delta = self.pose_branch(self.trunk_norm(y))
      raw = delta if raw is None else raw + delta
      outputs.append(activate_pose(raw))
    return outputs
