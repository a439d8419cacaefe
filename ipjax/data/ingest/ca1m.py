"""CA-1M (apple/ml-cubifyanything): one WebDataset tar per capture, read in place.

SRC is a tar `ca1m-<split>-<video_id>.tar` or a folder of them; the scan id is the video id. Members
are `<video_id>/<timestamp_ns>.<sensor>/<field>` (the WebDataset key is the part before the first
dot, the field is matched lower-case without its extension, as the reference reader does):

    wide/image.png          RGB, upright: 1024 x 768 or, for portrait captures, 768 x 1024
    wide/image/K.json       3 x 3 colour intrinsics (row-major JSON), for the stored, upright image
    _wide/image/size        [W, H] of the image
    wide/depth.png          ARKit LiDAR depth, uint16 mm, 256 x 192 (or transposed), + wide/depth/K.json
    gt/depth.png            depth rendered from the FARO scan, uint16 mm, 512 x 384, 0 = unregistered,
                            + gt/depth/K.json
    gt/RT.json              4 x 4 camera-to-world (OpenCV camera axes) in the laser scanner's frame
    wide/instances.json     per-frame boxes: id, category, position, scale, R (in the wide camera frame)
    <video_id>/world.gt/instances.json   every box in the laser (world) frame, structure included

The tar is indexed once at open (member offsets, no unpacking) and frames are read by seeking to their
members. Conventions handled:
- Poses and world boxes stay in the laser scanner's z-up frame (`Scan.up` = +z).
- Portrait frames: the images are already upright and every K describes the stored array, so nothing
  is rotated; the decoded size is checked against `_wide/image/size` ([W, H], not [H, W]).
- Intrinsics count from the top-left pixel's centre (ARKit / OpenCV); moved to our corner origin.
- `depth`: "faro" (default; gt/depth, registered to gt/RT), "lidar" (wide/depth) or "none"; each at its
  own resolution and intrinsics.
- Objects: world boxes (position, full scale, box-to-world R) -> `ScanObject.box` (`target_box`), label
  the caption when the file has one, else the category. CA-1M ids are opaque strings; they are
  numbered 1.. in the world file's order (`Scan.meta["object_keys"]` maps back). Boxes only in the
  per-frame files (a capture without its world file) are moved to the world by that frame's pose.
  `Scan.meta["frame_objects"]` lists each frame's boxed objects. CA-1M has no instance masks.
- A truncated tar: frames whose members are cut off lose them; a frame without its pose is listed in
  `Scan.skipped`, one without its image or depth fails `load` with a ScanError naming it.
"""

from __future__ import annotations

import json
import os
import re
import tarfile

import numpy as np

from ipjax.data.ingest import common
from ipjax.data.ingest.scan import Frame, Scan, ScanError, ScanObject

DATASET = "ca1m"
DESCRIPTION = "CA-1M WebDataset tars (ca1m-<split>-<video_id>.tar), read without unpacking"
OPTIONS = {
    "depth": ("faro", "which depth: faro (gt/depth.png), lidar (wide/depth.png) or none"),
    "frame_step": (1, "keep every n-th frame (CA-1M is released at full frame rate)"),
}
DEPTH_UNIT = 1e-3
_TAR_NAME = re.compile(r"ca1m-(?:[A-Za-z]+)-(\w+)\.tar")
_DEPTH_FIELD = {"faro": "gt/depth", "lidar": "wide/depth"}


def _tars(src: str) -> dict[str, str]:
  if os.path.isfile(src):
    paths = [src]
  elif os.path.isdir(src):
    paths = sorted(os.path.join(src, n) for n in os.listdir(src) if n.endswith(".tar"))
  else:
    raise ValueError(f"{src}: no such file or folder")
  out: dict[str, str] = {}
  for p in paths:
    name = os.path.basename(p)
    m = _TAR_NAME.fullmatch(name)
    vid = m.group(1) if m else os.path.splitext(name)[0]
    if vid in out:
      raise ValueError(f"{src}: video {vid} is in both {os.path.basename(out[vid])} and {name}")
    out[vid] = p
  return out


