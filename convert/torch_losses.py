"""PyTorch reference of the I-Perceive training losses (`ipjax/losses.py`), for parity tests and for
training the torch reference model.

Same terms, names, weights (`ipjax.losses.LossConfig`) and masking of missing supervision as the JAX
losses; inputs are torch tensors in the same layouts (channels last for depth/points, frames on axis 1,
T = observed frames + target):

  camera      VGGT's multi-stage L1 on the pose encoding, stage i of n weighted 0.6^(n-1-i):
              camera_T (clamped at 100), camera_R, camera_FL; camera = T + R + 0.5 FL; optionally
              (LossConfig.target_centre) the target's T on camera centres, (rotation_sign_invariant) R
              on the nearer of q and -q
  depth/point conf (gamma e c - alpha log c) and reg (e) through VGGT's quantile filter, plus a
              multi-scale gradient term on the masked residual
  grounding   heatmap (cross-entropy to a Gaussian at the target point, visible frames), visibility
              (BCE, valid frames), coord (soft-argmax L1 in [0, 1] image units, visible frames)
  mask        pixel-wise BCE + soft dice
  hypotheses  (K > 1 target hypotheses in the outputs) best-of-K: the camera terms with the winning hypothesis
              (least stage-weighted target error) as the target, times 1 - hypothesis_relax, plus
              hypothesis_relax times their mean over the K hypotheses as the target; hypothesis_score, the
              scores' cross-entropy against the winner
All in float32; a term with nothing to supervise is 0.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from ipjax.losses import HYPOTHESIS_TERMS, WEIGHTED_TERMS, LossConfig

__all__ = ["LossConfig", "camera_centre", "camera_loss", "quantile_filtered_mean", "gradient_loss",
           "regression_loss", "gaussian_heatmap", "grounding_loss", "mask_loss", "total_loss",
           "hypotheses_camera_loss"]


def _finite(x: torch.Tensor) -> torch.Tensor:
  """nan/inf -> 0 (VGGT's check_and_fix_inf_nan)."""
  return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
  """Mean of x over mask (broadcast from the left-aligned leading axes); 0 when nothing is valid."""
  m = mask.float()
  while m.ndim < x.ndim:
    m = m.unsqueeze(-1)
  m = m.expand_as(x)
  return (x * m).sum() / m.sum().clamp(min=1.0)


# ----------------------------------------------------------------------------------------------- camera

def camera_centre(pose_enc: torch.Tensor) -> torch.Tensor:
  """[..., 9] pose encodings (world-to-camera t, XYZW quaternion q of R) -> camera centres -R^T t [..., 3].

  R^T is the rotation of the conjugate quaternion; with q normalised to (v, w),
  R^T t = t - 2w (v x t) + 2 v x (v x t)."""
  t = pose_enc[..., :3]
  q = pose_enc[..., 3:7] / pose_enc[..., 3:7].norm(dim=-1, keepdim=True)
  v, w = q[..., :3], q[..., 3:]
  vt = torch.cross(v, t, dim=-1)
  return -(t - 2 * w * vt + 2 * torch.cross(v, vt, dim=-1))


def camera_loss(pose_enc_list: list[torch.Tensor], gt_pose_enc: torch.Tensor, pose_mask: torch.Tensor,
                cfg: LossConfig) -> dict[str, torch.Tensor]:
  """pose_enc_list: n stages [B, T, 9]; gt [B, T, 9]; pose_mask [B, T] bool.

  cfg.target_centre: the last (target) frame's translation error is |centre(pred) - centre(gt)| per axis
  instead of |t_pred - t_gt|. cfg.rotation_sign_invariant: per frame, the quaternion error is that of -q_pred
  when its L1 sum is strictly smaller (q and -q are one rotation)."""
  n = len(pose_enc_list)
  t_sum = r_sum = fl_sum = torch.zeros(())
  for i, pred in enumerate(pose_enc_list):
    weight = cfg.camera_stage_gamma ** (n - 1 - i)
    pred = pred.float()
    err = (pred - gt_pose_enc).abs()
    t_err, r_err = err[..., :3], err[..., 3:7]
    if cfg.target_centre:
      target = (camera_centre(pred[:, -1]) - camera_centre(gt_pose_enc[:, -1])).abs()
      t_err = torch.cat([t_err[:, :-1], target[:, None]], dim=1)
    if cfg.rotation_sign_invariant:
      r_flip = (pred[..., 3:7] + gt_pose_enc[..., 3:7]).abs()
      r_err = torch.where((r_flip.sum(-1) < r_err.sum(-1))[..., None], r_flip, r_err)
    t_sum = t_sum + weight * masked_mean(_finite(t_err).clamp(max=100.0), pose_mask)
    r_sum = r_sum + weight * masked_mean(_finite(r_err), pose_mask)
    fl_sum = fl_sum + weight * masked_mean(_finite(err[..., 7:]), pose_mask)
  out = {"camera_T": (t_sum / n).clamp(-100.0, 100.0), "camera_R": (r_sum / n).clamp(-100.0, 100.0),
         "camera_FL": (fl_sum / n).clamp(-100.0, 100.0)}
  out["camera"] = out["camera_T"] + out["camera_R"] + cfg.camera_fov_weight * out["camera_FL"]
  return out


def hypotheses_camera_loss(pose_enc_list: list[torch.Tensor], hypotheses_list: list[torch.Tensor],
                           scores: torch.Tensor, gt_pose_enc: torch.Tensor, pose_mask: torch.Tensor,
                           cfg: LossConfig) -> dict[str, torch.Tensor]:
  """Best-of-K: hypotheses_list n stages [B, K, 9], scores [B, K]; the rest as camera_loss.

  Per sample and hypothesis the target error is sum over stages of 0.6^(n-1-i) (mean |dt| over 3, or of the
  centres with target_centre, clamped at 100; L1 of q over 4 (the nearer of q, -q with
  rotation_sign_invariant) / 4; fov weight * mean |dFoV|); the winner is its argmin (detached)."""
  n, K = len(pose_enc_list), hypotheses_list[0].shape[1]
  gt = gt_pose_enc[:, -1:].float()  # [B, 1, 9], against every hypothesis
  err = torch.zeros(scores.shape)
  for i, h in enumerate(hypotheses_list):
    h = h.detach().float()
    d = (h - gt).abs()
    t = (camera_centre(h) - camera_centre(gt.expand_as(h))).abs() if cfg.target_centre else d[..., :3]
    r = _finite(d[..., 3:7]).sum(-1)
    if cfg.rotation_sign_invariant:
      r = torch.minimum(r, _finite((h[..., 3:7] + gt[..., 3:7]).abs()).sum(-1))
    e = _finite(t).clamp(max=100.0).mean(-1) + r / 4 + cfg.camera_fov_weight * _finite(d[..., 7:]).mean(-1)
    err = err + cfg.camera_stage_gamma ** (n - 1 - i) * e
  winner = err.argmin(dim=1)  # [B]
  rows = torch.arange(winner.shape[0])

  def with_target(j):  # j: [B] hypothesis index per sample
    return [torch.cat([p[:, :-1], h[rows, j][:, None].to(p.dtype)], dim=1)
            for p, h in zip(pose_enc_list, hypotheses_list)]

  out = camera_loss(with_target(winner), gt_pose_enc, pose_mask, cfg)
  if cfg.hypothesis_relax:
    each = [camera_loss(with_target(torch.full_like(winner, j)), gt_pose_enc, pose_mask, cfg) for j in range(K)]
    out = {key: (1 - cfg.hypothesis_relax) * v + cfg.hypothesis_relax * sum(e[key] for e in each) / K
           for key, v in out.items()}
  ce = F.cross_entropy(scores.float(), winner, reduction="none")
  out["hypothesis_score"] = masked_mean(ce, pose_mask[:, -1])
  return out


# ------------------------------------------------------------------------------------------ depth, points

def quantile_filtered_mean(values: torch.Tensor, mask: torch.Tensor, quantile: float,
                           min_elements: int = 1000, hard_max: float = 100.0) -> torch.Tensor:
  """VGGT's filter: values clamped at hard_max; with more than min_elements valid values, the mean of
  those strictly below the nearest-rank `quantile` value (if more than min_elements remain), else the
  plain mean over mask."""
  v = _finite(values).reshape(-1).clamp(max=hard_max)
  m = mask.reshape(-1).bool()
  n = int(m.sum())
  if n > min_elements:
    valid_sorted = torch.sort(v[m].detach()).values
    rank = min(max(int(torch.ceil(torch.tensor(quantile, dtype=torch.float32) * n)) - 1, 0), n - 1)
    threshold = valid_sorted[rank].clamp(max=hard_max)
    keep = m & (v < threshold)
    if int(keep.sum()) > min_elements:
      m = keep
  return masked_mean(v, m)


def gradient_loss(residual: torch.Tensor, mask: torch.Tensor, scales: int) -> torch.Tensor:
  """residual [N, H, W, C], mask [N, H, W]: L1 of x/y finite differences where both pixels are valid,
  clamped at 100, summed over pixels and divided by the number of valid pairs, averaged over strides
  1, 2, 4, ..."""
  total = torch.zeros(())
  for k in range(scales):
    step = 2 ** k
    r, m = residual[:, ::step, ::step], mask[:, ::step, ::step].float()
    pair_x = m[:, :, 1:] * m[:, :, :-1]
    pair_y = m[:, 1:] * m[:, :-1]
    dx = ((r[:, :, 1:] - r[:, :, :-1]).abs().sum(-1) * pair_x).clamp(max=100.0)
    dy = ((r[:, 1:] - r[:, :-1]).abs().sum(-1) * pair_y).clamp(max=100.0)
    total = total + (dx.sum() + dy.sum()) / (pair_x.sum() + pair_y.sum()).clamp(min=1.0)
  return total / scales


def regression_loss(pred: torch.Tensor, conf: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor,
                    cfg: LossConfig, name: str) -> dict[str, torch.Tensor]:
  """pred, gt [B, T, H, W, C]; conf, mask [B, T, H, W] -> {name_conf, name_reg, name_grad, name}."""
  pred = pred.float()
  if pred.shape[-1] > 1:
    err = ((gt - pred) ** 2).sum(-1).add(1e-12).sqrt()
  else:
    err = (gt - pred)[..., 0].abs()
  conf = conf.float()
  conf_term = cfg.conf_gamma * err * conf - cfg.conf_alpha * conf.log()
  out = {f"{name}_conf": quantile_filtered_mean(conf_term, mask, cfg.quantile),
         f"{name}_reg": quantile_filtered_mean(err, mask, cfg.quantile)}
  residual = torch.where(mask[..., None].bool(), pred - gt, torch.zeros(()))  # a masked nan/inf stays out
  out[f"{name}_grad"] = gradient_loss(residual.flatten(0, 1), mask.flatten(0, 1), cfg.grad_scales)
  out[name] = out[f"{name}_conf"] + out[f"{name}_reg"] + out[f"{name}_grad"]
  return out


# ----------------------------------------------------------------------------------------------- semantics

def gaussian_heatmap(point_xy: torch.Tensor, h: int, w: int, patch: int, sigma: float) -> torch.Tensor:
  """[..., h, w] Gaussian (sigma in patches) on the patch-centre grid around point_xy [..., 2] ((x, y) in
  [0, 1] of the image), normalised to sum 1."""
  px = (point_xy[..., 0] * (w * patch))[..., None, None]
  py = (point_xy[..., 1] * (h * patch))[..., None, None]
  xs = (torch.arange(w, dtype=torch.float32) + 0.5) * patch
  ys = (torch.arange(h, dtype=torch.float32) + 0.5) * patch
  d2 = ((xs.view(1, w) - px) ** 2 + (ys.view(h, 1) - py) ** 2) / (sigma * patch) ** 2
  g = torch.exp(-0.5 * d2)
  return g / g.sum((-2, -1), keepdim=True).clamp(min=1e-12)


def grounding_loss(grounding: dict, target_point: torch.Tensor, target_visible: torch.Tensor,
                   frame_mask: torch.Tensor, has_target: torch.Tensor, image_hw: tuple[int, int], patch: int,
                   cfg: LossConfig) -> dict[str, torch.Tensor]:
  """grounding {heatmap [B, T, h, w], visibility [B, T], point [B, T, 2] px}; target_point [B, T, 2] in
  [0, 1]; target_visible, frame_mask [B, T] bool; has_target [B] bool."""
  logits = grounding["heatmap"].float()
  h, w = logits.shape[-2:]
  valid = frame_mask.bool() & has_target.bool()[:, None]
  visible = valid & target_visible.bool()
  want = gaussian_heatmap(target_point, h, w, patch, cfg.heatmap_sigma)
  log_probs = logits.flatten(-2).log_softmax(-1).unflatten(-1, (h, w))
  ce = -(want * log_probs).sum((-2, -1))
  bce = F.binary_cross_entropy_with_logits(grounding["visibility"].float(), target_visible.float(),
                                           reduction="none")
  scale = torch.tensor([image_hw[1], image_hw[0]], dtype=torch.float32)  # (x, y) pixels -> [0, 1]
  l1 = (grounding["point"].float() / scale - target_point).abs().sum(-1)
  return {"heatmap": masked_mean(ce, visible), "visibility": masked_mean(bce, valid),
          "coord": masked_mean(l1, visible)}


def mask_loss(logits: torch.Tensor, target: torch.Tensor, frame_mask: torch.Tensor, has_target: torch.Tensor,
              cfg: LossConfig) -> dict[str, torch.Tensor]:
  """logits, target [B, T, H, W]; frame_mask [B, T]; has_target [B]."""
  x, y = logits.float(), target.float()
  valid = frame_mask.bool() & has_target.bool()[:, None]
  bce = F.binary_cross_entropy_with_logits(x, y, reduction="none").mean((-2, -1))
  p = x.sigmoid()
  dice = 1.0 - (2.0 * (p * y).sum((-2, -1)) + 1.0) / (p.sum((-2, -1)) + y.sum((-2, -1)) + 1.0)
  out = {"mask_bce": masked_mean(bce, valid), "mask_dice": masked_mean(dice, valid)}
  out["mask"] = out["mask_bce"] + cfg.mask_dice_weight * out["mask_dice"]
  return out


# ----------------------------------------------------------------------------------------------- total

def total_loss(outputs: dict, batch: dict, cfg: LossConfig, patch: int) -> tuple[torch.Tensor, dict]:
  """Every term the outputs and the batch allow, and the weighted sum (weight-0 terms skipped).

  batch: pose_enc [B, T, 9], pose_mask [B, T]; depth, depth_mask [B, T, H, W]; world_points
  [B, T, H, W, 3]; target_mask [B, T, H, W]; target_visible [B, T]; target_point [B, T, 2];
  has_target_mask [B] (the layout of ipjax/data/pipeline.py)."""
  metrics: dict = {}
  frame_mask = batch["pose_mask"].bool()
  if cfg.camera and "target_hypotheses_list" in outputs:
    metrics.update(hypotheses_camera_loss(outputs["pose_enc_list"], outputs["target_hypotheses_list"],
                                          outputs["target_scores"], batch["pose_enc"], frame_mask, cfg))
  elif cfg.camera and "pose_enc_list" in outputs:
    metrics.update(camera_loss(outputs["pose_enc_list"], batch["pose_enc"], frame_mask, cfg))
  if cfg.depth and "depth" in outputs:
    metrics.update(regression_loss(outputs["depth"], outputs["depth_conf"], batch["depth"][..., None],
                                   batch["depth_mask"], cfg, "depth"))
  if cfg.point and "world_points" in outputs:
    metrics.update(regression_loss(outputs["world_points"], outputs["world_points_conf"],
                                   batch["world_points"], batch["depth_mask"], cfg, "point"))
  has_target = batch["has_target_mask"].bool()
  if (cfg.heatmap or cfg.visibility or cfg.coord) and "grounding" in outputs:
    metrics.update(grounding_loss(outputs["grounding"], batch["target_point"], batch["target_visible"],
                                  frame_mask, has_target, tuple(batch["depth"].shape[-2:]), patch, cfg))
  if cfg.mask and "mask_logits" in outputs:
    metrics.update(mask_loss(outputs["mask_logits"], batch["target_mask"], frame_mask, has_target, cfg))
  total = sum(getattr(cfg, name) * metrics[name] for name in WEIGHTED_TERMS + HYPOTHESIS_TERMS
              if getattr(cfg, name) and name in metrics)
  metrics["total"] = total
  return total, metrics
