"""The paper's evaluation metrics (section 6, appendix E): pose errors, voxel-matching F1, constraint
violation, and percentile bootstrap intervals.

All poses are camera-to-world `[4, 4]` in OpenCV axes (x right, y down, z forward), metres, in the
scene's world frame.

- Translation error e_t: distance between the camera centres (not between w2c translations, which
  would mix rotation error into translation).
- Rotation error e_r: the geodesic angle of R_pred^T R_gt in degrees (`ipjax.geometry.rotation_angle`,
  accurate at small angles in float32 too).
- Voxel-matching F1 with k = 2: V(g) is the set of surface voxels of the scene's occupancy grid seen
  from pose g. ONE function (`SceneGrid.visible`, in ipjax/data/visibility.py, where the real-scan
  pipeline uses it too) serves ground truth and prediction, with its
  constants pinned there: rays through the pixel centres of a `VIS_WIDTH`-wide image (height by the
  camera's aspect, the camera's own focal lengths scaled to it) are traversed through the grid voxel by
  voxel (Amanatides-Woo), which gives the planar depth of the first occupied voxel per pixel (the
  occlusion, from the grid alone, independent of any renderer); a surface voxel is visible when its
  centre projects into the image in front of the camera, no farther than `MAX_RANGE`, and no deeper
  than that pixel's depth plus `DEPTH_TOL_VOXELS` voxels. Recall is the share of ground-truth voxels
  with a predicted voxel within L-inf distance k (voxels), precision the reverse; an empty prediction
  (or an empty ground truth) gives F1 = 0.
- Views no robot can take see nothing. A camera is feasible when its centre lies in the grid, in a free
  voxel, and (given the case's start camera) in the same 6-connected component of free voxels as the
  start camera's centre. Outside the room or below the floor is outside the grid; inside furniture is an
  occupied voxel (the grid's interiors are filled); behind a closed partition or inside a hollow scanned
  object is free space the robot cannot reach from where it stands. For an infeasible camera V(g) is
  empty, so its F1 is 0: the paper's intent (such a view observes nothing useful), where tracing rays from
  outside would instead score the room's shell seen from behind. A camera in free space but closer than
  `COLLISION_RADIUS` to a surface keeps its view (it is counted by the constraint violation instead).
- Constraint violation: the target is not visible in the rendered predicted view (fewer than
  `TARGET_VISIBLE_FRACTION` of its pixels show the target, the dataset's own "visible" threshold) or
  the camera centre is in collision: a sphere of `COLLISION_RADIUS` metres around it, tested against
  the grid's Euclidean distance transform as `edt[voxel(C)] - voxel / 2 < r`, or the centre outside
  the grid. The grid has filled interiors (ipjax.data.scene), so a camera inside furniture collides.
- Bootstrap: percentile intervals of the mean over test cases, 10,000 resamples, fixed seed.

`SceneGrid` is built once per scene (surface voxels, distance transform) and answers every case of it.
"""

from __future__ import annotations

import math

import numpy as np

from ipjax import geometry
from ipjax.data.visibility import (COLLISION_RADIUS, DEPTH_TOL_VOXELS, MAX_RANGE, VIS_WIDTH, SceneGrid,  # noqa: F401
                                   grid_depth, surface_mask, vis_camera)
from ipjax.data.synthetic import SynthConfig

# Pinned constants of the metrics (change them only with a note in the results).
K_MATCH = 2  # voxels: ~10 cm at the 5 cm pitch
TARGET_VISIBLE_FRACTION = SynthConfig.min_start_frac  # share of the view's pixels showing the target
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_LEVEL = 0.95
BOOTSTRAP_SEED = 0


# ------------------------------------------------------------------------------------------------ pose errors

def translation_error(c2w_pred: np.ndarray, c2w_gt: np.ndarray) -> np.ndarray:
  """Distance [...] between camera centres of camera-to-world poses [..., 4, 4] (metres when they are)."""
  p, g = np.asarray(c2w_pred, np.float64), np.asarray(c2w_gt, np.float64)
  return np.linalg.norm(p[..., :3, 3] - g[..., :3, 3], axis=-1)


