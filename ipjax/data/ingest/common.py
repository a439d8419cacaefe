"""What the format adapters share: decoding with errors that name the frame, pose checks, pixel and
camera conventions, the `objects.json` file a user's capture may carry.

Pixel origin. `ipjax.data.schema` counts pixel coordinates from the top-left corner of the top-left
pixel (its centre is (0.5, 0.5)). Calibrations in the OpenCV convention (ScanNet, CA-1M's ARKit
intrinsics, NICE-SLAM's Replica renders, whose cx = 599.5 is the centre of a 1200 pixel row) count from
that pixel's centre, so `centre_to_corner` adds half a pixel to their principal point.
"""

from __future__ import annotations

import json
import os
from typing import Any

import cv2
import numpy as np

from ipjax import geometry
from ipjax.data.ingest.scan import ScanError, ScanObject

# Right-multiplying an OpenGL camera-to-world (x right, y up, looking down -z) by this gives the OpenCV
# one (x right, y down, z forward): the camera's y and z axes flip, its centre stays.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
ROTATION_TOL = 1e-4  # as Sample.validate


def pose_problem(c2w: np.ndarray) -> str | None:
  """Why a camera-to-world [4, 4] is unusable (non-finite, bad last row, not a rotation), or None."""
  c2w = np.asarray(c2w, np.float64)
  if c2w.shape != (4, 4):
    return f"pose has shape {list(c2w.shape)}, not [4, 4]"
  if not np.all(np.isfinite(c2w)):
    return "pose has non-finite values"
  if not np.allclose(c2w[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
    return "pose's last row is not [0, 0, 0, 1]"
  rot = c2w[:3, :3]
  err = float(np.abs(rot @ rot.T - np.eye(3)).max())
  if err > ROTATION_TOL or np.linalg.det(rot) < 0:
    return f"pose's rotation is not orthonormal with det +1 (error {err:.2g})"
  return None


def centre_to_corner(k: np.ndarray) -> np.ndarray:
  """Intrinsics [3, 3] from the pixel-centre origin (OpenCV calibration) to ours (module docstring)."""
  k = np.array(k, np.float64)
  k[0, 2] += 0.5
  k[1, 2] += 0.5
  return k


def scale_intrinsics(k: np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]) -> np.ndarray:
  """The camera's intrinsics for its image resized from `from_hw` to `to_hw` (corner origin)."""
  k = np.array(k, np.float64)
  k[0] *= to_hw[1] / from_hw[1]
  k[1] *= to_hw[0] / from_hw[0]
  k[2] = [0.0, 0.0, 1.0]
  return k


def check_intrinsics(k: np.ndarray, what: str, scan_id: str) -> np.ndarray:
  """A finite pinhole matrix [3, 3] with positive focal lengths, or ScanError."""
  k = np.asarray(k, np.float64)
  if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0 \
      or not np.allclose(k[2], [0, 0, 1]) or k[1, 0] != 0:
    raise ScanError(scan_id, f"{what}: not a pinhole intrinsics matrix: {k.tolist()}")
  return k


def nearest_resize(mask: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  """Nearest-neighbour resize of an id mask [h, w] to hw, sampling at pixel centres; keeps the dtype.

  Output pixel (i, j) takes the input pixel whose area holds its centre ((i + 0.5) * h / H), so ids are
  never blended and an integer up/downscale is exact.
  """
  h, w = mask.shape[:2]
  if (h, w) == tuple(hw):
    return mask
  rows = np.minimum(((np.arange(hw[0]) + 0.5) * h / hw[0]).astype(np.int64), h - 1)
  cols = np.minimum(((np.arange(hw[1]) + 0.5) * w / hw[1]).astype(np.int64), w - 1)
  return mask[rows[:, None], cols[None, :]]


def decode_image(data: bytes, scan_id: str, frame_id: str, what: str, colour: bool) -> np.ndarray:
  """PNG / JPEG bytes -> uint8 RGB [H, W, 3] (colour; alpha dropped) or the raw single-channel array."""
  buf = np.frombuffer(data, np.uint8)
  img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
  if img is None:
    raise ScanError(scan_id, f"{what}: cannot decode the image ({len(data)} bytes)", frame_id)
  if colour:
    if img.ndim == 2:
      img = np.repeat(img[..., None], 3, axis=-1)
    elif img.shape[-1] == 4:
      img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
      img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.dtype == np.uint16:  # 16-bit colour PNGs exist (some capture apps)
      img = (img >> 8).astype(np.uint8)
    return img
  if img.ndim == 3:
    raise ScanError(scan_id, f"{what}: expected a single-channel image, got {img.shape[-1]} channels",
                    frame_id)
  return img


def read_file(path: str, scan_id: str, frame_id: str | None, what: str) -> bytes:
  try:
    with open(path, "rb") as f:
      return f.read()
  except OSError as e:
    raise ScanError(scan_id, f"{what}: cannot read {path} ({e.strerror or e})", frame_id) from None


def read_image(path: str, scan_id: str, frame_id: str, what: str, colour: bool) -> np.ndarray:
  return decode_image(read_file(path, scan_id, frame_id, what), scan_id, frame_id, what, colour)


def depth_metres(raw: np.ndarray, metres_per_unit: float, scan_id: str, frame_id: str,
                 what: str) -> np.ndarray:
  """A stored depth map (integer units or float) -> float32 planar metres, 0 where unknown or non-finite."""
  if raw.ndim != 2:
    raise ScanError(scan_id, f"{what}: expected a 2D depth map, got shape {list(raw.shape)}", frame_id)
  d = raw.astype(np.float64) * metres_per_unit
  d[~np.isfinite(d) | (d < 0)] = 0.0
  return d.astype(np.float32)


def check_size(arr: np.ndarray, hw: tuple[int, int], scan_id: str, frame_id: str, what: str) -> None:
  if tuple(arr.shape[:2]) != tuple(hw):
    raise ScanError(scan_id, f"{what} is {arr.shape[1]}x{arr.shape[0]}, expected {hw[1]}x{hw[0]} (W x H)",
                    frame_id)


def box_from_rotation(centre, size, rot, scan_id: str, what: str) -> np.ndarray:
  """target_box [10] from a centre [3], full sizes [3] and a box-to-world matrix [3, 3].

  A reflection (det -1, which some annotation tools write) describes the same box: one axis is negated.
  """
  c, s, r = (np.asarray(x, np.float64) for x in (centre, size, rot))
  if c.shape != (3,) or s.shape != (3,) or r.shape != (3, 3) or not (
      np.all(np.isfinite(c)) and np.all(np.isfinite(s)) and np.all(np.isfinite(r))) or np.any(s <= 0):
    raise ScanError(scan_id, f"{what}: bad box (centre {c.tolist()}, size {s.tolist()})")
  if np.abs(r @ r.T - np.eye(3)).max() > 1e-3:
    raise ScanError(scan_id, f"{what}: box rotation is not orthonormal")
  if np.linalg.det(r) < 0:
    r = r * np.array([1.0, 1.0, -1.0])
  return np.concatenate([c, s, geometry.mat_to_quat(r)])


def transform_box(transform: np.ndarray, box: np.ndarray) -> np.ndarray:
  """A target_box [10] moved by a rigid transform [4, 4] (a change of world frame)."""
  t = np.asarray(transform, np.float64)
  rot = t[:3, :3] @ geometry.quat_to_mat(box[6:10])
  return np.concatenate([t[:3, :3] @ box[:3] + t[:3, 3], box[3:6], geometry.mat_to_quat(rot)])


_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def parse_up(value, dataset: str) -> np.ndarray:
  """An `up` option ("x", "y", "z", "-x", "-y", "-z") -> the unit vector [3]."""
  v = str(value).strip().lower()
  if v.lstrip("+-") not in _AXES:
    raise ValueError(f"{dataset}: up must be one of x, y, z, -x, -y, -z, got {value!r}")
  return (-1.0 if v.startswith("-") else 1.0) * np.array(_AXES[v.lstrip("+-")])


def check_options(dataset: str, options: dict[str, Any], allowed: dict[str, Any]) -> dict[str, Any]:
  """`allowed` (name -> default) updated by `options`; an unknown name is a one-line ValueError."""
  unknown = sorted(set(options) - set(allowed))
  if unknown:
    known = ", ".join(sorted(allowed))
    raise ValueError(f"{dataset}: unknown option(s) {', '.join(unknown)} (known: {known})")
  return {**allowed, **options}


def load_objects_json(path: str, scan_id: str, transform: np.ndarray | None = None) -> list[ScanObject]:
  """An `objects.json` next to a capture: {"objects": [{"id": int > 0, "label": str, "box": [10] or null,
  "semantic_id": int (optional)}]}, boxes in `target_box` format in the capture's world (optionally
  moved by `transform`). Missing file: no objects."""
  if not os.path.exists(path):
    return []
  try:
    with open(path) as f:
      rows = json.load(f)["objects"]
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise ScanError(scan_id, f"{path}: not an objects file ({e})") from None
  out, seen = [], set()
  for n, row in enumerate(rows):
    try:
      oid, label = row["id"], row["label"]
    except (KeyError, TypeError):
      raise ScanError(scan_id, f"{path}: object {n} needs an 'id' and a 'label'") from None
    if isinstance(oid, bool) or not isinstance(oid, int) or not 0 < oid <= 65535 or oid in seen:
      raise ScanError(scan_id, f"{path}: object {n}: id {oid!r} must be a unique int in [1, 65535]")
    if not isinstance(label, str) or not label.strip():
      raise ScanError(scan_id, f"{path}: object {oid}: label must be a non-empty string")
    seen.add(oid)
    box = row.get("box")
    if box is not None:
      box = np.asarray(box, np.float64)
      if box.shape != (10,) or not np.all(np.isfinite(box)) or np.any(box[3:6] <= 0) \
          or abs(np.linalg.norm(box[6:]) - 1) > 1e-4:
        raise ScanError(scan_id, f"{path}: object {oid}: box must be 10 numbers [cx, cy, cz, sx, sy, sz, "
                                 "qx, qy, qz, qw] with positive sizes and a unit quaternion")
      if transform is not None:
        box = transform_box(transform, box)
    sem = row.get("semantic_id")
    out.append(ScanObject(object_id=oid, label=label.strip(), box=box,
                          semantic_id=None if sem is None else int(sem)))
  return out


def scan_folders(src: str, marker: str, what: str) -> list[str]:
  """The scans of a folder-per-scan format: SRC's own name when SRC holds `marker` (one scan), else the
  names of its sub-folders that do."""
  if os.path.exists(os.path.join(src, marker)):
    return [os.path.basename(os.path.normpath(src))]
  if not os.path.isdir(src):
    raise ValueError(f"{src}: not a folder")
  out = sorted(n for n in os.listdir(src) if os.path.exists(os.path.join(src, n, marker)))
  if not out:
    raise ValueError(f"{src}: no {what} (expected {src}/{marker} or {src}/<scan>/{marker})")
  return out


def scan_folder(src: str, scan_id: str, marker: str) -> str:
  """The folder of scan `scan_id` (`scan_folders` named it): SRC itself or SRC/<scan_id>."""
  if os.path.basename(os.path.normpath(src)) == scan_id and os.path.exists(os.path.join(src, marker)):
    return src
  return os.path.join(src, scan_id)


def frame_step(opt: dict, dataset: str) -> int:
  """The `frame_step` option (keep every n-th frame), checked."""
  step = int(opt["frame_step"])
  if step < 1:
    raise ValueError(f"{dataset}: frame_step must be >= 1")
  return step
