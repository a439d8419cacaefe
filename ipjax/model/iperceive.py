"""The I-Perceive model (paper section 4, appendix C) on top of the geometric pathway.

Frames: the S observed frames (start first, then context; padded frames marked False in
`frame_mask`), then one latent target frame appended last, so the model sees S + 1 frames.
Tokens per frame: `[camera(1), registers(R), semantic(Ns), patches(h*w)]`. The observed frames'
patches come from DINOv2; the target frame's are learned (a token plus its own learned position
grid, interpolated to the input grid by DINOv2's rule) and the target has its own camera and
register tokens. Semantic tokens (one learned token per frame kind, placed on the patch grid, one
per `semantic_pool`^2 patches) share the patches' RoPE positions, so frame attention grounds them
in their frame's content, and global attention spreads them across frames.

Fusion: after frame block `fusion_layers[j]` (before the global block of that layer), the semantic
tokens of every observed frame cross-attend to that frame's VLM image KV of VLM layer
`vlm_layers[j]`, and the target frame's semantic tokens to the instruction KV (ipjax/model/fusion.py).

Inputs (shapes static under jit):
  images      [B, S, H, W, 3] float in [0, 1], observed frames only (the target image never enters)
  frame_mask  [B, S] bool, True for real frames (frame 0 is always real)
  kv          dict (or None: no fusion, the geometric pathway alone) with
    kv_image_k, kv_image_v  [B, L, S, T_img, kv_heads, head_dim]   L = len(vlm_layers), in their order
    kv_image_mask           [B, S, T_img] bool
    kv_image_grid           [B, S, 2] int (VLM token grid h, w) or kv_image_pos [B, S, T_img, 2] (patch-grid frame)
    kv_text_k, kv_text_v    [B, L, T_txt, kv_heads, head_dim]
    kv_text_mask            [B, T_txt] bool
  (the loader's batch keys `ipjax.model.inputs.KV_KEYS`: a stored array's field name with "kv_" before it)
Outputs: everything per frame over the S + 1 frames (target last), see `IPerceive.__call__`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ipjax import geometry
from ipjax.model.aggregator import Aggregator
from ipjax.model.camera_head import CameraHead
from ipjax.model.config import IPerceiveConfig
from ipjax.model.dino import interpolate_pos_embed
from ipjax.model.dpt_head import DPTHead
from ipjax.model.fusion import CrossFusion, LinearFusion
from ipjax.model.layers import Mlp
from ipjax.model.rope import patch_positions
from ipjax.model.semantic_heads import GroundingHead, MaskHead
from ipjax.grids import vlm_token_positions

Array = jax.Array

GROUNDING_CUE_DIM = 7  # 3D point (3), its visibility (1), start-frame 2D point (2) and visibility (1)


def semantic_grid(h: int, w: int, pool: int) -> tuple[int, int]:
  return -(-h // pool), -(-w // pool)


def semantic_positions(h: int, w: int, pool: int) -> np.ndarray:
  """Cell centres `[hs*ws, 2]` of the semantic grid, in patch units (patch (i, j) at (i, j))."""
  hs, ws = semantic_grid(h, w, pool)
  ys, xs = np.meshgrid((np.arange(hs) + 0.5) * pool - 0.5, (np.arange(ws) + 0.5) * pool - 0.5, indexing="ij")
  return np.stack([ys.reshape(-1), xs.reshape(-1)], axis=-1)


def semantic_to_patch_index(h: int, w: int, pool: int) -> np.ndarray:
  """For each patch (row-major), the index of the semantic cell that covers it."""
  _, ws = semantic_grid(h, w, pool)
  ys, xs = np.meshgrid(np.arange(h) // pool, np.arange(w) // pool, indexing="ij")
  return (ys * ws + xs).reshape(-1)


def stacked_fusion(cfg: IPerceiveConfig, dtype, attention_impl: str, rngs: nnx.Rngs):
  cls = CrossFusion if cfg.fusion == "cross_attention" else LinearFusion
  dim = cfg.geometry.embed_dim

  @nnx.split_rngs(splits=len(cfg.fusion_layers))
  @nnx.vmap(in_axes=(0,), out_axes=0)
  def make(r: nnx.Rngs):
    return cls(dim, cfg.vlm_kv_heads, cfg.vlm_head_dim, query_heads=cfg.query_heads, dtype=dtype,
               rope_base_2d=cfg.fusion_rope_base_2d, rope_base_1d=cfg.fusion_rope_base_1d,
               attention_impl=attention_impl, rngs=r)

  return make(rngs)


def grounded_points(grounding: dict, world_points: Array, frame_mask: Array) -> tuple[Array, Array]:
  """Where the grounding heads put the target in each observed frame: `(point_3d [B, S, 3], vis [B, S])`.

  The heatmap's softmax over patches weights the predicted 3D points (the point head's, start-camera
  frame, scene-scale units; averaged per patch) into one point; vis is the visibility probability
  (0 on padded frames).
  """
  s = frame_mask.shape[1]
  heat = grounding["heatmap"][:, :s].astype(jnp.float32)  # [B, S, h, w]
  b, _, h, w = heat.shape
  probs = jax.nn.softmax(heat.reshape(b, s, h * w), axis=-1)
  pts = world_points[:, :s].astype(jnp.float32)
  ph, pw = pts.shape[2] // h, pts.shape[3] // w
  pts = jnp.clip(pts.reshape(b, s, h, ph, w, pw, 3).mean((3, 5)).reshape(b, s, h * w, 3), -10.0, 10.0)
  point_3d = jnp.einsum("bsp,bspc->bsc", probs, pts)
  vis = jax.nn.sigmoid(grounding["visibility"][:, :s].astype(jnp.float32)) * frame_mask
  return point_3d, vis


def grounding_cue(grounding: dict, world_points: Array, frame_mask: Array, hw: tuple[int, int]) -> Array:
  """What the grounding heads say about the target, as the target camera token's input `[B, 7]`.

  The per-frame grounded points (`grounded_points`) averaged by their frames' visibility, that
  visibility (the largest over frames), and the start frame's soft-argmax point (normalised to
  [-0.5, 0.5]) with its visibility. Gradient-stopped (config docstring).
  """
  point_3d, vis = grounded_points(grounding, world_points, frame_mask)
  weights = vis / (vis.sum(1, keepdims=True) + 1e-6)
  start_xy = grounding["point"][:, 0].astype(jnp.float32) / jnp.asarray([hw[1], hw[0]], jnp.float32) - 0.5
  cue = jnp.concatenate([(weights[..., None] * point_3d).sum(1), vis.max(1, keepdims=True),
                         start_xy * vis[:, :1], vis[:, :1]], axis=-1)
  return jax.lax.stop_gradient(cue)


AIM_VISIBILITY = 0.5  # the visibility above which `target_aim` turns the target camera
# Init scale of the hypothesis tokens (added to the target's camera token, whose entries are O(1)). Small: the
# K copies start as nearly one pose, so once the coordinates all modes share are fitted each copy wins the
# samples on its side and best-of-K pulls them apart. With 1.0 one copy started better on every coordinate,
# won every sample and left the other dead (the two-view toy in tests/test_hypotheses.py).
HYPOTHESIS_TOKEN_STD = 0.05


def aim_target(pose_enc: Array, point: Array, vis: Array, approach: float = 0.0, stand: str = "camera_head",
               always: bool = False) -> Array:
  """`pose_enc [B, S+1, 9]` with the target's camera (last) turned to look at a grounded point of
  `point [B, S, 3]` (start-camera frame) where that frame's `vis [B, S]` exceeds AIM_VISIBILITY, or
  everywhere with `always` (IPerceiveConfig.target_aim, target_stand, target_approach, target_aim_always).

  The point: the start frame's; with stand "start" or `always`, the start frame's when it sees the target,
  else that of the frame that sees it best. The centre: stand "camera_head" keeps the camera head's; stand
  "start" puts it `approach` of the way from the start camera (the origin) to the point."""
  target = pose_enc[:, -1].astype(jnp.float32)
  point, vis = jax.lax.stop_gradient(point), jax.lax.stop_gradient(vis)
  src = jnp.zeros(vis.shape[:1], jnp.int32)
  if stand == "start" or always:
    src = jnp.where(vis[:, 0] > AIM_VISIBILITY, 0, jnp.argmax(vis, axis=1)).astype(jnp.int32)
  p = jnp.take_along_axis(point, src[:, None, None], axis=1)[:, 0]  # [B, 3]
  aimed = geometry.aim_pose_encoding(target, p, centre=approach * p if stand == "start" else None)
  if not always:
    v = jnp.take_along_axis(vis, src[:, None], axis=1)[:, 0]  # [B]
    aimed = jnp.where(v[:, None] > AIM_VISIBILITY, aimed, target)
  return pose_enc.at[:, -1].set(aimed.astype(pose_enc.dtype))


def aim_hypotheses(hypotheses: Array, point: Array, vis: Array, approach: float = 0.0, stand: str = "camera_head",
                   always: bool = False) -> Array:
  """`aim_target` applied to each of the K target hypotheses `[B, K, 9]` (each is the target in turn)."""
  return jnp.stack([aim_target(hypotheses[:, k:k + 1], point, vis, approach, stand, always)[:, 0]
                    for k in range(hypotheses.shape[1])], axis=1)


def select_hypothesis(hypotheses: Array, scores: Array) -> Array:
  """The highest-scoring of `hypotheses [B, K, 9]` by `scores [B, K]`: `[B, 9]` (the model's pose)."""
  best = jnp.argmax(scores, axis=1)
  return jnp.take_along_axis(hypotheses, best[:, None, None], axis=1)[:, 0]


class IPerceive(nnx.Module):
  def __init__(self, cfg: IPerceiveConfig = IPerceiveConfig(), *, dtype=jnp.float32,
               attention_impl: str = "auto", remat: str = "none", rngs: nnx.Rngs):
    self.cfg = cfg
    g = cfg.geometry
    dim = g.embed_dim
    # VGGT's modules, with VGGT's names: initialised from a VGGT checkpoint as they are.
    self.aggregator = Aggregator(g, dtype=dtype, attention_impl=attention_impl, remat=remat, rngs=rngs)
    self.camera_head = CameraHead(g, attention_impl=attention_impl, remat=remat, rngs=rngs) if g.camera_head else None
    self.depth_head = DPTHead(g, 2, "exp", rngs=rngs) if g.depth_head else None
    self.point_head = DPTHead(g, 4, "inv_log", rngs=rngs) if g.point_head else None
    # New in I-Perceive.
    normal = lambda *shape: 0.02 * jax.random.normal(rngs.params(), shape)
    self.semantic_token = nnx.Param(normal(1, 2, 1, dim))  # slot 0: observed frames, slot 1: target
    self.target_camera_token = nnx.Param(normal(1, 1, 1, dim))
    self.target_register_token = nnx.Param(normal(1, 1, g.num_register_tokens, dim))
    self.target_patch_token = nnx.Param(normal(1, 1, dim))
    self.target_pos_embed = nnx.Param(normal(1, 1 + g.patch_grid ** 2, dim))  # DINOv2 layout (cls slot unused)
    self.fusion = stacked_fusion(cfg, dtype, attention_impl, rngs) if cfg.fusion_layers else None
    self.grounding_head = GroundingHead(2 * dim, g.patch_size, rngs=rngs) if cfg.grounding_head else None
    self.mask_head = MaskHead(2 * dim, g.patch_size, rngs=rngs) if cfg.mask_head else None
    if cfg.target_hypotheses > 1:  # config docstring; absent at K = 1, so the paper's model is unchanged
      k = cfg.target_hypotheses
      self.hypothesis_token = nnx.Param(HYPOTHESIS_TOKEN_STD * jax.random.normal(rngs.params(), (k, 2 * dim)))
      self.hypothesis_score = nnx.Linear(2 * dim, k, rngs=rngs)
    if cfg.target_grounding:  # zero-initialised output: an untrained cue leaves the camera head as VGGT's
      self.target_grounding_mlp = Mlp(GROUNDING_CUE_DIM, 2 * dim, 2 * dim, rngs=rngs)
      self.target_grounding_mlp.fc2.kernel.set_value(jnp.zeros_like(self.target_grounding_mlp.fc2.kernel[...]))

  # -------------------------------------------------------------------------------------------- tokens

  def _tokens(self, images: Array) -> tuple[Array, int, int]:
    """All frames' tokens `[B, S+1, P, C]` (target last); returns (tokens, h, w)."""
    g = self.cfg.geometry
    b, s = images.shape[:2]
    h, w = images.shape[2] // g.patch_size, images.shape[3] // g.patch_size
    hs, ws = semantic_grid(h, w, self.cfg.semantic_pool)
    dim = g.embed_dim
    observed = jnp.concatenate([
        self.aggregator.special_tokens(b, s),
        jnp.broadcast_to(self.semantic_token[:, 0:1], (b, s, hs * ws, dim)),
        self.aggregator.patch_tokens(images)], axis=2)
    target_patches = self.target_patch_token[...] + interpolate_pos_embed(self.target_pos_embed[...], h, w)[:, 1:]
    target = jnp.concatenate([
        self.target_camera_token[...][:, :, 0], self.target_register_token[...][:, 0],
        jnp.broadcast_to(self.semantic_token[:, 1], (1, hs * ws, dim)), target_patches], axis=1)
    target = jnp.broadcast_to(target[:, None], (b, 1) + target.shape[1:])
    return jnp.concatenate([observed, target], axis=1), h, w

  # -------------------------------------------------------------------------------------------- fusion

  def _fusion_hook(self, kv: dict, s: int, h: int, w: int):
    """`between(x, layer)` for the aggregator: the fusion at the configured layers, identity elsewhere."""
    cfg, g = self.cfg, self.cfg.geometry
    pool = cfg.semantic_pool
    ns = int(np.prod(semantic_grid(h, w, pool)))
    sem = slice(g.patch_start_idx, g.patch_start_idx + ns)
    q_pos = jnp.asarray(semantic_positions(h, w, pool), jnp.float32)
    b = kv["kv_image_k"].shape[0]
    t_img, t_txt = kv["kv_image_k"].shape[3], kv["kv_text_k"].shape[2]
    if "kv_image_pos" in kv:
      img_pos = jnp.asarray(kv["kv_image_pos"], jnp.float32)
    else:
      img_pos, _ = vlm_token_positions(kv["kv_image_grid"], (h, w), t_img)
    img_pos = img_pos.reshape(b * s, t_img, 2)
    img_valid = kv["kv_image_mask"].reshape(b * s, t_img)
    txt_pos = jnp.broadcast_to(jnp.arange(t_txt, dtype=jnp.float32), (b, t_txt))
    slots = np.full((g.depth,), -1, np.int32)
    slots[list(cfg.fusion_layers)] = np.arange(len(cfg.fusion_layers))
    slots = jnp.asarray(slots)
    fusion_def, fusion_state = nnx.split(self.fusion)

    def fuse(x: Array, j: Array) -> Array:
      layer = nnx.merge(fusion_def, jax.tree.map(lambda a: a[j], fusion_state))
      take = lambda a: jax.lax.dynamic_index_in_dim(a, j, axis=1, keepdims=False)
      obs = x[:, :s, sem].reshape(b * s, ns, -1)
      obs = layer(obs, take(kv["kv_image_k"]).reshape(b * s, t_img, *kv["kv_image_k"].shape[-2:]),
                  take(kv["kv_image_v"]).reshape(b * s, t_img, *kv["kv_image_v"].shape[-2:]), img_valid, q_pos, img_pos)
      text_k, text_v = take(kv["kv_text_k"]), take(kv["kv_text_v"])
      if cfg.observed_read_text:  # the same instruction read as the target's, per observed frame
        per_frame = lambda a: jnp.repeat(a, s, axis=0)
        obs = layer(obs, per_frame(text_k), per_frame(text_v), per_frame(kv["kv_text_mask"]), None,
                    per_frame(txt_pos))
      tgt = layer(x[:, s, sem], text_k, text_v, kv["kv_text_mask"], None, txt_pos)
      semantic = jnp.concatenate([obs.reshape(b, s, ns, -1), tgt[:, None]], axis=1)
      return x.at[:, :, sem].set(semantic.astype(x.dtype))

    def between(x: Array, layer_index: Array) -> Array:
      j = slots[layer_index]
      return jax.lax.cond(j >= 0, lambda x: fuse(x, jnp.maximum(j, 0)), lambda x: x, x)

    return between

  # -------------------------------------------------------------------------------------------- forward

  def __call__(self, images: Array, frame_mask: Array | None = None, kv: dict | None = None) -> dict:
    """-> dict over the S + 1 frames (target last):

    - `pose_enc [B, S+1, 9]`, `pose_enc_list` (per refinement), `target_pose_enc [B, 9]`;
    - `depth [B, S+1, H, W, 1]`, `depth_conf`, `world_points [B, S+1, H, W, 3]`, `world_points_conf`;
    - `grounding`: `heatmap [B, S+1, h, w]`, `visibility [B, S+1]`, `point [B, S+1, 2]` (x, y px);
    - `mask_logits [B, S+1, H, W]`; `layers` {layer: `[B, S+1, P, 2C]`}; `frame_mask [B, S+1]`;
    - with `target_hypotheses` K > 1 also `target_hypotheses [B, K, 9]`, `target_hypotheses_list` and
      `target_scores [B, K]` (`_hypotheses`).
    """
    cfg, g = self.cfg, self.cfg.geometry
    b, s = images.shape[:2]
    if frame_mask is None:
      frame_mask = jnp.ones((b, s), bool)
    full_mask = jnp.concatenate([frame_mask.astype(bool), jnp.ones((b, 1), bool)], axis=1)
    tokens, h, w = self._tokens(images)
    pool = cfg.semantic_pool
    ns = int(np.prod(semantic_grid(h, w, pool)))
    positions = np.concatenate([
        np.zeros((g.patch_start_idx, 2)), semantic_positions(h, w, pool) + 1,
        patch_positions(h, w, 0)], axis=0)  # VGGT's convention: patches at +1, specials at 0
    between = None
    if kv is not None and self.fusion is not None:
      between = self._fusion_hook(kv, s, h, w)
    layers = self.aggregator.run_blocks(tokens, positions, full_mask, between)

    out: dict = {"layers": layers, "frame_mask": full_mask}
    hw = images.shape[2:4]
    patch_start = g.patch_start_idx + ns
    last = layers[g.depth - 1]
    if self.depth_head is not None:
      out["depth"], out["depth_conf"] = self.depth_head(layers, hw, patch_start)
    if self.point_head is not None:
      out["world_points"], out["world_points_conf"] = self.point_head(layers, hw, patch_start)
    if self.grounding_head is not None or self.mask_head is not None:
      patches = last[:, :, patch_start:]
      semantic = last[:, :, g.patch_start_idx:patch_start][:, :, semantic_to_patch_index(h, w, pool)]
      grid = jnp.concatenate([patches, semantic], axis=-1).reshape(b, s + 1, h, w, -1)
      if self.grounding_head is not None:
        out["grounding"] = self.grounding_head(grid, last[:, :, 0])
      if self.mask_head is not None:
        out["mask_logits"] = self.mask_head(grid)
    if self.camera_head is not None:
      camera_in = last
      if cfg.target_grounding:
        cue = grounding_cue(out["grounding"], out["world_points"], frame_mask, hw)
        camera_in = last.at[:, s, 0].add(self.target_grounding_mlp(cue).astype(last.dtype))
      if cfg.target_hypotheses > 1:
        return self._hypotheses(out, camera_in, frame_mask, full_mask)
      poses = self.camera_head(camera_in, full_mask)
      if cfg.target_aim:  # grounded points in the start camera's frame (a context frame's rest on its predicted pose)
        point_3d, vis = grounded_points(out["grounding"], out["world_points"], frame_mask)
        poses = [aim_target(p, point_3d, vis, cfg.target_approach, cfg.target_stand, cfg.target_aim_always)
                 for p in poses]
      out.update(pose_enc_list=poses, pose_enc=poses[-1], target_pose_enc=poses[-1][:, -1])
    return out

  def _hypotheses(self, out: dict, camera_in: Array, frame_mask: Array, full_mask: Array) -> dict:
    """K > 1 (IPerceiveConfig.target_hypotheses): the camera head over the S observed frames and K copies of
    the target frame, each copy's camera token plus its hypothesis token. Adds to `out`:

    - `target_hypotheses_list` (per refinement) of `[B, K, 9]`, `target_hypotheses [B, K, 9]` (the last);
    - `target_scores [B, K]`: one logit per hypothesis (softmax: how likely each is the best one);
    - `pose_enc_list` / `pose_enc [B, S+1, 9]` / `target_pose_enc [B, 9]` as at K = 1, the target being the
      highest-scoring hypothesis (the loss reads the hypotheses, not this selection).
    """
    cfg = self.cfg
    b, s = frame_mask.shape
    k = cfg.target_hypotheses
    tokens = camera_in[:, :, :1]  # [B, S+1, 1, 2C]: the camera head reads each frame's camera token only
    copies = tokens[:, s:] + self.hypothesis_token[...][None, :, None].astype(tokens.dtype)  # [B, K, 1, 2C]
    mask = jnp.concatenate([full_mask[:, :s], jnp.ones((b, k), bool)], axis=1)
    poses = self.camera_head(jnp.concatenate([tokens[:, :s], copies], axis=1), mask)  # per stage [B, S+K, 9]
    hyps = [p[:, s:] for p in poses]
    if cfg.target_aim:
      point_3d, vis = grounded_points(out["grounding"], out["world_points"], frame_mask)
      hyps = [aim_hypotheses(h, point_3d, vis, cfg.target_approach, cfg.target_stand, cfg.target_aim_always)
              for h in hyps]
    scores = self.hypothesis_score(self.camera_head.token_norm(camera_in[:, s, 0].astype(jnp.float32)))
    chosen = [jnp.concatenate([p[:, :s], select_hypothesis(h, scores)[:, None]], axis=1) for p, h in zip(poses, hyps)]
    out.update(pose_enc_list=chosen, pose_enc=chosen[-1], target_pose_enc=chosen[-1][:, -1],
               target_hypotheses_list=hyps, target_hypotheses=hyps[-1], target_scores=scores)
    return out
