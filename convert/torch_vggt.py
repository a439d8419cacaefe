"""PyTorch reference of the VGGT geometric network: aggregator, camera head, DPT depth and point heads.

Over 500 lines on purpose: one file per reference model (VGGT's aggregator, heads and layers), so the
parity tests compare against one readable PyTorch program.

Our own code, written to VGGT's released numerics (upstream facebookresearch/vggt
main) and VGGT's exact state_dict key names and shapes, so that

  * the official VGGT-1B state_dict (minus `track_head.*`) loads into `VGGTReference(GeometryConfig())`
    with `load_state_dict(strict=True)`, and a state_dict of this model loads into VGGT;
  * the Flax model's parity tests compare against it (`perturbed_state_dict` gives weights moved away
    from their init, so the comparison exercises every path);
  * users can run exported ipjax weights in torch (`VGGTReference.from_file`).

Everything runs in float32. The track head is never built (I-Perceive does not use it).
Sizes come from `ipjax.model.config.GeometryConfig`; two sizes are fixed by VGGT rather than configured:
the DINOv2 LayerScale init (1.0) and the DPT head's last hidden width (32).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from ipjax.model.config import GeometryConfig

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
POSE_DIM = 9  # absT_quaR_FoV: t (3), quaternion xyzw (4), fov_h, fov_w
DPT_HEAD_HIDDEN = 32  # width of output_conv2's hidden layer, fixed in VGGT's DPTHead
DPT_FRAMES_CHUNK = 8  # VGGT's DPT heads run 8 frames at a time (memory only; no numerical effect)
DINO_EPS = 1e-6  # every LayerNorm inside DINOv2, and the camera head's adaln_norm
EPS = 1e-5  # every other LayerNorm (torch's default): aggregator blocks, QK-norm, heads
DINO_LAYERSCALE_INIT = 1.0


# ----------------------------------------------------------------------------------------------------------
# Transformer pieces shared by DINOv2, the aggregator and the camera trunk.


def rope_2d_tables(pos: torch.Tensor, head_dim: int, base: float) -> tuple[torch.Tensor, torch.Tensor]:
  """cos/sin tables of VGGT's 2D rotary embedding.

  pos: [..., N, 2] (row y, col x) per token (integers in VGGT; fractional positions are allowed, the
  I-Perceive fusion uses them). Returns cos, sin: [..., N, head_dim] float32, laid out so that
  the first head_dim/2 channels rotate by y and the last head_dim/2 by x, each half rotate-half style
  (angles of the head_dim/4 frequencies repeated twice). Frequencies base^(-2j/(head_dim/2)), computed
  in float32 like VGGT (so the tables match its cached ones bit for bit).
  """
  half = head_dim // 2
  inv_freq = 1.0 / (base ** (torch.arange(0, half, 2, device=pos.device).float() / half))  # [half/2]
  ang_y = pos[..., 0].float()[..., None] * inv_freq  # [..., N, half/2]
  ang_x = pos[..., 1].float()[..., None] * inv_freq
  ang = torch.cat([ang_y, ang_y, ang_x, ang_x], dim=-1)  # [N, head_dim]
  return ang.cos(), ang.sin()


def apply_rope_2d(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
  """x: [B, heads, N, D]; cos, sin: [N, D] from `rope_2d_tables` (or anything broadcasting to x, e.g.
  [B, 1, N, D] for per-sample positions). Rotate-half inside each D/2 half."""
  a, b, c, d = x.chunk(4, dim=-1)  # a,b: the y half; c,d: the x half
  rotated = torch.cat([-b, a, -d, c], dim=-1)
  return x * cos + rotated * sin


class LayerScale(nn.Module):
  def __init__(self, dim: int, init: float):
    super().__init__()
    self.gamma = nn.Parameter(torch.full((dim,), float(init)))

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return x * self.gamma


class Mlp(nn.Module):
  """fc1 -> exact (erf) GELU -> fc2."""

  def __init__(self, dim_in: int, hidden: int, dim_out: int):
    super().__init__()
    self.fc1 = nn.Linear(dim_in, hidden)
    self.fc2 = nn.Linear(hidden, dim_out)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    return self.fc2(F.gelu(self.fc1(x)))


class Attention(nn.Module):
  """Fused-qkv multi-head self-attention; optional per-head LayerNorm on q and k (QK-norm) and 2D RoPE."""

  def __init__(self, dim: int, num_heads: int, qk_norm: bool):
    super().__init__()
    if dim % num_heads:
      raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
    self.num_heads = num_heads
    self.head_dim = dim // num_heads
    self.qkv = nn.Linear(dim, 3 * dim)  # output axis: q, k, v, heads contiguous within each
    # QK-norm LayerNorm eps is torch's default 1e-5 in VGGT (the DINO blocks have no QK-norm).
    self.q_norm = nn.LayerNorm(self.head_dim, eps=EPS) if qk_norm else None
    self.k_norm = nn.LayerNorm(self.head_dim, eps=EPS) if qk_norm else None
    self.proj = nn.Linear(dim, dim)

  def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None,
              key_mask: torch.Tensor | None = None) -> torch.Tensor:
    """x: [B, N, dim]; rope: (cos, sin) [N, head_dim] or None; key_mask: [B, N] bool (True = attend; masks
    padded frames out of global attention) or None. Returns [B, N, dim]."""
    B, N, C = x.shape
    qkv = self.qkv(x).reshape(B, N, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
    q, k, v = qkv.unbind(0)  # [B, heads, N, head_dim]
    if self.q_norm is not None:
      q, k = self.q_norm(q), self.k_norm(k)
    if rope is not None:  # after QK-norm, on q and k only
      q, k = apply_rope_2d(q, *rope), apply_rope_2d(k, *rope)
    mask = None if key_mask is None else key_mask[:, None, None, :].bool()
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # scale 1/sqrt(head_dim)
    return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Block(nn.Module):
  """Pre-norm ViT block: x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x))."""

  def __init__(self, dim: int, num_heads: int, mlp_ratio: float, eps: float, ls_init: float, qk_norm: bool):
    super().__init__()
    self.norm1 = nn.LayerNorm(dim, eps=eps)
    self.attn = Attention(dim, num_heads, qk_norm)
    self.ls1 = LayerScale(dim, ls_init)
    self.norm2 = nn.LayerNorm(dim, eps=eps)
    self.mlp = Mlp(dim, int(dim * mlp_ratio), dim)
    self.ls2 = LayerScale(dim, ls_init)

  def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None,
              key_mask: torch.Tensor | None = None) -> torch.Tensor:
    x = x + self.ls1(self.attn(self.norm1(x), rope, key_mask))
    return x + self.ls2(self.mlp(self.norm2(x)))


# ----------------------------------------------------------------------------------------------------------
# DINOv2 ViT with registers (the aggregator's patch embedder).


class PatchConv(nn.Module):
  def __init__(self, patch_size: int, dim: int):
    super().__init__()
    self.proj = nn.Conv2d(3, dim, kernel_size=patch_size, stride=patch_size)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    """[N, 3, H, W] -> [N, h*w, dim], row-major over the patch grid."""
    return self.proj(x).flatten(2).transpose(1, 2)


def interpolate_pos_embed(pos_embed: torch.Tensor, grid: int, h: int, w: int,
                          square_image: bool) -> torch.Tensor:
  """DINOv2's position embedding for an (h, w) patch grid, as VGGT configures it.

  pos_embed: [1, 1 + grid^2, C] (cls first). Returned unchanged only when h*w == grid^2 and the image is
  square; otherwise the grid part is resized in float32 to exactly (h, w) with bicubic, antialias=True and
  a target size (interpolate_offset 0, so no scale factor), then concatenated after the cls entry.
  """
  if h * w == grid * grid and square_image:
    return pos_embed
  dtype = pos_embed.dtype
  pe = pos_embed.float()
  dim = pe.shape[-1]
  patch = pe[:, 1:].reshape(1, grid, grid, dim).permute(0, 3, 1, 2)  # [1, C, grid, grid]
  patch = F.interpolate(patch, size=(h, w), mode="bicubic", antialias=True)
  patch = patch.permute(0, 2, 3, 1).reshape(1, h * w, dim)
  return torch.cat([pe[:, :1], patch], dim=1).to(dtype)


class DinoViT(nn.Module):
  """DINOv2 ViT/14 with registers; returns the final-normed patch tokens (`x_norm_patchtokens`)."""

  def __init__(self, cfg: GeometryConfig):
    super().__init__()
    C, self.grid, self.patch_size = cfg.embed_dim, cfg.patch_grid, cfg.patch_size
    self.num_registers = cfg.dino_registers
    self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
    self.pos_embed = nn.Parameter(torch.zeros(1, 1 + self.grid * self.grid, C))
    self.register_tokens = nn.Parameter(torch.zeros(1, cfg.dino_registers, C))
    # In the checkpoint but unused at inference; frozen, as in VGGT.
    self.mask_token = nn.Parameter(torch.zeros(1, C), requires_grad=False)
    self.patch_embed = PatchConv(cfg.patch_size, C)
    self.blocks = nn.ModuleList(
        [Block(C, cfg.dino_heads, cfg.dino_mlp_ratio, DINO_EPS, DINO_LAYERSCALE_INIT, qk_norm=False)
         for _ in range(cfg.dino_depth)])
    self.norm = nn.LayerNorm(C, eps=DINO_EPS)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    """x: [N, 3, H, W] normalised images -> [N, h*w, C]."""
    N, _, H, W = x.shape
    h, w = H // self.patch_size, W // self.patch_size
    t = self.patch_embed(x)
    t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1)
    t = t + interpolate_pos_embed(self.pos_embed, self.grid, h, w, square_image=H == W)
    # Registers go in after the position embedding (they get none), right after cls.
    t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)
    for blk in self.blocks:
      t = blk(t)
    return self.norm(t)[:, 1 + self.num_registers:]


# ----------------------------------------------------------------------------------------------------------
# Aggregator.


def token_positions(h: int, w: int, num_special: int, device: torch.device | None = None) -> torch.Tensor:
  """[num_special + h*w, 2] int64 (y, x) positions of one frame's tokens: special tokens at (0, 0), patch
  (i, j) of the row-major grid at (i + 1, j + 1)."""
  ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
  patches = torch.stack([ys.reshape(-1), xs.reshape(-1)], dim=-1) + 1
  return torch.cat([torch.zeros(num_special, 2, dtype=torch.long, device=device), patches], dim=0)


def first_frame_slot(token: torch.Tensor, B: int, S: int) -> torch.Tensor:
  """token: [1, 2, X, C] -> [B*S, X, C]: slot 0 for frame 0 of every sequence, slot 1 for frames 1..S-1."""
  per_frame = torch.cat([token[:, :1].expand(B, 1, -1, -1), token[:, 1:].expand(B, S - 1, -1, -1)], dim=1)
  return per_frame.reshape(B * S, *token.shape[2:])


class Aggregator(nn.Module):
  """DINOv2 patch tokens plus camera/register tokens, then alternating frame and global attention."""

  def __init__(self, cfg: GeometryConfig):
    super().__init__()
    self.cfg = cfg
    C = cfg.embed_dim
    self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
    self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, C))
    self.patch_embed = DinoViT(cfg)

    def blocks() -> nn.ModuleList:
      return nn.ModuleList(
          [Block(C, cfg.num_heads, cfg.mlp_ratio, EPS, cfg.layerscale_init, qk_norm=True)
           for _ in range(cfg.depth)])

    self.frame_blocks = blocks()
    self.global_blocks = blocks()

  def patch_tokens(self, images: torch.Tensor) -> torch.Tensor:
    """images: [B, S, 3, H, W] in [0, 1] -> DINOv2 patch tokens [B, S, h*w, C]."""
    B, S, _, H, W = images.shape
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=images.device).view(1, 1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=images.device).view(1, 1, 3, 1, 1)
    x = ((images - mean) / std).reshape(B * S, 3, H, W)
    patches = self.patch_embed(x)  # [B*S, h*w, C]
    return patches.reshape(B, S, *patches.shape[1:])

  def special_tokens(self, B: int, S: int) -> torch.Tensor:
    """Camera and register tokens [B, S, 1 + R, C]: slot 0 for frame 0, slot 1 for the others."""
    special = torch.cat([first_frame_slot(self.camera_token, B, S),
                         first_frame_slot(self.register_token, B, S)], dim=1)  # [B*S, 1 + R, C]
    return special.reshape(B, S, *special.shape[1:])

  def run_blocks(self, tokens: torch.Tensor, pos: torch.Tensor, frame_mask: torch.Tensor | None = None,
                 between: Callable[[torch.Tensor, int], torch.Tensor] | None = None
                 ) -> dict[int, torch.Tensor]:
    """The alternating blocks over tokens [B, S, P, C] with per-frame RoPE positions pos [P, 2].

    frame_mask [B, S] bool (True = real frame) keeps padded frames' tokens out of global attention (as
    keys; their own rows are computed and ignored). between(x [B, S, P, C], i) -> x runs after frame block
    i, before global block i (the I-Perceive fusion hooks in here); the layer output's frame half is taken
    after it. Returns {layer: [B, S, P, 2C]} for cfg.kept_layers, channels (frame out, global out).
    """
    cfg = self.cfg
    B, S, P, C = tokens.shape
    # RoPE positions are per frame; global attention reuses them (no frame index).
    head_dim = C // cfg.num_heads
    rope_frame = rope_2d_tables(pos, head_dim, cfg.rope_base)
    rope_global = tuple(t.repeat(S, 1) for t in rope_frame)  # [S*P, head_dim]
    global_mask = None if frame_mask is None else frame_mask.bool().repeat_interleave(P, dim=1)  # [B, S*P]

    kept = set(cfg.kept_layers)
    out: dict[int, torch.Tensor] = {}
    for i in range(cfg.depth):
      tokens = self.frame_blocks[i](tokens.reshape(B * S, P, C), rope_frame).reshape(B, S, P, C)
      if between is not None:
        tokens = between(tokens, i)
      frame_out = tokens
      tokens = self.global_blocks[i](tokens.reshape(B, S * P, C), rope_global, global_mask)
      tokens = tokens.reshape(B, S, P, C)
      if i in kept:
        out[i] = torch.cat([frame_out, tokens], dim=-1)
    return out

  def forward(self, images: torch.Tensor, frame_mask: torch.Tensor | None = None) -> dict[int, torch.Tensor]:
    """images: [B, S, 3, H, W] in [0, 1] -> {layer: [B, S, P, 2C]} for cfg.kept_layers (ascending), where
    P = 1 + num_register_tokens + h*w and channels are (frame-block output, global-block output).
    frame_mask [B, S] (True = real frame) keeps padded frames out of global attention."""
    cfg = self.cfg
    B, S, _, H, W = images.shape
    h, w = H // cfg.patch_size, W // cfg.patch_size
    tokens = torch.cat([self.special_tokens(B, S), self.patch_tokens(images)], dim=2)  # [B, S, P, C]
    pos = token_positions(h, w, cfg.patch_start_idx, device=images.device)  # [P, 2]
    return self.run_blocks(tokens, pos, frame_mask)


# ----------------------------------------------------------------------------------------------------------
# Camera head.


def activate_pose(raw: torch.Tensor) -> torch.Tensor:
  """[..., 9] pre-activation -> encoding: translation and quaternion linear, the two FoVs ReLU."""
  return torch.cat([raw[..., :7], F.relu(raw[..., 7:])], dim=-1)


class CameraHead(nn.Module):
  """Iterative adaLN-modulated trunk over the frames' camera tokens (last aggregator layer, token 0)."""

  def __init__(self, cfg: GeometryConfig):
    super().__init__()
    D = 2 * cfg.embed_dim
    self.iters = cfg.camera_iters
    self.trunk = nn.Sequential(
        *[Block(D, cfg.camera_heads, cfg.mlp_ratio, EPS, cfg.layerscale_init, qk_norm=False)
          for _ in range(cfg.camera_trunk_depth)])
    self.token_norm = nn.LayerNorm(D, eps=EPS)
    self.trunk_norm = nn.LayerNorm(D, eps=EPS)
    self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_DIM))
    self.embed_pose = nn.Linear(POSE_DIM, D)
    self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(D, 3 * D))
    self.adaln_norm = nn.LayerNorm(D, elementwise_affine=False, eps=DINO_EPS)
    self.pose_branch = Mlp(D, D // 2, POSE_DIM)

  def forward(self, last_layer: torch.Tensor, frame_mask: torch.Tensor | None = None) -> list[torch.Tensor]:
    """last_layer: [B, S, P, 2C] -> list of `iters` activated encodings [B, S, 9]. frame_mask [B, S] (True =
    real frame) keeps padded frames out of the trunk's attention across frames."""
    tok = self.token_norm(last_layer[:, :, 0])  # [B, S, 2C]; never updated across iterations
    B, S, _ = tok.shape
    raw = None  # accumulated pre-activation encoding
    outs = []
    for _ in range(self.iters):
      if raw is None:
        e = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1))
      else:
        raw = raw.detach()  # no backprop through the refinement loop, as in VGGT
        e = self.embed_pose(raw)
      shift, scale, gate = self.poseLN_modulation(e).chunk(3, dim=-1)
      y = gate * (self.adaln_norm(tok) * (1 + scale) + shift) + tok
      for blk in self.trunk:  # the trunk attends across the S frames
        y = blk(y, None, frame_mask)
      delta = self.pose_branch(self.trunk_norm(y))
      raw = delta if raw is None else raw + delta
      outs.append(activate_pose(raw))
    return outs


