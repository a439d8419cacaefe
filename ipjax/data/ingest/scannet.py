"""ScanNet v2 scans, as the SensReader exporter writes a `.sens` out, with the scan's annotation files.

Layout of one scan (SRC/<scene>/, or SRC itself):

    color/<i>.jpg                     RGB, 1296 x 968 (or the size SensReader's image_size gave)
    depth/<i>.png                     uint16 millimetres, 640 x 480, 0 = no depth
    pose/<i>.txt                      4 x 4 camera-to-world, OpenCV camera axes, metres, scan frame
    intrinsic/intrinsic_color.txt     4 x 4 (its 3 x 3 block: the colour camera at colorWidth x colorHeight)
    intrinsic/intrinsic_depth.txt     4 x 4 (the depth camera at depthWidth x depthHeight)
    <scene>.txt                       "key = value" lines: axisAlignment (16 numbers, row-major), sizes
    <scene>_2d-instance-filt.zip      instance-filt/<i>.png, 8-bit, aggregation objectId + 1 (0 = none)
    <scene>_2d-label-filt.zip         label-filt/<i>.png, 16-bit ScanNet label ids
    <scene>.aggregation.json          segGroups: objectId, label (+ the segs JSON it refers to)

Frame indices are not zero-padded; frames are ordered numerically. Conventions handled:
- `axisAlignment` is applied by default (`align=True`): poses become A @ c2w, the aligned, z-up room
  frame of ScanNet's benchmarks (the raw scan frame is z-up too, but turned and shifted about z).
- Colour and depth keep their own intrinsics. The files' principal points count from the top-left
  pixel's centre and are moved to our corner origin. When the colour images were exported at another
  size than colorWidth x colorHeight, the colour intrinsics are scaled per axis to the stored size
  (SensReader's image_size resize changes the aspect ratio, 1296 x 968 -> 640 x 480). Depth must be at
  depthWidth x depthHeight.
- Instance and label masks are ScanNet's at 1296 x 968; they are nearest-resized to the stored colour
  size. Instance ids in the masks are objectId + 1, and so are the `ScanObject.object_id`s.
- Poses that are -inf / NaN (ScanNet issue #9, e.g. scene0711_00) or not rotations are dropped and
  listed in `Scan.skipped`.
- No boxes: ScanNet's objects are mesh segments; the pipeline fits boxes from the fused instance points.
"""

from __future__ import annotations

import json
import os
import re
import zipfile

import numpy as np

from ipjax.data.ingest import common
from ipjax.data.ingest.scan import Frame, Scan, ScanError, ScanObject

DATASET = "scannet"
DESCRIPTION = "ScanNet v2 scans as SensReader exports them (color/ depth/ pose/ intrinsic/, label zips)"
OPTIONS = {
    "align": (True, "apply the scan's axisAlignment so the world is the aligned z-up room frame"),
    "masks": ("filt", "which 2D label zips to read: filt (_2d-*-filt.zip), raw (_2d-*.zip) or none"),
    "frame_step": (1, "keep every n-th frame (ScanNet runs at 30 fps)"),
}
DEPTH_UNIT = 1e-3  # millimetres


def list_scans(src: str) -> list[str]:
  """Scene names under SRC (each a folder with pose/ from the SensReader export), or SRC's own name."""
  return common.scan_folders(src, "pose", "ScanNet scans from the SensReader export")


def _read_meta(path: str) -> dict[str, str]:
  meta = {}
  if os.path.exists(path):
    with open(path) as f:
      for line in f:
        if "=" in line:
          key, value = line.split("=", 1)
          meta[key.strip()] = value.strip()
  return meta


def _read_matrix(path: str, scan_id: str, what: str) -> np.ndarray:
  try:
    m = np.loadtxt(path, dtype=np.float64)
  except (OSError, ValueError) as e:
    raise ScanError(scan_id, f"{what}: cannot read {path} ({e})") from None
  if m.shape != (4, 4):
    raise ScanError(scan_id, f"{what}: {path} holds {m.size} numbers, not a 4 x 4 matrix")
  return m


def _frame_index(name: str) -> int | None:
  stem, _ = os.path.splitext(name)
  return int(stem) if stem.isdigit() else None


class _Zip:
  """A label zip read member by member without unpacking; reopened in each process (fork-safe)."""

  def __init__(self, path: str, folder: str):
    self.path, self.folder = path, folder
    with zipfile.ZipFile(path) as z:
      self.members = {}
      for name in z.namelist():
        m = re.fullmatch(rf"(?:.*/)?{re.escape(folder)}/(\d+)\.png", name)
        if m:
          self.members[str(int(m.group(1)))] = name
    self._zip, self._pid = None, None

  def read(self, frame_id: str, scan_id: str) -> bytes | None:
    name = self.members.get(frame_id)
    if name is None:
      return None
    if self._pid != os.getpid():
      self._zip, self._pid = zipfile.ZipFile(self.path), os.getpid()
    try:
      return self._zip.read(name)
    except (zipfile.BadZipFile, OSError, EOFError) as e:
      raise ScanError(scan_id, f"{os.path.basename(self.path)}: cannot read {name} ({e})", frame_id) from None

  def __getstate__(self):  # a worker process opens its own handle
    return {**self.__dict__, "_zip": None, "_pid": None}


