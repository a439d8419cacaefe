"""Renderer and scene geometry: depth against independent computations, masks against projected boxes."""

import math

import numpy as np
import pytest
from scipy.spatial import Delaunay

from ipjax import geometry
from ipjax.data.render import camera_rays, render
from ipjax.data.scene import Occupancy, Primitive, Scene, SceneObject
from ipjax.data.schema import box_corners
from ipjax.data.scenegen import make_scene

ROOM = (5.0, 4.0, 2.8)


def room_objects():
  names = ("floor", "ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1")
  return [SceneObject(k + 1, "wall" if n.startswith("wall") else n, "", (0.8, 0.8, 0.8), 0.0, [],
                      has_front=False, shape=n) for k, n in enumerate(names)]


def make_test_scene(extra=()):
  objs = room_objects() + [
      SceneObject(7, "crate", "red", (0.8, 0.1, 0.1), 0.5,
                  [Primitive("box", (3.0, 1.2, 0.4), (0.3, 0.2, 0.4, 0.5), (0.8, 0.1, 0.1))]),
      SceneObject(8, "bin", "blue", (0.1, 0.1, 0.8), 0.0,
                  [Primitive("cylinder", (2.5, 2.6, 0.5), (0.25, 0.0, 1.0), (0.1, 0.1, 0.8))],
                  has_front=False),
      SceneObject(9, "ball", "green", (0.1, 0.8, 0.1), 0.0,
                  [Primitive("sphere", (3.6, 2.2, 1.3), (0.3,), (0.1, 0.8, 0.1))], has_front=False),
      *extra]
  return Scene("t", ROOM, objs, light=(2.5, 2.0, 2.7))


def camera(eye, target, hw=(24, 32), fov=70.0):
  c2w = geometry.look_at_cam_to_world(np.array(eye, float), np.array(target, float))
  f = hw[1] / 2 / math.tan(math.radians(fov) / 2)
  return c2w, geometry.intrinsics_matrix(f, f * 1.02, hw[1] / 2, hw[0] / 2)


def marched_depth(scene, c2w, k, hw, step=0.002, t_max=8.0):
  """First t along each pixel ray where some primitive contains the point (independent of the renderer)."""
  o, d = camera_rays(c2w, k, hw)
  ts = np.arange(step, t_max, step)
  out = np.full(hw, np.inf)
  for i in range(hw[0]):
    pts = o + d[i][:, None, :] * ts[None, :, None]  # [W, T, 3]
    inside = np.zeros(pts.shape[:2], bool)
    for _, prim in scene.primitives():
      inside |= prim.contains(pts)
    # The room: leaving the interior box.
    inside |= np.any((pts <= 0) | (pts >= np.asarray(scene.size)), axis=-1)
    first = np.argmax(inside, axis=1)
    out[i] = np.where(inside.any(axis=1), ts[first], np.inf)
  return out


@pytest.mark.parametrize("eye, target", [((0.5, 0.5, 1.5), (3.0, 2.0, 0.6)),
                                         ((4.6, 3.7, 2.2), (2.6, 1.8, 0.5)),
                                         ((1.0, 3.5, 0.4), (3.5, 1.5, 1.2))])
def test_depth_matches_ray_marching(eye, target):
  scene = make_test_scene()
  hw = (24, 32)
  c2w, k = camera(eye, target, hw)
  r = render(scene, c2w, k, hw)
  ref = marched_depth(scene, c2w, k, hw)
  assert np.all(np.isfinite(ref)) and np.all(r.depth > 0)
  # Marching finds the first inside sample: at most one step past the surface.
  err = ref - r.depth
  assert err.min() >= -1e-6 and err.max() <= 0.002 + 1e-5, (err.min(), err.max())
  assert {7, 8, 9} <= set(np.unique(r.instance))


