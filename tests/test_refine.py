"""Collision-aware refinement (ipjax.refine) on hand-built depth maps: a wall in front, a camera behind it,
a pillar hiding the target, a view already feasible, and nowhere to go."""

import math

import numpy as np
import pytest

from ipjax import geometry
from ipjax.refine import Geometry, RefineConfig, fibonacci_sphere, refine, rotation_between, target_pixel

HW = (48, 64)
F = 40.0  # ~77 degrees across
K = geometry.intrinsics_matrix(F, F, HW[1] / 2, HW[0] / 2)


def camera(eye, look):
  """A camera at eye [3] looking at look [3], image down along -y of the world (y down, as OpenCV)."""
  return geometry.look_at_cam_to_world(np.array(eye, float), np.array(look, float), up=(0.0, -1.0, 0.0))


def observed(depth):
  """One observed frame at the origin looking along +z with the given depth map [h, w]."""
  start = camera((0, 0, 0), (0, 0, 1))
  return Geometry.from_depth(depth[None], None, start[None], K[None]), start


def test_geometry_from_depth_unprojects_through_the_camera():
  geo, start = observed(np.full(HW, 2.0))
  assert np.allclose(geo.points[..., 2], 2.0) and np.allclose(start, np.eye(4), atol=1e-12)
  assert geo.points[0, 0, 0, 0] == pytest.approx((0.5 - HW[1] / 2) / F * 2.0)


def test_a_camera_behind_the_wall_comes_back_in_front_of_it_and_turns_to_the_target():
  geo, start = observed(np.full(HW, 2.0))  # a wall at z = 2 m
  target = np.array([0.3, 0.0, 2.0])  # on the wall
  pred = camera((0, 0, 2.3), (0, 0, 3))  # 30 cm behind the wall, looking away from it
  r = refine(pred, K, HW, geo, target, start[:3, 3])
  assert r.before["free_space"] and r.status == "moved"
  c = r.cam_to_world[:3, 3]
  assert c[2] <= 2.0 - 0.15 + 1e-9 and r.moved_m == pytest.approx(np.linalg.norm(c - pred[:3, 3]))
  assert r.moved_m < 0.45 + 0.1  # the least move: just in front of the wall, a body radius away
  px = target_pixel(r.cam_to_world, K, target)  # the target was behind it; now at the image centre
  assert px is not None and np.allclose(px, (K[0, 2], K[1, 2]), atol=1e-6)
  to_target = target - c  # the smallest turn from +z to the target's direction
  assert r.turned_deg == pytest.approx(math.degrees(math.acos(to_target[2] / np.linalg.norm(to_target))), abs=1e-6)


def test_a_camera_too_near_the_wall_backs_off_a_body_radius():
  geo, start = observed(np.full(HW, 2.0))
  pred = camera((0.2, 0.1, 1.95), (0.2, 0.1, 3))
  r = refine(pred, K, HW, geo, None, start[:3, 3])
  assert r.before == {"clearance": True, "free_space": True}
  c = r.cam_to_world[:3, 3]
  assert 2.0 - c[2] >= 0.15 - 1e-9 and r.moved_m < 0.15  # 10 cm back, along about -z
  assert np.allclose(r.cam_to_world[:3, :3], pred[:3, :3])  # no target given: the rotation is kept


def test_a_pillar_hiding_the_target_is_walked_around():
  depth = np.full(HW, 3.0)  # the far wall at 3 m
  depth[:, 28:36] = 1.5  # a pillar in the middle, 8 px (30 cm) wide at 1.5 m
  geo, start = observed(depth)
  target = np.array([0.0, 0.0, 3.0])  # on the far wall, straight behind the pillar
  pred = camera((0, 0, 0.5), target)
  kept = refine(pred, K, HW, geo, target, start[:3, 3])  # physically feasible: kept unless asked
  assert kept.status == "kept" and kept.before["line_of_sight"] and np.array_equal(kept.cam_to_world, pred)
  r = refine(pred, K, HW, geo, target, start[:3, 3], RefineConfig(move_blocked=True))
  assert r.before["line_of_sight"] and not r.before["clearance"] and r.status == "moved"
  c = r.cam_to_world[:3, 3]
  assert abs(c[0]) > 0.05 and r.moved_m < 1.0  # stepped sideways
  from ipjax.refine import Scene
  scene = Scene(geo, RefineConfig())
  assert scene.line_of_sight(c[None], target)[0] and scene.in_free_space(c[None])[0]
  px = target_pixel(r.cam_to_world, K, target)
  assert px is not None and 0.1 * HW[1] <= px[0] <= 0.9 * HW[1]


def test_where_an_observed_camera_stood_is_free_space():
  from ipjax.refine import Scene
  geo, start = observed(np.full(HW, 3.0))
  scene = Scene(geo, RefineConfig())
  free = scene.in_free_space(np.array([[0.0, 0.0, 0.0], [0.1, 0.0, -0.05], [0.0, 0.0, -0.3], [0.0, 0.0, 1.0]]))
  assert free.tolist() == [True, True, False, True]  # the start camera's sphere; behind it; seen through
  pred = camera((0, 0, 0), (0.2, 0.0, 3.0))  # turning in place at the start is feasible
  r = refine(pred, K, HW, geo, np.array([0.2, 0.0, 3.0]), start[:3, 3])
  assert r.status == "kept"


def test_a_feasible_view_is_kept_as_it_is():
  geo, start = observed(np.full(HW, 3.0))
  target = np.array([0.2, 0.0, 3.0])
  pred = camera((0.1, 0.0, 1.0), target)
  r = refine(pred, K, HW, geo, target, start[:3, 3])
  assert r.status == "kept" and r.moved_m == 0.0 and np.array_equal(r.cam_to_world, pred)
  assert not any(r.before.values())


def test_nowhere_to_go_keeps_the_prediction_and_says_so():
  geo, start = observed(np.full(HW, 0.1))  # the start camera faces a surface 10 cm away
  pred = camera((0, 0, 2.0), (0, 0, 3))
  r = refine(pred, K, HW, geo, None, start[:3, 3], RefineConfig(max_move=0.5))
  assert r.status == "infeasible" and np.array_equal(r.cam_to_world, pred)


def test_helpers():
  d = fibonacci_sphere(200)
  assert np.allclose(np.linalg.norm(d, axis=1), 1) and np.abs(d.mean(0)).max() < 0.02
  rng = np.random.default_rng(0)
  for _ in range(5):
    a, b = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    q = rotation_between(a, b)
    assert np.allclose(q @ a, b, atol=1e-9) and np.allclose(q @ q.T, np.eye(3), atol=1e-9)
    assert math.degrees(math.acos(np.clip((np.trace(q) - 1) / 2, -1, 1))) == pytest.approx(
        math.degrees(math.acos(np.clip(a @ b, -1, 1))), abs=1e-6)
  assert np.allclose(rotation_between(a, -a) @ a, -a, atol=1e-9)
