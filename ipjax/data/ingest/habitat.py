"""Rendered indoor scenes: habitat-sim observations (HSSD, Replica) and NICE-SLAM's Replica renders.

## `habitat`: observations saved from habitat-sim

habitat-sim has no on-disk format of its own, so this is the layout to write while rendering (one
folder per scene, SRC/<scene>/ or SRC itself):

    habitat.json          {"hfov_deg": 90, "width": W, "height": H, "frames": [
                             {"id": "000000", "position": [x, y, z], "rotation_xyzw": [x, y, z, w]}, ...]}
    rgb/<id>.png          the COLOR sensor's RGBA (alpha dropped; RGB PNG / JPEG also read)
    depth/<id>.npy        the DEPTH sensor's float32 [H, W]: planar z-depth in metres, 0 = no geometry
    semantic/<id>.npy     the SEMANTIC sensor's uint32 [H, W] ids (optional)
    objects.json          optional: {"objects": [{"id", "label", "box", "semantic_id"}]}, Y-up world boxes

`position` / `rotation_*` are the colour sensor's world state, `agent.get_state().sensor_states["color"]`
(not the agent body's, which lacks the sensor's height offset). numpy-quaternion's
`quaternion.as_float_array(q)` is W-first and habitat's `quat_to_coeffs(q)` is XYZW: write
`"rotation_wxyz"` or `"rotation_xyzw"` accordingly, exactly one of the two per frame.
Conventions handled:
- The world stays Habitat's: Y up (`Scan.up` = +y), metres. The camera is OpenGL (x right, y up,
  looking down -z); c2w_cv = c2w_gl @ diag(1, -1, -1, 1).
- Intrinsics from the horizontal FoV: fx = fy = (W / 2) / tan(hfov / 2), principal point at the image
  centre (W / 2, H / 2) in our corner-origin pixels (habitat's symmetric frustum).
- `ids`: "instance" (default) when the semantic ids are per object (Replica, or HSSD with instance ids
  assigned) -> `Frame.instance`; "category" when they are category ids (HSSD's semantic lexicon)
  -> `Frame.semantic`. Ids above 65535 do not fit our 16-bit masks and fail the frame.

## `replica`: NICE-SLAM's pre-rendered Replica (Replica.zip of cvg/nice-slam)

    SRC/cam_params.json                  {"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}} (optional)
    SRC/<scene>/traj.txt                 one row-major 4 x 4 camera-to-world per line (OpenCV axes)
    SRC/<scene>/results/frame%06d.jpg    colour, 1200 x 680
    SRC/<scene>/results/depth%06d.png    uint16, value / scale = metres (scale 6553.5)

Without cam_params.json (or the width / height / fx / fy / cx / cy / depth_scale options) the intrinsics
are NICE-SLAM's: 1200 x 680, fx = fy = 600, cx = 599.5, cy = 339.5, scale 6553.5. The file's cx = 599.5
is the centre of a 1200-pixel row counted from the first pixel's centre; it becomes 600 in our corner
origin. traj.txt is already in OpenCV axes (NICE-SLAM's own loader flips y and z to get its OpenGL
poses); the world is the Replica mesh's, z up (`up` option to override).
"""

from __future__ import annotations

import json
import math
import os

import numpy as np

from ipjax import geometry
from ipjax.data.ingest import common
from ipjax.data.ingest.scan import Frame, Scan, ScanError
from ipjax.data.schema import MAX_LABEL

DATASET = "habitat"
DESCRIPTION = "habitat-sim renders (HSSD, Replica): habitat.json + rgb/ depth/ semantic/ per scene"
OPTIONS = {
    "ids": ("instance", "what the semantic sensor's ids are: instance (per object) or category"),
    "frame_step": (1, "keep every n-th frame"),
}
REPLICA_DATASET = "replica"
REPLICA_DESCRIPTION = "NICE-SLAM's Replica renders: <scene>/traj.txt + results/frame*.jpg, depth*.png"
REPLICA_CAMERA = {"width": 1200, "height": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5,
                  "depth_scale": 6553.5}
REPLICA_OPTIONS = {
    **{k: (None, f"camera {k} (default: cam_params.json, else NICE-SLAM's {v})")
       for k, v in REPLICA_CAMERA.items()},
    "up": ("z", "the world's up axis: x, y, z, -x, -y or -z"),
    "frame_step": (1, "keep every n-th frame"),
}


# -------------------------------------------------------------------------------------------- habitat

def list_scans(src: str) -> list[str]:
  """Scene folders under SRC holding a habitat.json (or SRC itself)."""
  return common.scan_folders(src, "habitat.json", "habitat scenes")


def hfov_intrinsics(hfov_deg: float, hw: tuple[int, int]) -> np.ndarray:
  """habitat-sim's pinhole camera: fx = fy = (W / 2) / tan(hfov / 2), principal point at the centre."""
  h, w = hw
  f = (w / 2) / math.tan(math.radians(hfov_deg) / 2)
  return geometry.intrinsics_matrix(f, f, w / 2, h / 2)


