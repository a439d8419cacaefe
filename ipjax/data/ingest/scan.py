"""An ingested scan: one capture of one scene, in our conventions, read lazily frame by frame.

Every adapter (`ipjax.data.ingest.<format>`) turns its on-disk format into a `Scan`; the generation
pipeline (paper appendix A.2: target views chosen from the real trajectory by object-centric
heuristics, start and context from nearby frames) turns a `Scan` into `Sample`s. Conventions are the
unified sample format's (`ipjax.data.schema`): camera-to-world poses in OpenCV camera axes (x right,
y down, z forward), metres, in the scan's world frame; intrinsics in pixels of the array they
describe, top-left pixel corner at (0, 0); depth planar z in metres (float32, 0 = unknown); instance
and semantic ids non-negative integers (0 = nothing).

`Scan.poses` holds every kept frame's pose up front (cheap: the pipeline selects frames by pose and
only then loads images); `Scan.load(i)` reads frame i from disk. Frames whose pose is invalid
(non-finite, not a rotation) are dropped by the adapter and listed in `Scan.skipped` with the reason.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np


class ScanError(ValueError):
  """Bad data in one scan or frame: names the scan (and frame) and what is wrong."""

  def __init__(self, scan_id: str, message: str, frame_id: str | None = None):
    where = f"scan {scan_id!r}" + (f" frame {frame_id!r}" if frame_id is not None else "")
    super().__init__(f"{where}: {message}")
    self.scan_id, self.frame_id, self.message = scan_id, frame_id, message

  def __reduce__(self):  # survives the trip from a worker process
    return type(self), (self.scan_id, self.message, self.frame_id)


@dataclasses.dataclass
class Frame:
  """One posed RGB(-D) frame. Colour and depth may have different sizes and intrinsics (ScanNet, CA-1M).

  image: uint8 [H, W, 3] RGB.              intrinsics: float64 [3, 3], pixels of `image`.
  cam_to_world: float64 [4, 4] (OpenCV axes, metres).
  depth: float32 [Hd, Wd] planar metres, 0 = unknown, or None.  depth_intrinsics: [3, 3] pixels of `depth`.
  instance, semantic: integer [H, W] at the colour resolution (nearest-resized by the adapter), or None.
  """

  frame_id: str
  image: np.ndarray
  cam_to_world: np.ndarray
  intrinsics: np.ndarray
  depth: np.ndarray | None = None
  depth_intrinsics: np.ndarray | None = None
  instance: np.ndarray | None = None
  semantic: np.ndarray | None = None
  timestamp: float | None = None  # seconds, when the format records it


@dataclasses.dataclass
class ScanObject:
  """One annotated object. `object_id` is its id in the frames' `instance` masks (> 0).

  label: its category or caption ("chair", "red office chair"); box: [10] oriented world box in the
  `target_box` format of `ipjax.data.schema`, or None when the format gives none (then the pipeline
  fits one from the fused instance points).
  """

  object_id: int
  label: str
  box: np.ndarray | None = None
  semantic_id: int | None = None


@dataclasses.dataclass
class Scan:
  """One capture. `frame_ids[i]`, `poses[i]` (float64 [N, 4, 4]) describe kept frame i; `load(i)` reads it.

  up: the world's up direction as a unit vector (ScanNet after axisAlignment and CA-1M: +z; Habitat:
  +y), so the pipeline can tell floor from wall and level its templates.
  skipped: (frame_id, reason) for every frame the adapter dropped (invalid pose, missing file, ...).
  """

  scan_id: str
  dataset: str
  frame_ids: list[str]
  poses: np.ndarray
  load: Callable[[int], Frame]
  objects: list[ScanObject] = dataclasses.field(default_factory=list)
  up: np.ndarray = dataclasses.field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
  skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
  meta: dict = dataclasses.field(default_factory=dict)

  def __len__(self) -> int:
    return len(self.frame_ids)