def list_scans(src: str) -> list[str]:
  """Video ids of the CA-1M tars at SRC (a tar, or a folder of them)."""
  out = sorted(_tars(src))
  if not out:
    raise ValueError(f"{src}: no CA-1M tars (ca1m-<split>-<video_id>.tar)")
  return out


def _index(path: str, scan_id: str) -> tuple[dict[str, dict[str, tuple[int, int]]], list[str], bool]:
  """{key: {field: (data offset, size)}}, names of cut-off members, whether the archive ended early."""
  size = os.path.getsize(path)
  members: dict[str, dict[str, tuple[int, int]]] = {}
  cut, truncated = [], False
  try:
    tf = tarfile.open(path, "r:")
  except (tarfile.TarError, OSError) as e:
    raise ScanError(scan_id, f"{os.path.basename(path)}: not a readable tar ({e})") from None
  with tf:
    while True:
      try:
        info = tf.next()
      except (tarfile.TarError, EOFError, OSError):
        truncated = True
        break
      if info is None:
        break
      if not info.isfile():
        continue
      parts = info.name.split(".")
      if len(parts) < 2:
        continue
      key, field = parts[0], parts[1].lower()
      fields = members.setdefault(key, {})  # a frame cut off mid-way is still known, to be reported
      if info.offset_data + info.size > size:
        cut.append(info.name)
        truncated = True
        continue
      fields[field] = (info.offset_data, info.size)
  return members, cut, truncated


def _json(data: bytes, what: str, scan_id: str, frame_id: str | None):
  try:
    return json.loads(data.decode("utf-8"))
  except (UnicodeDecodeError, ValueError) as e:
    raise ScanError(scan_id, f"{what}: not JSON ({e})", frame_id) from None