def test_box_depth_is_exact_ray_plane_distance():
  scene = make_test_scene()
  hw = (30, 40)
  c2w, k = camera((0.6, 0.4, 1.2), (3.0, 1.2, 0.4), hw, fov=40)
  r = render(scene, c2w, k, hw)
  o, d = camera_rays(c2w, k, hw)
  box = scene.object(7).primitives[0]
  hx, hy, hz, yaw = box.params
  rot = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
  # Face planes of the yawed box: n . p = n . c + h.
  best = np.full(hw, np.inf)
  for axis, half in enumerate((hx, hy, hz)):
    for sign in (-1, 1):
      n = rot[:, axis] * sign
      t = (n @ np.asarray(box.center) + half - d @ n * 0 - o @ n) / (d @ n)
      p = o + d * t[..., None]
      local = (p - np.asarray(box.center)) @ rot
      on_face = np.all(np.abs(local) <= np.array([hx, hy, hz]) + 1e-9, axis=-1)
      best = np.where(on_face & (t > 0) & (t < best), t, best)
  hit = r.instance == 7
  assert hit.sum() > 100
  np.testing.assert_allclose(r.depth[hit], best[hit], rtol=2e-7)  # float32 depth
  assert np.all(np.isinf(best[~hit]) | (r.instance[~hit] != 7))


def test_planar_depth_of_walls_and_spheres():
  sphere = Primitive("sphere", (4.0, 2.0, 1.4), (0.5,), (1, 0, 0))
  ball = SceneObject(7, "ball", "red", (1, 0, 0), 0.0, [sphere])
  scene = Scene("t", ROOM, room_objects() + [ball], light=(2.5, 2.0, 2.7))
  hw = (25, 33)
  # Facing the x1 wall head-on from x = 1: planar depth 4 everywhere on the wall.
  c2w, k = camera((1.0, 1.0, 1.0), (2.0, 1.0, 1.0), hw, fov=50)
  r = render(scene, c2w, k, hw)
  wall = r.instance == 4
  assert wall.mean() > 0.4
  np.testing.assert_allclose(r.depth[wall], 4.0, rtol=1e-6)
  # On the optical axis through the sphere centre: depth = distance - radius (odd image, centre pixel).
  c2w, k = camera((1.0, 2.0, 1.4), (4.0, 2.0, 1.4), hw, fov=50)
  r = render(scene, c2w, k, hw)
  assert r.instance[12, 16] == 7
  assert r.depth[12, 16] == pytest.approx(2.5, abs=1e-6)
  # Silhouette: a pixel ray is on the sphere iff its distance to the centre is below the radius.
  o, d = camera_rays(c2w, k, hw)
  u = d / np.linalg.norm(d, axis=-1, keepdims=True)
  oc = np.array([4.0, 2.0, 1.4]) - o
  miss = np.linalg.norm(oc - (u @ oc)[..., None] * u, axis=-1)
  assert np.all(r.instance[miss < 0.5 - 1e-6] == 7) and np.all(r.instance[miss > 0.5 + 1e-6] != 7)


def test_instance_masks_match_projected_boxes():
  scene = make_test_scene()
  hw = (48, 64)
  for eye, target in [((0.5, 0.5, 1.6), (3.0, 2.0, 0.6)), ((4.7, 0.3, 2.0), (2.8, 2.0, 0.5))]:
    c2w, k = camera(eye, target, hw)
    r = render(scene, c2w, k, hw)
    w2c = geometry.cam_to_world_to_extrinsics(c2w)
    obj = scene.object(7)
    corners = box_corners(obj.box())
    cam = geometry.transform_points(w2c, corners)
    uv = cam[:, :2] / cam[:, 2:] * np.array([k[0, 0], k[1, 1]]) + k[:2, 2]
    hull = Delaunay(uv)
    jj, ii = np.meshgrid(np.arange(hw[1]) + 0.5, np.arange(hw[0]) + 0.5)
    inside = hull.find_simplex(np.stack([jj, ii], -1).reshape(-1, 2)).reshape(hw) >= 0
    mask = r.instance == 7
    # A box seen alone: its silhouette is the hull of its projected corners (up to boundary pixels).
    disagree = mask ^ inside
    iou = (mask & inside).sum() / (mask | inside).sum()
    assert iou > 0.9, iou
    if disagree.any():
      from scipy.spatial import ConvexHull
      h = ConvexHull(uv)
      pts = np.stack([jj[disagree], ii[disagree]], -1)
      dist = np.min(np.abs(pts @ h.equations[:, :2].T + h.equations[:, 2]), axis=1)
      assert dist.max() < 0.75, dist.max()


