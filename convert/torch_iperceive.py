"""PyTorch reference of the full I-Perceive model (the Flax `ipjax.model.iperceive.IPerceive`).

Over 500 lines on purpose: one file per reference model, so the parity tests compare against one
readable PyTorch program.

Built on the VGGT reference (`convert/torch_vggt.py`): the aggregator, camera head and DPT heads are
VGGT's modules with VGGT's key names, and the new parts carry the Flax model's names:

  semantic_token [1, 2, 1, C]          slot 0: observed frames, slot 1: the target frame
  target_camera_token [1, 1, 1, C], target_register_token [1, 1, R, C]
  target_patch_token [1, 1, C], target_pos_embed [1, 1 + G*G, C]    (DINOv2 layout, cls slot unused)
  fusion.{j}.{norm, q_proj, q_norm, proj}.*, fusion.{j}.gamma        (cross-attention fusion)
  fusion.{j}.{proj.*, gamma}                                          (linear fusion ablation)
  grounding_head.{norm, heatmap, vis_norm, visibility}.*, mask_head.{norm, proj}.*
  target_grounding_mlp.{fc1, fc2}.*                                   (cfg.target_grounding)
  hypothesis_token [K, 2C], hypothesis_score.*                        (cfg.target_hypotheses K > 1)

so an ipjax checkpoint exported by `python -m convert.to_torch` loads here with strict=True and runs.

Inputs (torch tensors; the layout is torch's, channels first, which is the one difference from the
Flax model's inputs):
  images      [B, S, 3, H, W] float RGB in [0, 1], the observed frames (start first, then context)
  frame_mask  [B, S] bool, True for real frames (frame 0 is always real); None = all real
  kv          None (the geometric pathway alone) or a dict with the Flax model's keys and shapes
              (kv_image_k ... kv_text_mask, `ipjax.model.inputs.KV_KEYS`; listed in ipjax/model/iperceive.py)
Outputs: the Flax model's dict over the S + 1 frames (target last): pose_enc [B, S+1, 9], pose_enc_list,
target_pose_enc [B, 9], depth [B, S+1, H, W, 1], depth_conf, world_points [B, S+1, H, W, 3],
world_points_conf, grounding {heatmap [B, S+1, h, w], visibility [B, S+1], point [B, S+1, 2]},
mask_logits [B, S+1, H, W], layers {layer: [B, S+1, P, 2C]}, frame_mask [B, S+1].

Switches beyond the paper (IPerceiveConfig): `observed_read_text`, the observed frames' semantic tokens
read the instruction after their image KV, through the same fusion layer; `target_grounding`, the target
frame's camera token gets an MLP of the grounding cue (`grounding_cue`) before the camera head;
`target_aim`, the target camera is turned to look at a frame's grounded point (`aim_target`), standing at its
own centre or (`target_stand`) the start camera's, moved `target_approach` toward the point; with
`target_aim_always` wherever the frames' visibility is; `target_hypotheses` K > 1, the camera head runs over
the observed frames and K copies of the target's camera token (each plus its row of `hypothesis_token`), and
`hypothesis_score` (linear, on the camera head's token_norm of the target's camera token) scores them: the
outputs then add target_hypotheses [B, K, 9], target_hypotheses_list and target_scores [B, K], and the
target slot of pose_enc is the highest-scoring hypothesis.

Everything runs in float32, written from the architecture as the Flax docstrings state it (not by
translating the Flax code line by line), so that the parity tests compare two implementations.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from convert.torch_vggt import (
    EPS, Mlp, VGGTReference, apply_rope_2d, interpolate_pos_embed, load_state_dict_file, perturb_,
    rope_2d_tables, token_positions,
)
from ipjax.model.config import IPerceiveConfig, from_dict

FUSION_NORM_EPS = 1e-5  # LayerNorm on the semantic tokens before the query projection
QUERY_NORM_EPS = 1e-6  # per-head RMSNorm of the queries (as the VLM's own q_norm)
GROUNDING_CUE_DIM = 7  # target 3D point (3), its visibility (1), start-frame 2D point (2), its visibility (1)
POINT_CLIP = 10.0  # |coordinate| bound of the per-patch predicted points the cue averages (scene-scale units)
TOKEN_INIT_STD = 0.02  # the new learned tokens (training from scratch only; loaded weights replace it)
HYPOTHESIS_TOKEN_STD = 0.05  # the hypothesis tokens' init (from scratch only): the K copies start nearly alike
CONFIG_METADATA_KEY = "ipjax_config"  # safetensors __metadata__ entry holding the model config (JSON)


# ----------------------------------------------------------------------------------------------------------
# Geometry of the semantic tokens and of the VLM tokens, in the shared patch-grid frame.


def semantic_grid(h: int, w: int, pool: int) -> tuple[int, int]:
  """Semantic cells per side: one per pool x pool patches, the last row/column may be partial."""
  return math.ceil(h / pool), math.ceil(w / pool)


def semantic_cell_centres(h: int, w: int, pool: int) -> torch.Tensor:
  """[hs*ws, 2] float32 (row, col) cell centres, in patch units with patch (i, j) at (i, j).

  Cell (a, b) covers patches [a*pool, (a+1)*pool) x [b*pool, (b+1)*pool); its centre is the mean of
  those patch coordinates for a full cell, i.e. a*pool + (pool-1)/2 (partial cells keep the full-cell
  centre)."""
  hs, ws = semantic_grid(h, w, pool)
  rows = torch.arange(hs, dtype=torch.float64) * pool + (pool - 1) / 2
  cols = torch.arange(ws, dtype=torch.float64) * pool + (pool - 1) / 2
  grid = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1)
  return grid.reshape(-1, 2).float()


def patch_to_cell(h: int, w: int, pool: int) -> torch.Tensor:
  """[h*w] int64: for each patch (row-major) the index of the semantic cell it lies in."""
  _, ws = semantic_grid(h, w, pool)
  rows = torch.arange(h) // pool
  cols = torch.arange(w) // pool
  return (rows[:, None] * ws + cols[None, :]).reshape(-1)


def vlm_token_positions(grid: torch.Tensor, geo_hw: tuple[int, int], t_max: int) -> torch.Tensor:
  """VLM image tokens in the patch-grid frame (the mapping of ipjax/grids.py, no crop).

  grid [..., 2] int: each frame's VLM token grid (h, w). Token t sits at (r, c) = (t // w, t % w); its
  centre ((r + 0.5) / h, (c + 0.5) / w) in normalised image coordinates maps to patch coordinates
  (y * Hp - 0.5, x * Wp - 0.5). Returns [..., t_max, 2] float32; slots past h*w hold 0 (they are masked
  by kv_image_mask anyway).
  """
  grid = grid.long()
  hv = grid[..., 0:1].clamp(min=1)
  wv = grid[..., 1:2].clamp(min=1)
  t = torch.arange(t_max, device=grid.device)
  r, c = t // wv, t % wv
  y = (r.float() + 0.5) / hv.float()
  x = (c.float() + 0.5) / wv.float()
  pos = torch.stack([y * float(geo_hw[0]) - 0.5, x * float(geo_hw[1]) - 0.5], dim=-1)
  inside = (t < grid[..., 0:1] * grid[..., 1:2])[..., None]
  return torch.where(inside, pos, torch.zeros((), dtype=pos.dtype))


def rope_1d_tables(pos: torch.Tensor, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
  """cos, sin [..., T, head_dim] of a rotate-half 1D rotary embedding for positions pos [..., T]:
  frequencies base^(-2j/head_dim), angles repeated twice (first half, second half)."""
  inv_freq = 1.0 / (base ** (torch.arange(0, head_dim, 2, device=pos.device).float() / head_dim))
  ang = pos.float()[..., None] * inv_freq
  ang = torch.cat([ang, ang], dim=-1)
  return ang.cos(), ang.sin()


def apply_rope_1d(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
  """x [..., T, D] rotated by tables broadcasting to it: x cos + rotate_half(x) sin, with
  rotate_half([a, b]) = [-b, a]."""
  a, b = x.chunk(2, dim=-1)
  return x * cos + torch.cat([-b, a], dim=-1) * sin


def masked_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     key_valid: torch.Tensor) -> torch.Tensor:
  """softmax(q k^T / sqrt(D)) v over [N, heads, T, D] with key_valid [N, T_k] (True = attend).

  Written out (not SDPA) so that a row whose keys are all padding stays finite (uniform weights); the
  caller zeroes such rows' update."""
  scores = (q * q.shape[-1] ** -0.5) @ k.transpose(-1, -2)  # [N, heads, T_q, T_k]
  scores = scores.masked_fill(~key_valid[:, None, None, :], torch.finfo(scores.dtype).min)
  return scores.softmax(dim=-1) @ v