# ----------------------------------------------------------------------------------------------------------
# DPT heads.


def uv_pos_embed(h: int, w: int, channels: int, aspect: float, ratio: float = 0.1) -> torch.Tensor:
  """[channels, h, w] float32 sin-cos embedding of VGGT's aspect-normalised UV grid, times `ratio`.

  aspect = W_img / H_img. x spans +-aspect/sqrt(aspect^2+1) * (w-1)/w over w points, y likewise with
  1/sqrt(aspect^2+1) and h (positions in float32). Channels: [sin(x w_k), cos(x w_k), sin(y w_k), cos(y w_k)],
  w_k = 100^(-k/(channels/4)), computed in float64 and cast to float32 before the ratio.
  """
  if channels % 4:
    raise ValueError(f"UV position embedding needs channels divisible by 4, got {channels}")
  diag = (aspect ** 2 + 1.0) ** 0.5
  span_x, span_y = aspect / diag, 1.0 / diag
  xs = torch.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, steps=w, dtype=torch.float32)
  ys = torch.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, steps=h, dtype=torch.float32)
  quarter = channels // 4
  omega = torch.arange(quarter, dtype=torch.float64) / quarter
  omega = 1.0 / 100.0 ** omega  # [quarter]
  ax = xs.double()[None, :, None] * omega  # [1, w, quarter]
  ay = ys.double()[:, None, None] * omega  # [h, 1, quarter]
  emb = torch.cat([ax.sin().expand(h, w, quarter), ax.cos().expand(h, w, quarter),
                   ay.sin().expand(h, w, quarter), ay.cos().expand(h, w, quarter)], dim=-1).float()
  return (emb * ratio).permute(2, 0, 1)


