"""Training losses of I-Perceive, each returned as its own metric, weighted by `LossConfig`.

- camera: VGGT's multi-stage L1 on the pose encoding: per refinement stage i of n, weight
  gamma^(n-1-i); T (translation, clamped at 100), R (quaternion) and FL (the two FoVs) averaged over
  valid frames (observed and target), summed over stages and divided by n; camera = T + R + 0.5 FL.
  With `target_centre` the target frame's T compares camera centres instead, with
  `rotation_sign_invariant` R takes the nearer of q and -q (LossConfig). With K > 1 target hypotheses
  (IPerceiveConfig.target_hypotheses) best-of-K: the winning hypothesis is the target
  (`hypotheses_camera_loss`), and `hypothesis_score` is the scores' cross-entropy against the winner.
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
from ipjax.grids import patch_centres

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
  # K > 1 target hypotheses (IPerceiveConfig.target_hypotheses), trained best-of-K: the camera loss takes the
  # target's winner (the hypothesis of least target camera error) with weight 1 - hypothesis_relax and every
  # hypothesis with hypothesis_relax / K (a small pull on the losers, so none is left where no sample reaches
  # it, a dead hypothesis); `hypothesis_score` weights the cross-entropy of the scores against the winner.
  hypothesis_score: float = 0.1
  hypothesis_relax: float = 0.05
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


def target_pose_error(pred: Array, gt: Array, cfg: LossConfig) -> Array:
  """Per-sample camera error of target poses `pred [B, K, 9]` against `gt [B, 9]`: `[B, K]`, the target
  frame's share of `camera_loss` (T + R + fov weight * FL, each averaged over its components, with the
  target_centre and rotation_sign_invariant switches as there)."""
  pred = pred.astype(jnp.float32)
  gt = jnp.broadcast_to(gt[:, None], pred.shape)
  diff = jnp.abs(pred - gt)
  t = jnp.abs(camera_centre(pred) - camera_centre(gt)) if cfg.target_centre else diff[..., :3]
  r = _finite(diff[..., 3:7]).sum(-1)
  if cfg.rotation_sign_invariant:  # the nearer of q and -q
    r = jnp.minimum(r, _finite(jnp.abs(pred[..., 3:7] + gt[..., 3:7])).sum(-1))
  return (jnp.minimum(_finite(t), 100.0).mean(-1) + r / 4.0
          + cfg.camera_fov_weight * _finite(diff[..., 7:]).mean(-1))


def hypotheses_camera_loss(pose_enc_list: list[Array], hypotheses_list: list[Array], scores: Array,
                           gt_pose_enc: Array, pose_mask: Array, cfg: LossConfig) -> dict:
  """Best-of-K camera loss (LossConfig.hypothesis_relax, hypothesis_score).

  pose_enc_list: n stages of `[B, T, 9]` (the target slot, last, is replaced); hypotheses_list: n stages of
  `[B, K, 9]`; scores `[B, K]` logits; gt `[B, T, 9]`; pose_mask `[B, T]`. The winner per sample is the
  hypothesis of least stage-weighted target error (`target_pose_error`, no gradient through the choice);
  camera* terms are `camera_loss` with the winner as the target, times 1 - relax, plus relax times their mean
  over the K hypotheses as the target (the observed frames' share is then counted once);
  `hypothesis_score` is the cross-entropy of the scores against the winner over samples with a target pose.
  """
  n, k = len(pose_enc_list), hypotheses_list[0].shape[1]
  err = sum(cfg.camera_stage_gamma ** (n - 1 - i) * target_pose_error(h, gt_pose_enc[:, -1], cfg)
            for i, h in enumerate(hypotheses_list))
  winner = jnp.argmin(jax.lax.stop_gradient(err), axis=1)  # [B]
  pick = lambda h: jnp.take_along_axis(h, winner[:, None, None], axis=1)[:, 0]
  with_target = lambda t: [jnp.asarray(p).at[:, -1].set(t(h).astype(p.dtype))
                           for p, h in zip(pose_enc_list, hypotheses_list)]
  out = camera_loss(with_target(pick), gt_pose_enc, pose_mask, cfg)
  if cfg.hypothesis_relax:
    each = [camera_loss(with_target(lambda h, j=j: h[:, j]), gt_pose_enc, pose_mask, cfg) for j in range(k)]
    out = {key: (1.0 - cfg.hypothesis_relax) * v + cfg.hypothesis_relax * sum(e[key] for e in each) / k
           for key, v in out.items()}
  logits = scores.astype(jnp.float32)
  ce = jax.nn.logsumexp(logits, axis=1) - jnp.take_along_axis(logits, winner[:, None], axis=1)[:, 0]
  out["hypothesis_score"] = masked_mean(ce, pose_mask[:, -1])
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
  xs, ys = patch_centres(w, patch), patch_centres(h, patch)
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
HYPOTHESIS_TERMS = ("hypothesis_score",)  # weighted like the others, present only with K > 1 hypotheses


def total_loss(outputs: dict, batch: dict, cfg: LossConfig, patch: int) -> tuple[Array, dict]:
  """Every term the model's outputs and the batch's targets allow, and their weighted sum.

  batch (see ipjax/data/pipeline.py): pose_enc, pose_mask `[B, T, ...]`; depth, depth_mask
  `[B, T, H, W]`; world_points `[B, T, H, W, 3]`; target_mask `[B, T, H, W]`; target_visible
  `[B, T]`; target_point `[B, T, 2]`; has_target_mask `[B]`. Terms with weight 0 are skipped.
  """
  metrics: dict = {}
  frame_mask = batch["pose_mask"]
  if cfg.camera and "target_hypotheses_list" in outputs:  # K > 1 hypotheses: best-of-K
    metrics.update(hypotheses_camera_loss(outputs["pose_enc_list"], outputs["target_hypotheses_list"],
                                          outputs["target_scores"], batch["pose_enc"], frame_mask, cfg))
  elif cfg.camera and "pose_enc_list" in outputs:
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
  total = sum(getattr(cfg, name) * metrics[name] for name in WEIGHTED_TERMS + HYPOTHESIS_TERMS
              if getattr(cfg, name) and name in metrics)
  metrics["total"] = total
  return total, metrics