# ----------------------------------------------------------------------------------------------------------
# Fusion (paper eq. 2): s' = s + gamma * proj(attn(W_q s, K, V)).


class CrossFusion(nn.Module):
  """Semantic tokens cross-attend to one VLM layer's keys and values (used as given).

  Queries: LayerNorm -> q_proj to query_heads x head_dim -> per-head RMSNorm (the VLM's own q_norm scale).
  2D mode (observed frames): rotary on queries and keys from their patch-grid positions (base
  rope_base_2d). 1D mode (target frame): rotary on the instruction keys only, positions 0, 1, ... (base
  rope_base_1d). With more query heads than KV heads, query head i reads KV head i // (query/kv). The
  update is gated per channel by gamma (zero at init) and is zero for a row with no valid key.
  """

  def __init__(self, dim: int, kv_heads: int, head_dim: int, query_heads: int, rope_base_2d: float,
               rope_base_1d: float):
    super().__init__()
    self.kv_heads, self.head_dim, self.query_heads = kv_heads, head_dim, query_heads
    self.rope_base_2d, self.rope_base_1d = rope_base_2d, rope_base_1d
    self.norm = nn.LayerNorm(dim, eps=FUSION_NORM_EPS)
    self.q_proj = nn.Linear(dim, query_heads * head_dim)
    self.q_norm = nn.RMSNorm(head_dim, eps=QUERY_NORM_EPS)
    self.proj = nn.Linear(query_heads * head_dim, dim)
    self.gamma = nn.Parameter(torch.zeros(dim))

  def forward(self, s: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_valid: torch.Tensor,
              q_pos: torch.Tensor | None, k_pos: torch.Tensor) -> torch.Tensor:
    """s [N, Q, C]; k, v [N, T, kv_heads, head_dim]; key_valid [N, T] bool.
    2D: q_pos [Q, 2], k_pos [N, T, 2]. 1D (q_pos None): k_pos [N, T]. Returns s' [N, Q, C]."""
    N, Q, _ = s.shape
    q = self.q_norm(self.q_proj(self.norm(s)).reshape(N, Q, self.query_heads, self.head_dim))
    q, k, v = q.transpose(1, 2), k.float().transpose(1, 2), v.float().transpose(1, 2)  # [N, heads, T, D]
    if q_pos is not None:
      q = apply_rope_2d(q, *rope_2d_tables(q_pos, self.head_dim, self.rope_base_2d))
      cos, sin = rope_2d_tables(k_pos, self.head_dim, self.rope_base_2d)  # [N, T, D]
      k = apply_rope_2d(k, cos[:, None], sin[:, None])
    else:
      cos, sin = rope_1d_tables(k_pos, self.head_dim, self.rope_base_1d)
      k = apply_rope_1d(k, cos[:, None], sin[:, None])
    groups = self.query_heads // self.kv_heads
    k, v = k.repeat_interleave(groups, dim=1), v.repeat_interleave(groups, dim=1)
    key_valid = key_valid.bool()
    out = masked_attention(q, k, v, key_valid).transpose(1, 2).reshape(N, Q, -1)
    update = self.proj(out) * self.gamma
    return s + update * key_valid.any(dim=-1).to(update.dtype)[:, None, None]