def _habitat_pose(row: dict) -> tuple[np.ndarray | None, str | None]:
  """(OpenCV c2w, None) of a frame row, or (None, why not)."""
  has = [k for k in ("rotation_xyzw", "rotation_wxyz") if k in row]
  if len(has) != 1 or "position" not in row:
    return None, "needs a position and exactly one of rotation_xyzw / rotation_wxyz"
  try:
    q = np.asarray(row[has[0]], np.float64)
    p = np.asarray(row["position"], np.float64)
  except (TypeError, ValueError):
    return None, "position / rotation are not numbers"
  if q.shape != (4,) or p.shape != (3,):
    return None, "position must have 3 numbers and the rotation 4"
  if not (np.all(np.isfinite(q)) and np.all(np.isfinite(p))):
    return None, "pose has non-finite values"
  if abs(np.linalg.norm(q) - 1) > 1e-3:
    return None, f"rotation quaternion has norm {np.linalg.norm(q):.4g}, not 1"
  if has[0] == "rotation_wxyz":
    q = np.array([q[1], q[2], q[3], q[0]])
  gl = np.eye(4)
  gl[:3, :3] = geometry.quat_to_mat(q)
  gl[:3, 3] = p
  return gl @ common.GL_TO_CV, None


def open_scan(src: str, scan_id: str, **options) -> Scan:
  """One habitat render folder as a `Scan` (module docstring). Options: `OPTIONS`."""
  opt = common.check_options(DATASET, options, {k: v[0] for k, v in OPTIONS.items()})
  if opt["ids"] not in ("instance", "category"):
    raise ValueError(f"{DATASET}: ids must be instance or category, got {opt['ids']!r}")
  step = common.frame_step(opt, DATASET)
  d = common.scan_folder(src, scan_id, "habitat.json")
  try:
    with open(os.path.join(d, "habitat.json")) as f:
      spec = json.load(f)
    hw = (int(spec["height"]), int(spec["width"]))
    hfov = float(spec["hfov_deg"])
    rows = list(spec["frames"])
  except OSError as e:
    raise ScanError(scan_id, f"cannot read {d}/habitat.json ({e.strerror or e})") from None
  except (ValueError, KeyError, TypeError) as e:
    raise ScanError(scan_id, f"habitat.json needs width, height, hfov_deg and frames ({e})") from None
  if not 0 < hfov < 180 or min(hw) < 1:
    raise ScanError(scan_id, f"habitat.json: hfov_deg {hfov} / size {hw[1]}x{hw[0]} out of range")
  k = hfov_intrinsics(hfov, hw)

  frame_ids, poses, skipped = [], [], []
  for n, row in enumerate(rows[::step]):
    fid = str(row.get("id", n * step)) if isinstance(row, dict) else str(n * step)
    c2w, problem = _habitat_pose(row) if isinstance(row, dict) else (None, "frame entry is not an object")
    problem = problem or common.pose_problem(c2w)
    if problem:
      skipped.append((fid, problem))
      continue
    frame_ids.append(fid)
    poses.append(c2w)
  poses_arr = np.stack(poses) if poses else np.zeros((0, 4, 4))

  def find(folder: str, fid: str, exts: tuple[str, ...]) -> str:
    for ext in exts:
      path = os.path.join(d, folder, fid + ext)
      if os.path.exists(path):
        return path
    raise ScanError(scan_id, f"no {folder}/{fid}{exts[0]}", fid)

  def npy(path: str, fid: str, what: str) -> np.ndarray:
    try:
      return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
      raise ScanError(scan_id, f"{what}: cannot read {path} ({e})", fid) from None

  def load(n: int) -> Frame:
    fid = frame_ids[n]
    image = common.read_image(find("rgb", fid, (".png", ".jpg")), scan_id, fid, "rgb", colour=True)
    common.check_size(image, hw, scan_id, fid, "rgb")
    raw = npy(find("depth", fid, (".npy",)), fid, "depth")
    common.check_size(raw, hw, scan_id, fid, "depth")
    depth = common.depth_metres(raw, 1.0, scan_id, fid, "depth")
    instance = semantic = None
    sem_path = os.path.join(d, "semantic", fid + ".npy")
    if os.path.exists(sem_path):
      ids = npy(sem_path, fid, "semantic")
      common.check_size(ids, hw, scan_id, fid, "semantic")
      if ids.ndim != 2 or not np.issubdtype(ids.dtype, np.integer):
        raise ScanError(scan_id, f"semantic: expected integer ids [H, W], got {ids.dtype} {list(ids.shape)}",
                        fid)
      if ids.size and int(ids.max()) > MAX_LABEL:
        raise ScanError(scan_id, f"semantic: id {int(ids.max())} does not fit 16-bit masks (max {MAX_LABEL})",
                        fid)
      ids = ids.astype(np.int32)
      instance, semantic = (ids, None) if opt["ids"] == "instance" else (None, ids)
    return Frame(frame_id=fid, image=image, cam_to_world=poses_arr[n], intrinsics=k, depth=depth,
                 depth_intrinsics=k, instance=instance, semantic=semantic)

  return Scan(scan_id=scan_id, dataset=DATASET, frame_ids=frame_ids, poses=poses_arr, load=load,
              objects=common.load_objects_json(os.path.join(d, "objects.json"), scan_id),
              up=np.array([0.0, 1.0, 0.0]), skipped=skipped,
              meta={"source": os.path.abspath(d), "hfov_deg": hfov, "ids": opt["ids"]})


