"""Training losses of I-Perceive, each returned as its own metric, weighted by `LossConfig`.

- camera: VGGT's multi-stage L1 on the pose encoding: per refinement stage i of n, weight
  gamma^(n-1-i); T (translation, clamped at 100), R (quaternion) and FL (the two FoVs) averaged over
  valid frames (observed and target), summed over stages and divided by n; camera = T + R + 0.5 FL.
  With `target_centre` the target frame's T compares camera centres instead, with
  `rotation_sign_invariant` R takes the nearer of q and -q (LossConfig).
- depth / point: VGGT's regression loss (its training code): e = ||gt - pred||_2 over channels
  at valid pixels; confidence term gamma*e*c - alpha*log(c) and the plain e, each clamped at 100 and
  quantile-filtered (values below the nearest-rank 98th percentile, when more than 1000 remain), then
  averaged; plus a 4-scale gradient term on the residual.
- grounding: heatmap cross-entropy against a Gaussian (sigma in patches) at the target's 2D point,
  on frames where the target is visible; visibility BCE on every valid frame; soft-argmax point L1
  (normalised [0, 1] image coordinates) on visible frames.
- mask: pixel-wise BCE plus soft dice on the target-object mask.

Missing supervision is masked per sample: no depth (depth_mask all False), no target mask
(has_target_mask False) simply contributes nothing, and a term with nothing to supervise is 0.
All terms are computed in float32.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from ipjax import geometry

Array = jax.Array


@dataclasses.dataclass(frozen=True)
class LossConfig:
  camera: float = 1.0
  depth: float = 1.0
  point: float = 1.0
  heatmap: float = 1.0
  visibility: float = 0.5
  coord: float = 1.0
  mask: float = 1.0
  # Beyond the paper (off by default): the target frame's (last frame's) translation term compares camera
  # centres (-R^T t, start-camera frame) instead of VGGT's world-to-camera t. Under uncertainty L1 on t
  # favours t's median, which -R^T decodes to a camera behind the start; on centres it favours their median.
  target_centre: bool = False
  # Also beyond the paper: the R term takes the nearer of q and -q (both are the same rotation). VGGT's
  # standardised quaternions (w >= 0) flip sign across a 180-degree turn, so for targets behind the start
  # L1 sees two opposite answers for one pose and regresses to their mean, a rotation of neither.
  rotation_sign_invariant: bool = False
  camera_stage_gamma: float = 0.6
  camera_fov_weight: float = 0.5
  conf_gamma: float = 1.0
  conf_alpha: float = 0.2
  quantile: float = 0.98
  grad_scales: int = 4
  heatmap_sigma: float = 1.0  # in patches
  mask_dice_weight: float = 1.0


def _finite(x: Array) -> Array:
  """VGGT's check_and_fix_inf_nan: non-finite entries count as 0."""
  return jnp.where(jnp.isfinite(x), x, 0.0)


def masked_mean(x: Array, mask: Array) -> Array:
  m = mask.astype(jnp.float32)
  return jnp.sum(x * m) / jnp.maximum(jnp.sum(m), 1.0)


def _broadcast_mask(mask: Array, x: Array) -> Array:
  return jnp.broadcast_to(mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim)), x.shape)


# --------------------------------------------------------------------------------------------- camera

def camera_centre(pose_enc: Array) -> Array:
  """Camera centres `[..., 3]` (-R^T t) of VGGT pose encodings `[..., 9]`, in the world (start) frame."""
  rot = geometry.quat_to_mat(pose_enc[..., 3:7])
  return -jnp.einsum("...ji,...j->...i", rot, pose_enc[..., :3])


def camera_loss(pose_enc_list: list[Array], gt_pose_enc: Array, pose_mask: Array, cfg: LossConfig) -> dict:
  """pose_enc_list: n stages of `[B, T, 9]`; gt `[B, T, 9]`; pose_mask `[B, T]`."""
  n = len(pose_enc_list)
  totals = {"camera_T": 0.0, "camera_R": 0.0, "camera_FL": 0.0}
  for i, pred in enumerate(pose_enc_list):
    w = cfg.camera_stage_gamma ** (n - 1 - i)
    pred = pred.astype(jnp.float32)
    diff = jnp.abs(pred - gt_pose_enc)
    t = diff[..., :3]
    if cfg.target_centre:
      t = t.at[:, -1].set(jnp.abs(camera_centre(pred[:, -1]) - camera_centre(gt_pose_enc[:, -1])))
    t = jnp.minimum(_finite(t), 100.0)
    totals["camera_T"] += w * masked_mean(t, _broadcast_mask(pose_mask, t))
    r = diff[..., 3:7]
    if cfg.rotation_sign_invariant:
      flipped = jnp.abs(pred[..., 3:7] + gt_pose_enc[..., 3:7])
      r = jnp.where((flipped.sum(-1) < r.sum(-1))[..., None], flipped, r)
    totals["camera_R"] += w * masked_mean(_finite(r), _broadcast_mask(pose_mask, r))
    totals["camera_FL"] += w * masked_mean(_finite(diff[..., 7:]), _broadcast_mask(pose_mask, diff[..., 7:]))
  out = {k: jnp.clip(v / n, -100.0, 100.0) for k, v in totals.items()}
  out["camera"] = out["camera_T"] + out["camera_R"] + cfg.camera_fov_weight * out["camera_FL"]
  return out


