"""ipjax.geometry: round trips on random poses, known cases, numpy float64 and jax under jit."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ipjax import geometry as g


def random_rotations(rng, n):
  return Rotation.random(n, random_state=rng).as_matrix()


def random_extrinsics(rng, n):
  rot = random_rotations(rng, n)
  t = rng.normal(size=(n, 3, 1)) * 3.0
  return np.concatenate([rot, t], axis=-1)


def test_numpy_in_numpy_out_float64():
  rng = np.random.default_rng(0)
  e = random_extrinsics(rng, 4)
  for out in (g.mat_to_quat(e[:, :, :3]), g.extrinsics_to_cam_to_world(e), g.camera_centers(e)):
    assert isinstance(out, np.ndarray) and out.dtype == np.float64


def test_mat_to_quat_matches_scipy_and_is_standardised():
  rng = np.random.default_rng(1)
  rot = random_rotations(rng, 2000)
  q = g.mat_to_quat(rot)
  ref = Rotation.from_matrix(rot).as_quat()  # xyzw, independent implementation
  ref = np.where(ref[:, 3:] < 0, -ref, ref)
  np.testing.assert_allclose(q, ref, atol=1e-12)
  assert np.all(q[:, 3] >= 0)
  np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)


def test_quat_mat_round_trips():
  rng = np.random.default_rng(2)
  q = rng.normal(size=(1000, 4))
  q = g.standardize_quat(q / np.linalg.norm(q, axis=-1, keepdims=True))
  rot = g.quat_to_mat(q)
  eye = np.broadcast_to(np.eye(3), rot.shape)
  np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), eye, atol=1e-13)
  np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-13)
  np.testing.assert_allclose(g.mat_to_quat(rot), q, atol=1e-12)
  rot2 = random_rotations(rng, 1000)
  np.testing.assert_allclose(g.quat_to_mat(g.mat_to_quat(rot2)), rot2, atol=1e-12)


def test_quat_to_mat_ignores_scale_and_sign():
  rng = np.random.default_rng(3)
  q = rng.normal(size=(50, 4))
  scale = rng.uniform(0.1, 10.0, size=(50, 1))
  np.testing.assert_allclose(g.quat_to_mat(q * scale), g.quat_to_mat(q), atol=1e-12)
  np.testing.assert_allclose(g.quat_to_mat(-q), g.quat_to_mat(q), atol=1e-12)


def test_known_rotations():
  s = math.sqrt(0.5)
  rz90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
  np.testing.assert_allclose(g.mat_to_quat(rz90), [0, 0, s, s], atol=1e-15)
  np.testing.assert_allclose(g.quat_to_mat(np.array([0, 0, s, s])), rz90, atol=1e-15)
  rx90 = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
  np.testing.assert_allclose(g.mat_to_quat(rx90), [s, 0, 0, s], atol=1e-15)
  np.testing.assert_allclose(g.mat_to_quat(np.eye(3)), [0, 0, 0, 1], atol=0)
  # 180 degrees: w = 0, the case a w-only formula divides by zero on.
  np.testing.assert_allclose(g.mat_to_quat(np.diag([1.0, -1, -1])), [1, 0, 0, 0], atol=1e-15)
  np.testing.assert_allclose(g.mat_to_quat(np.diag([-1.0, 1, -1])), [0, 1, 0, 0], atol=1e-15)
  np.testing.assert_allclose(g.axis_angle_to_mat(np.array([0, 0, np.pi / 2])), rz90, atol=1e-15)
  np.testing.assert_allclose(g.axis_angle_to_mat(np.zeros(3)), np.eye(3), atol=0)
  assert g.rotation_angle_deg(np.eye(3), rz90) == pytest.approx(90.0, abs=1e-12)
  assert g.rotation_angle_deg(np.eye(3), np.diag([1.0, -1, -1])) == pytest.approx(180.0, abs=1e-12)
  assert g.rotation_angle(rz90, rz90) == 0.0


def test_quat_multiply_is_matrix_product():
  rng = np.random.default_rng(4)
  a, b = rng.normal(size=(2, 100, 4))
  np.testing.assert_allclose(g.quat_to_mat(g.quat_multiply(a, b)), g.quat_to_mat(a) @ g.quat_to_mat(b),
                             atol=1e-12)


def test_rigid_inverse_and_centres():
  rng = np.random.default_rng(5)
  e = random_extrinsics(rng, 200)
  c2w = g.extrinsics_to_cam_to_world(e)
  assert c2w.shape == (200, 4, 4)
  np.testing.assert_allclose(c2w[:, 3], np.broadcast_to([0, 0, 0, 1.0], (200, 4)), atol=0)
  np.testing.assert_allclose(g.to_homogeneous(e) @ c2w, np.broadcast_to(np.eye(4), (200, 4, 4)), atol=1e-12)
  np.testing.assert_allclose(c2w, np.linalg.inv(g.to_homogeneous(e)), atol=1e-12)
  np.testing.assert_allclose(g.cam_to_world_to_extrinsics(c2w), e, atol=1e-12)
  np.testing.assert_allclose(g.camera_centers(e), c2w[:, :3, 3], atol=1e-12)
  # The camera centre maps to the camera origin.
  np.testing.assert_allclose(g.transform_points(e, g.camera_centers(e)[:, None])[:, 0], 0.0, atol=1e-12)
  assert g.invert_rigid(e).shape == (200, 3, 4)
  with pytest.raises(ValueError):
    g.invert_rigid(np.zeros((3, 3)))


def test_fov_focal_formulas():
  # fx = W/2 is exactly a 90 degree horizontal FoV.
  assert g.fov_from_focal(320.0, 640) == pytest.approx(math.pi / 2, abs=1e-15)
  assert g.focal_from_fov(math.pi / 2, 640) == pytest.approx(320.0, abs=1e-12)
  # Spec section 3: fov_h = 2 atan((H/2)/fy), fov_w = 2 atan((W/2)/fx).
  h, w, fx, fy = 392, 518, 400.0, 410.0
  k = g.intrinsics_matrix(fx, fy, w / 2, h / 2)
  enc = g.extri_intri_to_pose_encoding(np.eye(4)[:3], k, (h, w))
  np.testing.assert_allclose(enc, [0, 0, 0, 0, 0, 0, 1, 2 * math.atan(h / 2 / fy), 2 * math.atan(w / 2 / fx)],
                             atol=1e-15)


def test_pose_encoding_round_trip():
  rng = np.random.default_rng(6)
  n, h, w = 300, 294, 518
  e = random_extrinsics(rng, n)
  fx = rng.uniform(150, 900, n)
  fy = fx * rng.uniform(0.9, 1.1, n)
  k = g.intrinsics_matrix(fx, fy, np.full(n, w / 2), np.full(n, h / 2))
  enc = g.extri_intri_to_pose_encoding(e, k, (h, w))
  assert enc.shape == (n, 9)
  assert np.all(enc[:, 6] >= 0)
  np.testing.assert_allclose(enc[:, :3], e[:, :, 3], atol=0)
  e2, k2 = g.pose_encoding_to_extri_intri(enc, (h, w))
  np.testing.assert_allclose(e2, e, atol=1e-12)
  np.testing.assert_allclose(k2, k, rtol=1e-12, atol=1e-10)
  np.testing.assert_allclose(g.extri_intri_to_pose_encoding(e2, k2, (h, w)), enc, atol=1e-12)
  # Decoding puts the principal point at the centre whatever the input had.
  off_centre = g.intrinsics_matrix(fx, fy, 3.0, 7.0)
  _, k3 = g.pose_encoding_to_extri_intri(g.extri_intri_to_pose_encoding(e, off_centre, (h, w)), (h, w))
  np.testing.assert_allclose(k3[:, :2, 2], np.broadcast_to([w / 2, h / 2], (n, 2)), atol=0)
  with pytest.raises(ValueError):
    g.pose_encoding_to_extri_intri(np.zeros((2, 8)), (h, w))


def test_rotation_angle_matches_constructed_angle():
  rng = np.random.default_rng(7)
  n = 1000
  r1 = random_rotations(rng, n)
  axis = rng.normal(size=(n, 3))
  axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
  angle = rng.uniform(0, np.pi, n)
  r2 = r1 @ g.axis_angle_to_mat(axis * angle[:, None])
  np.testing.assert_allclose(g.rotation_angle(r1, r2), angle, atol=1e-12)
  np.testing.assert_allclose(g.rotation_angle(r2, r1), angle, atol=1e-12)
  # The textbook forms agree: the quaternion angle and 2 arccos |q1 . q2|.
  q1, q2 = g.mat_to_quat(r1), g.mat_to_quat(r2)
  np.testing.assert_allclose(g.quat_angle(q1, q2), angle, atol=1e-12)
  dot = np.abs(np.sum(q1 * q2, axis=-1))
  keep = angle < 3.0  # arccos loses precision right at pi
  np.testing.assert_allclose(2 * np.arccos(np.clip(dot, 0, 1))[keep], angle[keep], atol=1e-7)
  # Same angle whether c2w or w2c rotations are compared.
  np.testing.assert_allclose(g.rotation_angle(r1.transpose(0, 2, 1), r2.transpose(0, 2, 1)), angle,
                             atol=1e-12)


def test_small_angles_in_float32():
  for angle in (1e-3, 1e-4, 1e-5):
    rot = g.axis_angle_to_mat(np.array([0.0, angle, 0.0])).astype(np.float32)
    got = float(g.rotation_angle(np.eye(3, dtype=np.float32), rot))
    assert got == pytest.approx(angle, rel=1e-3), (angle, got)
    got_j = float(jax.jit(g.rotation_angle)(jnp.eye(3), jnp.asarray(rot)))
    assert got_j == pytest.approx(angle, rel=1e-3), (angle, got_j)
    q = g.mat_to_quat(rot)
    assert float(g.quat_angle(np.array([0, 0, 0, 1], np.float32), q)) == pytest.approx(angle, rel=1e-3)


def test_relative_poses():
  rng = np.random.default_rng(8)
  e = random_extrinsics(rng, 12).reshape(3, 4, 3, 4)  # [B, F, 3, 4]
  rel = g.relative_extrinsics(e, ref_index=0)
  assert rel.shape == (3, 4, 3, 4)
  np.testing.assert_allclose(rel[:, 0], np.broadcast_to(np.eye(4)[:3], (3, 3, 4)), atol=1e-12)
  c2w = g.extrinsics_to_cam_to_world(e)
  rel_c2w = g.relative_cam_to_world(c2w, ref_index=0)
  np.testing.assert_allclose(g.cam_to_world_to_extrinsics(rel_c2w), rel, atol=1e-12)
  # Relative geometry is invariant: the angle and distance between cameras 1 and 2 do not change.
  np.testing.assert_allclose(g.rotation_angle(rel[:, 1, :, :3], rel[:, 2, :, :3]),
                             g.rotation_angle(e[:, 1, :, :3], e[:, 2, :, :3]), atol=1e-12)
  np.testing.assert_allclose(g.translation_distance(rel[:, 1], rel[:, 2]),
                             g.translation_distance(e[:, 1], e[:, 2]), atol=1e-12)
  # Reference camera 2: camera 2 is the identity.
  np.testing.assert_allclose(g.relative_extrinsics(e, ref_index=2)[:, 2],
                             np.broadcast_to(np.eye(4)[:3], (3, 3, 4)), atol=1e-12)


def test_look_at():
  eye = np.array([1.0, 2.0, 1.5])
  target = np.array([3.0, -1.0, 0.5])
  c2w = g.look_at_cam_to_world(eye, target)
  rot = c2w[:3, :3]
  np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-14)
  assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-14)
  w2c = g.cam_to_world_to_extrinsics(c2w)
  p = g.transform_points(w2c, target[None])[0]
  np.testing.assert_allclose(p[:2], 0.0, atol=1e-14)  # on the optical axis
  assert p[2] == pytest.approx(np.linalg.norm(target - eye))
  # A point above the target appears above it in the image (OpenCV: y down, so negative y).
  above = g.transform_points(w2c, (target + [0, 0, 1.0])[None])[0]
  assert above[1] < 0
  # The camera's x axis is horizontal (no roll).
  assert rot[2, 0] == pytest.approx(0.0, abs=1e-15)


def test_jax_jit_matches_numpy():
  rng = np.random.default_rng(9)
  e = random_extrinsics(rng, 64)
  k = g.intrinsics_matrix(rng.uniform(200, 400, 64), rng.uniform(200, 400, 64), 259.0, 196.0)
  hw = (392, 518)

  @jax.jit
  def round_trip(e, k):
    enc = g.extri_intri_to_pose_encoding(e, k, hw)
    e2, k2 = g.pose_encoding_to_extri_intri(enc, hw)
    c2w = g.extrinsics_to_cam_to_world(e2)
    return enc, e2, k2, c2w, g.camera_centers(e2), g.relative_extrinsics(e2[None])[0]

  outs_j = round_trip(jnp.asarray(e, jnp.float32), jnp.asarray(k, jnp.float32))
  assert all(isinstance(o, jax.Array) and o.dtype == jnp.float32 for o in outs_j)
  enc = g.extri_intri_to_pose_encoding(e, k, hw)
  e2, k2 = g.pose_encoding_to_extri_intri(enc, hw)
  outs_n = (enc, e2, k2, g.extrinsics_to_cam_to_world(e2), g.camera_centers(e2),
            g.relative_extrinsics(e2[None])[0])
  for oj, on in zip(outs_j, outs_n):
    np.testing.assert_allclose(np.asarray(oj), on, rtol=2e-5, atol=2e-4)


def test_jax_gradients_are_finite_at_identity():
  def loss(q):
    return jnp.sum(g.mat_to_quat(g.quat_to_mat(q))) + g.rotation_angle(jnp.eye(3), g.quat_to_mat(q))

  for q in ([0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [0.1, -0.2, 0.3, 0.9]):
    q = jnp.array(q)
    grad = jax.jit(jax.grad(loss))(q)
    assert np.all(np.isfinite(np.asarray(grad))), (q, grad)
  # The angle's gradient away from identity is the analytic one: d(angle)/d(theta) = 1 along the axis.
  d = jax.grad(lambda th: g.rotation_angle(jnp.eye(3), g.axis_angle_to_mat(jnp.array([0.0, 0.0, th]))))(0.7)
  assert float(d) == pytest.approx(1.0, abs=1e-5)


def test_geometry_does_not_import_jax():
  import subprocess
  import sys
  code = ("import sys, numpy as np; from ipjax import geometry as g; "
          "g.extri_intri_to_pose_encoding(np.eye(4)[:3], np.eye(3), (2, 2)); "
          "assert 'jax' not in sys.modules, 'jax imported'")
  subprocess.run([sys.executable, "-c", code], check=True)


def test_unproject_depth_reprojects_to_pixel_centres():
  rng = np.random.default_rng(10)
  e = random_extrinsics(rng, 2)
  k = g.intrinsics_matrix(np.array([40.0, 55.0]), np.array([42.0, 50.0]), np.array([16.0, 15.0]),
                          np.array([12.0, 13.0]))
  depth = rng.uniform(0.5, 5.0, (2, 24, 32))
  pts = g.unproject_depth(depth, e, k)
  assert pts.shape == (2, 24, 32, 3)
  cam = g.transform_points(e, pts.reshape(2, -1, 3)).reshape(2, 24, 32, 3)
  np.testing.assert_allclose(cam[..., 2], depth, rtol=1e-12)
  u = cam[..., 0] / cam[..., 2] * k[:, None, None, 0, 0] + k[:, None, None, 0, 2]
  v = cam[..., 1] / cam[..., 2] * k[:, None, None, 1, 1] + k[:, None, None, 1, 2]
  np.testing.assert_allclose(u, np.broadcast_to(np.arange(32) + 0.5, (2, 24, 32)), atol=1e-9)
  np.testing.assert_allclose(v, np.broadcast_to((np.arange(24) + 0.5)[:, None], (2, 24, 32)), atol=1e-9)
  pj = jax.jit(g.unproject_depth)(jnp.asarray(depth, jnp.float32), jnp.asarray(e, jnp.float32),
                                  jnp.asarray(k, jnp.float32))
  np.testing.assert_allclose(np.asarray(pj), pts, rtol=1e-5, atol=1e-4)
