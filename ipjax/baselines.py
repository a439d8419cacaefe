"""Baselines scored by the same evaluator as the model (`ipjax.evaluate`, `ipjax.closed_loop`).

A method maps a `Case` (the sample with its start and context frames, the scene's occupancy grid)
to one predicted camera-to-world pose in the scene's world frame (metres) and a dict of extras.

- `StartPose`: the start camera unchanged; the floor every method should beat.
- `BoxNBV`: a classical geometric next-best view that knows the target's 3D box (the paper's NBV+L
  without its VLM steps, appendix D): candidate cameras look at the box centre from 8 azimuths, 5
  elevations and 6 distances beyond the box's bounding sphere (the paper's metric grid 0.3-2.8 m);
  those whose centre is outside the robot's height band or in collision (the metrics' sphere test)
  are dropped; each remaining one is scored by the share of the target's surface that it sees, by
  frustum and line of sight through the occupancy grid (the surface voxels inside the box, each
  visible when the segment to it crosses no occupied voxel before its own neighbourhood). The best
  score wins; ties go to the nearer distance. It ignores the instruction's wording (which side, what
  intent), so it is a strong reference for "see the object" and a weak one for "see it as asked".
- `FaceTarget`: stays at the start camera's position and turns to look at the target box's centre
  (knows the box, as BoxNBV does): what localising the target alone, without moving, is worth. The
  gap between it and `StartPose` is what a model must learn by grounding the instruction.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ipjax import geometry
from ipjax.data.scene import Scene
from ipjax.data.schema import Sample
from ipjax.data.synthetic import SynthConfig
from ipjax.metrics import COLLISION_RADIUS, SceneGrid

MIN_EYE_HEIGHT = 0.25  # metres: the robot camera's height band (the synthetic data's own)
MAX_EYE_HEIGHT = SynthConfig.max_eye_height


@dataclasses.dataclass
class Case:
  """One test case as a method sees it. `sample` holds the observed frames and, last, the target frame:
  methods must use only `sample.observed_images()`, the observed poses / intrinsics / depth, the
  instruction, and (box-aware baselines only) `sample.target_box`."""

  sample: Sample
  scene: Scene
  grid: SceneGrid


class StartPose:
  name = "start"
  label = "Start pose"

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    return np.asarray(case.sample.cam_to_world[0], np.float64), {}


def box_surface_voxels(grid: SceneGrid, box: np.ndarray) -> np.ndarray:
  """Centres [N, 3] of the grid's surface voxels inside the oriented box (grown by one voxel)."""
  box = np.asarray(box, np.float64)
  rot = geometry.quat_to_mat(box[6:10])
  local = (grid.surface_centres - box[:3]) @ rot
  inside = np.all(np.abs(local) <= box[3:6] / 2 + grid.occ.voxel, axis=1)
  return grid.surface_centres[inside]


def line_of_sight(grid: SceneGrid, eye: np.ndarray, points: np.ndarray, skip: float = 1.5) -> np.ndarray:
  """bool [N]: the segment eye -> point crosses no occupied voxel, ignoring the last `skip` voxels before the
  point (its own neighbourhood, so grazing surfaces do not hide themselves). Sampled every half voxel."""
  occ = grid.occ
  seg = points - eye
  length = np.linalg.norm(seg, axis=1)
  reach = np.maximum(length - skip * occ.voxel, 0.0)
  n_steps = int(math.ceil(reach.max() / (occ.voxel / 2))) + 1 if len(points) else 0
  clear = np.ones(len(points), bool)
  for s in np.linspace(0.0, 1.0, max(n_steps, 2)):
    t = s * reach  # metres along each segment
    p = eye + seg * (t / np.maximum(length, 1e-9))[:, None]
    clear &= ~occ.occupied(p) | (t == 0)
  return clear


class BoxNBV:
  name = "nbv"
  label = "NBV (box-aware)"
  AZIMUTHS = 8
  ELEVATIONS_DEG = (-20.0, 0.0, 20.0, 40.0, 60.0)
  DISTANCES = (0.3, 0.8, 1.3, 1.8, 2.3, 2.8)  # metres beyond the box's bounding sphere

  def candidates(self, box: np.ndarray) -> np.ndarray:
    """Camera-to-world [N, 4, 4] looking at the box centre, ordered by distance, then elevation, azimuth."""
    centre = np.asarray(box[:3], np.float64)
    radius = float(np.linalg.norm(box[3:6])) / 2
    out = []
    for d in self.DISTANCES:
      for el in np.radians(self.ELEVATIONS_DEG):
        for az in np.arange(self.AZIMUTHS) * (2 * math.pi / self.AZIMUTHS):
          direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
          eye = centre + (radius + d) * direction
          out.append(geometry.look_at_cam_to_world(eye, centre))
    return np.stack(out)

  def score(self, grid: SceneGrid, c2w: np.ndarray, k: np.ndarray, hw: tuple[int, int],
            points: np.ndarray) -> float:
    """Share of the target surface points seen from the camera (frustum and line of sight)."""
    w2c = geometry.invert_rigid(c2w)
    pc = points @ w2c[:3, :3].T + w2c[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
      u, v = k[0, 0] * pc[:, 0] / z + k[0, 2], k[1, 1] * pc[:, 1] / z + k[1, 2]
    in_view = (z > 0.05) & (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
    if not in_view.any():
      return 0.0
    seen = line_of_sight(grid, c2w[:3, 3], points[in_view])
    return float(seen.sum()) / len(points)

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    s = case.sample
    if s.target_box is None:
      raise ValueError(f"sample {s.sample_id!r}: the NBV baseline needs target_box")
    k, hw = np.asarray(s.intrinsics[0], np.float64), s.frame_size
    points = box_surface_voxels(case.grid, s.target_box)
    best, best_score, feasible = None, -1.0, 0
    if len(points):
      for c2w in self.candidates(s.target_box):
        eye = c2w[:3, 3]
        if not MIN_EYE_HEIGHT <= eye[2] <= MAX_EYE_HEIGHT or case.grid.in_collision(eye, COLLISION_RADIUS):
          continue
        feasible += 1
        sc = self.score(case.grid, c2w, k, hw, points)
        if sc > best_score + 1e-9:
          best, best_score = c2w, sc
    if best is None:  # nothing feasible: stay
      return np.asarray(s.cam_to_world[0], np.float64), {"nbv_feasible": 0, "nbv_score": 0.0}
    return best, {"nbv_feasible": feasible, "nbv_score": best_score}


class FaceTarget:
  name = "face"
  label = "Face the target (box-aware)"

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    s = case.sample
    if s.target_box is None:
      raise ValueError(f"sample {s.sample_id!r}: the face-target baseline needs target_box")
    eye = np.asarray(s.cam_to_world[0][:3, 3], np.float64)
    return geometry.look_at_cam_to_world(eye, np.asarray(s.target_box[:3], np.float64)), {}


BASELINES = {"start": StartPose, "nbv": BoxNBV, "face": FaceTarget}
