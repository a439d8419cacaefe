"""Known-truth captures of a synthetic room, written in each real format the ingest adapters read.

`synthetic_capture` renders one of the repo's procedural rooms (`ipjax.data.scenegen`) along a
trajectory with `ipjax.data.render`: per frame RGB, planar depth, instance and semantic ids, the OpenCV
camera-to-world pose and the intrinsics (corner-origin pixels, as `ipjax.data.schema`), plus every
object's id, label and box. The `write_*` exporters save that capture the way each dataset stores it
(ScanNet SensReader export, CA-1M tar, habitat-sim observations, NICE-SLAM Replica, a Nerfstudio
transforms.json folder), with the dataset's own conventions applied in reverse, so an adapter that
reads them back must recover the truth.

Conventions of the exported files, which the adapters undo:
- ScanNet, CA-1M and NICE-SLAM Replica intrinsics count pixels from the centre of the top-left pixel
  (OpenCV calibration), so the files hold cx - 0.5, cy - 0.5; habitat (hfov) and Nerfstudio (whose ray
  generator offsets pixel indices by 0.5) use the corner origin as we do.
- ScanNet poses are in the unaligned scan frame: the files hold inv(axisAlignment) @ c2w.
- Habitat poses are OpenGL cameras in a Y-up world: c2w_gl = W @ c2w @ diag(1, -1, -1, 1), W = `Z_TO_Y_UP`.
- Nerfstudio poses are OpenGL cameras in the capture's world: c2w @ diag(1, -1, -1, 1).
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import os
import tarfile
import zipfile

import cv2
import numpy as np

from ipjax import geometry
from ipjax.data.render import Render, render
from ipjax.data.scene import STRUCTURE, Scene, structure_box
from ipjax.data.scenegen import make_scene
from ipjax.data.synthetic import intrinsics_for

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # right-multiplied: flips the camera's y and z axes
# Our Z-up world into Habitat's Y-up world: (x, y, z) -> (x, z, -y), a rotation of -90 degrees about x.
Z_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
CENTRE_ORIGIN = np.array([[0.0, 0, -0.5], [0, 0, -0.5], [0, 0, 0]])  # added to a K: corner -> centre origin


@dataclasses.dataclass(frozen=True)
class CaptureObject:
  object_id: int  # the id in `Capture.instance`
  label: str  # its category ("chair", "wall")
  box: np.ndarray  # [10] world target_box (ipjax.data.schema)
  semantic_id: int


@dataclasses.dataclass(frozen=True)
class Capture:
  """Ground truth of a capture. N frames of H x W; arrays are read-only (the capture is cached)."""

  scene: Scene
  frame_ids: list[str]
  rgb: np.ndarray  # uint8 [N, H, W, 3]
  depth: np.ndarray  # float32 [N, H, W] planar metres, 0 = nothing hit
  instance: np.ndarray  # int32 [N, H, W]
  semantic: np.ndarray  # int32 [N, H, W]
  c2w: np.ndarray  # float64 [N, 4, 4] OpenCV axes, world z up
  k: np.ndarray  # float64 [3, 3] corner-origin pixels of rgb
  objects: list[CaptureObject]

  @property
  def hw(self) -> tuple[int, int]:
    return int(self.rgb.shape[1]), int(self.rgb.shape[2])

  def __len__(self) -> int:
    return len(self.frame_ids)

  def render(self, i: int, k: np.ndarray, hw: tuple[int, int], shade: bool = False) -> Render:
    """Frame i's camera rendered with other intrinsics / size (a second sensor of the same rig)."""
    return render(self.scene, self.c2w[i], k, hw, shade=shade)

  def object(self, object_id: int) -> CaptureObject:
    return next(o for o in self.objects if o.object_id == object_id)


def _trajectory(scene: Scene, n: int, rng: np.random.Generator) -> np.ndarray:
  """[n, 4, 4] cameras on an arc around the room centre at eye height, each looking across the room."""
  sx, sy, _ = scene.size
  centre = np.array([sx / 2, sy / 2])
  radius = 0.3 * min(sx, sy)
  start = float(rng.uniform(0, 2 * math.pi))
  cams = []
  for i in range(n):
    theta = start + 1.6 * math.pi * i / max(n - 1, 1)
    direction = np.array([math.cos(theta), math.sin(theta)])
    for shrink in (1.0, 0.8, 0.6, 0.4, 0.2, 0.0):
      eye = np.array([*(centre + shrink * radius * direction), 1.35 + 0.15 * math.sin(3 * theta)])
      if float(scene.distance(eye)) >= 0.15:
        break
    aim_xy = centre - 0.8 * radius * direction + rng.normal(0, 0.3, 2)
    aim = np.array([*aim_xy, float(rng.uniform(0.4, 0.9))])
    cams.append(geometry.look_at_cam_to_world(eye, aim))
  return np.stack(cams)