def open_scan(src: str, scan_id: str, **options) -> Scan:
  """One CA-1M capture as a `Scan` (module docstring). Options: `OPTIONS`."""
  opt = common.check_options(DATASET, options, {k: v[0] for k, v in OPTIONS.items()})
  if opt["depth"] not in ("faro", "lidar", "none"):
    raise ValueError(f"{DATASET}: depth must be faro, lidar or none, got {opt['depth']!r}")
  step = common.frame_step(opt, DATASET)
  tars = _tars(src)
  if scan_id not in tars:
    raise ScanError(scan_id, f"no CA-1M tar for it at {src}")
  path = tars[scan_id]
  members, cut, truncated = _index(path, scan_id)

  with open(path, "rb") as f:
    def read(entry: tuple[int, int]) -> bytes:
      f.seek(entry[0])
      return f.read(entry[1])

    world_rows, frames = None, []
    for key, fields in members.items():
      vid, _, stamp = key.rpartition("/")
      if stamp == "world":
        if "gt/instances" in fields:
          world_rows = _json(read(fields["gt/instances"]), "world.gt/instances.json", scan_id, None)
      elif stamp.isdigit():
        frames.append((int(stamp), stamp, fields))
    if not frames:
      raise ScanError(scan_id, f"{os.path.basename(path)}: no frames (<video_id>/<timestamp>.wide/...)")
    frames.sort()
    frames = frames[::step]

    objects, keys, index_of = [], {}, {}

    def add_object(row, box_world):
      oid = len(objects) + 1
      label = str(row.get("caption") or row.get("category") or "object")
      objects.append(ScanObject(object_id=oid, label=label, box=box_world))
      keys[oid], index_of[str(row["id"])] = str(row["id"]), oid

    for n, row in enumerate(world_rows or []):
      try:
        box = common.box_from_rotation(row["position"], row["scale"], row["R"], scan_id, f"world box {n}")
        add_object(row, box)
      except (KeyError, TypeError):
        raise ScanError(scan_id, f"world.gt/instances.json: box {n} lacks id / position / scale / R"
                        ) from None

    frame_ids, poses, skipped, fields_of, frame_objects, bad_boxes = [], [], [], [], {}, []
    for _, stamp, fields in frames:
      if "gt/rt" not in fields:
        skipped.append((stamp, "no gt/RT.json" + (" (the tar is truncated)" if truncated else "")))
        continue
      try:
        c2w = np.asarray(_json(read(fields["gt/rt"]), "gt/RT.json", scan_id, stamp), np.float64).reshape(4, 4)
      except (ScanError, ValueError) as e:
        skipped.append((stamp, f"unreadable gt/RT.json ({e})"))
        continue
      problem = common.pose_problem(c2w)
      if problem:
        skipped.append((stamp, problem))
        continue
      seen = []
      if "wide/instances" in fields:
        try:
          rows = _json(read(fields["wide/instances"]), "wide/instances.json", scan_id, stamp)
          for row in rows:
            rid = str(row["id"])
            if rid not in index_of:  # only in the per-frame file: its camera-frame box, moved to the world
              box = common.box_from_rotation(row["position"], row["scale"], row["R"], scan_id,
                                             f"frame {stamp} box {rid}")
              add_object(row, common.transform_box(c2w, box))
            seen.append(index_of[rid])
        except (ScanError, KeyError, TypeError) as e:  # a hint for the pipeline; the world file is the truth
          bad_boxes.append((stamp, str(e)))
      frame_ids.append(stamp)
      poses.append(c2w)
      fields_of.append(fields)
      frame_objects[stamp] = sorted(set(seen))

  poses_arr = np.stack(poses) if poses else np.zeros((0, 4, 4))
  depth_field = _DEPTH_FIELD.get(opt["depth"])
  handle = {"pid": None, "file": None}

  def member(fields, field, fid) -> bytes:
    if field not in fields:
      cut_note = " (cut off: the tar is truncated)" if truncated else ""
      raise ScanError(scan_id, f"no {field} member{cut_note}", fid)
    if handle["pid"] != os.getpid():  # one handle per process (fork-safe)
      handle["file"], handle["pid"] = open(path, "rb"), os.getpid()
    fh = handle["file"]
    fh.seek(fields[field][0])
    data = fh.read(fields[field][1])
    if len(data) != fields[field][1]:
      raise ScanError(scan_id, f"{field}: member is truncated", fid)
    return data

  def intrinsics(fields, field, fid) -> np.ndarray:
    k = np.asarray(_json(member(fields, field, fid), field, scan_id, fid), np.float64)
    if k.size != 9:
      raise ScanError(scan_id, f"{field}: {k.size} numbers, not a 3 x 3 matrix", fid)
    return common.check_intrinsics(common.centre_to_corner(k.reshape(3, 3)), field, scan_id)

  def check_declared(fields, field, arr, fid):
    if field in fields:  # [W, H], as the reference reader compares (shape[1], shape[0])
      wh = _json(member(fields, field, fid), field, scan_id, fid)
      common.check_size(arr, (int(wh[1]), int(wh[0])), scan_id, fid, field.lstrip("_").rsplit("/", 1)[0])

  def load(n: int) -> Frame:
    fid, fields = frame_ids[n], fields_of[n]
    data = member(fields, "wide/image", fid)
    image = common.decode_image(data, scan_id, fid, "wide/image.png", colour=True)
    check_declared(fields, "_wide/image/size", image, fid)
    k = intrinsics(fields, "wide/image/k", fid)
    depth = k_depth = None
    if depth_field is not None:
      data = member(fields, depth_field, fid)
      raw = common.decode_image(data, scan_id, fid, f"{depth_field}.png", colour=False)
      check_declared(fields, f"_{depth_field}/size", raw, fid)
      depth = common.depth_metres(raw, DEPTH_UNIT, scan_id, fid, f"{depth_field}.png")
      k_depth = intrinsics(fields, f"{depth_field}/k", fid)
    return Frame(frame_id=fid, image=image, cam_to_world=poses_arr[n], intrinsics=k, depth=depth,
                 depth_intrinsics=k_depth, timestamp=int(fid) * 1e-9)

  return Scan(scan_id=scan_id, dataset=DATASET, frame_ids=frame_ids, poses=poses_arr, load=load,
              objects=objects, up=np.array([0.0, 0.0, 1.0]), skipped=skipped,
              meta={"source": os.path.abspath(path), "depth": opt["depth"], "object_keys": keys,
                    "frame_objects": frame_objects, "world_boxes": world_rows is not None,
                    "truncated": truncated, "cut_members": cut, "unreadable_frame_boxes": bad_boxes})