# --------------------------------------------------------------------------------------------- depth, points

def quantile_filtered_mean(values: Array, mask: Array, quantile: float, min_elements: int = 1000,
                           hard_max: float = 100.0) -> Array:
  """Mean of the valid `values` after VGGT's filter: clamp at `hard_max`; if more than
  `min_elements` are valid, drop those at or above the nearest-rank `quantile`, unless that leaves
  `min_elements` or fewer."""
  v = jnp.minimum(_finite(values).reshape(-1), hard_max)
  m = mask.reshape(-1)
  n = jnp.sum(m)
  ordered = jnp.sort(jnp.where(m, jax.lax.stop_gradient(v), jnp.inf))
  rank = jnp.clip(jnp.ceil(quantile * n).astype(jnp.int32) - 1, 0, v.shape[0] - 1)
  threshold = jnp.minimum(ordered[rank], hard_max)
  keep = m & (v < threshold)
  use_filter = (n > min_elements) & (jnp.sum(keep) > min_elements)
  return masked_mean(v, jnp.where(use_filter, keep, m))


def gradient_loss(residual: Array, mask: Array, scales: int) -> Array:
  """Multi-scale L1 of x/y finite differences of the residual `[N, H, W, C]` where both pixels are
  valid (`mask [N, H, W]`), averaged over strides 1, 2, 4, ...."""
  total = 0.0
  for k in range(scales):
    step = 2 ** k
    r, m = residual[:, ::step, ::step], mask[:, ::step, ::step].astype(jnp.float32)
    mx = m[:, :, 1:] * m[:, :, :-1]
    my = m[:, 1:] * m[:, :-1]
    gx = jnp.minimum(jnp.abs(r[:, :, 1:] - r[:, :, :-1]).sum(-1) * mx, 100.0)
    gy = jnp.minimum(jnp.abs(r[:, 1:] - r[:, :-1]).sum(-1) * my, 100.0)
    total += (gx.sum() + gy.sum()) / jnp.maximum(mx.sum() + my.sum(), 1.0)
  return total / scales


def regression_loss(pred: Array, conf: Array, gt: Array, mask: Array, cfg: LossConfig, name: str) -> dict:
  """pred, gt `[B, T, H, W, C]`; conf, mask `[B, T, H, W]` -> {name_conf, name_reg, name_grad, name}."""
  pred = pred.astype(jnp.float32)
  err = jnp.sqrt(jnp.sum((gt - pred) ** 2, axis=-1) + 1e-12) if pred.shape[-1] > 1 else jnp.abs(gt - pred)[..., 0]
  conf = conf.astype(jnp.float32)
  conf_term = cfg.conf_gamma * err * conf - cfg.conf_alpha * jnp.log(conf)
  out = {
      f"{name}_conf": quantile_filtered_mean(conf_term, mask, cfg.quantile),
      f"{name}_reg": quantile_filtered_mean(err, mask, cfg.quantile),
  }
  flat = lambda a: a.reshape((-1,) + a.shape[2:])
  residual = jnp.where(mask[..., None], pred - gt, 0.0)
  out[f"{name}_grad"] = gradient_loss(flat(residual), flat(mask), cfg.grad_scales)
  out[name] = out[f"{name}_conf"] + out[f"{name}_reg"] + out[f"{name}_grad"]
  return out


# --------------------------------------------------------------------------------------------- semantics

def gaussian_heatmap(point_xy: Array, h: int, w: int, patch: int, sigma: float) -> Array:
  """Normalised Gaussian `[..., h, w]` on the patch grid around `point_xy [..., 2]` in [0, 1] coords."""
  px = point_xy[..., 0, None, None] * (w * patch)
  py = point_xy[..., 1, None, None] * (h * patch)
  xs = (jnp.arange(w, dtype=jnp.float32) + 0.5) * patch
  ys = (jnp.arange(h, dtype=jnp.float32) + 0.5) * patch
  d2 = ((xs[None, :] - px) ** 2 + (ys[:, None] - py) ** 2) / (sigma * patch) ** 2
  g = jnp.exp(-0.5 * d2)
  return g / jnp.maximum(g.sum((-2, -1), keepdims=True), 1e-12)


