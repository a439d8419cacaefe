"""A user's own posed RGB(-D) capture as a Nerfstudio `transforms.json` folder.

This is what `ns-process-data` (from COLMAP, Record3D, Polycam, Metashape...) and phone-capture apps
write. SRC is the folder holding transforms.json (or a folder of such folders; the scan id is the
folder name):

    transforms.json   {"camera_model": "OPENCV" | "PINHOLE", "fl_x", "fl_y", "cx", "cy", "w", "h",
                       "k1", "k2", "k3", "k4", "p1", "p2" (optional, must be 0),
                       "frames": [{"file_path": "images/frame_00001.png",
                                   "transform_matrix": 4 x 4 camera-to-world (OpenGL camera),
                                   "depth_file_path": "depth/frame_00001.png"  (optional),
                                   "instance_file_path": "instance/frame_00001.png"  (optional, ours),
                                   any of fl_x ... h, k1 ... p2 to override the global ones}]}
    objects.json      optional: {"objects": [{"id": 3, "label": "red office chair",
                                              "box": [cx, cy, cz, sx, sy, sz, qx, qy, qz, qw] or null}]}

Conventions handled:
- `transform_matrix` is camera-to-world with Nerfstudio's OpenGL camera (x right, y up, looking down
  -z): c2w_cv = transform_matrix @ diag(1, -1, -1, 1). The world is the file's (any `applied_transform`
  is already in the matrices).
- Intrinsics are in pixels of the stored images with the corner origin (Nerfstudio casts rays through
  pixel index + 0.5), as ours. Per-frame values override the global ones.
- Distortion is refused with one line: undistorting resamples the images and changes the camera, so it
  belongs to the capture tool (`ns-process-data` undistorts for COLMAP; `cv2.undistort` otherwise) and
  the coefficients must then be 0. Fisheye and equirectangular camera models are refused likewise.
- Depth is optional: a 16-bit PNG (or .npy) times `depth_scale` metres per unit (default 1e-3, i.e.
  millimetres, as Nerfstudio's `depth_unit_scale_factor`), planar, 0 = unknown, at any resolution with
  the same field of view: its intrinsics are the colour ones scaled to its size.
- `instance_file_path` (our extension): a 16-bit PNG of object ids matching objects.json, 0 = none,
  nearest-resized to the image size. objects.json boxes are in the transforms.json world (`target_box`
  format of `ipjax.data.schema`: centre, full sizes, box-to-world XYZW quaternion).
- `up`: "auto" (default) takes the mean of the cameras' up directions (handheld captures are held
  roughly level); or an axis x, y, z, -x, -y, -z.
"""

from __future__ import annotations

import json
import os

import numpy as np

from ipjax import geometry
from ipjax.data.ingest import common
from ipjax.data.ingest.scan import Frame, Scan, ScanError

DATASET = "nerfstudio"
DESCRIPTION = "a Nerfstudio transforms.json folder (a user's own posed RGB-D capture)"
OPTIONS = {
    "depth_scale": (1e-3, "metres per stored depth unit (Nerfstudio's depth_unit_scale_factor)"),
    "up": ("auto", "the world's up: auto (mean camera up) or an axis x, y, z, -x, -y, -z"),
    "frame_step": (1, "keep every n-th frame"),
}
_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE")


def list_scans(src: str) -> list[str]:
  """SRC's name when it holds transforms.json, else its sub-folders that do."""
  return common.scan_folders(src, "transforms.json", "Nerfstudio captures")


def _up(value, poses: np.ndarray) -> np.ndarray:
  if str(value).strip().lower() != "auto":
    return common.parse_up(value, DATASET)
  if len(poses) == 0:
    return np.array([0.0, 0.0, 1.0])
  up = -poses[:, :3, 1].mean(axis=0)  # OpenCV camera y points down
  return up / max(float(np.linalg.norm(up)), 1e-12)


