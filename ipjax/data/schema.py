"""The unified sample (paper appendix A.1) and its validation.

A sample is one language-conditioned viewpoint tuple: a start frame, 0-5 context frames and the
target frame (last), with per-frame RGB, camera-to-world pose (OpenCV axes: x right, y down, z
forward; metres, in the scene's world frame), pinhole intrinsics in pixels of the stored images,
optional depth and masks, the instruction, and metadata.

Pixel coordinates (intrinsics, the instruction point) are continuous with the image's top-left
corner at (0, 0): pixel (row i, column j) covers [j, j+1) x [i, i+1) and its centre is (j + 0.5, i + 0.5).
Resizing by a factor s then scales every coordinate, fx, fy, cx and cy by s, with no half-pixel terms.

Depth is planar z-depth in metres (float32), 0 where unknown. Semantic and instance masks are
non-negative integer ids (0 = nothing / background), at most 65535 (stored as 16-bit PNG).

`target_box` is an oriented 3D box in the world frame, 10 numbers:
  [cx, cy, cz, sx, sy, sz, qx, qy, qz, qw]
centre (metres), full side lengths along the box's own x, y, z axes (metres), and the box-to-world
rotation as an XYZW quaternion (unit; [0, 0, 0, 1] for an axis-aligned box). `box_corners` expands it.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

from ipjax import geometry

MAX_CONTEXT = 5
MIN_FRAMES = 2  # start + target
MAX_FRAMES = 1 + MAX_CONTEXT + 1
MAX_LABEL = 65535
POINT_SCALE = 1000  # the instruction JSON's point is in [0, 1000] relative coordinates (Qwen3-VL grounding)


class SampleError(ValueError):
  """Bad data in one sample: names the sample and the field."""

  def __init__(self, sample_id: str, field: str, message: str):
    super().__init__(f"sample {sample_id!r}: field {field!r}: {message}")
    self.sample_id = sample_id
    self.field = field
    self.message = message

  def __reduce__(self):  # so the error survives the trip from a worker process
    return type(self), (self.sample_id, self.field, self.message)


@dataclasses.dataclass
class Sample:
  """One viewpoint tuple. F = 1 start + 0..5 context + 1 target frames; index 0 start, target last.

  images: uint8 [F, H, W, 3] RGB.
  cam_to_world: float [F, 4, 4], OpenCV camera axes, metres.
  intrinsics: float [F, 3, 3], pixels of `images`.
  depth: float32 [F, H, W] planar metres (0 = unknown), or None.
  semantic, instance: integer [F, H, W] ids, or None.
  instruction: {"text": str, optional "point": [x, y]} with the point in start-image pixels.
  target_object_id: the target's instance id (as in `instance`), or None.
  target_box: float [10] oriented world box (module docstring), or None.
  meta: JSON-able extras (dataset, intent kind, generator details...).
  """

  sample_id: str
  scene_id: str
  images: np.ndarray
  cam_to_world: np.ndarray
  intrinsics: np.ndarray
  instruction: dict
  depth: np.ndarray | None = None
  semantic: np.ndarray | None = None
  instance: np.ndarray | None = None
  target_object_id: int | None = None
  target_box: np.ndarray | None = None
  meta: dict = dataclasses.field(default_factory=dict)

  @property
  def num_frames(self) -> int:
    return int(self.images.shape[0])

  @property
  def num_observed(self) -> int:
    """Frames the model sees: start and context (F - 1); the target is supervision only."""
    return self.num_frames - 1

  @property
  def num_context(self) -> int:
    return self.num_frames - 2

  @property
  def frame_size(self) -> tuple[int, int]:
    """(H, W) of every frame."""
    return int(self.images.shape[1]), int(self.images.shape[2])

  def observed_images(self) -> np.ndarray:
    """uint8 [F-1, H, W, 3]: start and context frames, without the target."""
    return self.images[:-1]

  def instruction_json(self) -> str:
    """The compact JSON the model and the VLM see, e.g. `{"text":"look at the red chair","point":[412,230]}`.

    The point, when present, is in [0, 1000] relative coordinates of the start image (x right, y down,
    rounded to integers), the convention Qwen3-VL grounds points in, so the string does not change
    when the images are resized.
    """
    point = None
    if self.instruction.get("point") is not None:
      h, w = self.frame_size
      x, y = self.instruction["point"]
      point = [int(round(x / w * POINT_SCALE)), int(round(y / h * POINT_SCALE))]
    return instruction_json(self.instruction["text"], point)

  def validate(self) -> "Sample":
    """Checks every field; raises SampleError(sample_id, field, message) at the first problem."""
    sid = self.sample_id if isinstance(self.sample_id, str) else repr(self.sample_id)

    def fail(field, message):
      raise SampleError(sid, field, message)

    if not isinstance(self.sample_id, str) or not self.sample_id:
      fail("sample_id", "must be a non-empty string")
    if not isinstance(self.scene_id, str) or not self.scene_id:
      fail("scene_id", "must be a non-empty string")

    images = self.images
    if not isinstance(images, np.ndarray):
      fail("images", f"must be a numpy array, got {type(images).__name__}")
    if images.dtype != np.uint8:
      fail("images", f"dtype must be uint8, got {images.dtype}")
    if images.ndim != 4 or images.shape[-1] != 3:
      fail("images", f"shape must be [F, H, W, 3], got {list(images.shape)}")
    f, h, w, _ = images.shape
    if not MIN_FRAMES <= f <= MAX_FRAMES:
      fail("images", f"{f} frames; a sample has 1 start + 0..{MAX_CONTEXT} context + 1 target = "
                     f"{MIN_FRAMES}..{MAX_FRAMES} frames")
    if h < 1 or w < 1:
      fail("images", f"empty frames {h}x{w}")

    c2w = _float_array(self.cam_to_world, "cam_to_world", (f, 4, 4), fail)
    if not np.allclose(c2w[:, 3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
      fail("cam_to_world", "last row must be [0, 0, 0, 1]")
    rot = c2w[:, :3, :3]
    err = np.abs(rot @ np.swapaxes(rot, -1, -2) - np.eye(3)).max(axis=(-1, -2))
    if np.any(err > 1e-4) or np.any(np.linalg.det(rot) < 0):
      bad = int(np.argmax((err > 1e-4) | (np.linalg.det(rot) < 0)))
      fail("cam_to_world", f"frame {bad}: rotation is not orthonormal with det +1 (error {err[bad]:.2g})")

    k = _float_array(self.intrinsics, "intrinsics", (f, 3, 3), fail)
    if not (np.all(k[:, 2] == [0.0, 0.0, 1.0]) and np.all(k[:, 1, 0] == 0)):
      fail("intrinsics", "must be upper triangular pinhole matrices with last row [0, 0, 1]")
    if np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
      fail("intrinsics", "focal lengths must be positive")

    if self.depth is not None:
      d = _float_array(self.depth, "depth", (f, h, w), fail)
      if np.any(d < 0):
        fail("depth", "negative depth (use 0 for unknown)")
    for name in ("semantic", "instance"):
      m = getattr(self, name)
      if m is None:
        continue
      if not isinstance(m, np.ndarray) or not np.issubdtype(m.dtype, np.integer):
        fail(name, f"must be an integer numpy array, got {getattr(m, 'dtype', type(m).__name__)}")
      if m.shape != (f, h, w):
        fail(name, f"shape must be {[f, h, w]}, got {list(m.shape)}")
      if m.size and (m.min() < 0 or m.max() > MAX_LABEL):
        fail(name, f"ids must lie in [0, {MAX_LABEL}]")

    ins = self.instruction
    if not isinstance(ins, dict):
      fail("instruction", f"must be a dict, got {type(ins).__name__}")
    extra = set(ins) - {"text", "point"}
    if extra:
      fail("instruction", f"unknown keys {sorted(extra)} (allowed: text, point)")
    if not isinstance(ins.get("text"), str) or not ins["text"].strip():
      fail("instruction.text", "must be a non-empty string")
    if ins.get("point") is not None:
      p = np.asarray(ins["point"], dtype=np.float64) if _is_numeric_seq(ins["point"]) else None
      if p is None or p.shape != (2,) or not np.all(np.isfinite(p)):
        fail("instruction.point", f"must be [x, y] finite pixel coordinates, got {ins['point']!r}")
      if not (0 <= p[0] <= w and 0 <= p[1] <= h):
        fail("instruction.point", f"{p.tolist()} lies outside the {w}x{h} start image")

    if self.target_object_id is not None:
      if isinstance(self.target_object_id, bool) or not isinstance(self.target_object_id, (int, np.integer)) \
          or self.target_object_id < 0:
        fail("target_object_id", f"must be a non-negative int or None, got {self.target_object_id!r}")
    if self.target_box is not None:
      b = _float_array(self.target_box, "target_box", (10,), fail)
      if np.any(b[3:6] <= 0):
        fail("target_box", "side lengths must be positive")
      if abs(np.linalg.norm(b[6:]) - 1) > 1e-4:
        fail("target_box", "rotation quaternion must have unit norm")
    if not isinstance(self.meta, dict):
      fail("meta", "must be a dict")
    try:
      json.dumps(self.meta)
    except (TypeError, ValueError) as e:
      fail("meta", f"not JSON-serialisable ({e})")
    return self


def instruction_json(text: str, point: list[int] | None = None) -> str:
  """The instruction string the VLM reads (`Sample.instruction_json`); point in [0, POINT_SCALE]."""
  out: dict[str, Any] = {"text": text}
  if point is not None:
    out["point"] = point
  return json.dumps(out, separators=(",", ":"), ensure_ascii=False)


def _is_numeric_seq(x) -> bool:
  try:
    np.asarray(x, dtype=np.float64)
    return True
  except (TypeError, ValueError):
    return False


def _float_array(x, field, shape, fail) -> np.ndarray:
  numeric = isinstance(x, np.ndarray) and (np.issubdtype(x.dtype, np.floating)
                                           or np.issubdtype(x.dtype, np.integer))
  if not numeric:
    fail(field, f"must be a numeric numpy array, got {getattr(x, 'dtype', type(x).__name__)}")
  if x.shape != tuple(shape):
    fail(field, f"shape must be {list(shape)}, got {list(x.shape)}")
  if not np.all(np.isfinite(x)):
    idx = np.argwhere(~np.isfinite(x))[0].tolist()
    fail(field, f"non-finite value at index {idx}")
  return x.astype(np.float64, copy=False)


def box_corners(box: np.ndarray) -> np.ndarray:
  """The 8 corners [8, 3] (world) of a `target_box` [10]; corner k has signs (bit0: x, bit1: y, bit2: z)."""
  box = np.asarray(box, dtype=np.float64)
  signs = np.array([[(k >> a & 1) * 2 - 1 for a in range(3)] for k in range(8)], dtype=np.float64)
  local = signs * (box[3:6] / 2)
  return local @ geometry.quat_to_mat(box[6:10]).T + box[:3]


def axis_aligned_box(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
  """`target_box` [10] of the axis-aligned box [lo, hi] (world corners)."""
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  return np.concatenate([(lo + hi) / 2, hi - lo, [0.0, 0.0, 0.0, 1.0]])