class LinearFusion(nn.Module):
  """The paper's ablation: the mean over valid tokens of (K, V) concatenated per head, projected and gated."""

  def __init__(self, dim: int, kv_heads: int, head_dim: int, **_):
    super().__init__()
    self.proj = nn.Linear(2 * kv_heads * head_dim, dim)
    self.gamma = nn.Parameter(torch.zeros(dim))

  def forward(self, s: torch.Tensor, k: torch.Tensor, v: torch.Tensor, key_valid: torch.Tensor,
              q_pos=None, k_pos=None) -> torch.Tensor:
    kv = torch.cat([k, v], dim=-1).flatten(2).float()  # [N, T, kv_heads * 2 * head_dim]
    weight = key_valid.float()[..., None]
    pooled = (kv * weight).sum(1) / weight.sum(1).clamp(min=1.0)
    has_keys = (weight.sum(1) > 0).float()  # [N, 1]: rows without a valid key get no update
    return s + (self.proj(pooled) * self.gamma * has_keys)[:, None, :]


# ----------------------------------------------------------------------------------------------------------
# Semantic heads.


def soft_argmax(logits: torch.Tensor, patch: int) -> torch.Tensor:
  """logits [..., h, w] -> [..., 2], the expected (x, y) pixel position of the patch centres under
  softmax(logits)."""
  h, w = logits.shape[-2:]
  probs = logits.flatten(-2).softmax(dim=-1).unflatten(-1, (h, w))
  xs = (torch.arange(w, dtype=torch.float32) + 0.5) * patch
  ys = (torch.arange(h, dtype=torch.float32) + 0.5) * patch
  return torch.stack([(probs.sum(-2) * xs).sum(-1), (probs.sum(-1) * ys).sum(-1)], dim=-1)


class GroundingHead(nn.Module):
  """Per frame: heatmap logits on the patch grid from (patch, semantic) features, a visibility logit from
  the camera token, and the soft-argmax point in input pixels. dim = the aggregator layer width (2C)."""

  def __init__(self, dim: int, patch: int):
    super().__init__()
    self.patch = patch
    self.norm = nn.LayerNorm(2 * dim, eps=EPS)
    self.heatmap = nn.Linear(2 * dim, 1)
    self.vis_norm = nn.LayerNorm(dim, eps=EPS)
    self.visibility = nn.Linear(dim, 1)

  def forward(self, grid_features: torch.Tensor, camera_token: torch.Tensor) -> dict[str, torch.Tensor]:
    """grid_features [B, S, h, w, 2*dim]; camera_token [B, S, dim]."""
    logits = self.heatmap(self.norm(grid_features))[..., 0]
    vis = self.visibility(self.vis_norm(camera_token))[..., 0]
    return {"heatmap": logits, "visibility": vis, "point": soft_argmax(logits, self.patch)}