def open_scan(src: str, scan_id: str, **options) -> Scan:
  """One transforms.json capture as a `Scan` (module docstring). Options: `OPTIONS`."""
  opt = common.check_options(DATASET, options, {k: v[0] for k, v in OPTIONS.items()})
  depth_scale = float(opt["depth_scale"])
  step = int(opt["frame_step"])
  if not depth_scale > 0 or step < 1:
    raise ValueError(f"{DATASET}: depth_scale must be positive and frame_step >= 1")
  d = common.scan_folder(src, scan_id, "transforms.json")
  path = os.path.join(d, "transforms.json")
  try:
    with open(path) as f:
      spec = json.load(f)
    rows = list(spec["frames"])
  except OSError as e:
    raise ScanError(scan_id, f"cannot read {path} ({e.strerror or e})") from None
  except (ValueError, KeyError, TypeError) as e:
    raise ScanError(scan_id, f"{path}: not a Nerfstudio transforms.json ({e})") from None
  model = spec.get("camera_model", "OPENCV")
  if model not in _PINHOLE_MODELS:
    raise ScanError(scan_id, f"camera_model {model} is not a pinhole camera; reproject the images to a "
                             f"pinhole camera first (supported: {', '.join(_PINHOLE_MODELS)})")

  stems = [os.path.splitext(os.path.basename(str(r.get("file_path", ""))))[0] if isinstance(r, dict) else ""
           for r in rows]
  unique = len(set(stems)) == len(stems) and all(stems)
  frame_ids, poses, ks, entries, skipped = [], [], [], [], []
  for n in range(0, len(rows), step):
    row = rows[n]
    fid = stems[n] if unique else f"{n:05d}"
    if not isinstance(row, dict) or "file_path" not in row:
      skipped.append((fid, "frame has no file_path"))
      continue
    cam = {**{k: spec[k] for k in _INTRINSICS + _DISTORTION if k in spec},
           **{k: row[k] for k in _INTRINSICS + _DISTORTION if k in row}}
    bad = [f"{k}={cam[k]}" for k in _DISTORTION if float(cam.get(k, 0.0) or 0.0) != 0.0]
    if bad:
      raise ScanError(scan_id, f"lens distortion ({', '.join(bad)}) is not supported: undistort the images "
                               "(ns-process-data or cv2.undistort) and set the coefficients to 0")
    missing = [k for k in _INTRINSICS if k not in cam]
    if missing:
      skipped.append((fid, f"no intrinsics {', '.join(missing)} (globally or in the frame)"))
      continue
    try:
      fl_x, fl_y, cx, cy = (float(cam[key]) for key in ("fl_x", "fl_y", "cx", "cy"))
      k = geometry.intrinsics_matrix(fl_x, fl_y, cx, cy)
      k = common.check_intrinsics(k, "intrinsics", scan_id)
      hw = (int(cam["h"]), int(cam["w"]))
      m = np.asarray(row.get("transform_matrix"), np.float64)
    except (ScanError, TypeError, ValueError) as e:
      skipped.append((fid, f"bad intrinsics or transform_matrix ({e})"))
      continue
    if m.shape == (3, 4):
      m = np.concatenate([m, [[0.0, 0.0, 0.0, 1.0]]])
    problem = common.pose_problem(m) if m.shape == (4, 4) else f"transform_matrix has shape {list(m.shape)}"
    if problem:
      skipped.append((fid, problem))
      continue
    frame_ids.append(fid)
    poses.append(m @ common.GL_TO_CV)
    ks.append((k, hw))
    entries.append(row)
  poses_arr = np.stack(poses) if poses else np.zeros((0, 4, 4))
  up = _up(opt["up"], poses_arr)

  def ids_or_depth(rel: str, fid: str, what: str) -> np.ndarray:
    p = os.path.join(d, rel)
    if p.endswith(".npy"):
      try:
        return np.load(p, allow_pickle=False)
      except (OSError, ValueError) as e:
        raise ScanError(scan_id, f"{what}: cannot read {p} ({e})", fid) from None
    return common.read_image(p, scan_id, fid, what, colour=False)

  def load(n: int) -> Frame:
    fid, row = frame_ids[n], entries[n]
    k, hw = ks[n]
    image = common.read_image(os.path.join(d, row["file_path"]), scan_id, fid, "image", colour=True)
    common.check_size(image, hw, scan_id, fid, "image")
    depth = k_depth = instance = None
    if row.get("depth_file_path"):
      raw = ids_or_depth(row["depth_file_path"], fid, "depth")
      depth = common.depth_metres(raw, depth_scale, scan_id, fid, "depth")
      dh, dw = depth.shape
      if abs(dw / dh - hw[1] / hw[0]) > 0.02 * hw[1] / hw[0]:
        raise ScanError(scan_id, f"depth is {dw}x{dh}, not the image's {hw[1]}x{hw[0]} aspect", fid)
      k_depth = common.scale_intrinsics(k, hw, depth.shape)
    if row.get("instance_file_path"):
      ids = ids_or_depth(row["instance_file_path"], fid, "instance")
      if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
        raise ScanError(scan_id, f"instance: expected integer ids [H, W], got {ids.dtype} {list(ids.shape)}",
                        fid)
      instance = common.nearest_resize(ids, hw).astype(np.int32)
    return Frame(frame_id=fid, image=image, cam_to_world=poses_arr[n], intrinsics=k, depth=depth,
                 depth_intrinsics=k_depth, instance=instance)

  return Scan(scan_id=scan_id, dataset=DATASET, frame_ids=frame_ids, poses=poses_arr, load=load,
              objects=common.load_objects_json(os.path.join(d, "objects.json"), scan_id), up=up,
              skipped=skipped, meta={"source": os.path.abspath(d), "camera_model": model,
                                     "depth_scale": depth_scale})
