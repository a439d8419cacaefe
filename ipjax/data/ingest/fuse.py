"""Per-scan occupancy from depth fusion: the grid the generation pipeline checks views on and the evaluator
scores real scans on (paper appendix A.2; VM-F1, feasibility and constraint violation of `ipjax.metrics`).

Over 500 lines on purpose: fusion, the per-voxel instance vote, box fitting and the grid's save/load form
one on-disk contract (`Occupancy`) that the generator and the evaluator must read the same way.

`fuse(scan, cfg)` reads up to `cfg.max_frames` frames of a `Scan` (evenly spaced over the capture) once
and builds an `Occupancy` at the metrics' voxel pitch (`VOXEL`, the synthetic grids' own 5 cm):

- hits: every `stride`-th depth pixel per axis (depth in (`min_depth`, `max_depth`]) is back-projected at
  the depth intrinsics; the voxel it lands in counts one hit per frame. By default the stride is the
  largest that keeps neighbouring samples at most a voxel apart at `max_depth` (`auto_stride`: 4 for
  ScanNet's 640 x 480 depth), so subsampling loses no voxel.
- free space: a voxel is seen through by a frame when its centre projects (camera in front) onto a depth
  pixel whose depth exceeds the centre's own planar depth by more than `carve_margin` voxels (depth
  capped at `max_depth`); the test runs per voxel against the frame's depth image sampled on the same
  stride, which leaves no holes between rays however far the surface is.
- a hit voxel stays occupied unless frames saw through it far more often than they hit it
  (hits < `hit_ratio` * seen-through: a flying pixel at a depth edge, a moved object); occupancy wins
  otherwise, so grazing views never erode a surface.
- where the camera stood is free: every kept frame's centre and the segment to the next centre (when
  closer than `link_distance`: a real move, not a relocalisation jump) are free, so the whole trajectory
  is one 6-connected free region even where the depth saw nothing (a camera right at a surface).
- unknown (never observed) space is OCCUPIED. The metrics' grids have filled interiors and a room shell
  outside the walls; a fused grid gets both from this rule: object interiors and everything behind the
  walls were never seen, so a camera there is infeasible (outside the start camera's observed free
  space) or in collision (near unobserved space), and a visibility ray ends where the scan's knowledge
  ends. Surface voxels (`ipjax.data.visibility.surface_mask`) are then the observed surfaces plus the boundary of
  the observed free space; a camera inside the observed region sees mostly real surfaces.

Per occupied hit voxel, the instance id is the majority of the ids its hits saw in the frames' instance
masks (id 0, unlabelled, does not vote). Scans without masks (CA-1M gives boxes and captions) label a hit
voxel by the smallest annotated box holding its centre. Objects without a box get one fitted to their
voxels: upright (about the scan's `up`), turned to the smallest footprint.

Per fused frame the report keeps, per instance, its share of the frame's pixels and the mask centroid
(normalised to [0, 1]), and the frame's colour intrinsics and size: what target selection ranks frames by
before loading any image again.

Cost: one pass over the frames; per frame the hit points (~(W/stride)(H/stride)) and the voxels of the
box spanned by the camera and its hit points. 300 frames of 640 x 480 (auto stride 4) fused in 14 s on a
2-core machine under load 5 (the time of every scan is in its report); `max_frames` and `stride` trade it
against coverage.

`FusedScene` is what the evaluator loads for an ingested scan (`load_scene`): the grid, the per-voxel
instance ids, the objects, and `render` (depth, instance and a shaded image traced through the grid,
standing in for the synthetic renderer). Files in OUT/scenes/: `<id>.occ.npz` (`Occupancy.load`, as
the synthetic data writes), `<id>.inst.npz` (instance ids of the labelled voxels) and `<id>.scan.json`
(objects, up, fusion stats), written last: a scene without it is incomplete.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time

import numpy as np

from ipjax import geometry
from ipjax.data.ingest.scan import Frame, Scan, ScanError, ScanObject
from ipjax.data.render import Render, camera_rays
from ipjax.data.scene import Occupancy
from ipjax.data.schema import MAX_LABEL, box_corners
from ipjax.data.synthetic import SCENES_DIR, SynthConfig

VOXEL = SynthConfig.voxel  # the metrics' pitch: ingested grids are scored exactly like the synthetic ones
FUSED_SUFFIX = ".scan.json"
STRUCTURE_LABELS = ("floor", "wall", "ceiling")  # room surfaces: in the grid, not objects on a map or targets
_KEY_BITS = 21  # voxel keys pack (x, y, z) lattice indices, +-2^20 voxels (52 km at 5 cm) per axis
_KEY_OFF = 1 << (_KEY_BITS - 1)


@dataclasses.dataclass(frozen=True)
class FuseConfig:
  voxel: float = VOXEL
  max_frames: int = 300  # frames fused, evenly spaced over the capture
  stride: int | None = None  # depth pixels used, per axis; None: `auto_stride` per frame
  min_depth: float = 0.1  # metres
  max_depth: float = 6.0  # metres: consumer depth (ScanNet's structured light, LiDAR) is poor beyond
  carve_margin: float = 1.0  # voxels a seen-through voxel's centre lies in front of the surface
  hit_ratio: float = 0.2  # a hit voxel is freed when seen through more than 1 / hit_ratio times per hit
  link_distance: float = 0.5  # metres: consecutive cameras closer than this moved through free space
  pad: int = 2  # voxels of unknown (occupied) border around everything observed

  def __post_init__(self):
    if self.voxel <= 0 or self.max_frames < 1 or (self.stride is not None and self.stride < 1) \
        or not 0 < self.min_depth < self.max_depth:
      raise ValueError("FuseConfig: voxel, max_frames, stride must be positive and 0 < min_depth < max_depth")


@dataclasses.dataclass
class FrameStats:
  """Per instance seen in one fused frame: `ids` [n], `frac` [n] (share of the frame's pixels) and `centre`
  [n, 2] (mask centroid x, y, normalised to [0, 1])."""

  ids: np.ndarray
  frac: np.ndarray
  centre: np.ndarray

  def of(self, instance_id: int) -> tuple[float, np.ndarray] | None:
    hit = np.flatnonzero(self.ids == instance_id)
    if len(hit) == 0:
      return None
    k = int(hit[0])
    return float(self.frac[k]), self.centre[k]


@dataclasses.dataclass
class FusionReport:
  fused: list[int]  # kept-frame indices fused, in order
  stats: dict[int, FrameStats]  # by kept-frame index (every frame read, with or without depth)
  cameras: dict[int, tuple[np.ndarray, tuple[int, int]]]  # colour K [3, 3] and (H, W), by kept-frame index
  skipped: list[tuple[str, str]]  # (frame id, reason) of frames that failed to load or had no depth
  dropped_objects: list[tuple[int, str]]  # (object id, reason)
  seconds: float
  counts: dict


@dataclasses.dataclass
class FusedScene:
  """An ingested scan as the evaluator sees it (module docstring). `instance`: int32 [X, Y, Z] ids of the
  occupied voxels (0: none); `objects`: every object with a box (annotated or fitted)."""

  scene_id: str
  dataset: str
  occupancy: Occupancy
  instance: np.ndarray
  objects: list[ScanObject]
  up: np.ndarray
  meta: dict = dataclasses.field(default_factory=dict)

  def object(self, object_id: int) -> ScanObject:
    for o in self.objects:
      if o.object_id == object_id:
        return o
    raise KeyError(f"scan {self.scene_id}: no object with id {object_id}")

  def object_voxels(self, object_id: int) -> np.ndarray:
    """Indices [N, 3] of the voxels labelled `object_id`."""
    return np.argwhere(self.instance == object_id)

  def extent(self) -> tuple[np.ndarray, np.ndarray]:
    """World corners (lo [3], hi [3]) of the grid."""
    occ = self.occupancy
    return occ.origin.copy(), occ.origin + np.array(occ.grid.shape) * occ.voxel

  def map_axes(self) -> tuple[int, int]:
    """The two world axes of a top-down map: those least aligned with `up` ((0, 1) for z up)."""
    a, b = sorted(int(i) for i in np.argsort(np.abs(self.up))[:2])
    return a, b

  def footprints(self) -> tuple[list[int], list[tuple[np.ndarray, np.ndarray]]]:
    """(object ids, (lo [2], hi [2]) bounds of their boxes on `map_axes`), room surfaces left out."""
    axes = list(self.map_axes())
    objs = [o for o in self.objects if o.label.strip().lower() not in STRUCTURE_LABELS]
    corners = [box_corners(o.box)[:, axes] for o in objs]
    return [o.object_id for o in objs], [(c.min(0), c.max(0)) for c in corners]

  # -------------------------------------------------------------------------------------------- rendering
  def render(self, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
             shade: bool = True) -> Render:
    """Depth, instance and semantic ids of the first occupied voxel along each pixel-centre ray (the
    metrics' own traversal, `ipjax.data.visibility.grid_depth`), and when `shade` a grey image lit by depth and tinted
    by instance: the stand-in for the synthetic renderer (target visibility, galleries)."""
    from ipjax.data.visibility import grid_depth
    hw = (int(hw[0]), int(hw[1]))
    depth = grid_depth(self.occupancy, cam_to_world, intrinsics, hw)
    instance = _ids_at_hits(self.occupancy, self.instance, cam_to_world, intrinsics, hw, depth)
    sem = np.zeros(max([o.object_id for o in self.objects] + [int(instance.max())]) + 1, np.int32)
    for o in self.objects:
      sem[o.object_id] = o.semantic_id or 0
    hit = np.isfinite(depth)
    rgb = np.zeros(hw + (3,), np.uint8)
    if shade:
      light = np.where(hit, 0.25 + 0.75 * np.exp(-np.where(hit, depth, 0.0) / 4.0), 0.0)
      tint = _id_colours(instance)
      rgb = np.clip(light[..., None] * tint * 255.0, 0, 255).astype(np.uint8)
    return Render(rgb=rgb, depth=np.where(hit, depth, 0.0).astype(np.float32), instance=instance,
                  semantic=sem[instance])

  def silhouette(self, object_id: int, cam_to_world: np.ndarray, intrinsics: np.ndarray,
                 hw: tuple[int, int]) -> np.ndarray:
    """Bool [H, W]: pixels whose ray meets one of the object's voxels, nothing else in the way (the object
    alone, traced through a grid cropped to it)."""
    from ipjax.data.visibility import grid_depth
    idx = self.object_voxels(object_id)
    if len(idx) == 0:
      return np.zeros(tuple(hw), bool)
    lo, hi = idx.min(0), idx.max(0) + 1
    crop = self.instance[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] == object_id
    occ = Occupancy(crop, self.occupancy.origin + lo * self.occupancy.voxel, self.occupancy.voxel)
    return np.isfinite(grid_depth(occ, cam_to_world, intrinsics, tuple(hw)))

  # -------------------------------------------------------------------------------------------------- I/O
  def save(self, scenes_dir: str) -> None:
    """Writes the three files (module docstring), each atomically, the JSON last."""
    os.makedirs(scenes_dir, exist_ok=True)
    base = os.path.join(scenes_dir, self.scene_id)
    tmp = f"{base}.tmp{os.getpid()}"
    self.occupancy.save(tmp + ".occ.npz")
    os.replace(tmp + ".occ.npz", base + ".occ.npz")
    flat = np.flatnonzero(self.instance)
    np.savez_compressed(tmp + ".inst.npz", index=flat.astype(np.int64),
                        ids=self.instance.ravel()[flat].astype(np.uint16))
    os.replace(tmp + ".inst.npz", base + ".inst.npz")
    doc = {"scene_id": self.scene_id, "dataset": self.dataset, "up": self.up.tolist(), "meta": self.meta,
           "objects": [{"object_id": o.object_id, "label": o.label, "semantic_id": o.semantic_id,
                        "box": None if o.box is None else np.asarray(o.box, np.float64).tolist()}
                       for o in self.objects]}
    with open(tmp + FUSED_SUFFIX, "w") as f:
      json.dump(doc, f, separators=(",", ":"))
    os.replace(tmp + FUSED_SUFFIX, base + FUSED_SUFFIX)

  @classmethod
  def load(cls, scenes_dir: str, scene_id: str) -> FusedScene:
    base = os.path.join(scenes_dir, scene_id)
    with open(base + FUSED_SUFFIX) as f:
      doc = json.load(f)
    occ = Occupancy.load(base + ".occ.npz")
    instance = np.zeros(occ.grid.size, np.int32)
    with np.load(base + ".inst.npz", allow_pickle=False) as z:
      instance[z["index"]] = z["ids"]
    objects = [ScanObject(o["object_id"], o["label"], None if o["box"] is None else np.asarray(o["box"]),
                          o.get("semantic_id")) for o in doc["objects"]]
    return cls(doc["scene_id"], doc["dataset"], occ, instance.reshape(occ.grid.shape), objects,
               np.asarray(doc["up"], np.float64), doc.get("meta", {}))


def load_scene(data_dir: str, scene_id: str):
  """(scene, occupancy) of a scene stored beside a dataset: the synthetic `Scene` for the built-in data
  (`ipjax.data.synthetic.load_scene`), the `FusedScene` for an ingested scan."""
  from ipjax.data.synthetic import load_scene as load_synthetic
  base = os.path.join(data_dir, SCENES_DIR, scene_id)
  if os.path.exists(base + ".json"):
    return load_synthetic(data_dir, scene_id)
  if os.path.exists(base + FUSED_SUFFIX):
    fused = FusedScene.load(os.path.join(data_dir, SCENES_DIR), scene_id)
    return fused, fused.occupancy
  raise FileNotFoundError(f"{data_dir}: no scene {scene_id!r} in {SCENES_DIR}/")


def render_view(scene, cam_to_world: np.ndarray, intrinsics: np.ndarray, hw: tuple[int, int],
                shade: bool = True) -> Render:
  """A view of either kind of scene `load_scene` returns: the synthetic renderer, or the fused grid."""
  if isinstance(scene, FusedScene):
    return scene.render(cam_to_world, intrinsics, hw, shade=shade)
  from ipjax.data.render import render
  return render(scene, cam_to_world, intrinsics, hw, shade=shade)


# ================================================================================================ fusion

def fused_frame_indices(n: int, max_frames: int) -> list[int]:
  """At most `max_frames` kept-frame indices evenly spaced over [0, n) (all of them when n is smaller)."""
  if n <= max_frames:
    return list(range(n))
  return sorted({int(round(x)) for x in np.linspace(0, n - 1, max_frames)})


def check_frame(scan_id: str, frame: Frame) -> None:
  """Raises ScanError for a frame the pipeline cannot use (names the frame and the problem)."""
  fid = frame.frame_id
  img = frame.image
  if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
    raise ScanError(scan_id, f"image must be uint8 [H, W, 3], got {getattr(img, 'shape', None)}", fid)
  h, w = img.shape[:2]
  for name in ("instance", "semantic"):
    m = getattr(frame, name)
    if m is not None and m.shape != (h, w):
      raise ScanError(scan_id, f"{name} mask {list(m.shape)} is not the colour size {[h, w]}", fid)
  c2w = np.asarray(frame.cam_to_world, np.float64)
  if c2w.shape != (4, 4) or not np.all(np.isfinite(c2w)):
    raise ScanError(scan_id, "pose must be a finite [4, 4] matrix", fid)
  if frame.depth is not None:
    d = frame.depth
    if d.ndim != 2 or frame.depth_intrinsics is None:
      raise ScanError(scan_id, f"depth must be [H, W] with its intrinsics, got {list(d.shape)}", fid)
    kd = np.asarray(frame.depth_intrinsics, np.float64)
    if not (0 < kd[0, 2] < d.shape[1] and 0 < kd[1, 2] < d.shape[0]):
      raise ScanError(scan_id, f"depth {d.shape[1]}x{d.shape[0]}: principal point ({kd[0, 2]:.1f}, "
                               f"{kd[1, 2]:.1f}) outside it (wrong size or intrinsics)", fid)


def auto_stride(kd: np.ndarray, cfg: FuseConfig) -> int:
  """The largest depth-pixel stride whose samples stay a voxel apart or closer out to `max_depth`
  (4 for ScanNet's 640 x 480 depth, 1 for a 256 x 192 iPhone LiDAR map)."""
  return max(1, int(cfg.voxel * min(kd[0, 0], kd[1, 1]) / cfg.max_depth))


def _keys(ijk: np.ndarray) -> np.ndarray:
  """Packs integer lattice indices [N, 3] into int64 keys [N]."""
  k = ijk.astype(np.int64) + _KEY_OFF
  return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def _unkeys(keys: np.ndarray) -> np.ndarray:
  mask = (1 << _KEY_BITS) - 1
  return np.stack([(keys >> (2 * _KEY_BITS)) & mask, (keys >> _KEY_BITS) & mask, keys & mask], 1) - _KEY_OFF


@dataclasses.dataclass
class _FrameObs:
  c2w: np.ndarray
  kd: np.ndarray
  stride: int
  depth_hw: tuple[int, int]
  depth: np.ndarray  # float32 [Hd / stride, Wd / stride]: depth samples (0 = none), capped at max_depth
  keys: np.ndarray  # int64 [n] unique hit voxel keys
  vote_keys: np.ndarray  # int64 [m] (key, id) pairs with counts
  vote_ids: np.ndarray
  vote_counts: np.ndarray
  lo: np.ndarray  # [3] lattice bounds of the hits and the camera
  hi: np.ndarray


def _observe(frame: Frame, cfg: FuseConfig, objects: list[ScanObject]) -> tuple[_FrameObs | None, FrameStats]:
  """Hit voxels, instance votes and the frame's per-instance stats (module docstring)."""
  c2w = np.asarray(frame.cam_to_world, np.float64)
  h, w = frame.image.shape[:2]
  inst = frame.instance
  stats = _mask_stats(inst) if inst is not None else None
  if frame.depth is None:
    return None, stats if stats is not None else _empty_stats()
  kd = np.asarray(frame.depth_intrinsics, np.float64)
  s = cfg.stride or auto_stride(kd, cfg)
  d = np.asarray(frame.depth, np.float32)[s // 2::s, s // 2::s]
  d = np.where(np.isfinite(d) & (d > cfg.min_depth), d, 0.0).astype(np.float32)
  hd, wd = frame.depth.shape
  v, u = np.nonzero((d > 0) & (d <= cfg.max_depth))
  z = d[v, u].astype(np.float64)
  uu, vv = s * u + s // 2 + 0.5, s * v + s // 2 + 0.5  # the samples' pixel centres in the depth image
  cam = np.stack([(uu - kd[0, 2]) / kd[0, 0] * z, (vv - kd[1, 2]) / kd[1, 1] * z, z], 1)
  world = cam @ c2w[:3, :3].T + c2w[:3, 3]
  ijk = np.floor(world / cfg.voxel).astype(np.int64)
  keys = _keys(ijk)
  ids = np.zeros(len(z), np.int64)
  if inst is not None:
    # The id at the colour pixel the point projects to: colour and depth share the pose, not the intrinsics.
    k = np.asarray(frame.intrinsics, np.float64)
    cu = np.floor(k[0, 0] * cam[:, 0] / z + k[0, 2]).astype(np.int64)
    cv = np.floor(k[1, 1] * cam[:, 1] / z + k[1, 2]).astype(np.int64)
    ok = (cu >= 0) & (cu < w) & (cv >= 0) & (cv < h)
    ids[ok] = inst[cv[ok], cu[ok]]
  elif objects:
    ids = label_by_boxes(world, objects, cfg.voxel / 2)
    k = np.asarray(frame.intrinsics, np.float64)
    stats = _point_stats(ids, k[0, 0] * cam[:, 0] / z + k[0, 2], k[1, 1] * cam[:, 1] / z + k[1, 2], (h, w),
                         len(d.ravel()))
  ukeys, inv = np.unique(keys, return_inverse=True)
  voted = ids > 0
  # (voxel, id) pairs through the voxels' rank among this frame's keys (a packed key times the id overflows).
  pairs, counts = np.unique(inv[voted] * (MAX_LABEL + 1) + ids[voted], return_counts=True)
  centre_ijk = np.floor(c2w[:3, 3] / cfg.voxel).astype(np.int64)
  lo = np.minimum(ijk.min(0), centre_ijk) if len(ijk) else centre_ijk
  hi = np.maximum(ijk.max(0), centre_ijk) if len(ijk) else centre_ijk
  depth = np.minimum(d, cfg.max_depth)
  obs = _FrameObs(c2w, kd, s, (hd, wd), depth, ukeys, ukeys[pairs // (MAX_LABEL + 1)], pairs % (MAX_LABEL + 1),
                  counts, lo, hi)
  return obs, stats if stats is not None else _empty_stats()


def _empty_stats() -> FrameStats:
  return FrameStats(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2)))


def _mask_stats(inst: np.ndarray) -> FrameStats:
  h, w = inst.shape
  flat = inst.ravel().astype(np.int64)
  counts = np.bincount(flat)
  ids = np.flatnonzero(counts)
  ids = ids[ids > 0]
  if len(ids) == 0:
    return _empty_stats()
  jj = np.tile(np.arange(w) + 0.5, h)
  ii = np.repeat(np.arange(h) + 0.5, w)
  cx = np.bincount(flat, weights=jj)[ids] / counts[ids] / w
  cy = np.bincount(flat, weights=ii)[ids] / counts[ids] / h
  return FrameStats(ids, counts[ids] / flat.size, np.stack([cx, cy], 1))


def _point_stats(ids: np.ndarray, u: np.ndarray, v: np.ndarray, hw: tuple[int, int], n_samples: int) -> FrameStats:
  """Per-instance stats from depth samples labelled by boxes (scans without masks)."""
  h, w = hw
  keep = ids > 0
  ids, u, v = ids[keep], u[keep], v[keep]
  if len(ids) == 0:
    return _empty_stats()
  out_ids = np.unique(ids)
  frac = np.array([(ids == i).sum() for i in out_ids]) / max(n_samples, 1)
  centre = np.array([[u[ids == i].mean() / w, v[ids == i].mean() / h] for i in out_ids])
  return FrameStats(out_ids, frac, centre)


def label_by_boxes(points: np.ndarray, objects: list[ScanObject], grow: float = 0.0) -> np.ndarray:
  """Ids [N] of the smallest object box (grown by `grow` metres per side) holding each point [N, 3]; 0: none."""
  ids = np.zeros(len(points), np.int64)
  best = np.full(len(points), np.inf)
  for o in objects:
    if o.box is None:
      continue
    b = np.asarray(o.box, np.float64)
    rot = geometry.quat_to_mat(b[6:10])
    local = (points - b[:3]) @ rot
    inside = np.all(np.abs(local) <= b[3:6] / 2 + grow, axis=1)
    vol = float(np.prod(b[3:6]))
    take = inside & (vol < best)
    ids[take], best[take] = o.object_id, vol
  return ids


def fit_box(centres: np.ndarray, up: np.ndarray, voxel: float) -> np.ndarray:
  """Upright oriented box [10] (schema target_box) around voxel centres [N, 3]: one axis along `up`, the
  horizontal ones turned (in 1 degree steps) to the smallest footprint area; extents grown by half a voxel
  so the box covers the voxels, not just their centres."""
  up = np.asarray(up, np.float64) / np.linalg.norm(up)
  seed = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
  a = seed - up * (seed @ up)
  a /= np.linalg.norm(a)
  b = np.cross(up, a)
  flat = np.stack([centres @ a, centres @ b], 1)  # [N, 2] horizontal coordinates
  angles = np.deg2rad(np.arange(0.0, 90.0, 1.0))
  turned = flat[None] @ np.stack([np.stack([np.cos(angles), np.sin(angles)], 1),
                                  np.stack([-np.sin(angles), np.cos(angles)], 1)], 2)  # [A, N, 2]
  area = np.prod(np.ptp(turned, axis=1) + voxel, axis=1)
  th = angles[int(np.argmin(area))]
  ax1 = math.cos(th) * a + math.sin(th) * b
  ax2 = np.cross(up, ax1)
  rot = np.stack([ax1, ax2, up], 1)  # box-to-world, right-handed (ax1 x ax2 = up)
  local = centres @ rot
  lo, hi = local.min(0) - voxel / 2, local.max(0) + voxel / 2
  centre = rot @ ((lo + hi) / 2)
  return np.concatenate([centre, hi - lo, geometry.mat_to_quat(rot)])


def _carve(through: np.ndarray, origin_ijk: np.ndarray, obs: _FrameObs, cfg: FuseConfig) -> None:
  """Adds one to `through` for every voxel this frame saw through (module docstring)."""
  shape = np.array(through.shape)
  lo = np.clip(obs.lo - origin_ijk, 0, shape)
  hi = np.clip(obs.hi - origin_ijk + 1, 0, shape)
  if np.any(hi <= lo):
    return
  w2c = geometry.invert_rigid(obs.c2w)
  axes = [((np.arange(lo[a], hi[a]) + origin_ijk[a] + 0.5) * cfg.voxel).astype(np.float32) for a in range(3)]
  # Camera coordinates as sums of per-axis terms: no [X, Y, Z, 3] array of centres.
  r = w2c[:3, :3].astype(np.float32)
  t = w2c[:3, 3].astype(np.float32)
  pc = [r[c, 0] * axes[0][:, None, None] + r[c, 1] * axes[1][None, :, None] + r[c, 2] * axes[2][None, None, :]
        + t[c] for c in range(3)]
  z = pc[2]
  kd, s = obs.kd, obs.stride
  with np.errstate(divide="ignore", invalid="ignore"):
    u = (kd[0, 0] * pc[0] / z + kd[0, 2]).astype(np.float32)
    v = (kd[1, 1] * pc[1] / z + kd[1, 2]).astype(np.float32)
  hd, wd = obs.depth_hw
  ok = (z > 1e-3) & (u >= 0) & (u < wd) & (v >= 0) & (v < hd)
  jj = np.clip(np.floor(u[ok] / s).astype(np.int64), 0, obs.depth.shape[1] - 1)
  ii = np.clip(np.floor(v[ok] / s).astype(np.int64), 0, obs.depth.shape[0] - 1)
  free = z[ok] < obs.depth[ii, jj] - cfg.carve_margin * cfg.voxel
  view = through[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
  sel = np.zeros(view.shape, bool)
  sel[ok] = free
  view[sel] += 1


def _trajectory_free(poses: np.ndarray, origin_ijk: np.ndarray, shape: tuple[int, int, int],
                     cfg: FuseConfig) -> np.ndarray:
  """Bool grid: the voxels of every camera centre and of the segments between consecutive close ones."""
  centres = np.asarray(poses, np.float64)[:, :3, 3]
  pts = [centres]
  for a, b in zip(centres[:-1], centres[1:]):
    dist = float(np.linalg.norm(b - a))
    if 0 < dist <= cfg.link_distance:
      n = int(math.ceil(dist / (cfg.voxel / 4))) + 1
      pts.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
  ijk = np.floor(np.concatenate(pts) / cfg.voxel).astype(np.int64) - origin_ijk
  ok = np.all((ijk >= 0) & (ijk < np.array(shape)), axis=1)
  out = np.zeros(shape, bool)
  out[tuple(ijk[ok].T)] = True
  return out


def fuse(scan: Scan, cfg: FuseConfig = FuseConfig(), progress=None) -> tuple[FusedScene, FusionReport]:
  """The fused scene of a scan and the report (module docstring). `progress(n)` is called per frame.

  A frame that fails to load (ScanError, OSError, ValueError) or fails `check_frame` is skipped and
  listed in the report; a scan with no usable depth raises ScanError.
  """
  t0 = time.perf_counter()
  indices = fused_frame_indices(len(scan), cfg.max_frames)
  observations: list[_FrameObs] = []
  stats: dict[int, FrameStats] = {}
  cameras: dict[int, tuple[np.ndarray, tuple[int, int]]] = {}
  skipped: list[tuple[str, str]] = []
  fused: list[int] = []
  no_depth = 0
  boxed = [o for o in scan.objects if o.box is not None]
  any_masks = False
  for i in indices:
    try:
      frame = scan.load(i)
      check_frame(scan.scan_id, frame)
    except (ScanError, OSError, ValueError) as e:
      skipped.append((scan.frame_ids[i], getattr(e, "message", str(e))))
      if progress:
        progress(1)
      continue
    any_masks |= frame.instance is not None
    obs, st = _observe(frame, cfg, boxed)
    stats[i] = st
    cameras[i] = (np.asarray(frame.intrinsics, np.float64), tuple(frame.image.shape[:2]))
    if obs is None:
      no_depth += 1
    else:
      observations.append(obs)
      fused.append(i)
    if progress:
      progress(1)
  if not observations:
    raise ScanError(scan.scan_id, f"no frame with usable depth among {len(indices)} read "
                                  f"({len(skipped)} failed, {no_depth} without depth)")

  centres_ijk = np.floor(np.asarray(scan.poses)[:, :3, 3] / cfg.voxel).astype(np.int64)
  lo = np.minimum(np.min([o.lo for o in observations], 0), centres_ijk.min(0)) - cfg.pad
  hi = np.maximum(np.max([o.hi for o in observations], 0), centres_ijk.max(0)) + cfg.pad
  shape = tuple(int(x) for x in hi - lo + 1)
  n_vox = int(np.prod(shape))

  def flat_of(keys):
    ijk = _unkeys(keys) - lo
    return np.ravel_multi_index(tuple(ijk.T), shape)

  hits = np.zeros(n_vox, np.uint16)
  through = np.zeros(shape, np.uint16)
  vote_flat, vote_ids, vote_counts = [], [], []
  for obs in observations:
    hits[flat_of(obs.keys)] += 1
    _carve(through, lo, obs, cfg)
    vote_flat.append(flat_of(obs.vote_keys))
    vote_ids.append(obs.vote_ids)
    vote_counts.append(obs.vote_counts)
  hits = hits.reshape(shape)
  solid = (hits > 0) & (hits >= cfg.hit_ratio * through)
  free = ((through > 0) & ~solid) | _trajectory_free(scan.poses, lo, shape, cfg)
  occ = Occupancy(~free, lo * cfg.voxel, cfg.voxel)

  # Majority instance id per voxel: sum the per-frame (voxel, id) counts, keep each voxel's largest.
  instance = np.zeros(n_vox, np.int32)
  vf = np.concatenate(vote_flat)
  if len(vf):
    pair = vf * (MAX_LABEL + 1) + np.concatenate(vote_ids)
    upair, inv = np.unique(pair, return_inverse=True)
    total = np.bincount(inv, weights=np.concatenate(vote_counts))
    pf, pid = upair // (MAX_LABEL + 1), upair % (MAX_LABEL + 1)
    order = np.lexsort((total, pf))  # by voxel, then count ascending: the last of each voxel wins
    last = np.r_[pf[order][1:] != pf[order][:-1], True]
    instance[pf[order][last]] = pid[order][last]
  instance = instance.reshape(shape)
  if not any_masks and boxed:
    hit_idx = np.argwhere(solid)
    instance[tuple(hit_idx.T)] = label_by_boxes(occ.origin + (hit_idx + 0.5) * cfg.voxel, boxed, cfg.voxel / 2)
  instance[~occ.grid] = 0

  objects, dropped = [], []
  for o in scan.objects:
    box = o.box
    if box is None:
      idx = np.argwhere(instance == o.object_id)
      if len(idx) == 0:
        dropped.append((o.object_id, "no box and no fused voxels"))
        continue
      box = fit_box(occ.origin + (idx + 0.5) * cfg.voxel, scan.up, cfg.voxel)
    objects.append(dataclasses.replace(o, box=np.asarray(box, np.float64)))
  seconds = time.perf_counter() - t0
  counts = {"frames": len(scan), "frames_read": len(indices), "frames_fused": len(fused),
            "frames_failed": len(skipped), "frames_without_depth": no_depth, "grid_shape": list(shape),
            "voxels_hit": int(solid.sum()), "voxels_free": int(free.sum()),
            "voxels_labelled": int((instance > 0).sum()), "objects": len(objects),
            "objects_dropped": len(dropped), "seconds": round(seconds, 2)}
  scene = FusedScene(scan.scan_id, scan.dataset, occ, instance, objects, np.asarray(scan.up, np.float64),
                     meta={"fusion": {**dataclasses.asdict(cfg), **counts}})
  return scene, FusionReport(fused, stats, cameras, skipped, dropped, seconds, counts)


# ================================================================================================ helpers

def _ids_at_hits(occ: Occupancy, instance: np.ndarray, cam_to_world, intrinsics, hw, depth) -> np.ndarray:
  """Instance ids [H, W] of the voxels the rays first hit (`depth` is where each ray enters its voxel)."""
  origin, dirs = camera_rays(cam_to_world, intrinsics, hw)
  hit = np.isfinite(depth)
  out = np.zeros(hw, np.int32)
  if not hit.any():
    return out
  # A step of a thousandth of a voxel past the entry lies inside the hit voxel.
  p = origin + dirs[hit] * (depth[hit] + 1e-3 * occ.voxel)[:, None]
  idx = np.clip(occ.index(p), 0, np.array(occ.grid.shape) - 1)
  out[hit] = instance[idx[:, 0], idx[:, 1], idx[:, 2]]
  return out


def _id_colours(instance: np.ndarray) -> np.ndarray:
  """A fixed pale tint [H, W, 3] per instance id (grey for 0), for shaded grid views."""
  ids = instance.astype(np.uint64)
  h = (ids * np.uint64(2654435761)) % np.uint64(1 << 24)
  rgb = np.stack([(h >> np.uint64(s)) & np.uint64(255) for s in (0, 8, 16)], -1).astype(np.float64) / 255.0
  rgb = 0.55 + 0.45 * rgb
  return np.where(instance[..., None] > 0, rgb, 0.8)