class MaskHead(nn.Module):
  """Target-object mask logits [B, S, H, W]: each patch's features predict its patch x patch pixels
  (channel a * patch + b is pixel row a, column b inside the patch)."""

  def __init__(self, dim: int, patch: int):
    super().__init__()
    self.patch = patch
    self.norm = nn.LayerNorm(2 * dim, eps=EPS)
    self.proj = nn.Linear(2 * dim, patch * patch)

  def forward(self, grid_features: torch.Tensor) -> torch.Tensor:
    B, S, h, w, _ = grid_features.shape
    p = self.patch
    x = self.proj(self.norm(grid_features)).reshape(B, S, h, w, p, p)
    return x.permute(0, 1, 2, 4, 3, 5).reshape(B, S, h * p, w * p)


def grounded_points(grounding: Mapping[str, torch.Tensor], world_points: torch.Tensor,
                    frame_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
  """Per observed frame s of S: the heatmap-weighted 3D point p_s [B, S, 3] and its visibility v_s [B, S].

    p_s = sum over patches of softmax(heatmap_s) * (frame s's points averaged over each patch, each
          coordinate clipped to +-10);   v_s = sigmoid(visibility_s) * frame_mask_s
  grounding over >= S frames (heatmap [B, *, h, w], visibility [B, *]); world_points [B, *, H, W, 3].
  """
  S = frame_mask.shape[1]
  heat = grounding["heatmap"][:, :S].float()
  B, _, h, w = heat.shape
  probs = heat.flatten(-2).softmax(dim=-1)  # [B, S, h*w]
  pts = world_points[:, :S].float()
  ph, pw = pts.shape[2] // h, pts.shape[3] // w
  per_patch = pts.reshape(B, S, h, ph, w, pw, 3).mean(dim=(3, 5)).clamp(-POINT_CLIP, POINT_CLIP)
  target_3d = (probs[..., None] * per_patch.reshape(B, S, h * w, 3)).sum(2)  # [B, S, 3]
  vis = grounding["visibility"][:, :S].float().sigmoid() * frame_mask.float()  # [B, S]
  return target_3d, vis


def grounding_cue(grounding: Mapping[str, torch.Tensor], world_points: torch.Tensor, frame_mask: torch.Tensor,
                  hw: tuple[int, int]) -> torch.Tensor:
  """The grounding heads' answer about the target, [B, 7], detached (the pose reads it as an input):
  [sum_s v_s p_s / (sum_s v_s + 1e-6), max_s v_s, (point_0 / (W, H) - 0.5) * v_0, v_0] with p_s, v_s from
  `grounded_points`, point [B, *, 2] px, frame_mask [B, S] the observed frames, hw = (H, W)."""
  H, W = hw
  target_3d, vis = grounded_points(grounding, world_points, frame_mask)
  point_3d = (vis[..., None] * target_3d).sum(1) / (vis.sum(1, keepdim=True) + 1e-6)
  start = grounding["point"][:, 0].float() / torch.tensor([float(W), float(H)]) - 0.5  # [B, 2] in [-.5, .5]
  v0 = vis[:, :1]
  return torch.cat([point_3d, vis.max(dim=1, keepdim=True).values, start * v0, v0], dim=-1).detach()


AIM_VISIBILITY = 0.5


def _quat_xyzw_to_rot(q: torch.Tensor) -> torch.Tensor:
  """Unit-normalised XYZW quaternions [..., 4] -> rotation matrices [..., 3, 3] (Hamilton convention)."""
  x, y, z, w = (q / q.norm(dim=-1, keepdim=True)).unbind(-1)
  return torch.stack([
      torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
      torch.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
      torch.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def _rot_to_quat_xyzw(r: torch.Tensor) -> torch.Tensor:
  """Rotation matrices [..., 3, 3] -> XYZW quaternions with w >= 0: per matrix, the read-off whose squared
  component (from the diagonal) is largest."""
  tr = r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2]
  sq = torch.stack([1 + 2 * r[..., 0, 0] - tr, 1 + 2 * r[..., 1, 1] - tr, 1 + 2 * r[..., 2, 2] - tr, 1 + tr], -1)
  k = sq.argmax(-1, keepdim=True)  # 4 q_k^2 is sq[k]; divide the others by 4 q_k
  qk = 0.5 * sq.gather(-1, k).clamp(min=1e-12).sqrt()
  off = {  # 4 q_k q_j for the other j, by k
      0: lambda: (r[..., 1, 0] + r[..., 0, 1], r[..., 0, 2] + r[..., 2, 0], r[..., 2, 1] - r[..., 1, 2]),
      1: lambda: (r[..., 1, 0] + r[..., 0, 1], r[..., 1, 2] + r[..., 2, 1], r[..., 0, 2] - r[..., 2, 0]),
      2: lambda: (r[..., 0, 2] + r[..., 2, 0], r[..., 1, 2] + r[..., 2, 1], r[..., 1, 0] - r[..., 0, 1]),
      3: lambda: (r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1])}
  order = {0: (0, 1, 2, 3), 1: (1, 0, 2, 3), 2: (2, 0, 1, 3), 3: (3, 0, 1, 2)}  # k first, then the others
  cands = []
  for kk in range(4):
    vals = [qk[..., 0]] + [o / (4 * qk[..., 0]) for o in off[kk]()]
    q = torch.zeros(r.shape[:-2] + (4,), dtype=r.dtype)
    for slot, v in zip(order[kk], vals):
      q[..., slot] = v
    cands.append(q)
  q = torch.stack(cands, -2).gather(-2, k[..., None].expand(*k.shape[:-1], 1, 4))[..., 0, :]
  return torch.where(q[..., 3:] < 0, -q, q)


def aim_target(pose_enc: torch.Tensor, points: torch.Tensor, vis: torch.Tensor, approach: float = 0.0,
               stand: str = "camera_head", always: bool = False) -> torch.Tensor:
  """pose_enc [B, S+1, 9] with the target's camera (last) turned to look at a frame's grounded point
  (points [B, S, 3]) where that frame's vis [B, S] > 0.5 (everywhere with `always`, cfg.target_aim_always):
  z = unit(point - C), x = unit(y_old x z), y = z x x, t = -R C (cfg.target_aim). stand "camera_head"
  (cfg.target_stand): C the camera's own centre, the frame the start frame (unless `always`). stand "start":
  the start frame if it sees the target, else the most visible one, and C = approach * point
  (cfg.target_approach; the start camera is the origin)."""
  enc = pose_enc[:, -1].float()
  rows = torch.arange(points.shape[0])
  frame = torch.zeros_like(rows)
  if stand == "start" or always:
    frame = torch.where(vis[:, 0] > AIM_VISIBILITY, frame, vis.argmax(dim=1))
  point, vis = points.detach()[rows, frame], vis.detach()[rows, frame]
  rot = _quat_xyzw_to_rot(enc[:, 3:7])  # world-to-camera
  centre = approach * point if stand == "start" else -(rot.transpose(-1, -2) @ enc[:, :3, None])[..., 0]
  unit = lambda v: v / v.norm(dim=-1, keepdim=True).clamp(min=1e-6)
  z = unit(point - centre)
  x = unit(torch.cross(rot[:, 1], z, dim=-1))
  new_rot = torch.stack([x, torch.cross(z, x, dim=-1), z], dim=-2)
  aimed = torch.cat([-(new_rot @ centre[..., None])[..., 0], _rot_to_quat_xyzw(new_rot), enc[:, 7:9]], -1)
  out = pose_enc.clone()
  out[:, -1] = (aimed if always else torch.where(vis[:, None] > AIM_VISIBILITY, aimed, enc)).to(pose_enc.dtype)
  return out


def aim_hypotheses(hypotheses: torch.Tensor, points: torch.Tensor, vis: torch.Tensor, approach: float = 0.0,
                   stand: str = "camera_head", always: bool = False) -> torch.Tensor:
  """hypotheses [B, K, 9], each turned by `aim_target` as if it were the target frame."""
  return torch.cat([aim_target(hypotheses[:, k:k + 1], points, vis, approach, stand, always)
                    for k in range(hypotheses.shape[1])], dim=1)


# ----------------------------------------------------------------------------------------------------------
# The model.


class IPerceiveReference(VGGTReference):
  """I-Perceive: VGGT's network (inherited, `self.cfg` is its GeometryConfig) plus semantic tokens, the
  latent target frame, the fusion layers and the semantic heads. `self.model_cfg` is the IPerceiveConfig."""

  def __init__(self, cfg: IPerceiveConfig = IPerceiveConfig()):
    super().__init__(cfg.geometry)
    self.model_cfg = cfg
    g = cfg.geometry
    C = g.embed_dim
    self.semantic_token = nn.Parameter(torch.zeros(1, 2, 1, C))
    self.target_camera_token = nn.Parameter(torch.zeros(1, 1, 1, C))
    self.target_register_token = nn.Parameter(torch.zeros(1, 1, g.num_register_tokens, C))
    self.target_patch_token = nn.Parameter(torch.zeros(1, 1, C))
    self.target_pos_embed = nn.Parameter(torch.zeros(1, 1 + g.patch_grid ** 2, C))
    fusion_cls = CrossFusion if cfg.fusion == "cross_attention" else LinearFusion
    self.fusion = nn.ModuleList([
        fusion_cls(C, cfg.vlm_kv_heads, cfg.vlm_head_dim, query_heads=cfg.query_heads,
                   rope_base_2d=cfg.fusion_rope_base_2d, rope_base_1d=cfg.fusion_rope_base_1d)
        for _ in cfg.fusion_layers])
    self.grounding_head = GroundingHead(2 * C, g.patch_size) if cfg.grounding_head else None
    self.mask_head = MaskHead(2 * C, g.patch_size) if cfg.mask_head else None
    self.target_grounding_mlp = Mlp(GROUNDING_CUE_DIM, 2 * C, 2 * C) if cfg.target_grounding else None
    K = cfg.target_hypotheses
    self.hypothesis_token = nn.Parameter(torch.zeros(K, 2 * C)) if K > 1 else None
    self.hypothesis_score = nn.Linear(2 * C, K) if K > 1 else None
    with torch.no_grad():
      if self.target_grounding_mlp is not None:  # zero output at init: the camera head starts as VGGT's
        nn.init.zeros_(self.target_grounding_mlp.fc2.weight)
        nn.init.zeros_(self.target_grounding_mlp.fc2.bias)
      for t in (self.semantic_token, self.target_camera_token, self.target_register_token,
                self.target_patch_token, self.target_pos_embed):
        nn.init.normal_(t, std=TOKEN_INIT_STD)
      if self.hypothesis_token is not None:
        nn.init.normal_(self.hypothesis_token, std=HYPOTHESIS_TOKEN_STD)

  # ------------------------------------------------------------------------------------------------ tokens

  def _tokens(self, images: torch.Tensor) -> torch.Tensor:
    """[B, S+1, P, C]: observed frames [camera, registers, semantic, DINOv2 patches], then the target
    frame [target camera, target registers, target semantic, learned patches]."""
    g, pool = self.cfg, self.model_cfg.semantic_pool
    B, S, _, H, W = images.shape
    h, w = H // g.patch_size, W // g.patch_size
    ns = math.prod(semantic_grid(h, w, pool))
    C = g.embed_dim
    agg = self.aggregator
    observed = torch.cat([agg.special_tokens(B, S), self.semantic_token[:, :1].expand(B, S, ns, C),
                          agg.patch_tokens(images)], dim=2)
    pos_embed = interpolate_pos_embed(self.target_pos_embed, g.patch_grid, h, w, square_image=H == W)
    target = torch.cat([self.target_camera_token[:, 0], self.target_register_token[:, 0],
                        self.semantic_token[:, 1].expand(1, ns, C),
                        self.target_patch_token + pos_embed[:, 1:]], dim=1)  # [1, P, C]
    return torch.cat([observed, target[:, None].expand(B, 1, -1, -1)], dim=1)

  def _positions(self, h: int, w: int) -> torch.Tensor:
    """[P, 2] float RoPE positions of one frame: specials at 0, semantic cells and patches at their
    patch-grid position + 1 (VGGT's convention)."""
    g = self.cfg
    specials = torch.zeros(g.patch_start_idx, 2)
    semantic = semantic_cell_centres(h, w, self.model_cfg.semantic_pool) + 1
    patches = token_positions(h, w, 0).float()  # already at (i + 1, j + 1)
    return torch.cat([specials, semantic, patches], dim=0)

  # ------------------------------------------------------------------------------------------------ fusion

  def _fusion_hook(self, kv: Mapping[str, torch.Tensor], S: int, h: int, w: int):
    cfg, g = self.model_cfg, self.cfg
    ns = math.prod(semantic_grid(h, w, cfg.semantic_pool))
    s0, s1 = g.patch_start_idx, g.patch_start_idx + ns
    B, _, _, T_img, kvh, hd = kv["kv_image_k"].shape
    T_txt = kv["kv_text_k"].shape[2]
    q_pos = semantic_cell_centres(h, w, cfg.semantic_pool)  # [ns, 2], no +1: keys use the same frame
    if "kv_image_pos" in kv:
      img_pos = kv["kv_image_pos"].float()
    else:
      img_pos = vlm_token_positions(kv["kv_image_grid"], (h, w), T_img)
    img_pos = img_pos.reshape(B * S, T_img, 2)
    img_valid = kv["kv_image_mask"].bool().reshape(B * S, T_img)
    txt_pos = torch.arange(T_txt, dtype=torch.float32).expand(B, T_txt)
    slot = {layer: j for j, layer in enumerate(cfg.fusion_layers)}

    def between(x: torch.Tensor, i: int) -> torch.Tensor:
      if i not in slot:
        return x
      j = slot[i]
      fuse = self.fusion[j]
      image_k = kv["kv_image_k"][:, j].reshape(B * S, T_img, kvh, hd)
      image_v = kv["kv_image_v"][:, j].reshape(B * S, T_img, kvh, hd)
      obs = fuse(x[:, :S, s0:s1].reshape(B * S, ns, -1), image_k, image_v, img_valid, q_pos, img_pos)
      if cfg.observed_read_text:  # then the instruction, as the target reads it, once per observed frame
        per_frame = lambda t: t.repeat_interleave(S, dim=0)  # [B, ...] -> [B*S, ...], sample-major
        obs = fuse(obs, per_frame(kv["kv_text_k"][:, j]), per_frame(kv["kv_text_v"][:, j]),
                   per_frame(kv["kv_text_mask"].bool()), None, per_frame(txt_pos))
      tgt = fuse(x[:, S, s0:s1], kv["kv_text_k"][:, j], kv["kv_text_v"][:, j], kv["kv_text_mask"].bool(), None,
                 txt_pos)
      obs = obs.reshape(B, S, ns, -1)
      semantic = torch.cat([obs, tgt[:, None]], dim=1)
      return torch.cat([x[:, :, :s0], semantic, x[:, :, s1:]], dim=2)

    return between

  # ------------------------------------------------------------------------------------------------ forward

  def forward(self, images: torch.Tensor, frame_mask: torch.Tensor | None = None,
              kv: Mapping[str, torch.Tensor] | None = None) -> dict:
    cfg, g = self.model_cfg, self.cfg
    images = self._check_images(images)
    B, S, _, H, W = images.shape
    h, w = H // g.patch_size, W // g.patch_size
    if frame_mask is None:
      frame_mask = torch.ones(B, S, dtype=torch.bool)
    frame_mask = torch.as_tensor(frame_mask).bool()
    if frame_mask.shape != (B, S):
      raise ValueError(f"frame_mask must be [B, S] = [{B}, {S}], got shape {tuple(frame_mask.shape)}")
    full_mask = torch.cat([frame_mask, torch.ones(B, 1, dtype=torch.bool)], dim=1)  # [B, S+1]
    between = None
    if kv is not None and len(self.fusion):
      kv = {k: torch.as_tensor(v) for k, v in kv.items()}
      between = self._fusion_hook(kv, S, h, w)
    layers = self.aggregator.run_blocks(self._tokens(images), self._positions(h, w), full_mask, between)

    out: dict = {"layers": layers, "frame_mask": full_mask}
    ns = math.prod(semantic_grid(h, w, cfg.semantic_pool))
    patch_start = g.patch_start_idx + ns
    last = layers[g.depth - 1]
    if self.depth_head is not None:
      out["depth"], out["depth_conf"] = self.depth_head(layers, H, W, patch_start)
    if self.point_head is not None:
      out["world_points"], out["world_points_conf"] = self.point_head(layers, H, W, patch_start)
    if self.grounding_head is not None or self.mask_head is not None:
      semantic = last[:, :, g.patch_start_idx:patch_start][:, :, patch_to_cell(h, w, cfg.semantic_pool)]
      grid = torch.cat([last[:, :, patch_start:], semantic], dim=-1).reshape(B, S + 1, h, w, -1)
      if self.grounding_head is not None:
        out["grounding"] = self.grounding_head(grid, last[:, :, 0])
      if self.mask_head is not None:
        out["mask_logits"] = self.mask_head(grid)
    if self.camera_head is not None:  # last: with target_grounding it reads the grounding and point heads
      camera_in = last
      if self.target_grounding_mlp is not None:
        cue = grounding_cue(out["grounding"], out["world_points"], frame_mask, (H, W))
        camera_in = last.clone()
        camera_in[:, S, 0] = last[:, S, 0] + self.target_grounding_mlp(cue)
      if self.hypothesis_token is not None:
        return self._hypotheses(out, camera_in, frame_mask)
      poses = self.camera_head(camera_in, full_mask)
      if self.model_cfg.target_aim:  # grounded points, start-camera frame
        target_3d, vis = grounded_points(out["grounding"], out["world_points"], frame_mask)
        c = self.model_cfg
        poses = [aim_target(p, target_3d, vis, c.target_approach, c.target_stand, c.target_aim_always)
                 for p in poses]
      out.update(pose_enc_list=poses, pose_enc=poses[-1], target_pose_enc=poses[-1][:, -1])
    return out

  def _hypotheses(self, out: dict, camera_in: torch.Tensor, frame_mask: torch.Tensor) -> dict:
    """cfg.target_hypotheses K > 1: frames [observed 0..S-1, hypothesis 0..K-1] into the camera head, the
    hypotheses being the target's camera token plus hypothesis_token[k]; the hypotheses aimed one by one
    (with target_aim); scores = hypothesis_score(camera_head.token_norm(target camera token)); the target slot
    of pose_enc the argmax-score hypothesis."""
    c = self.model_cfg
    B, S = frame_mask.shape
    K = c.target_hypotheses
    observed = camera_in[:, :S, :1]  # the camera head reads token 0 of each frame
    copies = camera_in[:, S:S + 1, :1] + self.hypothesis_token[None, :, None, :]  # [B, K, 1, 2C]
    mask = torch.cat([frame_mask, torch.ones(B, K, dtype=torch.bool)], dim=1)
    poses = self.camera_head(torch.cat([observed, copies], dim=1), mask)
    hyps = [p[:, S:] for p in poses]
    if c.target_aim:
      target_3d, vis = grounded_points(out["grounding"], out["world_points"], frame_mask)
      hyps = [aim_hypotheses(h, target_3d, vis, c.target_approach, c.target_stand, c.target_aim_always)
              for h in hyps]
    scores = self.hypothesis_score(self.camera_head.token_norm(camera_in[:, S, 0]))  # [B, K]
    best = scores.argmax(dim=1)
    rows = torch.arange(B)
    chosen = [torch.cat([p[:, :S], h[rows, best][:, None]], dim=1) for p, h in zip(poses, hyps)]
    out.update(pose_enc_list=chosen, pose_enc=chosen[-1], target_pose_enc=chosen[-1][:, -1],
               target_hypotheses_list=hyps, target_hypotheses=hyps[-1], target_scores=scores)
    return out

  # ------------------------------------------------------------------------------------------------ files

  @classmethod
  def from_file(cls, path: str | Path, cfg: IPerceiveConfig | None = None) -> "IPerceiveReference":
    """Loads a safetensors file written by `python -m convert.to_torch` strictly (bf16 files are read as
    float32). The config comes from the file's metadata unless given."""
    if cfg is None:
      cfg = config_from_safetensors(path)
    sd = load_state_dict_file(path)
    with torch.device("meta"):
      model = cls(cfg)
    load_strict_iperceive(model, sd, assign=True)
    return model.eval()


def config_from_safetensors(path: str | Path) -> IPerceiveConfig:
  """The IPerceiveConfig stored in a safetensors file's `__metadata__` by convert.to_torch."""
  from safetensors import safe_open
  if not Path(path).is_file():
    raise FileNotFoundError(f"no checkpoint file at {path}")
  with safe_open(str(path), framework="numpy") as f:
    meta = f.metadata() or {}
  if CONFIG_METADATA_KEY not in meta:
    raise ValueError(f"{path} has no '{CONFIG_METADATA_KEY}' metadata entry; pass the config explicitly")
  return from_dict(IPerceiveConfig, json.loads(meta[CONFIG_METADATA_KEY]))


def load_strict_iperceive(model: IPerceiveReference, sd: Mapping[str, torch.Tensor],
                          assign: bool = False) -> None:
  """load_state_dict(strict=True); on a mismatch a ValueError lists missing, unexpected and mis-shaped
  keys."""
  expected = model.state_dict()
  missing = sorted(set(expected) - set(sd))
  unexpected = sorted(set(sd) - set(expected))
  misshaped = sorted(f"{k}: file {tuple(sd[k].shape)} vs model {tuple(expected[k].shape)}"
                     for k in set(sd) & set(expected) if sd[k].shape != expected[k].shape)
  if missing or unexpected or misshaped:
    def show(xs):
      return ", ".join(xs[:10]) + (f", ... ({len(xs)} in all)" if len(xs) > 10 else "") if xs else "none"
    raise ValueError(f"state_dict does not match IPerceiveReference: missing: {show(missing)}; "
                     f"unexpected: {show(unexpected)}; mis-shaped: {show(misshaped)}")
  model.load_state_dict(sd, strict=True, assign=assign)


# Perturbation rules for the parameters VGGT does not have ({name: (mean, std)}); module-class rules
# (Linear, LayerNorm, RMSNorm) come from torch_vggt.perturb_. The fusion gates get both signs so the
# fusion clearly moves every output.
PERTURB_EXTRA = {"semantic_token": (0.0, 1.0), "target_camera_token": (0.0, 1.0),
                 "target_register_token": (0.0, 1.0), "target_patch_token": (0.0, 1.0),
                 "target_pos_embed": (0.0, 0.5), "gamma": (0.0, 0.5), "hypothesis_token": (0.0, 1.0)}


def perturbed_state_dict(cfg: IPerceiveConfig, seed: int, layerscale: float = 0.3) -> dict[str, torch.Tensor]:
  """State dict of an IPerceiveReference(cfg) with every weight (fusion gates included, non-zero) drawn
  from `seed` by torch_vggt.perturb_ with the PERTURB_EXTRA rules (float32, CPU)."""
  with torch.device("meta"):
    model = IPerceiveReference(cfg)
  model = perturb_(model.to_empty(device="cpu"), seed, layerscale, extra=PERTURB_EXTRA)
  return {k: v.detach().clone() for k, v in model.state_dict().items()}