def resize_align_corners(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
  return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


class ResidualConvUnit(nn.Module):
  """relu -> conv3x3 -> relu -> conv3x3, plus a skip that is relu(x): VGGT's first ReLU is in place, so its
  skip connection adds the rectified input. (Written out of place here, so the caller's tensor is kept.)"""

  def __init__(self, features: int):
    super().__init__()
    self.conv1 = nn.Conv2d(features, features, 3, padding=1)
    self.conv2 = nn.Conv2d(features, features, 3, padding=1)

  def forward(self, x: torch.Tensor) -> torch.Tensor:
    x = F.relu(x)
    return self.conv2(F.relu(self.conv1(x))) + x


class FusionBlock(nn.Module):
  """(prev + rcu1(skip)) -> rcu2 -> bilinear (align_corners) to `size` or x2 -> 1x1 out_conv."""

  def __init__(self, features: int, has_residual: bool):
    super().__init__()
    self.out_conv = nn.Conv2d(features, features, 1)
    self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
    self.resConfUnit2 = ResidualConvUnit(features)

  def forward(self, x: torch.Tensor, skip: torch.Tensor | None = None,
              size: tuple[int, int] | None = None) -> torch.Tensor:
    if self.resConfUnit1 is not None:
      x = x + self.resConfUnit1(skip)
    x = self.resConfUnit2(x)
    if size is None:
      size = (int(x.shape[-2] * 2), int(x.shape[-1] * 2))
    return self.out_conv(resize_align_corners(x, size))


class DPTHead(nn.Module):
  """DPT dense head over four aggregator layers; `activation` is "exp" (depth) or "inv_log" (points)."""

  def __init__(self, cfg: GeometryConfig, output_dim: int, activation: str):
    super().__init__()
    if activation not in ("exp", "inv_log"):
      raise ValueError(f"unknown DPT activation {activation!r}")
    D, feats, oc = 2 * cfg.embed_dim, cfg.dpt_features, cfg.dpt_out_channels
    self.patch_size, self.layers, self.activation = cfg.patch_size, tuple(cfg.dpt_layers), activation
    self.patch_start = cfg.patch_start_idx
    self.norm = nn.LayerNorm(D, eps=EPS)
    self.projects = nn.ModuleList([nn.Conv2d(D, c, 1) for c in oc])
    self.resize_layers = nn.ModuleList([
        nn.ConvTranspose2d(oc[0], oc[0], kernel_size=4, stride=4),  # x4
        nn.ConvTranspose2d(oc[1], oc[1], kernel_size=2, stride=2),  # x2
        nn.Identity(),
        nn.Conv2d(oc[3], oc[3], kernel_size=3, stride=2, padding=1),  # /2, ceil
    ])
    self.scratch = nn.Module()
    for k in range(4):
      setattr(self.scratch, f"layer{k + 1}_rn", nn.Conv2d(oc[k], feats, 3, padding=1, bias=False))
    for k in range(1, 4):
      setattr(self.scratch, f"refinenet{k}", FusionBlock(feats, has_residual=True))
    self.scratch.refinenet4 = FusionBlock(feats, has_residual=False)
    self.scratch.output_conv1 = nn.Conv2d(feats, feats // 2, 3, padding=1)
    self.scratch.output_conv2 = nn.Sequential(
        nn.Conv2d(feats // 2, DPT_HEAD_HIDDEN, 3, padding=1), nn.ReLU(),
        nn.Conv2d(DPT_HEAD_HIDDEN, output_dim, 1))

  def forward(self, inter: Mapping[int, torch.Tensor], H: int, W: int,
              patch_start: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """inter: {layer: [B, S, P, 2C]} -> (values [B, S, H, W, output_dim-1], conf [B, S, H, W]).

    patch_start: index of a frame's first patch token (default: after the camera and register tokens;
    I-Perceive puts its semantic tokens in between)."""
    S = inter[self.layers[0]].shape[1]
    start = self.patch_start if patch_start is None else patch_start
    if S <= DPT_FRAMES_CHUNK:
      return self._forward_frames(inter, H, W, 0, S, start)
    parts = [self._forward_frames(inter, H, W, s, min(s + DPT_FRAMES_CHUNK, S), start)
             for s in range(0, S, DPT_FRAMES_CHUNK)]
    return torch.cat([p[0] for p in parts], dim=1), torch.cat([p[1] for p in parts], dim=1)

  def _forward_frames(self, inter: Mapping[int, torch.Tensor], H: int, W: int, s0: int, s1: int,
                      patch_start: int):
    h, w = H // self.patch_size, W // self.patch_size
    aspect = W / H
    feats = []
    for k, layer in enumerate(self.layers):
      x = inter[layer][:, s0:s1, patch_start:]  # [B, s, h*w, 2C]
      B, s = x.shape[:2]
      x = self.norm(x.reshape(B * s, h * w, -1))
      x = x.permute(0, 2, 1).reshape(B * s, -1, h, w)
      x = self.projects[k](x)
      x = x + uv_pos_embed(h, w, x.shape[1], aspect).to(x.device)
      feats.append(self.resize_layers[k](x))
    sc = self.scratch
    l1, l2, l3, l4 = (getattr(sc, f"layer{k + 1}_rn")(f) for k, f in enumerate(feats))
    out = sc.refinenet4(l4, size=l3.shape[-2:])
    out = sc.refinenet3(out, l3, size=l2.shape[-2:])
    out = sc.refinenet2(out, l2, size=l1.shape[-2:])
    out = sc.refinenet1(out, l1)  # x2
    out = sc.output_conv1(out)
    out = resize_align_corners(out, (h * self.patch_size, w * self.patch_size))
    out = out + uv_pos_embed(out.shape[-2], out.shape[-1], out.shape[1], aspect).to(out.device)
    out = sc.output_conv2(out).permute(0, 2, 3, 1)  # [B*s, H, W, output_dim]
    vals, conf = out[..., :-1], out[..., -1]
    if self.activation == "exp":
      vals = torch.exp(vals)
    else:  # inv_log
      vals = torch.sign(vals) * torch.expm1(torch.abs(vals))
    conf = 1 + torch.exp(conf)
    return vals.reshape(B, s, *vals.shape[1:]), conf.reshape(B, s, *conf.shape[1:])


# ----------------------------------------------------------------------------------------------------------
# The full network.


class VGGTReference(nn.Module):
  """VGGT's geometric network (no track head) with VGGT's state_dict layout, sized by a GeometryConfig."""

  def __init__(self, cfg: GeometryConfig = GeometryConfig()):
    super().__init__()
    self.cfg = cfg
    self.aggregator = Aggregator(cfg)
    self.camera_head = CameraHead(cfg) if cfg.camera_head else None
    self.point_head = DPTHead(cfg, 4, "inv_log") if cfg.point_head else None
    self.depth_head = DPTHead(cfg, 2, "exp") if cfg.depth_head else None
    self._init_like_vggt()

  @torch.no_grad()
  def _init_like_vggt(self):
    """VGGT's initialisation where it differs from torch's module defaults (the DINOv2 timm init, tiny
    special tokens). Matters only for training from scratch; loaded weights replace all of it."""
    dino = self.aggregator.patch_embed
    nn.init.trunc_normal_(dino.pos_embed, std=0.02)
    agg = self.aggregator
    for t in (dino.cls_token, dino.register_tokens, agg.camera_token, agg.register_token):
      nn.init.normal_(t, std=1e-6)
    for m in dino.blocks.modules():
      if isinstance(m, nn.Linear):
        nn.init.trunc_normal_(m.weight, std=0.02)
        nn.init.zeros_(m.bias)

  def forward(self, images: torch.Tensor, frame_mask: torch.Tensor | None = None) -> dict:
    """images: [B, S, 3, H, W] or [S, 3, H, W], RGB in [0, 1], H and W multiples of the patch size.
    frame_mask: optional [B, S] bool, True for real frames; padded frames are kept out of the global
    attention and the camera trunk, so they change no real frame's output.

    Returns a dict (keys present for the heads that exist):
      pose_enc [B, S, 9] (last iteration), pose_enc_list (camera_iters tensors [B, S, 9]),
      depth [B, S, H, W, 1], depth_conf [B, S, H, W], world_points [B, S, H, W, 3],
      world_points_conf [B, S, H, W], intermediates {layer: [B, S, P, 2C]} for cfg.kept_layers.
    """
    images = self._check_images(images)
    H, W = images.shape[-2:]
    if frame_mask is not None and frame_mask.ndim == 1:
      frame_mask = frame_mask.unsqueeze(0)
    inter = self.aggregator(images, frame_mask)
    out: dict = {"intermediates": inter}
    # VGGT runs its heads with CUDA autocast off (fp32 even under mixed precision).
    with torch.autocast("cuda", enabled=False):
      if self.camera_head is not None:
        poses = self.camera_head(inter[self.cfg.depth - 1], frame_mask)
        out["pose_enc"], out["pose_enc_list"] = poses[-1], poses
      if self.depth_head is not None:
        out["depth"], out["depth_conf"] = self.depth_head(inter, H, W)
      if self.point_head is not None:
        out["world_points"], out["world_points_conf"] = self.point_head(inter, H, W)
    return out

  def _check_images(self, images: torch.Tensor) -> torch.Tensor:
    if not isinstance(images, torch.Tensor):
      raise ValueError(f"images must be a torch.Tensor, got {type(images).__name__}")
    if images.ndim == 4:
      images = images.unsqueeze(0)
    if images.ndim != 5:
      raise ValueError(f"images must be [B, S, 3, H, W] or [S, 3, H, W], got shape {tuple(images.shape)}")
    if not images.is_floating_point():
      raise ValueError(f"images must be floating point RGB in [0, 1], got dtype {images.dtype}")
    B, S, C, H, W = images.shape
    if C != 3:
      raise ValueError(f"images must have 3 (RGB) channels at axis -3, got {C} (shape {tuple(images.shape)})")
    p = self.cfg.patch_size
    if H % p or W % p or H < p or W < p:
      raise ValueError(
          f"image height and width must be positive multiples of the patch size {p}, got {H}x{W}")
    if B == 0 or S == 0:
      raise ValueError(f"images must hold at least one frame, got shape {tuple(images.shape)}")
    return images

  @classmethod
  def from_file(cls, path: str | Path, cfg: GeometryConfig = GeometryConfig()) -> "VGGTReference":
    """Builds the model without allocating init weights and loads `path` (.pt/.pth or .safetensors) strictly.

    `track_head.*` keys (official VGGT checkpoints) and the keys of heads that cfg disables are dropped;
    any other missing, unexpected or mis-shaped key raises an error listing them.
    """
    sd = load_state_dict_file(path)
    with torch.device("meta"):
      model = cls(cfg)
    load_strict(model, sd, assign=True)
    return model.eval()


# ----------------------------------------------------------------------------------------------------------
# State dicts: files, strict loading, perturbed weights for parity tests.


def load_state_dict_file(path: str | Path) -> dict[str, torch.Tensor]:
  """Reads a state_dict safely: .safetensors via safetensors, otherwise torch.load(weights_only=True).
  Tensors are cast to float32 (the reference runs in float32)."""
  path = Path(path)
  if not path.is_file():
    raise FileNotFoundError(f"no checkpoint file at {path}")
  if path.suffix == ".safetensors":
    from safetensors.torch import load_file
    sd = load_file(str(path))
  else:
    try:  # memory-mapped: the tensors stay in the page cache instead of a second copy in RAM
      sd = torch.load(str(path), map_location="cpu", weights_only=True, mmap=True)
    except RuntimeError:  # files in torch's legacy (pre-zip) format cannot be mapped
      sd = torch.load(str(path), map_location="cpu", weights_only=True)
  if not isinstance(sd, Mapping) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
    raise ValueError(f"{path} does not hold a state_dict (a flat mapping of names to tensors)")
  return {k: (v if v.dtype == torch.float32 else v.float()) for k, v in sd.items()}


def save_state_dict(sd: Mapping[str, torch.Tensor], path: str | Path) -> None:
  """Writes a state_dict as .safetensors (by suffix) or with torch.save otherwise."""
  path = Path(path)
  sd = {k: v.detach().contiguous().cpu() for k, v in sd.items()}
  if path.suffix == ".safetensors":
    from safetensors.torch import save_file
    save_file(sd, str(path))
  else:
    torch.save(sd, str(path))


def load_strict(model: VGGTReference, sd: Mapping[str, torch.Tensor], assign: bool = False) -> None:
  """load_state_dict(strict=True) after dropping only `track_head.*` and the keys of disabled heads; on a
  mismatch raises ValueError listing missing, unexpected and mis-shaped keys."""
  cfg = model.cfg
  skipped = ("track_head.",) + tuple(f"{name}." for name, on in
                                      (("camera_head", cfg.camera_head), ("depth_head", cfg.depth_head),
                                       ("point_head", cfg.point_head)) if not on)
  sd = {k: v for k, v in sd.items() if not k.startswith(skipped)}
  expected = model.state_dict()
  missing = sorted(set(expected) - set(sd))
  unexpected = sorted(set(sd) - set(expected))
  misshaped = sorted(f"{k}: file {tuple(sd[k].shape)} vs model {tuple(expected[k].shape)}"
                     for k in set(sd) & set(expected) if sd[k].shape != expected[k].shape)
  if missing or unexpected or misshaped:
    def show(xs):
      return ", ".join(xs[:10]) + (f", ... ({len(xs)} in all)" if len(xs) > 10 else "") if xs else "none"
    raise ValueError(f"state_dict does not match VGGTReference: missing: {show(missing)}; "
                     f"unexpected: {show(unexpected)}; mis-shaped: {show(misshaped)}")
  model.load_state_dict(sd, strict=True, assign=assign)


@torch.no_grad()
def perturb_(model: nn.Module, seed: int, layerscale: float = 0.3,
             extra: Mapping[str, tuple[float, float]] | None = None) -> nn.Module:
  """Redraws every parameter, deterministically from `seed`, away from VGGT's init so that parity tests
  exercise every path (random-init parity is weak: LayerScale 0.01 and zero biases hide most of the
  network).

  LayerScale gammas layerscale +- 0.05; LayerNorm weights 1 +- 0.1 and biases +- 0.1; every bias N(0, 0.1);
  Linear/conv weights N(0, 1/fan_in) (variance preserving); aggregator camera/register tokens N(0, 1); DINO
  cls/register/mask tokens, pos_embed and the empty pose token N(0, 0.25). RMSNorm weights (none in VGGT)
  like LayerNorm weights. `extra` adds rules for a larger model's own parameters: {parameter name: (mean,
  std)}, looked up by the parameter's own name after the module-class rules.
  """
  g = torch.Generator().manual_seed(seed)

  def normal(p: torch.Tensor, std: float, mean: float = 0.0) -> None:
    p.copy_(torch.randn(p.shape, generator=g, dtype=torch.float32) * std + mean)

  tokens = {"camera_token": (0.0, 1.0), "register_token": (0.0, 1.0), "cls_token": (0.0, 0.5),
            "register_tokens": (0.0, 0.5), "mask_token": (0.0, 0.5), "pos_embed": (0.0, 0.5),
            "empty_pose_tokens": (0.0, 0.5), **(extra or {})}
  for _, module in model.named_modules():
    for pname, p in module.named_parameters(recurse=False):
      if isinstance(module, LayerScale):
        normal(p, 0.05, layerscale)
      elif isinstance(module, (nn.LayerNorm, nn.RMSNorm)):
        normal(p, 0.1, 1.0 if pname == "weight" else 0.0)
      elif isinstance(module, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d)):
        if pname == "bias":
          normal(p, 0.1)
        else:
          # ConvTranspose2d weight is [in, out, k, k] with stride == k: each output pixel sees `in` inputs.
          fan_in = p.shape[0] if isinstance(module, nn.ConvTranspose2d) else math.prod(p.shape[1:])
          normal(p, fan_in ** -0.5)
      elif pname in tokens:
        mean, std = tokens[pname]
        normal(p, std, mean)
      else:
        raise AssertionError(f"perturb_ has no rule for parameter {pname} of {type(module).__name__}")
  return model


def perturbed_state_dict(cfg: GeometryConfig, seed: int, layerscale: float = 0.3) -> dict[str, torch.Tensor]:
  """State dict of a VGGTReference(cfg) with every weight drawn by `perturb_` from `seed` (float32, CPU)."""
  with torch.device("meta"):  # no init draws: perturb_ sets every parameter
    model = VGGTReference(cfg)
  model = perturb_(model.to_empty(device="cpu"), seed, layerscale)
  return {k: v.detach().clone() for k, v in model.state_dict().items()}
