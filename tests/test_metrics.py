"""The paper's metrics against hand-computed cases: pose errors, grid visibility, voxel-matching F1,
constraint violation and bootstrap intervals."""

import math

import numpy as np
import pytest

from ipjax import geometry
from ipjax import metrics as M
from ipjax.data.render import render
from ipjax.data.scene import Primitive, Scene, SceneObject

ROOM = (6.0, 4.0, 3.0)
HW = (48, 64)


def room_objects():
  names = ("floor", "ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1")
  return [SceneObject(k + 1, "wall" if n.startswith("wall") else n, "", (0.8, 0.8, 0.8), 0.0, [],
                      has_front=False, shape=n) for k, n in enumerate(names)]


def scene_with(*objects):
  return Scene("metrics", ROOM, room_objects() + list(objects), light=(3.0, 2.0, 2.8))


# A partition across the room at x in [3.0, 3.5], and a crate in the first half.
PARTITION = SceneObject(7, "cabinet", "white", (0.9, 0.9, 0.9), 0.0,
                        [Primitive("box", (3.25, 2.0, 1.5), (0.25, 2.0, 1.5, 0.0), (0.9, 0.9, 0.9))])
CRATE = SceneObject(8, "crate", "red", (0.8, 0.1, 0.1), 0.0,
                    [Primitive("box", (2.0, 1.0, 0.3), (0.3, 0.3, 0.3, 0.0), (0.8, 0.1, 0.1))])


def camera(eye, target, fov=60.0):
  c2w = geometry.look_at_cam_to_world(np.array(eye, float), np.array(target, float))
  f = HW[1] / 2 / math.tan(math.radians(fov) / 2)
  return c2w, geometry.intrinsics_matrix(f, f, HW[1] / 2, HW[0] / 2)


@pytest.fixture(scope="module")
def grids():
  open_room = scene_with(CRATE)
  walled = scene_with(PARTITION, CRATE)
  return {"open": (open_room, M.SceneGrid(open_room.occupancy())),
          "walled": (walled, M.SceneGrid(walled.occupancy()))}


def test_pose_errors_of_identical_and_known_poses():
  rng = np.random.default_rng(0)
  c2w = geometry.to_homogeneous(np.concatenate([geometry.axis_angle_to_mat(rng.normal(size=3)),
                                                rng.normal(size=(3, 1))], axis=1))
  assert M.translation_error(c2w, c2w) == 0.0
  assert M.rotation_error_deg(c2w, c2w) == 0.0
  # A rotation by 37 degrees about an arbitrary axis, then a (3, 4, 0) m shift of the centre.
  axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
  moved = c2w.copy()
  moved[:3, :3] = geometry.axis_angle_to_mat(axis * math.radians(37.0)) @ c2w[:3, :3]
  moved[:3, 3] += [3.0, 4.0, 0.0]
  assert M.rotation_error_deg(moved, c2w) == pytest.approx(37.0, abs=1e-9)
  assert M.translation_error(moved, c2w) == pytest.approx(5.0, abs=1e-12)
  # Tiny angles survive (the float32 arccos form would give 0 here).
  small = c2w.copy()
  small[:3, :3] = geometry.axis_angle_to_mat(axis * 1e-4) @ c2w[:3, :3]
  assert M.rotation_error_deg(small.astype(np.float32), c2w.astype(np.float32)) == pytest.approx(
      math.degrees(1e-4), rel=1e-2)


