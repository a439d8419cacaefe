"""Ray-cast rendering of a `Scene` from any camera: RGB, planar depth, instance and semantic ids.

`render(scene, cam_to_world, intrinsics, (H, W))` casts one ray per pixel centre (u, v) = (j + 0.5, i + 0.5)
(the corner-origin pixel convention of `ipjax.data.schema`) with direction R K^-1 [u, v, 1]^T, so the
ray parameter t at a hit is the planar z-depth. Intersections are analytic and vectorised in numpy:
slab tests for the (yawed) boxes and the room, the quadratic plus two caps for vertical cylinders,
the quadratic for spheres. Each primitive is only tested on the pixel rectangle its bounds project
to. Cameras outside the room see its outside; pixels that hit nothing get depth 0 and instance 0.

Shading: the primitive's colour times a solid texture evaluated in its local frame (checker,
stripes, value noise, floor planks), lit by ambient light, a fixed directional light and the
scene's point light (no shadows). Deterministic: the same scene and camera give the same bytes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ipjax.data.scene import SEMANTIC_ID, TEX_CHECKER, TEX_NOISE, TEX_PLANKS, TEX_STRIPES, Primitive, Scene

EPS = 1e-6
_SUN = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])


@dataclasses.dataclass
class Render:
  rgb: np.ndarray  # uint8 [H, W, 3]
  depth: np.ndarray  # float32 [H, W] planar metres, 0 where nothing was hit
  instance: np.ndarray  # int32 [H, W], 0 where nothing was hit
  semantic: np.ndarray  # int32 [H, W]


def camera_rays(cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int]
                ) -> tuple[np.ndarray, np.ndarray]:
  """(origin [3], directions [H, W, 3]) in world coordinates, scaled to unit camera z (t = planar depth)."""
  h, w = hw
  k = np.asarray(intrinsics, np.float64)
  c2w = np.asarray(cam_to_world, np.float64)
  u = (np.arange(w) + 0.5 - k[0, 2]) / k[0, 0]
  v = (np.arange(h) + 0.5 - k[1, 2]) / k[1, 1]
  # Zero skew assumed (validated in the schema).
  d_cam = np.stack(np.broadcast_arrays(u[None, :], v[:, None], np.ones((1, 1))), axis=-1)
  return c2w[:3, 3].copy(), d_cam @ c2w[:3, :3].T


# ------------------------------------------------------------------------------------------- intersections

def _box_t(o, d, prim: Primitive):
  hx, hy, hz, yaw = prim.params
  c, s = math.cos(yaw), math.sin(yaw)
  ox, oy, oz = o[0] - prim.center[0], o[1] - prim.center[1], o[2] - prim.center[2]
  o_l = (c * ox + s * oy, -s * ox + c * oy, oz)
  d_l = (c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2])
  near, far = None, None
  for a, half in enumerate((hx, hy, hz)):
    inv = 1.0 / d_l[a]
    t1, t2 = (-half - o_l[a]) * inv, (half - o_l[a]) * inv
    lo, hi = np.fmin(t1, t2), np.fmax(t1, t2)
    near = lo if near is None else np.fmax(near, lo)
    far = hi if far is None else np.fmin(far, hi)
  t = np.where(near > EPS, near, far)  # from inside a box the far face is seen
  return np.where((near <= far) & (far > EPS), t, np.inf)


def _cylinder_t(o, d, prim: Primitive):
  r, z0, z1 = prim.params
  ox, oy = o[0] - prim.center[0], o[1] - prim.center[1]
  dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
  a = dx * dx + dy * dy
  b = 2.0 * (ox * dx + oy * dy)
  cc = ox * ox + oy * oy - r * r
  disc = b * b - 4.0 * a * cc
  sq = np.sqrt(np.maximum(disc, 0.0))
  best = np.full(dx.shape, np.inf)
  for sign in (-1.0, 1.0):  # the far root matters when the camera is inside the infinite cylinder
    t = (-b + sign * sq) / (2.0 * a)
    z = o[2] + t * dz
    ok = (disc >= 0) & (a > 0) & (t > EPS) & (z >= z0) & (z <= z1)
    best = np.where(ok & (t < best), t, best)
  for zc in (z0, z1):
    t = (zc - o[2]) / dz
    x, y = ox + t * dx, oy + t * dy
    ok = (t > EPS) & (x * x + y * y <= r * r)
    best = np.where(ok & (t < best), t, best)
  return best


def _sphere_t(o, d, prim: Primitive):
  r = prim.params[0]
  oc = o - np.asarray(prim.center)
  a = np.sum(d * d, axis=-1)
  b = d @ oc
  cc = float(oc @ oc) - r * r
  disc = b * b - a * cc
  sq = np.sqrt(np.maximum(disc, 0.0))
  t_near, t_far = (-b - sq) / a, (-b + sq) / a
  t = np.where(t_near > EPS, t_near, t_far)
  return np.where((disc >= 0) & (t > EPS), t, np.inf)


_INTERSECT = {"box": _box_t, "cylinder": _cylinder_t, "sphere": _sphere_t}


def _room_t(o, d, size):
  """t and surface index (0 floor, 1 ceiling, 2 wall_x0, 3 wall_x1, 4 wall_y0, 5 wall_y1; -1 miss)."""
  lo, hi = np.zeros(3), np.asarray(size, np.float64)
  near_a, far_a = [], []
  for a in range(3):
    inv = 1.0 / d[..., a]
    t1, t2 = (lo[a] - o[a]) * inv, (hi[a] - o[a]) * inv
    near_a.append(np.fmin(t1, t2))
    far_a.append(np.fmax(t1, t2))
  near_a, far_a = np.stack(near_a, -1), np.stack(far_a, -1)
  near, far = near_a.max(-1), far_a.min(-1)
  inside = bool(np.all(o > lo) and np.all(o < hi))
  if inside:
    t, axis = far, np.argmin(far_a, axis=-1)
    positive = np.take_along_axis(d, axis[..., None], -1)[..., 0] > 0  # exits through the high face
  else:
    t, axis = near, np.argmax(near_a, axis=-1)
    positive = np.take_along_axis(d, axis[..., None], -1)[..., 0] < 0  # enters through the high face
  hit = (near <= far) & (t > EPS)
  # axis 2 (z): low = floor (0), high = ceiling (1); x: 2, 3; y: 4, 5.
  surface = np.where(axis == 2, positive.astype(int), 2 * axis + 2 + positive.astype(int))
  return np.where(hit, t, np.inf), np.where(hit, surface, -1)


def _pixel_rect(o, w2c, k, hw, lo, hi):
  """Pixel rows/cols (i0, i1, j0, j1) covering the projection of the world box [lo, hi]; None if behind."""
  corners = np.array([[lo[0] if m & 1 == 0 else hi[0], lo[1] if m & 2 == 0 else hi[1],
                       lo[2] if m & 4 == 0 else hi[2]] for m in range(8)])
  pc = corners @ w2c[:3, :3].T + w2c[:3, 3]
  z = pc[:, 2]
  h, w = hw
  if np.all(z <= EPS):
    return None
  if np.any(z <= 0.05):  # straddles the camera plane: projection unbounded, test everything
    return 0, h, 0, w
  u = k[0, 0] * pc[:, 0] / z + k[0, 2]
  v = k[1, 1] * pc[:, 1] / z + k[1, 2]
  j0, j1 = max(0, int(math.floor(u.min() - 1))), min(w, int(math.ceil(u.max() + 1)))
  i0, i1 = max(0, int(math.floor(v.min() - 1))), min(h, int(math.ceil(v.max() + 1)))
  if j1 <= j0 or i1 <= i0:
    return None
  return i0, i1, j0, j1


def trace(scene: Scene, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
          only: set[int] | None = None):
  """Nearest hits: (origin [3], dirs [H, W, 3], t [H, W] (inf = miss), prim index [H, W] (-1 = room),
  room surface [H, W] (-1 unless the room was hit), the flat primitive list [(instance_id, Primitive)]).

  `only`: intersect just these objects' primitives (and the room), e.g. to measure occlusion.
  """
  o, d = camera_rays(cam_to_world, intrinsics, hw)
  c2w = np.asarray(cam_to_world, np.float64)
  w2c = np.linalg.inv(c2w)
  k = np.asarray(intrinsics, np.float64)
  prims = [(i, p) for i, p in scene.primitives() if only is None or i in only]
  with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
    t_best, surface = _room_t(o, d, scene.size)
    pid = np.full(hw, -1, np.int32)
    for n, (_, prim) in enumerate(prims):
      lo, hi = prim.bounds()
      rect = _pixel_rect(o, w2c, k, hw, lo, hi)
      if rect is None:
        continue
      i0, i1, j0, j1 = rect
      t = _INTERSECT[prim.kind](o, d[i0:i1, j0:j1], prim)
      sub = t_best[i0:i1, j0:j1]
      closer = t < sub
      sub[closer] = t[closer]
      pid[i0:i1, j0:j1][closer] = n
  surface = np.where(pid >= 0, -1, surface)
  return o, d, t_best, pid, surface, prims


def render(scene: Scene, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
           shade: bool = True, only: set[int] | None = None) -> Render:
  """Renders one view. `shade=False` skips colour (rgb is zeros), for fast visibility probes; `only`
  renders just those objects (and the room)."""
  hw = (int(hw[0]), int(hw[1]))
  o, d, t, pid, surface, prims = trace(scene, cam_to_world, intrinsics, hw, only)
  hit = np.isfinite(t)
  depth = np.where(hit, t, 0.0).astype(np.float32)
  inst_of_prim = np.array([i for i, _ in prims] + [0], np.int32)  # index -1 -> 0
  room_ids = np.array([1, 2, 3, 4, 5, 6, 0], np.int32)  # surface -1 -> 0
  instance = np.where(pid >= 0, inst_of_prim[pid], room_ids[surface]).astype(np.int32)
  sem_of = np.zeros(max(o.instance_id for o in scene.objects) + 1, np.int32)
  for obj in scene.objects:
    sem_of[obj.instance_id] = SEMANTIC_ID[obj.category]
  semantic = sem_of[instance]
  rgb = np.zeros(hw + (3,), np.uint8)
  if shade:
    rgb = _shade(scene, o, d, t, pid, surface, prims, hit)
  return Render(rgb=rgb, depth=depth, instance=instance, semantic=semantic)


# ---------------------------------------------------------------------------------------------- shading

def _hash3(ix, iy, iz, seed):
  h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (iz.astype(np.int64) * 83492791)
  h = (h ^ (seed * 2654435761)) & 0xFFFFFFFF
  h = (h * 0x45D9F3B) & 0xFFFFFFFF
  h ^= h >> 16
  return (h & 0xFFFF) / 65535.0


_NOISE_N = 32
_NOISE = np.random.default_rng(20240607).random(_NOISE_N ** 3).astype(np.float32)  # fixed lattice values


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
  """Smooth 3D value noise in [0, 1] at points [N, 3] (lattice spacing 1, period 32, shifted per seed)."""
  shift = np.array([(seed * 0.6180339887) % 1.0, (seed * 0.7548776662) % 1.0, (seed * 0.5698402910) % 1.0])
  q = (p + shift * _NOISE_N).astype(np.float32)
  f = np.floor(q)
  w = q - f
  w = w * w * (3 - 2 * w)
  i = f.astype(np.int32) & (_NOISE_N - 1)
  j = (i + 1) & (_NOISE_N - 1)
  n2 = _NOISE_N * _NOISE_N
  x0, x1 = i[:, 0] * n2, j[:, 0] * n2
  y0, y1 = i[:, 1] * _NOISE_N, j[:, 1] * _NOISE_N
  z0, z1 = i[:, 2], j[:, 2]
  wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
  t = _NOISE
  c00 = t[x0 + y0 + z0] * (1 - wz) + t[x0 + y0 + z1] * wz
  c01 = t[x0 + y1 + z0] * (1 - wz) + t[x0 + y1 + z1] * wz
  c10 = t[x1 + y0 + z0] * (1 - wz) + t[x1 + y0 + z1] * wz
  c11 = t[x1 + y1 + z0] * (1 - wz) + t[x1 + y1 + z1] * wz
  return (c00 * (1 - wy) + c01 * wy) * (1 - wx) + (c10 * (1 - wy) + c11 * wy) * wx


def _texture(kind: int, p: np.ndarray, scale: float, seed: int) -> np.ndarray:
  """Brightness multiplier [N] of a solid texture at local points [N, 3]."""
  q = p / scale
  if kind == TEX_CHECKER:
    parity = (np.floor(q[:, 0] + 1e-4) + np.floor(q[:, 1] + 1e-4) + np.floor(q[:, 2] + 1e-4)) % 2
    return 0.68 + 0.32 * parity
  if kind == TEX_STRIPES:
    grain = value_noise(q * np.array([0.5, 4.0, 4.0]), seed)
    return 0.78 + 0.22 * np.sin(2 * np.pi * (q[:, 0] + 0.6 * grain)) ** 2
  if kind == TEX_NOISE:
    n = 0.6 * value_noise(q, seed) + 0.4 * value_noise(q * 2.7, seed + 1)
    return 0.6 + 0.45 * n
  if kind == TEX_PLANKS:
    plank = np.floor(q[:, 1])
    along = q[:, 0] + _hash3(plank, plank, plank, seed) * 5
    board = np.floor(along / 3.0)
    tone = 0.75 + 0.25 * _hash3(plank, board, plank, seed + 7)
    edge = np.minimum(q[:, 1] - plank, 1 - (q[:, 1] - plank))
    seam = np.where(edge < 0.04, 0.55, 1.0)
    grain = 0.9 + 0.1 * value_noise(np.stack([q[:, 0] * 0.7, q[:, 1] * 9, q[:, 2]], -1), seed)
    return tone * seam * grain
  return 0.94 + 0.06 * value_noise(q, seed)  # plain: faint mottling


def _local(prim: Primitive, p: np.ndarray) -> np.ndarray:
  q = p - np.asarray(prim.center)
  if prim.kind == "box":
    c, s = math.cos(prim.params[3]), math.sin(prim.params[3])
    q = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], -1)
  return q


def _normal(prim: Primitive, p: np.ndarray) -> np.ndarray:
  q = _local(prim, p)
  if prim.kind == "box":
    hx, hy, hz, yaw = prim.params
    r = np.abs(q) / np.array([hx, hy, hz])
    axis = np.argmax(r, axis=-1)
    n_l = np.zeros_like(q)
    n_l[np.arange(len(q)), axis] = np.sign(q[np.arange(len(q)), axis])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([c * n_l[:, 0] - s * n_l[:, 1], s * n_l[:, 0] + c * n_l[:, 1], n_l[:, 2]], -1)
  if prim.kind == "cylinder":
    r, z0, z1 = prim.params
    radial = np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2)
    z = p[:, 2]
    cap_err = np.minimum(np.abs(z - z0), np.abs(z - z1))
    on_cap = cap_err < np.abs(radial - r)
    side = np.stack([q[:, 0], q[:, 1], np.zeros(len(q))], -1) / np.maximum(radial, 1e-9)[:, None]
    cap = np.zeros_like(q)
    cap[:, 2] = np.where(np.abs(z - z1) < np.abs(z - z0), 1.0, -1.0)
    return np.where(on_cap[:, None], cap, side)
  return q / prim.params[0]


def _shade(scene, o, d, t, pid, surface, prims, hit) -> np.ndarray:
  h, w = t.shape
  flat_t, flat_pid, flat_surf = t.ravel(), pid.ravel(), surface.ravel()
  dirs = d.reshape(-1, 3)
  p_all = o + dirs * np.where(np.isfinite(flat_t), flat_t, 0.0)[:, None]
  albedo = np.zeros((h * w, 3))
  normal = np.zeros((h * w, 3))
  # Group pixels by what they hit: one argsort, then a contiguous slice per primitive / surface.
  key = np.where(flat_pid >= 0, flat_pid, len(prims) + np.where(flat_surf >= 0, flat_surf, 6))
  order = np.argsort(key, kind="stable")
  bounds = np.searchsorted(key[order], np.arange(len(prims) + 8))
  structure = sorted((ob for ob in scene.objects if ob.is_structure), key=lambda ob: ob.instance_id)
  for g in range(len(prims) + 7):
    idx = order[bounds[g]:bounds[g + 1]]
    if len(idx) == 0:
      continue
    p = p_all[idx]
    if g < len(prims):
      prim = prims[g][1]
      m = _texture(prim.texture, _local(prim, p), prim.tex_scale, prim.tex_seed)
      albedo[idx] = np.asarray(prim.rgb) * m[:, None]
      normal[idx] = _normal(prim, p)
    elif g - len(prims) < 6:
      s = g - len(prims)
      ob = structure[s]
      tex, scale, seed = ob.texture, ob.tex_scale, ob.tex_seed
      # Walls carry their texture in (along-wall, height) coordinates.
      local = p[:, [1, 0, 2]] if s in (2, 3) else p
      m = _texture(tex, local, scale, seed)
      albedo[idx] = np.asarray(ob.rgb) * m[:, None]
      axis, sign = [(2, 1.0), (2, -1.0), (0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)][s]
      n = np.zeros((len(idx), 3))
      n[:, axis] = sign
      inside = bool(np.all(o > 0) and np.all(o < np.asarray(scene.size)))
      normal[idx] = n if inside else -n
  to_light = np.asarray(scene.light) - p_all
  dist2 = np.sum(to_light * to_light, -1)
  to_light /= np.sqrt(np.maximum(dist2, 1e-12))[:, None]
  # Two-sided: a surface seen from behind is lit as if facing the camera.
  facing = np.where(np.sum(normal * dirs, -1, keepdims=True) > 0, -normal, normal)
  diffuse = 0.4 * np.clip(facing @ _SUN, 0, None) + 0.75 * np.clip(np.sum(facing * to_light, -1), 0, None) / (
      1.0 + 0.08 * dist2)
  light = 0.38 + diffuse
  rgb = np.clip(albedo * light[:, None], 0.0, 1.0)
  rgb[~hit.ravel()] = 0.0
  return np.round(rgb * 255).astype(np.uint8).reshape(h, w, 3)