def grounding_loss(grounding: dict, target_point: Array, target_visible: Array, frame_mask: Array,
                   has_target: Array, image_hw: tuple[int, int], patch: int, cfg: LossConfig) -> dict:
  """grounding: heatmap `[B, T, h, w]`, visibility `[B, T]`, point `[B, T, 2]` (px);
  target_point `[B, T, 2]` in [0, 1]; target_visible, frame_mask `[B, T]`; has_target `[B]`."""
  logits = grounding["heatmap"].astype(jnp.float32)
  h, w = logits.shape[-2:]
  valid = frame_mask & has_target[:, None]
  visible = valid & target_visible
  want = gaussian_heatmap(target_point, h, w, patch, cfg.heatmap_sigma)
  logp = jax.nn.log_softmax(logits.reshape(logits.shape[:2] + (-1,)), axis=-1).reshape(logits.shape)
  ce = -jnp.sum(want * logp, axis=(-2, -1))
  vis_logit = grounding["visibility"].astype(jnp.float32)
  bce = jnp.maximum(vis_logit, 0) - vis_logit * target_visible + jnp.log1p(jnp.exp(-jnp.abs(vis_logit)))
  hh, ww = image_hw
  point = grounding["point"].astype(jnp.float32) / jnp.asarray([ww, hh], jnp.float32)
  l1 = jnp.abs(point - target_point).sum(-1)
  return {"heatmap": masked_mean(ce, visible), "visibility": masked_mean(bce, valid),
          "coord": masked_mean(l1, visible)}


def mask_loss(logits: Array, target: Array, frame_mask: Array, has_target: Array, cfg: LossConfig) -> dict:
  """logits, target `[B, T, H, W]`; frame_mask `[B, T]`; has_target `[B]`."""
  x = logits.astype(jnp.float32)
  y = target.astype(jnp.float32)
  valid = frame_mask & has_target[:, None]
  bce = (jnp.maximum(x, 0) - x * y + jnp.log1p(jnp.exp(-jnp.abs(x)))).mean((-2, -1))
  p = jax.nn.sigmoid(x)
  dice = 1.0 - (2.0 * (p * y).sum((-2, -1)) + 1.0) / (p.sum((-2, -1)) + y.sum((-2, -1)) + 1.0)
  out = {"mask_bce": masked_mean(bce, valid), "mask_dice": masked_mean(dice, valid)}
  out["mask"] = out["mask_bce"] + cfg.mask_dice_weight * out["mask_dice"]
  return out


# --------------------------------------------------------------------------------------------- total

WEIGHTED_TERMS = ("camera", "depth", "point", "heatmap", "visibility", "coord", "mask")


def total_loss(outputs: dict, batch: dict, cfg: LossConfig, patch: int) -> tuple[Array, dict]:
  """Every term the model's outputs and the batch's targets allow, and their weighted sum.

  batch (see ipjax/data/pipeline.py): pose_enc, pose_mask `[B, T, ...]`; depth, depth_mask
  `[B, T, H, W]`; world_points `[B, T, H, W, 3]`; target_mask `[B, T, H, W]`; target_visible
  `[B, T]`; target_point `[B, T, 2]`; has_target_mask `[B]`. Terms with weight 0 are skipped.
  """
  metrics: dict = {}
  frame_mask = batch["pose_mask"]
  if cfg.camera and "pose_enc_list" in outputs:
    metrics.update(camera_loss(outputs["pose_enc_list"], batch["pose_enc"], frame_mask, cfg))
  if cfg.depth and "depth" in outputs:
    metrics.update(regression_loss(outputs["depth"], outputs["depth_conf"], batch["depth"][..., None],
                                   batch["depth_mask"], cfg, "depth"))
  if cfg.point and "world_points" in outputs:
    metrics.update(regression_loss(outputs["world_points"], outputs["world_points_conf"], batch["world_points"],
                                   batch["depth_mask"], cfg, "point"))
  has_target = batch["has_target_mask"]
  if (cfg.heatmap or cfg.visibility or cfg.coord) and "grounding" in outputs:
    g = grounding_loss(outputs["grounding"], batch["target_point"], batch["target_visible"], frame_mask,
                       has_target, batch["depth"].shape[-2:], patch, cfg)
    metrics.update(g)
  if cfg.mask and "mask_logits" in outputs:
    metrics.update(mask_loss(outputs["mask_logits"], batch["target_mask"], frame_mask, has_target, cfg))
  total = sum(getattr(cfg, name) * metrics[name] for name in WEIGHTED_TERMS if getattr(cfg, name) and name in metrics)
  metrics["total"] = total
  return total, metrics