def test_render_deterministic_and_cameras_outside():
  scene = make_scene(np.random.default_rng(5), "x")
  c2w, k = camera((0.8, 0.8, 1.5), (3.0, 2.0, 0.8), (48, 64))
  a, b = render(scene, c2w, k, (48, 64)), render(scene, c2w, k, (48, 64))
  for f in ("rgb", "depth", "instance", "semantic"):
    np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
  assert a.rgb.std() > 10  # textured, lit: not flat
  # Outside the room, looking at it: the outside of a wall, nothing inside; and looking away: no hits.
  c2w, k = camera((-2.0, 2.0, 1.5), (3.0, 2.0, 1.5), (24, 32), fov=30)
  r = render(scene, c2w, k, (24, 32))
  assert np.all(r.instance == 3) and np.allclose(r.depth[12, 16], 2.0, atol=0.02)
  c2w, k = camera((-2.0, 2.0, 1.5), (-5.0, 2.0, 1.5), (24, 32))
  r = render(scene, c2w, k, (24, 32))
  assert np.all(r.instance == 0) and np.all(r.depth == 0) and np.all(r.rgb == 0)


def test_occupancy_filled_and_round_trips(tmp_path):
  scene = make_test_scene()
  occ = scene.occupancy(0.05)
  centres = occ.voxel_centres()
  # Box interior is filled: the voxel at the box centre and all voxels inside.
  box = scene.object(7).primitives[0]
  assert occ.occupied(np.array(box.center))
  inside = box.contains(centres)
  assert inside.sum() > 100 and np.all(occ.grid[inside])
  # Room shell occupied, free air in the middle.
  assert occ.grid[0].all() and occ.grid[:, :, 0].all() and occ.grid[:, :, -1].all()
  assert not occ.occupied(np.array([1.0, 1.0, 2.0]))
  assert occ.occupied(np.array([-1.0, 1.0, 1.0]))  # outside the grid
  # Clearance is a lower bound on the distance to the box surface.
  p = np.array([3.0, 1.2, 1.2])  # 0.4 m above the box top
  assert 0.4 - 2 * occ.voxel < occ.clearance(p) <= 0.4
  assert scene.distance(p) == pytest.approx(0.4, abs=1e-12)  # analytic
  assert scene.distance(np.array(box.center)) < 0
  occ.save(str(tmp_path / "o.npz"))
  occ2 = Occupancy.load(str(tmp_path / "o.npz"))
  np.testing.assert_array_equal(occ2.grid, occ.grid)
  np.testing.assert_array_equal(occ2.origin, occ.origin)
  assert occ2.voxel == occ.voxel


def test_scene_json_round_trip(tmp_path):
  scene = make_scene(np.random.default_rng(11), "rt")
  scene.save(str(tmp_path / "s.json"))
  again = Scene.load(str(tmp_path / "s.json"))
  assert again.to_json() == scene.to_json()
  c2w, k = camera((0.8, 0.8, 1.5), (3.0, 2.0, 0.8), (24, 32))
  np.testing.assert_array_equal(render(scene, c2w, k, (24, 32)).rgb, render(again, c2w, k, (24, 32)).rgb)
  for o in scene.furniture():
    lo, hi = o.bounds()
    c = box_corners(o.box())
    assert np.all(c.min(0) >= lo - 1e-9) and np.all(c.max(0) <= hi + 1e-9) or o.yaw % (math.pi / 2) > 1e-9
