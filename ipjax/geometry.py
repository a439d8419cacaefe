"""Camera geometry: VGGT's pose encoding, quaternions, camera conventions, rotation distances.

Conventions (VGGT's, kept from disk to the model):
- Camera axes are OpenCV: x right, y down, z forward.
- "extrinsics" are world-to-camera `[R | t]`, shape `[..., 3, 4]` (VGGT's convention); a camera
  maps a world point p to `R p + t`. "cam_to_world" (what the data stores) is the inverse, `[..., 4, 4]`.
- Quaternions are XYZW (scalar last). `mat_to_quat` returns unit quaternions standardised to qw >= 0;
  `quat_to_mat` scales by 2/|q|^2, so it accepts unnormalised quaternions (the camera head emits them).
- Pose encoding `absT_quaR_FoV`, 9 numbers: `[tx, ty, tz, qx, qy, qz, qw, fov_h, fov_w]` of the
  world-to-camera transform, with `fov_h = 2 atan((H/2)/fy)`, `fov_w = 2 atan((W/2)/fx)` for an image of
  size `(H, W)`. Decoding puts the principal point at `(W/2, H/2)`.

Every function is array-namespace generic: numpy in, numpy out (float64 stays float64; data workers use
this without importing jax), jax in, jax out (works under `jit` and `grad`). jax is never imported
here; a jax array is recognised only when jax is already loaded.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

Array = Any  # np.ndarray or jax.Array


def array_namespace(*xs) -> Any:
  """numpy, or jax.numpy when any argument is a jax array (a tracer included)."""
  jax = sys.modules.get("jax")
  if jax is not None and any(isinstance(x, jax.Array) for x in xs):
    import jax.numpy as jnp
    return jnp
  return np


def _as_float(xp, x):
  x = xp.asarray(x)
  if not xp.issubdtype(x.dtype, xp.floating):
    x = x.astype(xp.float64 if xp is np else xp.float32)
  return x


# ----------------------------------------------------------------------------------------------- quaternions

def quat_to_mat(quat: Array) -> Array:
  """XYZW quaternions `[..., 4]` -> rotation matrices `[..., 3, 3]`; any non-zero scale of q is accepted."""
  xp = array_namespace(quat)
  q = _as_float(xp, quat)
  x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  two_s = 2.0 / xp.sum(q * q, axis=-1)
  rows = [
      1 - two_s * (y * y + z * z), two_s * (x * y - z * w), two_s * (x * z + y * w),
      two_s * (x * y + z * w), 1 - two_s * (x * x + z * z), two_s * (y * z - x * w),
      two_s * (x * z - y * w), two_s * (y * z + x * w), 1 - two_s * (x * x + y * y),
  ]
  return xp.stack(rows, axis=-1).reshape(q.shape[:-1] + (3, 3))


def standardize_quat(quat: Array) -> Array:
  """Flips quaternions `[..., 4]` (XYZW) with qw < 0, so that qw >= 0 (q and -q are one rotation)."""
  xp = array_namespace(quat)
  q = _as_float(xp, quat)
  return xp.where(q[..., 3:4] < 0, -q, q)


def mat_to_quat(mat: Array) -> Array:
  """Rotation matrices `[..., 3, 3]` -> unit XYZW quaternions `[..., 4]` with qw >= 0.

  Of the four ways to read q off R (each proportional to q times one of its components), the one whose
  component is largest is taken, so no division by a small number happens. Free of sqrt of zero, so
  its jax gradient is finite everywhere.
  """
  xp = array_namespace(mat)
  m = _as_float(xp, mat)
  m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
  m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
  m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
  # Candidate k is 4 q_k q (XYZW order), exact for an orthonormal R.
  cand = xp.stack([
      xp.stack([1 + m00 - m11 - m22, m10 + m01, m02 + m20, m21 - m12], axis=-1),  # from x
      xp.stack([m10 + m01, 1 - m00 + m11 - m22, m12 + m21, m02 - m20], axis=-1),  # from y
      xp.stack([m02 + m20, m12 + m21, 1 - m00 - m11 + m22, m10 - m01], axis=-1),  # from z
      xp.stack([m21 - m12, m02 - m20, m10 - m01, 1 + m00 + m11 + m22], axis=-1),  # from w
  ], axis=-2)  # [..., 4 candidates, 4]
  diag = xp.stack([cand[..., 0, 0], cand[..., 1, 1], cand[..., 2, 2], cand[..., 3, 3]], axis=-1)  # 4 q_k^2
  best = xp.argmax(diag, axis=-1)
  onehot = (best[..., None] == xp.arange(4)).astype(m.dtype)
  q = xp.sum(cand * onehot[..., :, None], axis=-2)
  q = q / xp.linalg.norm(q, axis=-1, keepdims=True)
  return standardize_quat(q)


def quat_multiply(a: Array, b: Array) -> Array:
  """Hamilton product of XYZW quaternions `[..., 4]`: the rotation `quat_to_mat(a) @ quat_to_mat(b)`."""
  xp = array_namespace(a, b)
  a, b = _as_float(xp, a), _as_float(xp, b)
  ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
  bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  return xp.stack([
      aw * bx + ax * bw + ay * bz - az * by,
      aw * by - ax * bz + ay * bw + az * bx,
      aw * bz + ax * by - ay * bx + az * bw,
      aw * bw - ax * bx - ay * by - az * bz,
  ], axis=-1)


def axis_angle_to_mat(axis_angle: Array) -> Array:
  """Rotation vectors `[..., 3]` (axis times angle in radians) -> rotation matrices `[..., 3, 3]`."""
  xp = array_namespace(axis_angle)
  v = _as_float(xp, axis_angle)
  sq = xp.sum(v * v, axis=-1, keepdims=True)
  nonzero = sq > 0
  angle = xp.sqrt(xp.where(nonzero, sq, 1.0))
  half = 0.5 * xp.where(nonzero, angle, 0.0)
  # sin(half)/angle, with its limit 1/2 at zero.
  scale = xp.where(nonzero, xp.sin(half) / angle, 0.5)
  q = xp.concatenate([v * scale, xp.cos(half)], axis=-1)
  return quat_to_mat(q)


# ------------------------------------------------------------------------------------------- rigid transforms

def to_homogeneous(transform: Array) -> Array:
  """`[..., 3, 4]` or `[..., 4, 4]` rigid transforms -> `[..., 4, 4]` with the last row [0, 0, 0, 1]."""
  xp = array_namespace(transform)
  t = _as_float(xp, transform)
  if t.shape[-2:] == (4, 4):
    return t
  if t.shape[-2:] != (3, 4):
    raise ValueError(f"expected [..., 3, 4] or [..., 4, 4], got {t.shape}")
  bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype=t.dtype), t.shape[:-2] + (1, 4))
  return xp.concatenate([t, bottom], axis=-2)


def invert_rigid(transform: Array) -> Array:
  """Closed-form inverse `[R^T | -R^T t]` of rigid transforms `[..., 3|4, 4]` (same shape out)."""
  xp = array_namespace(transform)
  t = _as_float(xp, transform)
  if t.shape[-1] != 4 or t.shape[-2] not in (3, 4):
    raise ValueError(f"expected [..., 3, 4] or [..., 4, 4], got {t.shape}")
  rot_t = xp.swapaxes(t[..., :3, :3], -1, -2)
  trans = -(rot_t @ t[..., :3, 3:4])
  inv = xp.concatenate([rot_t, trans], axis=-1)
  return to_homogeneous(inv) if t.shape[-2] == 4 else inv


def cam_to_world_to_extrinsics(cam_to_world: Array) -> Array:
  """Camera-to-world `[..., 4, 4]` (or 3x4) -> world-to-camera extrinsics `[..., 3, 4]`."""
  return invert_rigid(cam_to_world)[..., :3, :]


def extrinsics_to_cam_to_world(extrinsics: Array) -> Array:
  """World-to-camera extrinsics `[..., 3, 4]` (or 4x4) -> camera-to-world `[..., 4, 4]`."""
  return to_homogeneous(invert_rigid(extrinsics))


def camera_centers(extrinsics: Array) -> Array:
  """Camera centres in world coordinates `[..., 3]` from world-to-camera extrinsics: C = -R^T t."""
  xp = array_namespace(extrinsics)
  e = _as_float(xp, extrinsics)
  return -(xp.swapaxes(e[..., :3, :3], -1, -2) @ e[..., :3, 3:4])[..., 0]


def relative_extrinsics(extrinsics: Array, ref_index: int = 0) -> Array:
  """Re-expresses world-to-camera extrinsics `[..., F, 3|4, 4]` in the frame of camera `ref_index`.

  E'_i = E_i E_ref^-1 (VGGT's normalisation), so camera `ref_index` becomes the identity. Returns
  `[..., F, 3, 4]`.
  """
  e = to_homogeneous(extrinsics)
  ref_inv = invert_rigid(e[..., ref_index:ref_index + 1, :, :])
  return (e @ ref_inv)[..., :3, :]


def relative_cam_to_world(cam_to_world: Array, ref_index: int = 0) -> Array:
  """Camera-to-world `[..., F, 4, 4]` re-expressed with camera `ref_index` as the world: c2w_ref^-1 c2w_i."""
  c = to_homogeneous(cam_to_world)
  return invert_rigid(c[..., ref_index:ref_index + 1, :, :]) @ c


def transform_points(transform: Array, points: Array) -> Array:
  """Applies rigid transforms `[..., 3|4, 4]` to points `[..., N, 3]`: R p + t."""
  xp = array_namespace(transform, points)
  t, p = _as_float(xp, transform), _as_float(xp, points)
  return p @ xp.swapaxes(t[..., :3, :3], -1, -2) + t[..., None, :3, 3]


def look_at_cam_to_world(eye: Array, target: Array, up: Array = (0.0, 0.0, 1.0)) -> Array:
  """OpenCV camera-to-world `[..., 4, 4]` at `eye` looking at `target`, world `up` up in the image.

  z (forward) = target - eye, x (right) = z x up, y (down) = z x x. Undefined when looking along `up`.
  """
  xp = array_namespace(eye, target, up)
  eye, target = _as_float(xp, eye), _as_float(xp, target)
  up = xp.broadcast_to(xp.asarray(up, dtype=eye.dtype), eye.shape)
  z = target - eye
  z = z / xp.linalg.norm(z, axis=-1, keepdims=True)
  x = xp.cross(z, up)
  x = x / xp.linalg.norm(x, axis=-1, keepdims=True)
  y = xp.cross(z, x)
  rot = xp.stack([x, y, z], axis=-1)  # columns are the camera axes in world coordinates
  return to_homogeneous(xp.concatenate([rot, eye[..., :, None]], axis=-1))


def aim_pose_encoding(pose_encoding: Array, point: Array, centre: Array | None = None, eps: float = 1e-6
                      ) -> Array:
  """Turns the cameras of `absT_quaR_FoV` encodings `[..., 9]` to look at `point` `[..., 3]` (world).

  The camera centre C = -R^T t (or `centre` `[..., 3]`, moving the camera there) and the FoV are kept; the
  new optical axis z runs from C to the point, x = y_old x z keeps the image's "down" as near the old one as
  a camera looking along z allows, and y = z x x. The translation is re-derived, t = -R C. Undefined when
  the old down axis is along z.
  """
  xp = array_namespace(pose_encoding, point)
  enc, p = _as_float(xp, pose_encoding), _as_float(xp, point)
  rot = quat_to_mat(enc[..., 3:7])  # world-to-camera: rows are the camera axes in world coordinates
  if centre is None:
    centre = -(xp.swapaxes(rot, -1, -2) @ enc[..., 0:3, None])[..., 0]
  centre = _as_float(xp, centre)
  unit = lambda v: v / xp.maximum(xp.sqrt(xp.sum(v * v, axis=-1, keepdims=True)), eps)
  z = unit(p - centre)
  x = unit(xp.cross(rot[..., 1, :], z))
  y = xp.cross(z, x)
  new_rot = xp.stack([x, y, z], axis=-2)
  t = -(new_rot @ centre[..., None])[..., 0]
  return xp.concatenate([t, mat_to_quat(new_rot), enc[..., 7:9]], axis=-1)


# ----------------------------------------------------------------------------------------- intrinsics and FoV

def fov_from_focal(focal: Array, size: Array) -> Array:
  """Field of view (radians) of `size` pixels at focal length `focal` pixels: 2 atan(size / 2 / f)."""
  xp = array_namespace(focal, size)
  return 2.0 * xp.arctan((_as_float(xp, size) / 2.0) / _as_float(xp, focal))


def focal_from_fov(fov: Array, size: Array) -> Array:
  """Focal length in pixels for a field of view `fov` (radians) over `size` pixels: (size/2) / tan(fov/2)."""
  xp = array_namespace(fov, size)
  return (_as_float(xp, size) / 2.0) / xp.tan(_as_float(xp, fov) / 2.0)


def intrinsics_matrix(fx: Array, fy: Array, cx: Array, cy: Array) -> Array:
  """Pinhole matrices `[..., 3, 3]` from broadcastable focal lengths and principal points (pixels)."""
  xp = array_namespace(fx, fy, cx, cy)
  fx, fy, cx, cy = (_as_float(xp, v) for v in (fx, fy, cx, cy))
  fx, fy, cx, cy = xp.broadcast_arrays(fx, fy, cx, cy)
  zero, one = xp.zeros_like(fx), xp.ones_like(fx)
  return xp.stack([fx, zero, cx, zero, fy, cy, zero, zero, one], axis=-1).reshape(fx.shape + (3, 3))


def extri_intri_to_pose_encoding(extrinsics: Array, intrinsics: Array,
                                 image_size_hw: tuple[int, int]) -> Array:
  """World-to-camera extrinsics `[..., 3|4, 4]` and intrinsics `[..., 3, 3]` -> `absT_quaR_FoV` `[..., 9]`.

  `image_size_hw` is (H, W) in pixels, the size the intrinsics refer to.
  """
  xp = array_namespace(extrinsics, intrinsics)
  e, k = _as_float(xp, extrinsics), _as_float(xp, intrinsics)
  height, width = image_size_hw
  quat = mat_to_quat(e[..., :3, :3])
  fov_h = fov_from_focal(k[..., 1, 1], height)
  fov_w = fov_from_focal(k[..., 0, 0], width)
  return xp.concatenate([e[..., :3, 3], quat, fov_h[..., None], fov_w[..., None]], axis=-1)


def pose_encoding_to_extri_intri(pose_encoding: Array, image_size_hw: tuple[int, int]) -> tuple[Array, Array]:
  """`absT_quaR_FoV` `[..., 9]` -> (world-to-camera extrinsics `[..., 3, 4]`, intrinsics `[..., 3, 3]`).

  The principal point is the image centre (W/2, H/2) for `image_size_hw` = (H, W).
  """
  xp = array_namespace(pose_encoding)
  enc = _as_float(xp, pose_encoding)
  if enc.shape[-1] != 9:
    raise ValueError(f"a pose encoding has 9 numbers, got shape {enc.shape}")
  height, width = image_size_hw
  rot = quat_to_mat(enc[..., 3:7])
  extrinsics = xp.concatenate([rot, enc[..., 0:3, None]], axis=-1)
  fy = focal_from_fov(enc[..., 7], height)
  fx = focal_from_fov(enc[..., 8], width)
  intrinsics = intrinsics_matrix(fx, fy, xp.full_like(fx, width / 2.0), xp.full_like(fy, height / 2.0))
  return extrinsics, intrinsics


def unproject_depth(depth: Array, extrinsics: Array, intrinsics: Array) -> Array:
  """Planar depth maps `[..., H, W]` -> world points `[..., H, W, 3]`.

  Pixel (i, j) is the ray through its centre (u, v) = (j + 0.5, i + 0.5) (corner-origin pixel
  coordinates, the convention of `ipjax.data`); X_c = ((u - cx) d / fx, (v - cy) d / fy, d) and
  X_w = R^T (X_c - t) for world-to-camera extrinsics `[..., 3, 4]`. (VGGT's own helper uses u = j,
  a half-pixel shift.) Zero depth gives the camera centre; mask those points with `depth > 0`.
  """
  xp = array_namespace(depth, extrinsics, intrinsics)
  d = _as_float(xp, depth)
  e, k = _as_float(xp, extrinsics), _as_float(xp, intrinsics)
  h, w = d.shape[-2:]
  u = xp.arange(w, dtype=d.dtype) + 0.5
  v = xp.arange(h, dtype=d.dtype) + 0.5
  fx, fy = k[..., 0, 0, None, None], k[..., 1, 1, None, None]
  cx, cy = k[..., 0, 2, None, None], k[..., 1, 2, None, None]
  cam = xp.stack([(u[None, :] - cx) * d / fx, (v[:, None] - cy) * d / fy, d], axis=-1)  # [..., H, W, 3]
  rot, t = e[..., None, None, :3, :3], e[..., None, None, :3, 3]
  return ((cam - t)[..., None, :] @ rot)[..., 0, :]


# ------------------------------------------------------------------------------------------------- distances

def _safe_norm(xp, v):
  """Euclidean norm over the last axis whose gradient at 0 is 0 instead of NaN."""
  sq = xp.sum(v * v, axis=-1)
  pos = sq > 0
  return xp.where(pos, xp.sqrt(xp.where(pos, sq, 1.0)), 0.0)


def rotation_angle(rot_a: Array, rot_b: Array) -> Array:
  """Geodesic angle (radians) between rotation matrices `[..., 3, 3]`: the angle of R_a^T R_b.

  atan2(|vee(R - R^T)|/2, (tr R - 1)/2): accurate at small angles even in float32, where the plain
  arccos((tr R - 1)/2) collapses to 0 below ~1e-4 rad.
  """
  xp = array_namespace(rot_a, rot_b)
  a, b = _as_float(xp, rot_a), _as_float(xp, rot_b)
  rel = xp.swapaxes(a, -1, -2) @ b
  vee = xp.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                  rel[..., 1, 0] - rel[..., 0, 1]], axis=-1)
  sin = 0.5 * _safe_norm(xp, vee)
  cos = 0.5 * (rel[..., 0, 0] + rel[..., 1, 1] + rel[..., 2, 2] - 1.0)
  return xp.arctan2(sin, cos)


def rotation_angle_deg(rot_a: Array, rot_b: Array) -> Array:
  """`rotation_angle` in degrees."""
  xp = array_namespace(rot_a, rot_b)
  return rotation_angle(rot_a, rot_b) * (180.0 / xp.pi)


def quat_angle(quat_a: Array, quat_b: Array) -> Array:
  """Geodesic angle (radians) between XYZW quaternions `[..., 4]` (any scale, either sign).

  2 atan2(|q_a x q_b| , |q_a . q_b|) on the normalised quaternions, which equals 2 arccos(|q_a . q_b|)
  without the arccos's loss of precision near 0.
  """
  xp = array_namespace(quat_a, quat_b)
  a, b = _as_float(xp, quat_a), _as_float(xp, quat_b)
  a = a / xp.linalg.norm(a, axis=-1, keepdims=True)
  b = b / xp.linalg.norm(b, axis=-1, keepdims=True)
  dot = xp.abs(xp.sum(a * b, axis=-1))
  # |a x b| in 4D: the norm of the component of b orthogonal to a (Lagrange identity).
  perp = b - xp.sum(a * b, axis=-1, keepdims=True) * a
  return 2.0 * xp.arctan2(_safe_norm(xp, perp), dot)


def translation_distance(extrinsics_a: Array, extrinsics_b: Array) -> Array:
  """Distance `[...]` between the camera centres of two sets of world-to-camera extrinsics `[..., 3|4, 4]`."""
  xp = array_namespace(extrinsics_a, extrinsics_b)
  return _safe_norm(xp, camera_centers(extrinsics_a) - camera_centers(extrinsics_b))