@functools.lru_cache(maxsize=8)
def synthetic_capture(tmp_seed: int = 0, n_frames: int = 12, hw: tuple[int, int] = (96, 128)) -> Capture:
  """A small synthetic room captured along a trajectory, with its ground truth (module docstring).

  Deterministic in (tmp_seed, n_frames, hw); cached, so callers must not modify the arrays.
  """
  hw = (int(hw[0]), int(hw[1]))
  rng = np.random.default_rng(np.random.SeedSequence([1414, tmp_seed]))
  scene = make_scene(rng, f"capture{tmp_seed}", seed=tmp_seed)
  c2w = _trajectory(scene, n_frames, rng)
  k = intrinsics_for(62.0, (min(hw), max(hw)))  # a 62 degree FoV along the long side
  if hw[0] > hw[1]:  # portrait: the same sensor turned upright
    k = geometry.intrinsics_matrix(k[0, 0], k[1, 1], hw[1] / 2, hw[0] / 2)
  renders = [render(scene, c, k, hw) for c in c2w]
  objects = []
  for o in scene.objects:
    box = structure_box(scene.size, STRUCTURE[o.instance_id - 1]) if o.is_structure else o.box()
    objects.append(CaptureObject(o.instance_id, o.category, box, o.semantic_id))
  names = ("rgb", "depth", "instance", "semantic")
  arrays = {name: np.stack([getattr(r, name) for r in renders]) for name in names}
  arrays.update(c2w=c2w, k=k)
  for a in arrays.values():
    a.flags.writeable = False
  return Capture(scene=scene, frame_ids=[str(i) for i in range(n_frames)], objects=objects, **arrays)


# --------------------------------------------------------------------------------------------- helpers

def _png(arr: np.ndarray) -> bytes:
  if arr.ndim == 3:
    arr = cv2.cvtColor(arr, cv2.COLOR_RGBA2BGRA if arr.shape[-1] == 4 else cv2.COLOR_RGB2BGR)
  ok, buf = cv2.imencode(".png", arr)
  assert ok
  return buf.tobytes()


def _jpg(rgb: np.ndarray, quality: int = 95) -> bytes:
  ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
  assert ok
  return buf.tobytes()


def _write(path: str, data: bytes | str) -> None:
  os.makedirs(os.path.dirname(path), exist_ok=True)
  with open(path, "wb" if isinstance(data, bytes) else "w") as f:
    f.write(data)


def _mm(depth: np.ndarray) -> np.ndarray:
  """Metres -> uint16 millimetres (0 stays 0), the ScanNet / CA-1M / Nerfstudio depth PNG."""
  return np.round(np.asarray(depth, np.float64) * 1000.0).astype(np.uint16)


def _matrix_text(m: np.ndarray) -> str:
  return "\n".join(" ".join(f"{v:.17g}" for v in row) for row in np.asarray(m)) + "\n"


def scaled_k(k: np.ndarray, s: float) -> np.ndarray:
  """Intrinsics of the same camera at s times the resolution (corner-origin pixels)."""
  out = np.asarray(k, np.float64).copy()
  out[:2] *= s
  return out


def box_in(transform: np.ndarray, box: np.ndarray) -> np.ndarray:
  """A target_box [10] moved by a rigid 4x4 transform."""
  rot = transform[:3, :3] @ geometry.quat_to_mat(box[6:10])
  return np.concatenate([transform[:3, :3] @ box[:3] + transform[:3, 3], box[3:6], geometry.mat_to_quat(rot)])


# ------------------------------------------------------------------------------------------ ScanNet v2

# A scan's axisAlignment: a turn about z and a shift, as ScanNet's aligned frames differ from the scan's.
SCANNET_ALIGN = np.array([[math.cos(0.6), -math.sin(0.6), 0, 1.25], [math.sin(0.6), math.cos(0.6), 0, -0.75],
                          [0, 0, 1, 0.05], [0, 0, 0, 1]])