def rotation_error_deg(c2w_pred: np.ndarray, c2w_gt: np.ndarray) -> np.ndarray:
  """Geodesic angle [...] in degrees between the rotations of poses [..., 3|4, 3|4] (c2w or w2c alike)."""
  p, g = np.asarray(c2w_pred, np.float64), np.asarray(c2w_gt, np.float64)
  return geometry.rotation_angle_deg(p[..., :3, :3], g[..., :3, :3])


# ------------------------------------------------------------------------------------------------ F1

def voxel_f1(gt: np.ndarray, pred: np.ndarray, k: int = K_MATCH) -> dict[str, float]:
  """Voxel-matching precision, recall and F1 of two voxel index sets [N, 3] with L-inf tolerance k.

  recall = |{v in gt: some u in pred, |u - v|_inf <= k}| / |gt|, precision symmetric; computed by
  dilating each set with a (2k+1)^3 cube inside the bounding box of both. Empty pred or gt: all 0.
  """
  from scipy.ndimage import maximum_filter
  gt = np.unique(np.asarray(gt, np.int64).reshape(-1, 3), axis=0)
  pred = np.unique(np.asarray(pred, np.int64).reshape(-1, 3), axis=0)
  if len(gt) == 0 or len(pred) == 0:
    return {"precision": 0.0, "recall": 0.0, "f1": 0.0, "n_gt": len(gt), "n_pred": len(pred)}
  lo = np.minimum(gt.min(0), pred.min(0)) - k
  hi = np.maximum(gt.max(0), pred.max(0)) + k + 1
  shape = tuple(hi - lo)

  def grid_of(ix):
    g = np.zeros(shape, np.uint8)
    g[tuple((ix - lo).T)] = 1
    return g

  g_gt, g_pred = grid_of(gt), grid_of(pred)
  size = 2 * k + 1
  near_pred = maximum_filter(g_pred, size=size, mode="constant")
  near_gt = maximum_filter(g_gt, size=size, mode="constant")
  recall = float(near_pred[tuple((gt - lo).T)].mean())
  precision = float(near_gt[tuple((pred - lo).T)].mean())
  f1 = 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)
  return {"precision": precision, "recall": recall, "f1": f1, "n_gt": len(gt), "n_pred": len(pred)}


# ------------------------------------------------------------------------------------------------ CV

def target_fraction(instance: np.ndarray, target_id: int) -> float:
  """Share of a rendered view's pixels (instance ids [H, W]) that show the target."""
  return float(np.mean(np.asarray(instance) == int(target_id)))


def constraint_violation(target_frac: float, in_collision: bool) -> bool:
  """The paper's CV flag: the target is not visible in the predicted view, or the camera collides."""
  return bool(target_frac < TARGET_VISIBLE_FRACTION or in_collision)


# ------------------------------------------------------------------------------------------------ bootstrap

def bootstrap_ci(values, n_resamples: int = BOOTSTRAP_RESAMPLES, level: float = BOOTSTRAP_LEVEL,
                 seed: int = BOOTSTRAP_SEED) -> dict[str, float]:
  """Percentile bootstrap interval of the mean of per-case values [n].

  Resamples the cases with replacement `n_resamples` times (in chunks, so memory stays bounded),
  takes each resample's mean and reports the (1 - level)/2 and (1 + level)/2 percentiles, plus the
  paper's conservative half-width max(mean - lo, hi - mean). NaN entries are dropped first.
  """
  x = np.asarray(values, np.float64).ravel()
  x = x[np.isfinite(x)]
  n = len(x)
  if n == 0:
    return {"mean": math.nan, "lo": math.nan, "hi": math.nan, "half_width": math.nan, "n": 0}
  rng = np.random.default_rng(seed)
  means = np.empty(n_resamples)
  chunk = max(1, min(n_resamples, 2_000_000 // n))
  for s in range(0, n_resamples, chunk):
    m = min(chunk, n_resamples - s)
    means[s:s + m] = x[rng.integers(0, n, (m, n))].mean(axis=1)
  alpha = (1 - level) / 2
  lo, hi = np.quantile(means, [alpha, 1 - alpha])
  mean = float(x.mean())
  half = float(max(mean - lo, hi - mean))
  return {"mean": mean, "lo": float(lo), "hi": float(hi), "half_width": half, "n": n}