# --------------------------------------------------------------------------------- NICE-SLAM Replica

def list_replica_scans(src: str) -> list[str]:
  """Scene folders under SRC holding a traj.txt (or SRC itself)."""
  return common.scan_folders(src, "traj.txt", "NICE-SLAM Replica scenes")


def _replica_camera(src: str, d: str, opt: dict, scan_id: str) -> dict:
  cam = dict(REPLICA_CAMERA)
  for path in (os.path.join(d, "cam_params.json"), os.path.join(os.path.dirname(os.path.normpath(d)),
                                                                 "cam_params.json")):
    if os.path.exists(path):
      try:
        with open(path) as f:
          c = json.load(f)["camera"]
        cam.update(width=int(c["w"]), height=int(c["h"]), fx=float(c["fx"]), fy=float(c["fy"]),
                   cx=float(c["cx"]), cy=float(c["cy"]),
                   depth_scale=float(c.get("scale", cam["depth_scale"])))
      except (OSError, ValueError, KeyError, TypeError) as e:
        raise ScanError(scan_id, f"{path}: not a NICE-SLAM cam_params.json ({e})") from None
      break
  cam.update({k: v for k, v in opt.items() if k in REPLICA_CAMERA and v is not None})
  return cam


def open_replica_scan(src: str, scan_id: str, **options) -> Scan:
  """One NICE-SLAM Replica scene as a `Scan` (module docstring). Options: `REPLICA_OPTIONS`."""
  opt = common.check_options(REPLICA_DATASET, options, {k: v[0] for k, v in REPLICA_OPTIONS.items()})
  up = common.parse_up(opt["up"], REPLICA_DATASET)
  step = common.frame_step(opt, REPLICA_DATASET)
  d = common.scan_folder(src, scan_id, "traj.txt")
  cam = _replica_camera(src, d, opt, scan_id)
  hw = (int(cam["height"]), int(cam["width"]))
  k = common.check_intrinsics(common.centre_to_corner(
      geometry.intrinsics_matrix(float(cam["fx"]), float(cam["fy"]), float(cam["cx"]), float(cam["cy"]))),
      "camera", scan_id)
  scale = float(cam["depth_scale"])
  if not scale > 0:
    raise ScanError(scan_id, f"depth scale must be positive, got {scale}")
  try:
    with open(os.path.join(d, "traj.txt")) as f:
      lines = [ln for ln in f.read().splitlines() if ln.strip()]
  except OSError as e:
    raise ScanError(scan_id, f"cannot read {d}/traj.txt ({e.strerror or e})") from None

  frame_ids, poses, skipped = [], [], []
  for i in range(0, len(lines), step):
    fid = f"{i:06d}"
    try:
      vals = np.array([float(v) for v in lines[i].split()], np.float64)
    except ValueError:
      skipped.append((fid, "traj.txt line is not numbers"))
      continue
    problem = f"traj.txt line holds {vals.size} numbers, not 16" if vals.size != 16 else \
        common.pose_problem(vals.reshape(4, 4))
    if problem:
      skipped.append((fid, problem))
      continue
    frame_ids.append(fid)
    poses.append(vals.reshape(4, 4))
  poses_arr = np.stack(poses) if poses else np.zeros((0, 4, 4))

  def load(n: int) -> Frame:
    fid = frame_ids[n]
    results = os.path.join(d, "results")
    image = common.read_image(os.path.join(results, f"frame{fid}.jpg"), scan_id, fid, "colour", colour=True)
    if image.shape[:2] != hw:
      raise ScanError(scan_id, f"colour is {image.shape[1]}x{image.shape[0]} but the camera is "
                               f"{hw[1]}x{hw[0]} "
                               "(write cam_params.json or pass width/height/fx/fy/cx/cy)", fid)
    raw = common.read_image(os.path.join(results, f"depth{fid}.png"), scan_id, fid, "depth", colour=False)
    common.check_size(raw, hw, scan_id, fid, "depth")
    depth = common.depth_metres(raw, 1.0 / scale, scan_id, fid, "depth")
    return Frame(frame_id=fid, image=image, cam_to_world=poses_arr[n], intrinsics=k, depth=depth,
                 depth_intrinsics=k)

  return Scan(scan_id=scan_id, dataset=REPLICA_DATASET, frame_ids=frame_ids, poses=poses_arr, load=load,
              up=up, skipped=skipped, meta={"source": os.path.abspath(d), "camera": cam})