def scannet_depth_camera(cap: Capture) -> tuple[np.ndarray, tuple[int, int]]:
  """The export's depth sensor: half the colour resolution and a slightly different focal / centre."""
  h, w = cap.hw
  k = scaled_k(cap.k, 0.5)
  k[0, 0] *= 1.04
  k[1, 1] *= 1.03
  k[0, 2] += 0.7
  k[1, 2] -= 0.4
  return k, (h // 2, w // 2)


def write_scannet(cap: Capture, root: str, scene_id: str = "scene0000_00", mask_scale: int = 1,
                  align: np.ndarray = SCANNET_ALIGN) -> str:
  """The SensReader export plus the annotation files of one scan, in root/<scene_id>/. Returns that folder.

  Colour at the capture's size and intrinsics, depth at `scannet_depth_camera`, 2D label / instance
  zips at `mask_scale` times the colour size (ScanNet's masks are at 1296 x 968 even when the colour was
  exported smaller). Instance PNG values are aggregation objectId + 1.
  """
  d = os.path.join(root, scene_id)
  kd, hwd = scannet_depth_camera(cap)
  h, w = cap.hw
  raw = np.linalg.inv(align) @ cap.c2w
  for i, fid in enumerate(cap.frame_ids):
    _write(os.path.join(d, "color", f"{fid}.jpg"), _jpg(cap.rgb[i]))
    _write(os.path.join(d, "depth", f"{fid}.png"), _png(_mm(cap.render(i, kd, hwd).depth)))
    _write(os.path.join(d, "pose", f"{fid}.txt"), _matrix_text(raw[i]))
  k4 = np.eye(4)
  k4[:3, :3] = cap.k + CENTRE_ORIGIN
  _write(os.path.join(d, "intrinsic", "intrinsic_color.txt"), _matrix_text(k4))
  k4[:3, :3] = kd + CENTRE_ORIGIN
  _write(os.path.join(d, "intrinsic", "intrinsic_depth.txt"), _matrix_text(k4))
  _write(os.path.join(d, "intrinsic", "extrinsic_color.txt"), _matrix_text(np.eye(4)))
  _write(os.path.join(d, "intrinsic", "extrinsic_depth.txt"), _matrix_text(np.eye(4)))
  meta = {"axisAlignment": " ".join(f"{v:.17g}" for v in align.ravel()), "colorHeight": h, "colorWidth": w,
          "depthHeight": hwd[0], "depthWidth": hwd[1], "fx_color": cap.k[0, 0], "fy_color": cap.k[1, 1],
          "mx_color": cap.k[0, 2] - 0.5, "my_color": cap.k[1, 2] - 0.5, "numColorFrames": len(cap),
          "numDepthFrames": len(cap), "sceneType": "Living room / Lounge"}
  _write(os.path.join(d, f"{scene_id}.txt"), "".join(f"{k} = {v}\n" for k, v in meta.items()))
  for kind, arrays, dtype in (("instance", cap.instance, np.uint8), ("label", cap.semantic, np.uint16)):
    with zipfile.ZipFile(os.path.join(d, f"{scene_id}_2d-{kind}-filt.zip"), "w") as z:
      for i, fid in enumerate(cap.frame_ids):
        m = np.repeat(np.repeat(arrays[i], mask_scale, 0), mask_scale, 1).astype(dtype)
        z.writestr(f"{kind}-filt/{fid}.png", _png(m))
  groups = [{"id": o.object_id - 1, "objectId": o.object_id - 1, "label": o.label,
             "segments": [3 * o.object_id, 3 * o.object_id + 1]} for o in cap.objects]
  agg = {"sceneId": f"scannet.{scene_id}", "appId": "Aggregator.v2", "segGroups": groups,
         "segmentsFile": f"scannet.{scene_id}_vh_clean_2.0.010000.segs.json"}
  _write(os.path.join(d, f"{scene_id}.aggregation.json"), json.dumps(agg))
  _write(os.path.join(d, f"{scene_id}_vh_clean_2.0.010000.segs.json"),
         json.dumps({"sceneId": scene_id, "segIndices": sorted(s for g in groups for s in g["segments"])}))
  return d


# ---------------------------------------------------------------------------------------------- CA-1M

CA1M_T0_NS = 752833256948125


def ca1m_timestamps(cap: Capture) -> list[str]:
  return [str(CA1M_T0_NS + 33_333_333 * i) for i in range(len(cap))]


def ca1m_object_key(object_id: int) -> str:
  return f"{object_id * 7919:08x}"  # CA-1M ids are opaque strings, stable within a capture


def write_ca1m(cap: Capture, root: str, video_id: str = "42898570", split: str = "val",
               edit: dict[tuple[int, str], bytes | None] | None = None, world: bool = True) -> str:
  """One capture as CA-1M's WebDataset tar root/ca1m-<split>-<video_id>.tar. Returns its path.

  Members `<video_id>/<timestamp_ns>.<sensor>/<field>`: wide/image.png (the capture's RGB at its size:
  pass a portrait capture for upright portrait frames), wide/depth.png (LiDAR at a quarter of the size)
  and gt/depth.png (FARO at half) as uint16 mm, each with its K.json (centre-origin) and _…/size [W, H],
  gt/RT.json (c2w), wide/T_gravity.json, wide/instances.json (boxes in the wide camera frame), and
  `<video_id>/world.gt/instances.json` (every object, world boxes; structure included; left out when
  `world` is False). `edit` maps (frame index, field) such as (3, "gt/RT.json") to the bytes to store
  instead, or None to leave the member out.
  """
  edit = edit or {}
  path = os.path.join(root, f"ca1m-{split}-{video_id}.tar")
  os.makedirs(root, exist_ok=True)
  h, w = cap.hw
  sensors = {"wide/depth": (0.25, scaled_k(cap.k, 0.25)), "gt/depth": (0.5, scaled_k(cap.k, 0.5))}

  def add(tf, name, data: bytes):
    info = tarfile.TarInfo(f"{video_id}/{name}")
    info.size = len(data)
    info.mtime = 0
    tf.addfile(info, io.BytesIO(data))

  with tarfile.open(path, "w") as tf:
    for i, ts in enumerate(ca1m_timestamps(cap)):
      files = {"wide/image.png": _png(cap.rgb[i]),
               "wide/image/K.json": json.dumps((cap.k + CENTRE_ORIGIN).tolist()).encode(),
               "_wide/image/size": json.dumps([w, h]).encode()}
      for sensor, (s, k) in sensors.items():
        hw = (int(round(h * s)), int(round(w * s)))
        files[f"{sensor}.png"] = _png(_mm(cap.render(i, k, hw).depth))
        files[f"{sensor}/K.json"] = json.dumps((k + CENTRE_ORIGIN).tolist()).encode()
        files[f"_{sensor}/size"] = json.dumps([hw[1], hw[0]]).encode()
      files["gt/RT.json"] = json.dumps(cap.c2w[i].tolist()).encode()
      files["wide/T_gravity.json"] = json.dumps(cap.c2w[i][:3, :3].tolist()).encode()
      w2c = np.linalg.inv(cap.c2w[i])
      seen = []
      for oid in np.unique(cap.instance[i]):
        if oid == 0:
          continue
        o = cap.object(int(oid))
        b = box_in(w2c, o.box)
        seen.append({"id": ca1m_object_key(o.object_id), "category": o.label, "position": b[:3].tolist(),
                     "scale": b[3:6].tolist(), "R": geometry.quat_to_mat(b[6:10]).tolist()})
      files["wide/instances.json"] = json.dumps(seen).encode()
      for field, data in files.items():
        data = edit.get((i, field), data)
        if data is not None:
          add(tf, f"{ts}.{field}", data)
    if not world:
      return path
    rows = [{"id": ca1m_object_key(o.object_id), "category": o.label, "position": o.box[:3].tolist(),
              "scale": o.box[3:6].tolist(), "R": geometry.quat_to_mat(o.box[6:10]).tolist()}
             for o in cap.objects]
    add(tf, "world.gt/instances.json", json.dumps(rows).encode())
  return path


# -------------------------------------------------------------------------------------------- Habitat

def write_habitat(cap: Capture, root: str, scene: str = "apartment_0", quat_order: str = "xyzw") -> str:
  """habitat-sim observations of the capture in root/<scene>/ (the layout of `ipjax.data.ingest.habitat`).

  The world is Habitat's Y-up frame (`Z_TO_Y_UP` @ ours), the sensor poses OpenGL cameras; colour RGBA
  PNG, depth float32 planar metres .npy, semantic uint32 .npy (instance ids), objects.json boxes in
  the Y-up world. Needs square pixels and a centred principal point (what hfov describes).
  """
  d = os.path.join(root, scene)
  h, w = cap.hw
  assert np.allclose([cap.k[1, 1], cap.k[0, 2], cap.k[1, 2]], [cap.k[0, 0], w / 2, h / 2], atol=1e-9)
  hfov = math.degrees(2 * math.atan(w / 2 / cap.k[0, 0]))
  frames = []
  for i, fid in enumerate(cap.frame_ids):
    name = f"{int(fid):06d}"
    gl = Z_TO_Y_UP @ cap.c2w[i] @ GL_FROM_CV
    q = geometry.mat_to_quat(gl[:3, :3])
    rot = {"rotation_xyzw": q.tolist()} if quat_order == "xyzw" else {"rotation_wxyz": [q[3], *q[:3]]}
    frames.append({"id": name, "position": gl[:3, 3].tolist(), **rot})
    rgba = np.concatenate([cap.rgb[i], np.full((h, w, 1), 255, np.uint8)], axis=-1)
    _write(os.path.join(d, "rgb", f"{name}.png"), _png(rgba))
    os.makedirs(os.path.join(d, "depth"), exist_ok=True)
    np.save(os.path.join(d, "depth", f"{name}.npy"), cap.depth[i].astype(np.float32))
    os.makedirs(os.path.join(d, "semantic"), exist_ok=True)
    np.save(os.path.join(d, "semantic", f"{name}.npy"), cap.instance[i].astype(np.uint32))
  _write(os.path.join(d, "habitat.json"),
         json.dumps({"hfov_deg": hfov, "width": w, "height": h, "frames": frames}))
  objects = [{"id": o.object_id, "label": o.label, "semantic_id": o.semantic_id,
              "box": box_in(Z_TO_Y_UP, o.box).tolist()} for o in cap.objects]
  _write(os.path.join(d, "objects.json"), json.dumps({"objects": objects}))
  return d


# ------------------------------------------------------------------------------------ NICE-SLAM Replica

REPLICA_DEPTH_SCALE = 6553.5


def write_replica(cap: Capture, root: str, scene: str = "room0", cam_params: bool = True) -> str:
  """NICE-SLAM's Replica layout: root/<scene>/results/frame%06d.jpg + depth%06d.png (value / 6553.5 =
  metres), root/<scene>/traj.txt (one row-major c2w per line, OpenCV axes) and root/cam_params.json."""
  d = os.path.join(root, scene)
  lines = []
  for i in range(len(cap)):
    _write(os.path.join(d, "results", f"frame{i:06d}.jpg"), _jpg(cap.rgb[i]))
    depth = np.round(cap.depth[i].astype(np.float64) * REPLICA_DEPTH_SCALE).astype(np.uint16)
    _write(os.path.join(d, "results", f"depth{i:06d}.png"), _png(depth))
    lines.append(" ".join(f"{v:.17g}" for v in cap.c2w[i].ravel()))
  _write(os.path.join(d, "traj.txt"), "\n".join(lines) + "\n")
  if cam_params:
    h, w = cap.hw
    k = cap.k + CENTRE_ORIGIN
    _write(os.path.join(root, "cam_params.json"), json.dumps(
        {"camera": {"w": w, "h": h, "fx": k[0, 0], "fy": k[1, 1], "cx": k[0, 2], "cy": k[1, 2],
                    "scale": REPLICA_DEPTH_SCALE}}))
  return d


# ----------------------------------------------------------------------------------------- Nerfstudio

def write_nerfstudio(cap: Capture, root: str, per_frame_intrinsics: bool = False, depth: bool = True,
                     depth_scale: float = 1e-3, objects: bool = True, instances: bool = True) -> str:
  """A Nerfstudio transforms.json folder in root/: images/, depth/ (uint16 PNG, value * depth_scale =
  metres, at half the image size), instance/ (uint16 PNG, our `instance_file_path` extension) and
  objects.json (labels and world boxes). Returns root."""
  h, w = cap.hw
  intr = {"fl_x": cap.k[0, 0], "fl_y": cap.k[1, 1], "cx": cap.k[0, 2], "cy": cap.k[1, 2], "w": w, "h": h}
  frames = []
  for i, fid in enumerate(cap.frame_ids):
    frame = {"file_path": f"images/frame_{i:05d}.png",
             "transform_matrix": (cap.c2w[i] @ GL_FROM_CV).tolist()}
    _write(os.path.join(root, frame["file_path"]), _png(cap.rgb[i]))
    if depth:
      dd = cap.render(i, scaled_k(cap.k, 0.5), (h // 2, w // 2)).depth
      frame["depth_file_path"] = f"depth/frame_{i:05d}.png"
      _write(os.path.join(root, frame["depth_file_path"]),
             _png(np.round(dd.astype(np.float64) / depth_scale).astype(np.uint16)))
    if instances:
      frame["instance_file_path"] = f"instance/frame_{i:05d}.png"
      _write(os.path.join(root, frame["instance_file_path"]), _png(cap.instance[i].astype(np.uint16)))
    if per_frame_intrinsics:
      frame.update(intr)
    frames.append(frame)
  meta = {"camera_model": "OPENCV", "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
  if not per_frame_intrinsics:
    meta.update(intr)
  _write(os.path.join(root, "transforms.json"), json.dumps(meta, indent=1))
  if objects:
    objs = [{"id": o.object_id, "label": o.label, "box": o.box.tolist()} for o in cap.objects]
    _write(os.path.join(root, "objects.json"), json.dumps({"objects": objs}))
  return root