def open_scan(src: str, scan_id: str, **options) -> Scan:
  """One ScanNet scan as a `Scan` (module docstring). Options: `OPTIONS`."""
  opt = common.check_options(DATASET, options, {k: v[0] for k, v in OPTIONS.items()})
  if opt["masks"] not in ("filt", "raw", "none"):
    raise ValueError(f"{DATASET}: masks must be filt, raw or none, got {opt['masks']!r}")
  step = common.frame_step(opt, DATASET)
  d = common.scan_folder(src, scan_id, "pose")
  if not os.path.isdir(os.path.join(d, "pose")):
    raise ScanError(scan_id, f"no SensReader export at {d} (pose/ is missing)")
  meta = _read_meta(os.path.join(d, f"{scan_id}.txt"))

  align = None
  if opt["align"]:
    if "axisAlignment" in meta:
      try:
        align = np.array([float(v) for v in meta["axisAlignment"].split()], np.float64).reshape(4, 4)
      except ValueError:
        raise ScanError(scan_id, f"{scan_id}.txt: axisAlignment is not 16 numbers") from None
      if common.pose_problem(align) is not None:
        raise ScanError(scan_id, f"{scan_id}.txt: axisAlignment is not a rigid transform")
  # ScanNet's test scans have no axisAlignment: their raw frame is used, and meta says so.

  def size(prefix: str) -> tuple[int, int] | None:
    try:
      return int(meta[f"{prefix}Height"]), int(meta[f"{prefix}Width"])
    except (KeyError, ValueError):
      return None

  color_hw, depth_hw = size("color"), size("depth")
  def intrinsics(name: str) -> np.ndarray:
    k = _read_matrix(os.path.join(d, "intrinsic", name), scan_id, name)[:3, :3]
    return common.check_intrinsics(common.centre_to_corner(k), name, scan_id)

  k_color, k_depth = intrinsics("intrinsic_color.txt"), intrinsics("intrinsic_depth.txt")

  indices = sorted(i for i in (_frame_index(n) for n in os.listdir(os.path.join(d, "pose"))) if i is not None)
  if not indices:
    raise ScanError(scan_id, f"{d}/pose/ holds no <i>.txt poses")
  frame_ids, poses, skipped = [], [], []
  for i in indices[::step]:
    fid = str(i)
    try:
      raw = np.loadtxt(os.path.join(d, "pose", f"{i}.txt"), dtype=np.float64)
    except (OSError, ValueError) as e:
      skipped.append((fid, f"unreadable pose ({e})"))
      continue
    problem = common.pose_problem(raw) if raw.shape == (4, 4) else f"pose holds {raw.size} numbers, not 16"
    if problem:
      skipped.append((fid, problem))
      continue
    frame_ids.append(fid)
    poses.append(raw if align is None else align @ raw)

  objects = []
  for name in (f"{scan_id}.aggregation.json", f"{scan_id}_vh_clean.aggregation.json"):
    path = os.path.join(d, name)
    if os.path.exists(path):
      try:
        with open(path) as f:
          groups = json.load(f)["segGroups"]
        objects = [ScanObject(object_id=int(g["objectId"]) + 1, label=str(g["label"])) for g in groups]
      except (OSError, ValueError, KeyError, TypeError) as e:
        raise ScanError(scan_id, f"{name}: not an aggregation file ({e})") from None
      break

  zips = {}
  if opt["masks"] != "none":
    tag = "-filt" if opt["masks"] == "filt" else ""
    for kind in ("instance", "label"):
      path = os.path.join(d, f"{scan_id}_2d-{kind}{tag}.zip")
      if os.path.exists(path):
        try:
          zips[kind] = _Zip(path, f"{kind}{tag}")
        except (zipfile.BadZipFile, OSError) as e:
          raise ScanError(scan_id, f"{os.path.basename(path)}: not a readable zip ({e})") from None

  poses_arr = np.stack(poses) if poses else np.zeros((0, 4, 4))

  def load(n: int) -> Frame:
    fid = frame_ids[n]
    image = common.read_image(os.path.join(d, "color", f"{fid}.jpg"), scan_id, fid, "colour", colour=True)
    hw = image.shape[:2]
    k = k_color if color_hw is None or hw == color_hw else common.scale_intrinsics(k_color, color_hw, hw)
    raw_depth = common.read_image(os.path.join(d, "depth", f"{fid}.png"), scan_id, fid, "depth", colour=False)
    if depth_hw is not None:
      common.check_size(raw_depth, depth_hw, scan_id, fid, "depth")
    depth = common.depth_metres(raw_depth, DEPTH_UNIT, scan_id, fid, "depth")
    masks = {}
    for kind, z in zips.items():
      data = z.read(fid, scan_id)
      if data is not None:
        m = common.decode_image(data, scan_id, fid, f"{kind} mask", colour=False)
        masks[kind] = common.nearest_resize(m, hw).astype(np.int32)
    return Frame(frame_id=fid, image=image, cam_to_world=poses_arr[n], intrinsics=k, depth=depth,
                 depth_intrinsics=k_depth, instance=masks.get("instance"), semantic=masks.get("label"))

  return Scan(scan_id=scan_id, dataset=DATASET, frame_ids=frame_ids, poses=poses_arr, load=load,
              objects=objects, up=np.array([0.0, 0.0, 1.0]), skipped=skipped,
              meta={"source": os.path.abspath(d), "aligned": align is not None,
                    "axis_alignment": None if align is None else align.tolist(),
                    "scene_type": meta.get("sceneType"), "masks": sorted(zips),
                    "semantic_ids": "ScanNet label ids (scannetv2-labels.combined.tsv)"})