def test_grid_depth_and_occlusion(grids):
  scene, grid = grids["walled"]
  c2w, k = camera((1.0, 2.0, 1.5), (5.0, 2.0, 1.5))
  depth = M.grid_depth(grid.occ, c2w, k, HW)
  # The partition's near face is at x = 3.0; the occupancy grows it by half a voxel, so the first
  # occupied voxel starts at x = 2.95: planar depth 1.95 along the optical axis.
  assert depth[HW[0] // 2, HW[1] // 2] == pytest.approx(1.95, abs=1e-6)
  # Against the analytic renderer: the partition faces the camera squarely at planar depth 2.0, the
  # grid's face is one voxel nearer at every pixel that sees it (no silhouette crosses it but the crate's).
  r = render(scene, c2w, k, HW, shade=False)
  wall = r.instance == PARTITION.instance_id
  assert wall.mean() > 0.5 and np.allclose(r.depth[wall], 2.0, atol=1e-5)
  assert np.mean(np.abs(depth[wall] - 1.95) < 1e-6) > 0.95
  assert np.all(depth[wall] >= 1.95 - 1e-6)
  assert np.all(depth <= r.depth + 1e-5)  # grid solids contain the analytic ones: never deeper
  vis = grid.visible(c2w, k, HW)
  centres = grid.occ.origin + (vis + 0.5) * grid.occ.voxel
  assert len(vis) > 500
  assert centres[:, 0].max() < 3.0  # nothing behind the partition
  assert centres[:, 0].min() > 1.0  # nothing behind the camera
  # Without the partition the far wall (x = 6 m) is seen.
  _, open_grid = grids["open"]
  far = open_grid.occ.origin + (open_grid.visible(c2w, k, HW) + 0.5) * open_grid.occ.voxel
  assert far[:, 0].max() > 6.0


def test_voxel_f1_hand_computed():
  gt = np.array([[0, 0, 0], [10, 0, 0]])
  pred = np.array([[2, 0, 0]])
  r = M.voxel_f1(gt, pred, k=2)
  assert r["recall"] == 0.5 and r["precision"] == 1.0
  assert r["f1"] == pytest.approx(2 * 0.5 * 1.0 / 1.5, abs=1e-12)
  assert M.voxel_f1(gt, pred, k=1)["f1"] == 0.0
  assert M.voxel_f1(gt, np.array([[2, 2, -2]]), k=2)["recall"] == 0.5  # L-inf, not L2
  assert M.voxel_f1(gt, np.zeros((0, 3), int))["f1"] == 0.0  # empty prediction


def test_identical_views_give_f1_one_and_disjoint_views_zero(grids):
  _, grid = grids["open"]
  c2w, k = camera((3.0, 2.0, 1.5), (5.0, 2.0, 1.5))  # looks at the x = 6 wall
  back, _ = camera((3.0, 2.0, 1.5), (1.0, 2.0, 1.5))  # looks at the x = 0 wall
  vis = grid.visible(c2w, k, HW)
  same = M.voxel_f1(vis, grid.visible(c2w.copy(), k, HW))
  assert same["f1"] == 1.0 and same["n_gt"] == len(vis) > 0
  opposite = M.voxel_f1(vis, grid.visible(back, k, HW))
  assert opposite["n_pred"] > 0 and opposite["f1"] == 0.0


def test_constraint_violation_cases(grids):
  scene, grid = grids["open"]
  c2w, k = camera((0.8, 1.0, 0.6), (2.0, 1.0, 0.3))  # free space, looking at the crate
  frac = M.target_fraction(render(scene, c2w, k, HW, shade=False).instance, CRATE.instance_id)
  assert frac > 0.05 and not grid.in_collision(c2w[:3, 3])
  assert not M.constraint_violation(frac, grid.in_collision(c2w[:3, 3]))
  away, _ = camera((0.8, 1.0, 0.6), (0.0, 3.0, 0.6))  # free, but the crate is out of view
  frac_away = M.target_fraction(render(scene, away, k, HW, shade=False).instance, CRATE.instance_id)
  assert frac_away == 0.0 and M.constraint_violation(frac_away, grid.in_collision(away[:3, 3]))
  inside = np.array([2.0, 1.0, 0.3])  # the crate's centre: the filled grid reports a collision
  assert grid.in_collision(inside) and M.constraint_violation(1.0, grid.in_collision(inside))
  assert grid.in_collision(np.array([2.0, 1.0, 0.7]))  # 10 cm above the crate's top: within the sphere
  assert not grid.in_collision(np.array([2.0, 1.0, 0.9]))  # 30 cm above it
  assert grid.in_collision(np.array([3.0, 3.92, 1.5]))  # 8 cm from a wall
  assert grid.in_collision(np.array([3.0, 2.0, 9.0]))  # outside the grid


def test_views_no_robot_can_take_see_nothing(grids):
  _, grid = grids["walled"]
  start = np.array([1.0, 2.0, 1.5])
  good, k = camera(start, (2.0, 1.0, 0.3))  # in the room, looking at the crate
  ref = M.voxel_f1(grid.visible(good, k, HW, reachable_from=start), grid.visible(good, k, HW))
  assert ref["f1"] == 1.0 and ref["n_gt"] > 100  # a feasible camera keeps its view
  cases = {"outside the room, looking in": camera((-1.5, 2.0, 1.5), (2.0, 1.0, 0.3)),
           "5 m below the floor, looking up": camera((2.0, 1.0, -5.0), (2.1, 1.0, 1.0)),
           "inside the crate": camera((2.0, 1.0, 0.3), (5.0, 2.0, 1.5)),
           "behind the partition": camera((5.0, 2.0, 1.5), (1.0, 2.0, 1.5))}
  for name, (c2w, kk) in cases.items():
    assert not grid.feasible(c2w[:3, 3], reachable_from=start), name
    assert len(grid.visible(c2w, kk, HW, reachable_from=start)) == 0, name
    assert M.voxel_f1(grid.visible(good, k, HW), grid.visible(c2w, kk, HW, reachable_from=start))["f1"] == 0.0
  # From outside, rays would still reach the room's shell: the rule, not the traversal, empties the view.
  outside, kk = cases["outside the room, looking in"]
  assert np.isfinite(M.grid_depth(grid.occ, outside, kk, HW)).mean() > 0.5
  # The far side of the partition is free space; only its link to the start camera is missing.
  behind = cases["behind the partition"][0][:3, 3]
  assert grid.feasible(behind) and grid.feasible(behind, reachable_from=np.array([5.5, 1.0, 1.0]))
  # A camera 8 cm from a wall is in free space: it keeps its view and is counted as a collision instead.
  near_wall = np.array([1.0, 3.92, 1.5])
  assert grid.feasible(near_wall, reachable_from=start) and grid.in_collision(near_wall)


def test_ground_truth_views_of_generated_data_pass_the_checks():
  from ipjax.data import synthetic
  cfg = synthetic.SynthConfig(width=64, height=48, samples_per_scene=2, max_context=0)
  scene, occ, samples = synthetic.generate_scene(3, 1, cfg)
  grid = M.SceneGrid(occ)
  assert samples
  for s in samples:
    gt = s.cam_to_world[-1]
    frac = M.target_fraction(s.instance[-1], s.target_object_id)
    assert not M.constraint_violation(frac, grid.in_collision(gt[:3, 3]))
    start = s.cam_to_world[0][:3, 3]
    assert all(grid.feasible(c[:3, 3], reachable_from=start) for c in s.cam_to_world)
    vis = grid.visible(gt, s.intrinsics[-1], s.frame_size, reachable_from=start)
    assert M.voxel_f1(vis, vis)["f1"] == 1.0


def test_bootstrap_interval_covers_the_mean_and_shrinks():
  rng = np.random.default_rng(1)
  small = M.bootstrap_ci(rng.normal(2.0, 1.0, 30))
  large = M.bootstrap_ci(rng.normal(2.0, 1.0, 3000))
  for ci in (small, large):
    assert ci["lo"] <= ci["mean"] <= ci["hi"]
    assert ci["half_width"] == pytest.approx(max(ci["mean"] - ci["lo"], ci["hi"] - ci["mean"]))
  # The interval of a mean shrinks like 1/sqrt(n): 10x narrower for 100x the cases (within 30%).
  ratio = (small["hi"] - small["lo"]) / (large["hi"] - large["lo"])
  assert 7.0 < ratio < 13.0
  assert large["lo"] < 2.0 < large["hi"]
  # Deterministic (fixed seed), constant data has a zero-width interval, NaNs are dropped.
  assert M.bootstrap_ci([1.0, 5.0, 2.0]) == M.bootstrap_ci([1.0, 5.0, 2.0])
  assert M.bootstrap_ci([3.0] * 7) == {"mean": 3.0, "lo": 3.0, "hi": 3.0, "half_width": 0.0, "n": 7}
  assert M.bootstrap_ci([1.0, np.nan, 3.0])["n"] == 2
  # Percentiles of the resampled means, as the definition says (checked with an independent draw).
  x = rng.random(17)
  means = x[np.random.default_rng(M.BOOTSTRAP_SEED).integers(0, 17, (M.BOOTSTRAP_RESAMPLES, 17))].mean(1)
  ci = M.bootstrap_ci(x)
  assert ci["lo"] == pytest.approx(np.quantile(means, 0.025))
  assert ci["hi"] == pytest.approx(np.quantile(means, 0.975))
