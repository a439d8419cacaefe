"""The paper's evaluation metrics (section 6, appendix E): pose errors, voxel-matching F1, constraint
violation, and percentile bootstrap intervals.

All poses are camera-to-world `[4, 4]` in OpenCV axes (x right, y down, z forward), metres, in the
scene's world frame.

- Translation error e_t: distance between the camera centres (not between w2c translations, which
  would mix rotation error into translation).
- Rotation error e_r: the geodesic angle of R_pred^T R_gt in degrees (`ipjax.geometry.rotation_angle`,
  accurate at small angles in float32 too).
- Voxel-matching F1 with k = 2: V(g) is the set of surface voxels of the scene's occupancy grid seen
  from pose g. ONE function (`SceneGrid.visible`) serves ground truth and prediction, with its
  constants pinned below: rays through the pixel centres of a `VIS_WIDTH`-wide image (height by the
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
from ipjax.data.render import camera_rays
from ipjax.data.scene import Occupancy
from ipjax.data.synthetic import SynthConfig

# Pinned constants of the metrics (change them only with a note in the results).
VIS_WIDTH = 128  # rays across the visibility image; 128 px gives F1 0.98 against an analytic reference
MAX_RANGE = 10.0  # metres
DEPTH_TOL_VOXELS = 1.0  # a voxel centre may lie this far behind its pixel's first hit (the hit voxel itself)
K_MATCH = 2  # voxels: ~10 cm at the 5 cm pitch
COLLISION_RADIUS = 0.15  # metres: the camera body's sphere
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


# ------------------------------------------------------------------------------------------------ visibility

def vis_camera(intrinsics: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, tuple[int, int]]:
  """(K [3, 3], (h, w)) of the pinned visibility image for a camera with `intrinsics` at size `hw`."""
  h, w = int(hw[0]), int(hw[1])
  vw = VIS_WIDTH
  vh = max(1, int(round(h * vw / w)))
  k = np.asarray(intrinsics, np.float64).copy()
  k[0] *= vw / w
  k[1] *= vh / h
  return k, (vh, vw)


def grid_depth(occ: Occupancy, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
               max_range: float = MAX_RANGE) -> np.ndarray:
  """Planar depth [h, w] (metres) of the first occupied voxel along each pixel-centre ray; inf on a miss.

  Exact voxel traversal (Amanatides-Woo), all rays at once: each round steps every live ray into its
  next voxel across the nearest voxel face. The depth is where the ray enters the hit voxel (0 when
  the camera sits in an occupied voxel). Cameras outside the grid start where their rays enter it.
  """
  origin, dirs = camera_rays(cam_to_world, intrinsics, hw)  # unit camera z: the ray parameter is planar depth
  shape = np.array(occ.grid.shape)
  n = dirs.shape[0] * dirs.shape[1]
  d = dirs.reshape(n, 3) / occ.voxel  # grid units per unit of depth
  p0 = (origin - occ.origin) / occ.voxel
  with np.errstate(divide="ignore", invalid="ignore"):
    inv = 1.0 / d
    # Entry into the grid box [0, shape] (t >= 0), for cameras outside it.
    t1, t2 = (0.0 - p0) * inv, (shape - p0) * inv
    t_enter = np.nanmax(np.fmin(t1, t2), axis=1)
    t_exit = np.nanmin(np.fmax(t1, t2), axis=1)
  t_enter = np.maximum(t_enter, 0.0)
  depth = np.full(n, np.inf)
  live = np.flatnonzero((t_enter < t_exit) & (t_enter <= max_range))
  if len(live) == 0:
    return depth.reshape(dirs.shape[:2])
  t_cur = t_enter[live]
  dl = d[live]
  pos = p0 + (t_cur + 1e-9)[:, None] * dl
  idx = np.clip(np.floor(pos).astype(np.int64), 0, shape - 1)
  step = np.where(dl > 0, 1, -1)
  with np.errstate(divide="ignore", invalid="ignore"):
    t_delta = np.where(dl != 0, np.abs(1.0 / dl), np.inf)
    boundary = idx + (step > 0)
    t_max = np.where(dl != 0, (boundary - p0) / dl, np.inf)
  grid = occ.grid
  rays = live
  for _ in range(int(shape.sum()) + 3):
    hit = grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    depth[rays[hit]] = t_cur[hit]
    axis = np.argmin(t_max, axis=1)
    rows = np.arange(len(rays))
    t_next = t_max[rows, axis]
    idx[rows, axis] += step[rows, axis]
    t_max[rows, axis] += t_delta[rows, axis]
    inside = np.all((idx >= 0) & (idx < shape), axis=1)
    keep = ~hit & inside & (t_next <= max_range)
    if not keep.any():
      break
    rays, idx, t_max, t_cur = rays[keep], idx[keep], t_max[keep], t_next[keep]
    step, t_delta = step[keep], t_delta[keep]
  return depth.reshape(dirs.shape[:2])


def surface_mask(grid: np.ndarray) -> np.ndarray:
  """Occupied voxels with a free 6-neighbour (outside the grid counts as occupied)."""
  padded = np.pad(grid, 1, constant_values=True)
  free_nb = np.zeros_like(grid)
  core = (slice(1, -1),) * 3
  for axis in range(3):
    for shift in (-1, 1):
      free_nb |= ~np.roll(padded, shift, axis=axis)[core]
  return grid & free_nb


class SceneGrid:
  """One scene's occupancy with what the metrics need from it, built once: surface voxels, the EDT and the
  connected components of free space."""

  def __init__(self, occ: Occupancy):
    from scipy.ndimage import label
    self.occ = occ
    self.surface_index = np.argwhere(surface_mask(occ.grid))  # [M, 3]
    self.surface_centres = occ.origin + (self.surface_index + 0.5) * occ.voxel  # [M, 3]
    self.edt = occ.distance_field()
    # int32 [X, Y, Z]: 0 where occupied, 1.. the free regions (6-connected)
    self.free_component, _ = label(~occ.grid)

  def component(self, centre: np.ndarray) -> int:
    """The free-space component holding the point [3]; 0 when it is occupied or outside the grid."""
    idx = self.occ.index(np.asarray(centre, np.float64))
    if np.any(idx < 0) or np.any(idx >= np.array(self.occ.grid.shape)):
      return 0
    return int(self.free_component[idx[0], idx[1], idx[2]])

  def feasible(self, centre: np.ndarray, reachable_from: np.ndarray | None = None) -> bool:
    """Whether a camera centre [3] is in free space, and in the start camera's component when
    `reachable_from` [3] is given (and is itself in free space; module docstring)."""
    c = self.component(centre)
    if c == 0 or reachable_from is None:
      return c != 0
    ref = self.component(reachable_from)
    return ref == 0 or c == ref

  def visible(self, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
              reachable_from: np.ndarray | None = None) -> np.ndarray:
    """Voxel indices [N, 3] (int64) of the surface voxels seen from the camera (module docstring).

    intrinsics: the camera's K at image size hw = (H, W); the test runs at the pinned VIS_WIDTH.
    reachable_from: the case's start camera centre [3]; the camera must share its free space. An
    infeasible camera sees nothing ([0, 3]).
    """
    if not self.feasible(np.asarray(cam_to_world, np.float64)[:3, 3], reachable_from):
      return np.zeros((0, 3), np.int64)
    k, vhw = vis_camera(intrinsics, hw)
    depth = grid_depth(self.occ, cam_to_world, k, vhw)
    w2c = geometry.invert_rigid(np.asarray(cam_to_world, np.float64))
    pc = self.surface_centres @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    front = (z > 1e-6) & (z <= MAX_RANGE)
    with np.errstate(divide="ignore", invalid="ignore"):
      u = k[0, 0] * pc[:, 0] / z + k[0, 2]
      v = k[1, 1] * pc[:, 1] / z + k[1, 2]
    inside = front & (u >= 0) & (u < vhw[1]) & (v >= 0) & (v < vhw[0])
    sel = np.flatnonzero(inside)
    i = np.floor(v[sel]).astype(np.int64)
    j = np.floor(u[sel]).astype(np.int64)
    seen = z[sel] <= depth[i, j] + DEPTH_TOL_VOXELS * self.occ.voxel
    return self.surface_index[sel[seen]]

  def in_collision(self, centre: np.ndarray, radius: float = COLLISION_RADIUS) -> bool:
    """Whether a sphere of `radius` metres at `centre` [3] hits the grid (or the centre is outside it)."""
    idx = self.occ.index(np.asarray(centre, np.float64))
    if np.any(idx < 0) or np.any(idx >= np.array(self.occ.grid.shape)):
      return True
    return bool(self.edt[idx[0], idx[1], idx[2]] - self.occ.voxel / 2 < radius)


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
