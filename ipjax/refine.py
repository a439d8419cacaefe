"""Collision-aware viewpoint refinement against the model's own predicted geometry (no scene grid).

The paper names it as a limitation: a predicted view may put the camera inside an object, behind a wall,
or where the target is blocked. This moves the predicted camera the least distance that satisfies three
constraints judged from what the model predicted for the observed frames, everything in one frame (the
start camera's) and in metres:

1. clearance: no predicted surface point within `radius` of the camera centre (the body's sphere; 0.15 m,
   the evaluator's collision radius);
2. observed free space: the centre is space an observed camera saw through (in at least one observed
   frame it projects into the image nearer than that pixel's predicted depth, by `radius`) or stood in
   (within `radius` of an observed camera's centre). A camera behind a wall, below the floor or outside
   the room is in neither;
3. line of sight: the segment from the centre to the target's predicted location (the grounded point)
   passes no surface point nearer than `los_radius`, except within `target_extent` of that point (the
   target's own surface: the grounded point is a heatmap-weighted mean of patch points, so it may sit
   inside the object or just behind its silhouette).

A prediction that keeps clearance and stands in observed free space is physically feasible and kept as
it is (a blocked sight line alone moves it only with `move_blocked`: judged from predicted geometry, a
sight line is the least reliable of the three, and on the main command's model moving such views cost
F1); one that breaks either is moved, and the place it moves to must satisfy all three.
Candidates are the centre moved by d along `directions` unit vectors for d = 0, step, ..., max_move, and
points on the segment to the start camera (which stood in observed free space); the feasible one nearest
to the prediction wins. The rotation is kept while the target stays inside the image (with `margin`);
otherwise the camera turns by the smallest rotation that puts the target back where it was in the view,
or at the image centre if it was not in view. With no feasible candidate the prediction is kept and
flagged.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ipjax import geometry


@dataclasses.dataclass(frozen=True)
class RefineConfig:
  radius: float = 0.15  # metres: the camera body's sphere (as `ipjax.metrics.COLLISION_RADIUS`)
  los_radius: float = 0.05  # metres: how near to the sight line a surface point blocks it
  target_extent: float = 0.3  # metres around the grounded point that are the target itself, not a block
  step: float = 0.05  # metres between candidate shells
  max_move: float = 1.5  # metres: the farthest candidate
  directions: int = 96  # unit directions per shell (a Fibonacci sphere)
  margin: float = 0.1  # share of the image size kept between the target and the image border
  min_confidence_share: float = 0.3  # drop this share of each frame's least confident points
  move_blocked: bool = False  # also move a physically feasible view whose sight line to the target is blocked


@dataclasses.dataclass(frozen=True)
class Geometry:
  """What the model predicted for the observed frames, in the start camera's frame, metres.

  points: [S, h, w, 3] surface points per pixel; conf: [S, h, w] their confidences (or None);
  cam_to_world: [S, 4, 4]; intrinsics: [S, 3, 3] at the points' resolution (h, w).
  """

  points: np.ndarray
  conf: np.ndarray | None
  cam_to_world: np.ndarray
  intrinsics: np.ndarray


  @classmethod
  def from_depth(cls, depth: np.ndarray, conf: np.ndarray | None, cam_to_world: np.ndarray,
                 intrinsics: np.ndarray) -> "Geometry":
    """From planar depth maps [S, h, w] (0 or non-finite: unknown) through their cameras."""
    depth = np.asarray(depth, np.float64)
    s, h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w] + 0.5  # pixel centres
    k = np.asarray(intrinsics, np.float64)
    x = (u[None] - k[:, None, None, 0, 2]) / k[:, None, None, 0, 0] * depth
    y = (v[None] - k[:, None, None, 1, 2]) / k[:, None, None, 1, 1] * depth
    cam = np.stack([x, y, depth], axis=-1)
    c2w = np.asarray(cam_to_world, np.float64)
    pts = np.einsum("sij,shwj->shwi", c2w[:, :3, :3], cam) + c2w[:, None, None, :3, 3]
    pts[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return cls(pts, conf, c2w, k)


@dataclasses.dataclass(frozen=True)
class Refined:
  cam_to_world: np.ndarray  # [4, 4]
  status: str  # "kept" (already feasible), "moved", or "infeasible" (nothing feasible nearby: unchanged)
  moved_m: float
  turned_deg: float
  before: dict  # which constraints the prediction broke: clearance, free_space, line_of_sight


def fibonacci_sphere(n: int) -> np.ndarray:
  """[n, 3] unit vectors spread evenly over the sphere."""
  i = np.arange(n) + 0.5
  z = 1 - 2 * i / n
  r = np.sqrt(1 - z * z)
  phi = math.pi * (1 + 5 ** 0.5) * i
  return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """The smallest rotation [3, 3] taking unit vector a [3] to unit vector b [3]."""
  axis = np.cross(a, b)
  s, c = np.linalg.norm(axis), float(np.clip(a @ b, -1.0, 1.0))
  if s < 1e-12:
    if c > 0:
      return np.eye(3)
    perp = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])  # any axis normal to a
    return geometry.axis_angle_to_mat(perp / np.linalg.norm(perp) * math.pi)
  return geometry.axis_angle_to_mat(axis / s * math.atan2(s, c))


class Scene:
  """The predicted surface as a KD-tree plus each observed frame's camera and depth map, built once."""

  def __init__(self, geo: Geometry, cfg: RefineConfig):
    from scipy.spatial import cKDTree
    pts = np.asarray(geo.points, np.float64)
    s, h, w, _ = pts.shape
    keep = np.isfinite(pts).all(-1)
    if geo.conf is not None and cfg.min_confidence_share > 0:
      conf = np.asarray(geo.conf, np.float64).reshape(s, -1)
      cut = np.quantile(conf, cfg.min_confidence_share, axis=1)
      keep &= (conf >= cut[:, None]).reshape(s, h, w)
    self.cfg = cfg
    self.tree = cKDTree(pts[keep]) if keep.any() else None
    self.w2c = geometry.invert_rigid(np.asarray(geo.cam_to_world, np.float64))  # [S, 4, 4]
    self.k = np.asarray(geo.intrinsics, np.float64)
    self.centres = np.asarray(geo.cam_to_world, np.float64)[:, :3, 3]  # [S, 3]
    cam = np.einsum("sij,shwj->shwi", self.w2c[:, :3, :3], pts) + self.w2c[:, None, None, :3, 3]
    self.depth = np.where(keep, cam[..., 2], np.inf)  # [S, h, w]: the surface each frame saw (inf: unknown)
    self.hw = (h, w)

  def clearance(self, centres: np.ndarray) -> np.ndarray:
    """Distance [N] from each centre [N, 3] to the nearest surface point (inf with no points)."""
    if self.tree is None:
      return np.full(len(centres), np.inf)
    return self.tree.query(centres, k=1)[0]

  def in_free_space(self, centres: np.ndarray) -> np.ndarray:
    """Whether each centre [N, 3] is in observed free space: seen through, `radius` before a frame's surface,
    or stood in, within `radius` of an observed camera."""
    h, w = self.hw
    pc = np.einsum("sij,nj->sni", self.w2c[:, :3, :3], centres) + self.w2c[:, None, :3, 3]  # [S, N, 3]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
      u = self.k[:, None, 0, 0] * pc[..., 0] / z + self.k[:, None, 0, 2]
      v = self.k[:, None, 1, 1] * pc[..., 1] / z + self.k[:, None, 1, 2]
    inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ui = np.clip(np.nan_to_num(u), 0, w - 1).astype(np.int64)
    vi = np.clip(np.nan_to_num(v), 0, h - 1).astype(np.int64)
    surface = self.depth[np.arange(len(self.k))[:, None], vi, ui]  # [S, N]
    seen_through = np.any(inside & (z < surface - self.cfg.radius), axis=0)
    stood_in = np.linalg.norm(centres[:, None] - self.centres[None], axis=-1).min(1) <= self.cfg.radius
    return seen_through | stood_in

  def line_of_sight(self, centres: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Whether the segment from each centre [N, 3] to the target [3] is clear of surface points."""
    if self.tree is None:
      return np.ones(len(centres), bool)
    cfg = self.cfg
    length = np.linalg.norm(target - centres, axis=-1)  # [N]
    n = max(2, int(math.ceil(length.max() / (cfg.los_radius / 2))))
    t = np.linspace(0.0, 1.0, n)
    samples = centres[:, None] + t[None, :, None] * (target - centres)[:, None]  # [N, n, 3]
    near_target = (1 - t)[None, :] * length[:, None] < cfg.target_extent  # the target's own surface
    d = self.tree.query(samples.reshape(-1, 3), k=1, distance_upper_bound=cfg.los_radius)[0]
    d = d.reshape(len(centres), n)
    return np.all((d >= cfg.los_radius) | near_target, axis=1)

  def feasible(self, centres: np.ndarray, target: np.ndarray | None) -> dict[str, np.ndarray]:
    out = {"clearance": self.clearance(centres) >= self.cfg.radius, "free_space": self.in_free_space(centres)}
    if target is not None:
      out["line_of_sight"] = self.line_of_sight(centres, target)
    return out


def target_pixel(c2w: np.ndarray, k: np.ndarray, target: np.ndarray) -> np.ndarray | None:
  """The target's pixel (u, v) in the camera, or None when behind it."""
  pc = geometry.invert_rigid(c2w) @ np.append(target, 1.0)
  if pc[2] <= 1e-6:
    return None
  return np.array([k[0, 0] * pc[0] / pc[2] + k[0, 2], k[1, 1] * pc[1] / pc[2] + k[1, 2]])


def in_view(px: np.ndarray | None, hw: tuple[int, int], margin: float) -> bool:
  if px is None:
    return False
  h, w = hw
  return bool(margin * w <= px[0] <= (1 - margin) * w and margin * h <= px[1] <= (1 - margin) * h)


def refine(c2w: np.ndarray, k: np.ndarray, hw: tuple[int, int], geo: Geometry, target: np.ndarray | None,
           start_centre: np.ndarray, cfg: RefineConfig = RefineConfig()) -> Refined:
  """The predicted camera [4, 4] (intrinsics k at image size hw) moved and turned least to satisfy the
  module's constraints; `target` [3] the target's predicted location (None: no sight-line or view
  constraint), `start_centre` [3] the start camera's centre. All in one frame, metres."""
  c2w = np.asarray(c2w, np.float64)
  centre = c2w[:3, 3]
  scene = Scene(geo, cfg)
  target = None if target is None or not np.all(np.isfinite(target)) else np.asarray(target, np.float64)
  before = {name: not bool(ok[0]) for name, ok in scene.feasible(centre[None], target).items()}
  physical = before["clearance"] or before["free_space"]
  if not physical and not (cfg.move_blocked and before.get("line_of_sight")):
    return Refined(c2w, "kept", 0.0, 0.0, before)
  shells = np.arange(0.0, cfg.max_move + 1e-9, cfg.step)
  dirs = fibonacci_sphere(cfg.directions)
  cands = np.concatenate([centre[None], (centre + shells[1:, None, None] * dirs[None]).reshape(-1, 3),
                          centre + np.linspace(0, 1, 41)[:, None] * (np.asarray(start_centre) - centre)])
  dist = np.linalg.norm(cands - centre, axis=-1)
  order = np.argsort(dist, kind="stable")
  cands, dist = cands[order], dist[order]
  ok = np.all(np.stack(list(scene.feasible(cands, target).values())), axis=0)
  if not ok.any():
    return Refined(c2w, "infeasible", 0.0, 0.0, before)
  new_centre = cands[np.argmax(ok)]
  out = c2w.copy()
  out[:3, 3] = new_centre
  turned = 0.0
  if target is not None and not in_view(target_pixel(out, k, target), hw, cfg.margin):
    was = target_pixel(c2w, k, target)
    want_px = was if in_view(was, hw, cfg.margin) else np.array([k[0, 2], k[1, 2]])
    want = np.linalg.inv(k) @ np.append(want_px, 1.0)
    now = c2w[:3, :3].T @ (target - new_centre)
    q = rotation_between(want / np.linalg.norm(want), now / np.linalg.norm(now))  # takes `want` to `now`
    out[:3, :3] = c2w[:3, :3] @ q  # the target's direction in the new camera is `want`
    turned = math.degrees(math.acos(float(np.clip((np.trace(q) - 1) / 2, -1.0, 1.0))))
  status = "moved" if dist[np.argmax(ok)] > 0 or turned > 0 else "kept"
  return Refined(out, status, float(dist[np.argmax(ok)]), turned, before)
