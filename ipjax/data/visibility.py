"""What a camera sees of a voxel grid, and where a robot can stand: the one visibility function of the
metrics (`ipjax.metrics`, paper appendix E) and of the real-scan generation pipeline (`ipjax.data.ingest`).

Rays through the pixel centres of a `VIS_WIDTH`-wide image (height by the camera's aspect, the camera's
own focal lengths scaled to it) are traversed through the grid voxel by voxel (Amanatides-Woo), which
gives the planar depth of the first occupied voxel per pixel (the occlusion, from the grid alone,
independent of any renderer); a surface voxel is visible when its centre projects into the image in
front of the camera, no farther than `MAX_RANGE`, and no deeper than that pixel's depth plus
`DEPTH_TOL_VOXELS` voxels. A camera is feasible when its centre lies in a free voxel 6-connected to the
start camera's; an infeasible camera sees nothing. Collision: a sphere of `COLLISION_RADIUS` metres
around the centre against the grid's Euclidean distance transform. These constants are pinned: change
them only with a note in the results.
"""

from __future__ import annotations

import numpy as np

from ipjax import geometry
from ipjax.data.render import camera_rays
from ipjax.data.scene import Occupancy

VIS_WIDTH = 128  # rays across the visibility image; 128 px gives F1 0.98 against an analytic reference
MAX_RANGE = 10.0  # metres
DEPTH_TOL_VOXELS = 1.0  # a voxel centre may lie this far behind its pixel's first hit (the hit voxel itself)
COLLISION_RADIUS = 0.15  # metres: the camera body's sphere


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
