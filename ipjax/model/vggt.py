"""The geometric pathway as a standalone VGGT: aggregator plus camera, depth and point heads.

Module names follow VGGT's state_dict (`aggregator`, `camera_head`, `depth_head`, `point_head`), so
`convert/vggt.py` maps the official checkpoint onto it by a table. The I-Perceive model builds on
the same aggregator and heads.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.model.aggregator import Aggregator
from ipjax.model.camera_head import CameraHead
from ipjax.model.config import GeometryConfig
from ipjax.model.dpt_head import DPTHead

Array = jax.Array


class VGGT(nnx.Module):
  """images `[B, S, H, W, 3]` in [0, 1] (H, W multiples of the patch size) -> outputs dict:

  - `pose_enc [B, S, 9]` (last refinement), `pose_enc_list` (one per iteration): absT_quaR_FoV of
    world->camera with frame 0 as the world;
  - `depth [B, S, H, W, 1]`, `depth_conf [B, S, H, W]`;
  - `world_points [B, S, H, W, 3]`, `world_points_conf [B, S, H, W]`;
  - `layers`: {layer index: `[B, S, P, 2C]`} aggregator outputs the heads read.

  `frame_mask [B, S]` (True = real frame; frame 0 must be real), when given, keeps padded frames out
  of the global attention and the camera head's trunk, as the I-Perceive model does; their own
  outputs are then meaningless and must be masked by the caller.
  """

  def __init__(self, cfg: GeometryConfig = GeometryConfig(), *, dtype=jnp.float32,
               attention_impl: str = "auto", remat: str = "none", rngs: nnx.Rngs):
    self.cfg = cfg
    self.aggregator = Aggregator(cfg, dtype=dtype, attention_impl=attention_impl, remat=remat, rngs=rngs)
    self.camera_head = (CameraHead(cfg, attention_impl=attention_impl, remat=remat, rngs=rngs)
                        if cfg.camera_head else None)
    self.depth_head = DPTHead(cfg, 2, "exp", rngs=rngs) if cfg.depth_head else None
    self.point_head = DPTHead(cfg, 4, "inv_log", rngs=rngs) if cfg.point_head else None

  def __call__(self, images: Array, frame_mask: Array | None = None) -> dict:
    layers = self.aggregator(images, frame_mask)
    out: dict = {"layers": layers}
    hw = images.shape[2:4]
    if self.camera_head is not None:
      poses = self.camera_head(layers[self.cfg.depth - 1], frame_mask)
      out["pose_enc_list"] = poses
      out["pose_enc"] = poses[-1]
    if self.depth_head is not None:
      out["depth"], out["depth_conf"] = self.depth_head(layers, hw)
    if self.point_head is not None:
      out["world_points"], out["world_points_conf"] = self.point_head(layers, hw)
    return out
