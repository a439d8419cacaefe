"""World-model post-training data (paper section 5.1 step (e), appendix A.5): generated videos -> samples.

Over 500 lines on purpose: the whole appendix-A.5 job (video reading, camera recovery through the caller's
estimator, the target-pose adjustment, failure reasons, resume) kept together so its failure accounting is
checked in one place.

    python -m ipjax.recover_cameras SRC OUT --vggt CKPT [--frames 8] [--workers 2]

(`main` here is that command line; the caller passes the camera estimator, because the data package does
not import the model. `python -m ipjax.data.ingest world-model` and `python -m ipjax.data.ingest.world_model`
parse the same arguments and point to `ipjax.recover_cameras`.)

The paper's pipeline samples a real key frame whose centre shows a meaningful object, has a VLM write
an active-perception instruction and a camera-motion prompt, lets a video model (Wan2.2) synthesise a
static-scene camera-motion video from the key frame, recovers the video's cameras with VGGT, and takes
the final frame's pose as an improved target pose. This module is the last part: from the videos and
their conditioning frames to validated samples in the records format (`ipjax.data.records`).

Input layout (one folder per generated video; the folder name is the sample id):

    SRC/<item>/condition.json     the conditioning (key) frame and the task, below
    SRC/<item>/video.mp4          the generated video (any container OpenCV's FFmpeg reads), or
    SRC/<item>/frames/*.png|jpg   its frames as images, in natural name order (frame_2 < frame_10)
    SRC/<item>/<key image>, [<key depth>], [context images / depths]   as condition.json names them

condition.json (paths relative to the item folder; poses camera-to-world, OpenCV axes x right, y down,
z forward, metres, in the scene's world frame; intrinsics in pixels of the image they describe):

    {"scene_id": "ca1m-42445991",                  required
     "dataset": "ca1m",                            optional: where the key frame comes from
     "image": "key.png",                           the real key frame (RGB; default "key.png")
     "cam_to_world": [[...4...] x 4],              its pose, required
     "intrinsics": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],  required
     "depth": "key_depth.png",                     optional: 16-bit PNG of millimetres or .npy float
                                                   metres; 0 = unknown; the image's size, or the same
                                                   aspect ratio (then nearest-resized to it)
     "instruction": "look at the oven from the front"   or {"text": ..., "point": [x, y]} (key pixels)
     "target": {"label": "oven", "box": [10 numbers], "object_id": 12},   optional; box as
                                                   `ipjax.data.schema` target_box (world frame)
     "context": [{"image": ..., "cam_to_world": ..., "intrinsics": ..., "depth": ...}, ...],
                                                   optional, at most 5: real frames near the key frame
                                                   (the paper resamples context from the scan), the
                                                   key image's size
     "video": "video.mp4"}                         optional: default video.mp4, else frames/

What it does per item (`make_sample`):

1. frames: the video's frames are resized to the key image's size (an image-to-video model resizes its
   conditioning image to its own output size; this undoes that), `--frames N` of them go to the camera
   estimator: frame 0 is the real key image (the video starts from it, and its depth is what sets the
   scale), then N - 1 video frames evenly spaced up to the final one (`video_frame_indices`). The
   video's first frame must look like the key image (`Checks.max_first_frame_diff`).
2. cameras: a `CameraEstimator` (the command line's is `ipjax.recover_cameras.VGGTCameraEstimator`) returns
   every frame's camera relative to frame 0, in its own arbitrary unit, and frame 0's depth in that unit.
3. metric scale s (metres per estimator unit): with the key frame's real depth, the median of
   real / estimated depth over pixels where both are known; without depth (the documented fallback),
   with the target box: the median over the box's pixels of the planar depth at which each pixel's ray
   enters the box over the estimated depth there (exact for box-shaped targets; for others the surface
   lies behind the box's face, so s comes out low by up to the object's depth over its distance).
4. target pose: the final frame's relative camera T (translation times s), composed with the key frame's
   pose: cam_to_world_target = cam_to_world_key @ T. The target's intrinsics are the key frame's (the
   video is a camera motion, not a zoom: `Checks.max_focal_change` holds the estimator to that).
5. sample: start = the key frame (its depth), context = the condition's real frames, target = the final
   video frame (resized to the key's size, depth unknown), the instruction, the target's id and box;
   meta records the item, the scale and its source, and the recovered motion.

Failures, separated by reason as the paper does (appendix A.5), each item reported by id and skipped:

  malformed_input        condition.json missing / not JSON / a bad field (a NaN pose, a non-rotation, a
                         depth of the wrong size...), a missing, unreadable or truncated video, too few
                         frames, a video that does not start at the key frame;
  pose_recovery          the estimator failed or returned non-finite cameras, no metric scale could be
                         found (no depth and no usable box), degenerate motion (the final frame is the
                         key frame's camera: `Checks.min_rotation_deg` and `min_translation_m`);
  geometric_validation   the estimated depth disagrees with the real depth (`max_depth_spread`), the
                         focal length changed (`max_focal_change`), the motion jumps between sampled
                         frames (`max_step_deg`) or runs too far (`max_translation_m`), the target box
                         is not in the final view, or the assembled sample fails `Sample.validate`.

Output (OUT is a records data directory; `python -m ipjax.train --config configs/posttrain.py` reads it
through `--config.data.sources`):

    OUT/manifest.json                          rewritten after every closed shard
    OUT/<split>/wm-r<run>-<k>.array_record     samples (+ .json index), `--items-per-shard` per shard
    OUT/world_model_report.json                counts, failures by reason (id and message), scales

Resumable: items already in a complete shard of OUT are skipped, failed items are retried (their input
may have been fixed), a shard left without its index by a killed run is incomplete and is deleted.
SIGTERM or Ctrl-C closes the open shard (its samples are kept) and writes the manifest and report.
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures
import dataclasses
import json
import math
import os
import re
import signal
import sys
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import cv2
import numpy as np

from ipjax import geometry
from ipjax.data import records
from ipjax.data.render import camera_rays
from ipjax.data.schema import MAX_CONTEXT, Sample, SampleError

GENERATOR = "ipjax.data.ingest.world_model"
GENERATOR_VERSION = "1.0"
CONDITION = "condition.json"
VIDEO = "video.mp4"
FRAMES_DIR = "frames"
REPORT = "world_model_report.json"
SHARD_PREFIX = "wm-r"
IMAGE_EXTS = (".png", ".jpg", ".jpeg")

MALFORMED, POSE, GEOMETRY = "malformed_input", "pose_recovery", "geometric_validation"
REASONS = (MALFORMED, POSE, GEOMETRY)


class ItemError(ValueError):
  """One item that cannot become a sample: its id, the failure reason (one of `REASONS`), the detail."""

  def __init__(self, item_id: str, reason: str, message: str):
    super().__init__(f"item {item_id!r}: {reason}: {message}")
    self.item_id, self.reason, self.message = item_id, reason, message

  def __reduce__(self):
    return type(self), (self.item_id, self.reason, self.message)


# ================================================================================ the estimator contract

class CameraEstimate(NamedTuple):
  """Cameras of N frames recovered from their pixels alone, frame 0 the reference (a plain tuple in this
  order is accepted too).

  cam_to_world: float [N, 4, 4] camera i -> camera 0 (OpenCV axes; frame 0 the identity), translations
    in the estimator's own unit (any positive scale: VGGT normalises its scenes).
  focal: float [N, 2] (fx, fy) in pixels of the frames given.
  depth: float [H, W] frame 0's planar depth in the same unit at the frames' pixels, 0 = unknown, or
    None when the estimator has no depth (then no scale can come from depth).
  """

  cam_to_world: np.ndarray
  focal: np.ndarray
  depth: np.ndarray | None = None


class CameraEstimator(Protocol):
  def __call__(self, frames: np.ndarray) -> CameraEstimate:
    """frames: uint8 [N, H, W, 3] RGB, frame 0 the key image."""
    ...


@dataclasses.dataclass(frozen=True)
class Checks:
  """Validation thresholds (module docstring). Angles in degrees, lengths in metres."""

  min_rotation_deg: float = 3.0  # degenerate motion: below this rotation AND below min_translation_m
  min_translation_m: float = 0.10
  max_translation_m: float = 20.0
  max_step_deg: float = 45.0  # rotation between consecutive sampled frames
  max_focal_change: float = 0.25  # |f_final / f_key - 1| as the estimator sees it
  max_depth_spread: float = 0.3  # median |ratio / median ratio - 1| of real over estimated depth
  min_scale_pixels: float = 0.02  # share of the key image's pixels that must support the scale
  max_first_frame_diff: float = 0.15  # mean |video frame 0 - key image| / 255
  target_in_view: bool = True  # the target box's centre must project into the final view


# ================================================================================ reading one item

@dataclasses.dataclass
class RealFrame:
  """A real posed frame: uint8 [H, W, 3] image, [4, 4] cam_to_world, [3, 3] intrinsics, [H, W] depth or None."""

  image: np.ndarray
  cam_to_world: np.ndarray
  intrinsics: np.ndarray
  depth: np.ndarray | None


@dataclasses.dataclass
class Item:
  """An item read from disk: the condition and the frames the estimator gets."""

  item_id: str
  scene_id: str
  dataset: str
  key: RealFrame
  context: list[RealFrame]
  instruction: dict
  label: str | None
  box: np.ndarray | None
  object_id: int | None
  frames: np.ndarray  # uint8 [N, H, W, 3]: the key image, then the sampled video frames at its size
  video_indices: list[int]  # the video frame index of frames[1:]
  video_length: int
  first_frame_diff: float


def list_items(src: str) -> list[str]:
  """Item ids (folder names of SRC that hold a condition.json or a video), sorted."""
  if not os.path.isdir(src):
    raise FileNotFoundError(f"{src}: not a directory")
  out = []
  for name in sorted(os.listdir(src)):
    d = os.path.join(src, name)
    if os.path.isdir(d) and any(os.path.exists(os.path.join(d, f)) for f in (CONDITION, VIDEO, FRAMES_DIR)):
      out.append(name)
  return out


def video_frame_indices(video_length: int, num_frames: int) -> list[int]:
  """The video frames the estimator sees after the key image: num_frames - 1 of them, evenly spaced over
  (0, video_length - 1], the last always the final frame (fewer when the video is shorter)."""
  if video_length < 2 or num_frames < 2:
    raise ValueError(f"need a video of at least 2 frames and num_frames >= 2, got {video_length}, {num_frames}")
  picks = np.linspace(0, video_length - 1, num_frames)[1:]
  return sorted({int(round(p)) for p in picks} - {0})


def _matrix(item_id: str, field: str, value, shape: tuple[int, int]) -> np.ndarray:
  try:
    m = np.asarray(value, dtype=np.float64)
  except (TypeError, ValueError):
    raise ItemError(item_id, MALFORMED, f"{field} must be a {shape[0]}x{shape[1]} matrix of numbers") from None
  if m.shape != shape:
    raise ItemError(item_id, MALFORMED, f"{field} must be {shape[0]}x{shape[1]}, got shape {list(m.shape)}")
  if not np.all(np.isfinite(m)):
    raise ItemError(item_id, MALFORMED, f"{field} has a non-finite value at {np.argwhere(~np.isfinite(m))[0].tolist()}")
  return m


def _pose(item_id: str, field: str, value) -> np.ndarray:
  m = _matrix(item_id, field, value, (4, 4))
  rot = m[:3, :3]
  if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6) or np.abs(rot @ rot.T - np.eye(3)).max() > 1e-4 \
      or np.linalg.det(rot) < 0:
    raise ItemError(item_id, MALFORMED, f"{field} is not a rigid camera-to-world transform")
  return m


def _intrinsics(item_id: str, field: str, value) -> np.ndarray:
  k = _matrix(item_id, field, value, (3, 3))
  if not (np.all(k[2] == [0, 0, 1]) and k[1, 0] == 0 and k[0, 0] > 0 and k[1, 1] > 0):
    raise ItemError(item_id, MALFORMED, f"{field} is not a pinhole matrix [[fx,s,cx],[0,fy,cy],[0,0,1]]")
  return k


def _file(item_id: str, item_dir: str, field: str, name) -> str:
  if not isinstance(name, str) or not name:
    raise ItemError(item_id, MALFORMED, f"{field} must be a file name, got {name!r}")
  path = os.path.join(item_dir, name)
  if not os.path.isfile(path):
    raise ItemError(item_id, MALFORMED, f"{field}: {name} not found")
  return path


def _read_rgb(item_id: str, path: str, what: str) -> np.ndarray:
  bgr = cv2.imread(path, cv2.IMREAD_COLOR)
  if bgr is None:
    raise ItemError(item_id, MALFORMED, f"{what}: {os.path.basename(path)} is not a readable image")
  return np.ascontiguousarray(bgr[..., ::-1])


def _read_depth(item_id: str, path: str, hw: tuple[int, int], what: str) -> np.ndarray:
  """float32 [H, W] metres at the image's size (16-bit PNG of mm, or .npy metres); 0 = unknown."""
  if path.endswith(".npy"):
    try:
      d = np.load(path, allow_pickle=False).astype(np.float32)
    except (OSError, ValueError) as e:
      raise ItemError(item_id, MALFORMED, f"{what}: cannot read {os.path.basename(path)} ({e})") from None
  else:
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16 or raw.ndim != 2:
      raise ItemError(item_id, MALFORMED, f"{what}: {os.path.basename(path)} is not a 16-bit single-channel PNG")
    d = raw.astype(np.float32) / np.float32(1000.0)
  if d.ndim != 2:
    raise ItemError(item_id, MALFORMED, f"{what}: depth must be 2-D, got shape {list(d.shape)}")
  d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
  if d.shape != hw:
    # A lower-resolution depth of the same camera (LiDAR): same aspect, nearest-resized.
    if abs(d.shape[1] / d.shape[0] - hw[1] / hw[0]) > 0.01 * hw[1] / hw[0]:
      raise ItemError(item_id, MALFORMED, f"{what}: depth is {d.shape[1]}x{d.shape[0]}, the image "
                                          f"{hw[1]}x{hw[0]} (sizes must match or share the aspect ratio)")
    d = cv2.resize(d, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
  return d


def _real_frame(item_id: str, item_dir: str, d: dict, what: str, default_image: str | None = None,
                hw: tuple[int, int] | None = None) -> RealFrame:
  if not isinstance(d, dict):
    raise ItemError(item_id, MALFORMED, f"{what} must be an object")
  image = _read_rgb(item_id, _file(item_id, item_dir, f"{what}.image", d.get("image", default_image)), what)
  if hw is not None and image.shape[:2] != hw:
    raise ItemError(item_id, MALFORMED, f"{what}: image is {image.shape[1]}x{image.shape[0]}, the key image "
                                        f"{hw[1]}x{hw[0]}")
  for field in ("cam_to_world", "intrinsics"):
    if field not in d:
      raise ItemError(item_id, MALFORMED, f"{what}: {field} is missing")
  c2w = _pose(item_id, f"{what}.cam_to_world", d["cam_to_world"])
  k = _intrinsics(item_id, f"{what}.intrinsics", d["intrinsics"])
  depth = None
  if d.get("depth") is not None:
    depth = _read_depth(item_id, _file(item_id, item_dir, f"{what}.depth", d["depth"]), image.shape[:2], what)
  return RealFrame(image, c2w, k, depth)


def _natural_key(name: str):
  return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _fit(frame: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
  """A video frame resized to the key image's (H, W)."""
  if frame.shape[:2] == hw:
    return frame
  shrink = frame.shape[0] * frame.shape[1] > hw[0] * hw[1]
  return cv2.resize(frame, (hw[1], hw[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def read_video(item_id: str, path: str, num_frames: int, hw: tuple[int, int]
               ) -> tuple[np.ndarray, list[int], int]:
  """(video frame 0 and the picked frames, uint8 [1 + M, H, W, 3] at `hw`; their indices (the picks);
  the video's length). `path` is an mp4 (any container FFmpeg reads) or a folder of frame images."""
  if os.path.isdir(path):
    names = sorted((n for n in os.listdir(path) if n.lower().endswith(IMAGE_EXTS)), key=_natural_key)
    if len(names) < 2:
      raise ItemError(item_id, MALFORMED, f"{FRAMES_DIR}/ holds {len(names)} frame image(s), need at least 2")
    picks = video_frame_indices(len(names), num_frames)
    frames = [_fit(_read_rgb(item_id, os.path.join(path, names[i]), f"video frame {names[i]}"), hw)
              for i in [0, *picks]]
    return np.stack(frames), picks, len(names)
  cap = cv2.VideoCapture(path)
  try:
    if not cap.isOpened():
      raise ItemError(item_id, MALFORMED, f"{os.path.basename(path)} cannot be opened (not a video, or truncated)")
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    if reported >= 2:  # decode up to the last pick, keeping the picks only
      picks = video_frame_indices(reported, num_frames)
      want, kept, i = {0, *picks}, {}, 0
      while i <= picks[-1]:
        ok, bgr = cap.read()
        if not ok:
          raise ItemError(item_id, MALFORMED, f"{os.path.basename(path)} is truncated: decoded {i} of "
                                              f"{reported} frames")
        if i in want:
          kept[i] = _fit(np.ascontiguousarray(bgr[..., ::-1]), hw)
        i += 1
      return np.stack([kept[j] for j in [0, *picks]]), picks, reported
    every = []  # the container does not say: decode everything (at the key's size)
    while True:
      ok, bgr = cap.read()
      if not ok:
        break
      every.append(_fit(np.ascontiguousarray(bgr[..., ::-1]), hw))
    if len(every) < 2:
      raise ItemError(item_id, MALFORMED, f"{os.path.basename(path)}: decoded {len(every)} frame(s), need at least 2")
    picks = video_frame_indices(len(every), num_frames)
    return np.stack([every[j] for j in [0, *picks]]), picks, len(every)
  finally:
    cap.release()


def read_item(src: str, item_id: str, num_frames: int) -> Item:
  """Reads and checks one item's inputs (raises ItemError(malformed_input) naming what is wrong)."""
  item_dir = os.path.join(src, item_id)
  cpath = os.path.join(item_dir, CONDITION)
  if not os.path.isfile(cpath):
    raise ItemError(item_id, MALFORMED, f"{CONDITION} not found")
  try:
    with open(cpath) as f:
      cond = json.load(f)  # NaN / Infinity literals parse; the field checks reject them
  except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
    raise ItemError(item_id, MALFORMED, f"{CONDITION} is not valid JSON ({e})") from None
  if not isinstance(cond, dict):
    raise ItemError(item_id, MALFORMED, f"{CONDITION} must hold an object")
  scene_id = cond.get("scene_id")
  if not isinstance(scene_id, str) or not scene_id:
    raise ItemError(item_id, MALFORMED, "scene_id must be a non-empty string")
  ins = cond.get("instruction")
  ins = {"text": ins} if isinstance(ins, str) else ins
  if not isinstance(ins, dict) or not isinstance(ins.get("text"), str) or not ins["text"].strip() \
      or set(ins) - {"text", "point"}:
    raise ItemError(item_id, MALFORMED, "instruction must be a non-empty string or {\"text\": ..., \"point\": [x, y]}")
  ins = {k: v for k, v in ins.items() if v is not None}
  key = _real_frame(item_id, item_dir, cond, "key frame", default_image="key.png")
  hw = key.image.shape[:2]
  ctx = cond.get("context") or []
  if not isinstance(ctx, list) or len(ctx) > MAX_CONTEXT:
    raise ItemError(item_id, MALFORMED, f"context must be a list of at most {MAX_CONTEXT} frames")
  context = [_real_frame(item_id, item_dir, c, f"context[{i}]", hw=hw) for i, c in enumerate(ctx)]
  target = cond.get("target") or {}
  if not isinstance(target, dict):
    raise ItemError(item_id, MALFORMED, "target must be an object {label, box, object_id}")
  label = target.get("label")
  if label is not None and not isinstance(label, str):
    raise ItemError(item_id, MALFORMED, f"target.label must be a string, got {label!r}")
  box = None
  if target.get("box") is not None:
    try:
      box = np.asarray(target["box"], np.float64)
    except (TypeError, ValueError):
      box = np.full(1, np.nan)
    if box.shape != (10,) or not np.all(np.isfinite(box)) or np.any(box[3:6] <= 0) \
        or abs(np.linalg.norm(box[6:]) - 1) > 1e-4:
      raise ItemError(item_id, MALFORMED, "target.box must be 10 finite numbers [centre, sizes > 0, unit xyzw quaternion]")
  object_id = target.get("object_id")
  if object_id is not None and (isinstance(object_id, bool) or not isinstance(object_id, int) or object_id < 0):
    raise ItemError(item_id, MALFORMED, f"target.object_id must be a non-negative integer, got {object_id!r}")
  if cond.get("video") is not None:
    vpath = _file(item_id, item_dir, "video", cond["video"])
  elif os.path.isfile(os.path.join(item_dir, VIDEO)):
    vpath = os.path.join(item_dir, VIDEO)
  elif os.path.isdir(os.path.join(item_dir, FRAMES_DIR)):
    vpath = os.path.join(item_dir, FRAMES_DIR)
  else:
    raise ItemError(item_id, MALFORMED, f"no video: neither {VIDEO} nor {FRAMES_DIR}/")
  video, picks, length = read_video(item_id, vpath, num_frames, hw)
  diff = float(np.abs(video[0].astype(np.float32) - key.image.astype(np.float32)).mean() / 255.0)
  frames = np.concatenate([key.image[None], video[1:]])
  return Item(item_id=item_id, scene_id=scene_id, dataset=str(cond.get("dataset", "unknown")), key=key,
              context=context, instruction=ins, label=label, box=box, object_id=object_id, frames=frames,
              video_indices=picks, video_length=length, first_frame_diff=diff)


# ================================================================================ the adjustment

def box_entry_depth(box: np.ndarray, cam_to_world: np.ndarray, intrinsics: np.ndarray,
                    hw: tuple[int, int]) -> np.ndarray:
  """float [H, W]: the planar depth at which each pixel's ray enters the oriented box [10] (0 where the ray
  misses it, or the camera is inside it)."""
  origin, dirs = camera_rays(cam_to_world, intrinsics, hw)  # dirs scaled to unit camera z: t is planar depth
  rot = geometry.quat_to_mat(box[6:10])  # box -> world
  o = (origin - box[:3]) @ rot  # in the box's frame
  d = dirs @ rot
  half = box[3:6] / 2
  with np.errstate(divide="ignore", invalid="ignore"):
    t1, t2 = (-half - o) / d, (half - o) / d
  near = np.nanmax(np.fmin(t1, t2), axis=-1)
  far = np.nanmin(np.fmax(t1, t2), axis=-1)
  hit = (near <= far) & (near > 0)
  return np.where(hit, near, 0.0)


def metric_scale(item: Item, est: CameraEstimate, checks: Checks) -> tuple[float, str, float]:
  """(s metres per estimator unit, source "depth" | "box", spread: median |ratio / s - 1|) (module
  docstring, step 3). Raises ItemError(pose_recovery) when neither depth nor box gives one."""
  if est.depth is None:
    raise ItemError(item.item_id, POSE, "no metric scale: the estimator gives no depth")
  hw = item.key.image.shape[:2]
  d_est = np.asarray(est.depth, np.float64)
  if d_est.shape != hw:
    raise ItemError(item.item_id, POSE, f"estimator depth is {list(d_est.shape)}, frames {list(hw)}")
  if item.key.depth is not None:
    source, real = "depth", item.key.depth.astype(np.float64)
  elif item.box is not None:
    source, real = "box", box_entry_depth(item.box, item.key.cam_to_world, item.key.intrinsics, hw)
  else:
    raise ItemError(item.item_id, POSE, "no metric scale: the key frame has no depth and the target no box")
  valid = (real > 0) & np.isfinite(d_est) & (d_est > 0)
  need = max(1, int(math.ceil(checks.min_scale_pixels * hw[0] * hw[1])))
  if valid.sum() < need:
    raise ItemError(item.item_id, POSE, f"no metric scale: {int(valid.sum())} pixels with {source} and "
                                        f"estimated depth, need {need}")
  ratio = real[valid] / d_est[valid]
  s = float(np.median(ratio))
  spread = float(np.median(np.abs(ratio / s - 1.0)))
  if not (np.isfinite(s) and s > 0):
    raise ItemError(item.item_id, POSE, f"no metric scale: median ratio {s}")
  return s, source, spread


def check_item(item: Item, checks: Checks = Checks()) -> None:
  """The input checks that need no cameras (run before the estimator, which is the costly part)."""
  if item.first_frame_diff > checks.max_first_frame_diff:
    raise ItemError(item.item_id, MALFORMED, f"the video does not start at the key frame (mean difference "
                                             f"{item.first_frame_diff:.3f} > {checks.max_first_frame_diff})")


def make_sample(item: Item, est: CameraEstimate, checks: Checks = Checks()) -> Sample:
  """The validated sample of one item (`check_item` passed) and its camera estimate (module docstring,
  steps 3-5)."""
  iid = item.item_id
  n = item.frames.shape[0]
  est = CameraEstimate(*est)
  hw = item.key.image.shape[:2]
  rel = np.asarray(est.cam_to_world, np.float64)
  focal = np.asarray(est.focal, np.float64)
  if rel.shape != (n, 4, 4) or focal.shape != (n, 2):
    raise ItemError(iid, POSE, f"estimator returned cameras {list(rel.shape)} and focals {list(focal.shape)} "
                               f"for {n} frames")
  if not (np.all(np.isfinite(rel)) and np.all(np.isfinite(focal))) or np.any(focal <= 0):
    raise ItemError(iid, POSE, "estimator returned non-finite cameras or focal lengths")
  rel = geometry.relative_cam_to_world(rel, 0)  # exactly frame 0 = identity, whatever the estimator gave
  scale, source, spread = metric_scale(item, est, checks)
  final = rel[-1].copy()
  final[:3, 3] *= scale
  rot_deg = float(np.degrees(geometry.rotation_angle(np.eye(3), final[:3, :3])))
  dist = float(np.linalg.norm(final[:3, 3]))
  if rot_deg < checks.min_rotation_deg and dist < checks.min_translation_m:
    raise ItemError(iid, POSE, f"degenerate motion: the final frame is {rot_deg:.2f} deg and {dist:.3f} m "
                               f"from the key frame")
  if source == "depth" and spread > checks.max_depth_spread:
    raise ItemError(iid, GEOMETRY, f"estimated depth disagrees with the real depth (spread {spread:.2f} > "
                                   f"{checks.max_depth_spread})")
  focal_change = float(np.abs(focal[-1] / focal[0] - 1).max())
  if focal_change > checks.max_focal_change:
    raise ItemError(iid, GEOMETRY, f"focal length changed by {focal_change:.0%} over the video (a zoom, "
                                   f"not a camera motion)")
  steps = np.degrees(geometry.rotation_angle(rel[:-1, :3, :3], rel[1:, :3, :3]))
  if steps.max() > checks.max_step_deg:
    raise ItemError(iid, GEOMETRY, f"the camera jumps {steps.max():.0f} deg between sampled frames "
                                   f"{int(np.argmax(steps))} and {int(np.argmax(steps)) + 1}")
  if dist > checks.max_translation_m:
    raise ItemError(iid, GEOMETRY, f"the final camera is {dist:.1f} m from the key frame "
                                   f"(> {checks.max_translation_m})")
  target_c2w = item.key.cam_to_world @ final
  k = item.key.intrinsics
  if checks.target_in_view and item.box is not None:
    cam = geometry.transform_points(geometry.invert_rigid(target_c2w), item.box[None, :3])[0]
    u, v = (k[:2, :2] @ (cam[:2] / cam[2]) + k[:2, 2]) if cam[2] > 0 else (-1.0, -1.0)
    if not (cam[2] > 0 and 0 <= u <= hw[1] and 0 <= v <= hw[0]):
      raise ItemError(iid, GEOMETRY, "the target box's centre is not in the final view")
  real = [item.key, *item.context]
  depth = None
  if any(f.depth is not None for f in real):
    zeros = np.zeros(hw, np.float32)
    depth = np.stack([f.depth if f.depth is not None else zeros for f in real] + [zeros])
  sample = Sample(
      sample_id=iid, scene_id=item.scene_id,
      images=np.stack([f.image for f in real] + [item.frames[-1]]),
      cam_to_world=np.stack([f.cam_to_world for f in real] + [target_c2w]),
      intrinsics=np.stack([f.intrinsics for f in real] + [k]),
      instruction=dict(item.instruction), depth=depth,
      target_object_id=item.object_id, target_box=item.box,
      meta={"dataset": "world_model", "source_dataset": item.dataset, "generator": GENERATOR,
            "generator_version": GENERATOR_VERSION, "item": iid, "target_label": item.label,
            "scale": scale, "scale_source": source, "scale_spread": spread,
            "target_rotation_deg": rot_deg, "target_translation_m": dist, "focal_change": focal_change,
            "video_length": item.video_length, "video_frames": item.video_indices},
  )
  try:
    return sample.validate()
  except SampleError as e:
    raise ItemError(iid, GEOMETRY, f"the sample is invalid: field {e.field!r}: {e.message}") from None


# ================================================================================ the run

def _done_ids(out: str, split: str) -> tuple[set[str], int]:
  """(sample ids in complete shards of OUT/split, the next run number); deletes incomplete shards."""
  split_dir = os.path.join(out, split)
  done, run = set(), 0
  if not os.path.isdir(split_dir):
    return done, 1
  for name in sorted(os.listdir(split_dir)):
    base, ext = os.path.splitext(name)
    m = re.match(rf"{SHARD_PREFIX}(\d+)-", base)
    if m:
      run = max(run, int(m.group(1)))
    if ext == records.SHARD_SUFFIX and not os.path.exists(os.path.join(split_dir, base + ".json")):
      os.remove(os.path.join(split_dir, name))  # ShardWriter writes the index last: this one never finished
    elif ext == ".json" and os.path.exists(os.path.join(split_dir, base + records.SHARD_SUFFIX)):
      with open(os.path.join(split_dir, name)) as f:
        done.update(json.load(f)["sample_ids"])
  return done, run + 1


class _Interrupted(Exception):
  pass


def run(src: str, out: str, estimator: Callable[[np.ndarray], CameraEstimate], frames: int = 8,
        workers: int = 1, split: str = "train", checks: Checks = Checks(), items_per_shard: int = 64,
        progress: bool = True, extra_report: dict | None = None) -> dict:
  """Ingests every item of SRC not yet in OUT; returns the report (also written to OUT/REPORT).

  `workers` threads read and decode items ahead of the estimator, which runs one item at a time in
  this thread (one model, one accelerator)."""
  from tqdm import tqdm

  if frames < 2:
    raise ValueError(f"--frames must be at least 2 (the key image and the final frame), got {frames}")
  if workers < 1 or items_per_shard < 1:
    raise ValueError("workers and items_per_shard must be positive")
  t0 = time.time()
  items = list_items(src)
  if not items:
    raise FileNotFoundError(f"{src}: no items (folders with {CONDITION} and {VIDEO} or {FRAMES_DIR}/)")
  os.makedirs(out, exist_ok=True)
  done, run_no = _done_ids(out, split)
  todo = [i for i in items if i not in done]
  failures: dict[str, list[dict]] = {r: [] for r in REASONS}
  written: list[str] = []
  scale_sources: collections.Counter = collections.Counter()
  shard, writer, in_shard = 0, None, 0
  manifest = lambda: records.write_manifest(out, GENERATOR, GENERATOR_VERSION, extra={"source": os.path.abspath(src)})

  def close():
    nonlocal writer
    if writer is not None:
      writer.close()
      writer = None
      manifest()

  def report(status: str) -> dict:
    rep = {"generator": GENERATOR, "generator_version": GENERATOR_VERSION, "status": status,
           "src": os.path.abspath(src), "out": os.path.abspath(out), "split": split, "frames": frames,
           "checks": dataclasses.asdict(checks), **(extra_report or {}),
           "counts": {"items": len(items), "already_written": len(items) - len(todo), "written": len(written),
                      "failed": {r: len(v) for r, v in failures.items()},
                      "scale_sources": dict(scale_sources)},
           "failures": failures, "written": written, "seconds": round(time.time() - t0, 1)}
    records.write_json_atomic(os.path.join(out, REPORT), rep)
    return rep

  status = "complete"
  window = 2 * workers  # items read ahead: bounds the decoded frames held in memory
  with concurrent.futures.ThreadPoolExecutor(workers) as pool:
    pending: collections.deque = collections.deque()
    queue = iter(todo)

    def refill():
      while len(pending) < window:
        iid = next(queue, None)
        if iid is None:
          return
        pending.append((iid, pool.submit(read_item, src, iid, frames)))

    bar = tqdm(total=len(todo), unit="video", desc="world-model", disable=not progress, dynamic_ncols=True)
    try:
      refill()
      while pending:
        iid, fut = pending.popleft()
        refill()
        try:
          item = fut.result()
          check_item(item, checks)
          try:
            est = estimator(item.frames)
          except Exception as e:  # a model failure on one item must not end the run; named in the report
            raise ItemError(iid, POSE, f"the estimator failed ({type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''})") from None
          sample = make_sample(item, est, checks)
        except ItemError as e:
          failures[e.reason].append({"id": iid, "reason": e.message})
          if progress:
            tqdm.write(f"skipped {iid}: {e.reason}: {e.message}", file=sys.stderr)
        else:
          if writer is None:
            writer = records.ShardWriter(out, split, f"{SHARD_PREFIX}{run_no:03d}-{shard:05d}")
            shard, in_shard = shard + 1, 0
          writer.write(sample)
          written.append(iid)
          in_shard += 1
          scale_sources[sample.meta["scale_source"]] += 1
          if in_shard >= items_per_shard:
            close()
        bar.update(1)
        bar.set_postfix(written=len(written), failed=sum(len(v) for v in failures.values()))
    except (KeyboardInterrupt, _Interrupted):
      status = "interrupted"
      for _, fut in pending:
        fut.cancel()
    finally:
      bar.close()
      close()  # every sample written so far is complete: keep it (an exception still propagates)
  if not os.path.exists(os.path.join(out, records.MANIFEST)):  # nothing written, ever: an empty data dir
    manifest()
  return report(status)


# ================================================================================ command line

def _sigterm(signum, frame):
  raise _Interrupted()


def main(argv: Sequence[str] | None,
         make_estimator: Callable[[argparse.Namespace], CameraEstimator],
         prog: str = "python -m ipjax.recover_cameras") -> int:
  """The command line. Camera recovery needs the model, which the data package does not import: the caller
  passes `make_estimator` (parsed args -> estimator); `python -m ipjax.recover_cameras` is that caller for
  VGGT."""
  p = argparse.ArgumentParser(prog=prog,
                              description="World-model videos -> post-training samples (paper appendix A.5).")
  p.add_argument("src", help="folder of items: SRC/<item>/condition.json + video.mp4 or frames/")
  p.add_argument("out", help="output records directory (resumed when it exists)")
  p.add_argument("--vggt", required=True, help="VGGT Orbax checkpoint written by `python -m convert.vggt`")
  p.add_argument("--vggt-config", default=None,
                 help="its GeometryConfig: vggt-1b, tiny or a JSON file (default: what convert.vggt recorded)")
  p.add_argument("--image-width", type=int, default=None,
                 help="VGGT input width (default: the geometry stand-in's when its config is beside the "
                      "checkpoint, else 518)")
  p.add_argument("--frames", type=int, default=8, help="frames VGGT sees: the key image + N-1 video frames")
  p.add_argument("--workers", type=int, default=2, help="threads reading and decoding items ahead")
  p.add_argument("--split", default="train")
  p.add_argument("--items-per-shard", type=int, default=64)
  defaults = Checks()
  for f in dataclasses.fields(Checks):
    flag = "--" + f.name.replace("_", "-")
    if f.type in (bool, "bool"):
      p.add_argument(flag, type=lambda s: s.lower() in ("1", "true", "yes"), default=f.default,
                     help=f"check (default {f.default})")
    else:
      p.add_argument(flag, type=float, default=getattr(defaults, f.name), help=f"threshold (default {f.default})")
  a = p.parse_args(argv)
  checks = Checks(**{f.name: getattr(a, f.name) for f in dataclasses.fields(Checks)})
  name = prog.removeprefix("python -m ")
  try:
    if not os.path.isdir(a.src):
      raise FileNotFoundError(f"{a.src}: not a directory")
    if a.frames < 2:
      raise ValueError(f"--frames must be at least 2, got {a.frames}")
    estimator = make_estimator(a)
  except (FileNotFoundError, ValueError, KeyError) as e:
    print(f"{name}: error: {str(e).splitlines()[0]}", file=sys.stderr)
    return 2
  previous = signal.signal(signal.SIGTERM, _sigterm)
  try:
    rep = run(a.src, a.out, estimator, frames=a.frames, workers=a.workers, split=a.split, checks=checks,
              items_per_shard=a.items_per_shard, extra_report={"vggt": os.path.abspath(a.vggt),
                                                               "image_width": getattr(estimator, "image_width", None)})
  except (FileNotFoundError, ValueError, OSError) as e:
    print(f"{name}: error: {str(e).splitlines()[0]}", file=sys.stderr)
    return 2
  finally:
    signal.signal(signal.SIGTERM, previous)
  c = rep["counts"]
  failed = ", ".join(f"{r} {n}" for r, n in c["failed"].items())
  print(f"{rep['status']}: wrote {c['written']} samples ({c['already_written']} already there), "
        f"failed: {failed}; report {os.path.join(a.out, REPORT)}")
  return 130 if rep["status"] == "interrupted" else 0

