"""An ingested scan turned into active-perception samples (paper section 5.1 steps a-d, appendix A.2).

`generate(scan, fused, report, cfg, writer, seed)` writes up to `cfg.samples_per_scene` samples, each:

1. target (step a): an object and one of its view templates (`ipjax.data.instructions`), and a frame of
   the real trajectory that shows it as the template asks. Candidate frames are the fused frames
   (`fuse.FusionReport.stats`, no image loaded again) where the object's mask covers at least
   `min_target_frac` of the image with its centroid within `max_centre_offset` of the image centre, and
   whose camera is consistent with the template: elevation above the look-at point within the template's
   range widened by `elevation_tol` degrees, distance (in units of the distance at which the object's
   bounding sphere fills the view, the templates' unit) within the template's range widened by the factor
   `1 + distance_tol` either way. A few of them are then checked against the object's fused voxels traced
   alone (`FusedScene.silhouette`, at `probe_width` pixels on a camera padded by half the image each side):
   at least `min_in_view` of the silhouette inside the image (not cut off), the mask at least
   `min_unoccluded` of the silhouette inside the image (not hidden behind something; the 5 cm voxels make
   the silhouette a little larger than the object), the silhouette at most `max_fill` of the image (not so
   close that it is never seen whole), and the camera centre in free space of the fused grid. Templates
   that need an object's front (front, sides, back, sit...) or a landmark relation (spatial) are not used:
   real scans annotate neither.
2. start and context (step b): the start is a frame within `window` frames of the target (at least
   `min_gap` away), in the same free space of the fused grid (`ipjax.data.visibility.SceneGrid.feasible`); in a share
   `p_hidden` of the samples (exact per scan when the scan allows it) no target pixel is visible in it,
   otherwise at least `min_start_frac` of its pixels are. Context frames (0 to `max_context`) lie between
   start and target in the sequence, one from each of equal parts of that stretch, in order from the start.
3. instruction (steps c-d): the template phrased with the object's label (`instructions.compose`), then
   handed to the `InstructionWriter` (the templates by default, a VLM with `--instructions vlm`) in one
   batch per scan. The words are ambiguous when another object has the same label; the writer may judge
   otherwise. Ambiguous words get the 2D point (the target mask pixel nearest its centroid in the start
   image, in stored pixels); a target ambiguous by its label is never given a hidden start, and a sample
   the writer finds ambiguous whose target the start does not show is dropped ("ambiguous-hidden").

Frames are stored at `width` pixels wide (height by the target frame's aspect): colour area-resampled with
the intrinsics scaled per axis; depth resampled to the stored colour pixels (nearest, each stored pixel's
ray taken into the depth image through the depth intrinsics: colour and depth share the pose); instance and
semantic masks nearest. A frame without masks in a scan with boxes gets its instance ids from the boxes
(the depth of each stored pixel back-projected and labelled by the smallest box, grown by half a voxel,
holding it).

Deterministic: everything is a function of (seed, scan id).
"""

from __future__ import annotations

import collections
import dataclasses
import math
import zlib

import cv2
import numpy as np

from ipjax import geometry
from ipjax.data import instructions as ins
from ipjax.data.ingest.fuse import (
  STRUCTURE_LABELS,
  VOXEL,
  FusedScene,
  FusionReport,
  check_frame,
  label_by_boxes,
)
from ipjax.data.ingest.phrasing import InstructionRequest, InstructionWriter, TemplateWriter
from ipjax.data.ingest.scan import Frame, Scan, ScanError, ScanObject
from ipjax.data.scene import Scene, SceneObject
from ipjax.data.schema import MAX_CONTEXT, Sample
from ipjax.data.synthetic import SynthConfig, _point_on_mask

GENERATOR = "ipjax.data.ingest"
GENERATOR_VERSION = "1.0"
BOX_GROW = VOXEL / 2  # metres a box is grown by when it labels depth points (a surface lies on its faces)
# Labels never made targets: room structure and the datasets' catch-all classes.
EXCLUDE_LABELS = (*STRUCTURE_LABELS, "object", "objects", "otherprop", "otherstructure",
                  "otherfurniture", "unknown", "unlabeled", "void", "misc")


@dataclasses.dataclass(frozen=True)
class GenConfig:
  width: int = 518  # stored frame width (the paper model's input width)
  samples_per_scene: int = 16
  max_context: int = MAX_CONTEXT
  p_hidden: float = 0.3
  window: int = 150  # frames either side of the target (paper: +-150 at 30 fps, about 5 s)
  min_gap: int = 10  # frames between start and target at least
  min_target_frac: float = SynthConfig.min_target_frac
  min_start_frac: float = SynthConfig.min_start_frac
  max_centre_offset: float = 0.3  # of the image size, mask centroid to image centre, per axis
  min_in_view: float = 0.8
  min_unoccluded: float = 0.5
  max_fill: float = 0.85
  elevation_tol: float = 10.0  # degrees
  distance_tol: float = 0.5
  probe_width: int = 96
  checks_per_target: int = 6  # candidate frames checked against the silhouette per try
  start_tries: int = 12
  exclude_labels: tuple[str, ...] = EXCLUDE_LABELS

  def __post_init__(self):
    if self.width < 8 or self.samples_per_scene < 1 or self.window < 1 or self.min_gap < 0:
      raise ValueError("width must be at least 8, samples_per_scene and window positive, min_gap not negative")
    if not 0 <= self.max_context <= MAX_CONTEXT:
      raise ValueError(f"max_context must lie in [0, {MAX_CONTEXT}]")
    if not 0 <= self.p_hidden <= 1:
      raise ValueError("p_hidden must lie in [0, 1]")


@dataclasses.dataclass
class GenReport:
  samples: int = 0
  hidden: int = 0
  reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)  # failed tries
  skipped_frames: list[tuple[str, str]] = dataclasses.field(default_factory=list)
  instruction_sources: collections.Counter = dataclasses.field(default_factory=collections.Counter)


@dataclasses.dataclass
class StoredFrame:
  """One frame at the stored size (module docstring)."""

  index: int
  frame_id: str
  image: np.ndarray  # uint8 [H, W, 3]
  cam_to_world: np.ndarray
  intrinsics: np.ndarray
  depth: np.ndarray | None
  instance: np.ndarray | None
  semantic: np.ndarray | None


def scan_rng(seed: int, scan_id: str) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(scan_id.encode())]))


def stored_size(hw: tuple[int, int], width: int) -> tuple[int, int]:
  """(H, W) of a frame of size hw stored `width` wide, keeping the aspect."""
  return max(1, int(round(width * hw[0] / hw[1]))), int(width)


def _nearest_rows(src: int, dst: int) -> np.ndarray:
  """Source index of each destination pixel centre under a resize src -> dst (nearest)."""
  return np.minimum(np.floor((np.arange(dst) + 0.5) * src / dst).astype(np.int64), src - 1)


def store_frame(index: int, frame: Frame, size: tuple[int, int], boxed: list[ScanObject]) -> StoredFrame:
  """The frame resampled to `size` = (H, W) (module docstring)."""
  h, w = frame.image.shape[:2]
  hs, ws = size
  interp = cv2.INTER_AREA if ws < w else cv2.INTER_LINEAR
  image = cv2.resize(frame.image, (ws, hs), interpolation=interp)
  k = np.asarray(frame.intrinsics, np.float64)
  ks = np.diag([ws / w, hs / h, 1.0]) @ k
  depth = None
  if frame.depth is not None:
    kd = np.asarray(frame.depth_intrinsics, np.float64)
    x = (np.arange(ws) + 0.5 - ks[0, 2]) / ks[0, 0]
    y = (np.arange(hs) + 0.5 - ks[1, 2]) / ks[1, 1]
    xx, yy = np.meshgrid(x, y)
    xx = xx - ks[0, 1] / ks[0, 0] * yy  # undo skew (zero for every dataset we read)
    ud = np.floor(kd[0, 0] * xx + kd[0, 1] * yy + kd[0, 2]).astype(np.int64)
    vd = np.floor(kd[1, 1] * yy + kd[1, 2]).astype(np.int64)
    src = np.asarray(frame.depth, np.float32)
    ok = (ud >= 0) & (ud < src.shape[1]) & (vd >= 0) & (vd < src.shape[0])
    depth = np.zeros(size, np.float32)
    depth[ok] = src[vd[ok], ud[ok]]
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
  rows, cols = _nearest_rows(h, hs), _nearest_rows(w, ws)
  instance = None if frame.instance is None else np.asarray(frame.instance)[rows][:, cols].astype(np.int32)
  semantic = None if frame.semantic is None else np.asarray(frame.semantic)[rows][:, cols].astype(np.int32)
  if instance is None and depth is not None and boxed:
    c2w = np.asarray(frame.cam_to_world, np.float64)
    cam = np.stack([xx * depth, yy * depth, depth], -1).reshape(-1, 3)
    ids = label_by_boxes(cam @ c2w[:3, :3].T + c2w[:3, 3], boxed, grow=BOX_GROW)
    instance = np.where(depth.ravel() > 0, ids, 0).reshape(size).astype(np.int32)
  return StoredFrame(index, frame.frame_id, image, np.asarray(frame.cam_to_world, np.float64), ks, depth, instance,
                     semantic)


def normalise_label(label: str) -> str:
  return " ".join(label.replace("_", " ").strip().lower().split())


def language_scene(scan: Scan, objects: list[ScanObject]) -> tuple[Scene, dict[int, SceneObject]]:
  """The objects as the templates and the naming rules of `ipjax.data.instructions` see them: category =
  the label, no colour word, no known front. Only `templates_for`, `base_words` and `ambiguous` (with
  colour off) are used on it: they read the category alone."""
  objs = {o.object_id: SceneObject(instance_id=o.object_id, category=normalise_label(o.label), colour="",
                                   rgb=(0.0, 0.0, 0.0), yaw=0.0, primitives=[], has_front=False)
          for o in objects}
  return Scene(scan.scan_id, (1.0, 1.0, 1.0), list(objs.values()), (0.0, 0.0, 0.0)), objs


def usable_templates(obj: SceneObject) -> list[ins.ViewTemplate]:
  """The object's templates a scan can check: no front (azimuth) and no landmark relation (spatial)."""
  return [t for t in ins.templates_for(obj) if t.azimuth is None and t.intent != "spatial"]


def _box_geometry(box: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float, float]:
  """(centre [3], bounding-sphere radius, half height along `up`) of a target_box."""
  rot = geometry.quat_to_mat(box[6:10])
  half = box[3:6] / 2
  return box[:3], float(np.linalg.norm(half)), float(np.abs(rot.T @ up) @ half)


def view_geometry(c2w: np.ndarray, k: np.ndarray, hw: tuple[int, int], box: np.ndarray, up: np.ndarray,
                  tpl: ins.ViewTemplate) -> tuple[float, float]:
  """(elevation in degrees of the camera above the template's look-at point, distance in units of the
  distance at which the box's bounding sphere fills the view's smaller field of view)."""
  centre, radius, half_up = _box_geometry(box, up)
  look = centre + (up * half_up if tpl.look_at == "top" else 0.0)
  v = c2w[:3, 3] - look
  dist = float(np.linalg.norm(v))
  elev = math.degrees(math.asin(np.clip(v @ up / max(dist, 1e-9), -1, 1)))
  fov = 2 * math.atan(min(hw[0] / 2 / k[1, 1], hw[1] / 2 / k[0, 0]))
  fill = radius / math.tan(fov / 2)
  return elev, dist / max(fill, 1e-9)


def consistent(tpl: ins.ViewTemplate, elev: float, dist_units: float, cfg: GenConfig) -> bool:
  e0, e1 = tpl.elevation
  d0, d1 = tpl.distance
  f = 1 + cfg.distance_tol
  return e0 - cfg.elevation_tol <= elev <= e1 + cfg.elevation_tol and d0 / f <= dist_units <= d1 * f


def _probe_camera(k: np.ndarray, hw: tuple[int, int], width: int) -> tuple[np.ndarray, tuple[int, int], int, int]:
  """(K, (H, W)) of a probe image `width` wide padded by half its size each side, and the inner offsets."""
  h, w = hw
  s = width / w
  hp, wp = max(4, int(round(h * s))), int(width)
  kp = np.diag([wp / w, hp / h, 1.0]) @ np.asarray(k, np.float64)
  oy, ox = hp // 2, wp // 2
  kp[0, 2] += ox
  kp[1, 2] += oy
  return kp, (hp + 2 * oy, wp + 2 * ox), oy, ox


class _Generator:
  def __init__(self, scan: Scan, fused: FusedScene, report: FusionReport, cfg: GenConfig,
               rng: np.random.Generator):
    from ipjax.data.visibility import SceneGrid
    self.scan, self.fused, self.report, self.cfg, self.rng = scan, fused, report, cfg, rng
    self.grid = SceneGrid(fused.occupancy)
    self.up = np.asarray(scan.up, np.float64) / np.linalg.norm(scan.up)
    self.lang, self.lang_objs = language_scene(scan, fused.objects)
    self.boxed = [o for o in fused.objects if o.box is not None]
    self.targets = [o for o in fused.objects if normalise_label(o.label) not in cfg.exclude_labels
                    and usable_templates(self.lang_objs[o.object_id])]
    self.size: tuple[int, int] | None = None
    self.cache: collections.OrderedDict[int, StoredFrame | None] = collections.OrderedDict()
    self.out = GenReport()

  def frame(self, i: int) -> StoredFrame | None:
    """Frame i at the stored size (cached); None when it fails to load (reported once)."""
    if i in self.cache:
      self.cache.move_to_end(i)
      return self.cache[i]
    try:
      f = self.scan.load(i)
      check_frame(self.scan.scan_id, f)
      if self.size is None:
        self.size = stored_size(f.image.shape[:2], self.cfg.width)
      sf = store_frame(i, f, self.size, self.boxed)
    except (ScanError, OSError, ValueError) as e:
      self.out.skipped_frames.append((self.scan.frame_ids[i], getattr(e, "message", str(e))))
      sf = None
    self.cache[i] = sf
    if len(self.cache) > 48:
      self.cache.popitem(last=False)
    return sf

  # ------------------------------------------------------------------------------------------------ target
  def target_candidates(self, obj: ScanObject) -> list[tuple[int, float]]:
    """(fused frame index, mask share) of the frames that show the object big and centred enough."""
    out = []
    for i, st in self.report.stats.items():
      got = st.of(obj.object_id)
      if got is None:
        continue
      frac, centre = got
      if frac >= self.cfg.min_target_frac and np.all(np.abs(centre - 0.5) <= self.cfg.max_centre_offset):
        out.append((i, frac))
    return out

  def pick_target(self, obj: ScanObject) -> tuple[ins.ViewTemplate, int, dict] | None:
    cands = self.target_candidates(obj)
    if not cands:
      self.out.reasons["no-visible-centred-frame"] += 1
      return None
    by_tpl = {}
    for tpl in usable_templates(self.lang_objs[obj.object_id]):
      ok = []
      for i, frac in cands:
        k, hw = self.report.cameras[i]
        elev, dist = view_geometry(self.scan.poses[i], k, hw, obj.box, self.up, tpl)
        if consistent(tpl, elev, dist, self.cfg):
          ok.append((i, frac, elev, dist))
      if ok:
        by_tpl[tpl.name] = (tpl, ok)
    if not by_tpl:
      self.out.reasons["no-frame-fits-a-template"] += 1
      return None
    names = sorted(by_tpl)
    tpl, ok = by_tpl[names[int(self.rng.integers(len(names)))]]
    order = self.rng.permutation(len(ok))[:self.cfg.checks_per_target]
    for n in order:
      i, frac, elev, dist = ok[int(n)]
      c2w = self.scan.poses[i]
      if not self.grid.feasible(c2w[:3, 3]):
        self.out.reasons["target-camera-not-free"] += 1
        continue
      k, hw = self.report.cameras[i]
      kp, hwp, oy, ox = _probe_camera(k, hw, self.cfg.probe_width)
      sil = self.fused.silhouette(obj.object_id, c2w, kp, hwp)
      inner = sil[oy:hwp[0] - oy, ox:hwp[1] - ox]
      total = int(sil.sum())
      if total == 0:
        self.out.reasons["no-fused-voxels"] += 1
        continue
      in_view = float(inner.sum()) / total
      fill = float(inner.mean())
      unoccluded = frac / max(fill, 1e-9)
      if in_view < self.cfg.min_in_view or fill > self.cfg.max_fill or unoccluded < self.cfg.min_unoccluded:
        self.out.reasons["cut-off-occluded-or-too-close"] += 1
        continue
      return tpl, i, {"target_frac": frac, "in_view": in_view, "fill": fill, "unoccluded": min(unoccluded, 1.0),
                      "elevation_deg": elev, "distance_units": dist}
    return None

  # ------------------------------------------------------------------------------------------------- start
  def pick_start(self, obj: ScanObject, t: int, hidden: bool) -> StoredFrame | None:
    cfg, n = self.cfg, len(self.scan)
    window = [i for i in range(max(0, t - cfg.window), min(n, t + cfg.window + 1)) if abs(i - t) >= max(cfg.min_gap, 1)]
    if not window:
      self.out.reasons["no-frame-in-window"] += 1
      return None
    target_c = self.scan.poses[t][:3, 3]
    order = self.rng.permutation(len(window))
    tries = 0
    for n_ in order:
      i = window[int(n_)]
      st = self.report.stats.get(i)
      if st is not None and obj.object_id in st.ids and hidden:  # cheap rejections before loading
        continue
      if st is not None and not hidden and (st.of(obj.object_id) or (0.0,))[0] < cfg.min_start_frac:
        continue
      if not self.grid.feasible(target_c, reachable_from=self.scan.poses[i][:3, 3]) \
          or not self.grid.feasible(self.scan.poses[i][:3, 3]):
        continue
      tries += 1
      if tries > cfg.start_tries:
        break
      sf = self.frame(i)
      if sf is None or sf.instance is None:
        continue
      frac = float(np.mean(sf.instance == obj.object_id))
      if (hidden and frac == 0) or (not hidden and frac >= cfg.min_start_frac):
        return sf
    self.out.reasons["no-hidden-start" if hidden else "no-visible-start"] += 1
    return None

  def context(self, s: int, t: int) -> list[StoredFrame]:
    between = list(range(s + 1, t)) if s < t else list(range(s - 1, t, -1))
    n = min(int(self.rng.integers(0, self.cfg.max_context + 1)), len(between))
    out = []
    for part in np.array_split(np.arange(len(between)), n) if n else []:
      sf = self.frame(between[int(part[int(self.rng.integers(len(part)))])])
      if sf is not None:
        out.append(sf)
    return out

  # ------------------------------------------------------------------------------------------------ sample
  def draft(self, slot: int, obj: ScanObject, hidden: bool) -> dict | None:
    picked = self.pick_target(obj)
    if picked is None:
      return None
    tpl, t, heur = picked
    target = self.frame(t)
    if target is None or target.instance is None or not (target.instance == obj.object_id).any():
      self.out.reasons["target-frame-unusable"] += 1
      return None
    start = self.pick_start(obj, t, hidden)
    if start is None:
      return None
    frames = [start] + self.context(start.index, t) + [target]
    lang = self.lang_objs[obj.object_id]
    words = ins.base_words(lang, with_colour=False)
    amb = ins.ambiguous(lang, self.lang, with_colour=False)
    text = ins.compose(tpl, words, self.rng)
    visible = bool((start.instance == obj.object_id).any())
    ii, jj = np.nonzero(target.instance == obj.object_id)
    box2d = np.array([jj.min(), ii.min(), jj.max() + 1, ii.max() + 1], np.float64)
    intent = tpl.texts[0].replace("the {obj}", "it").replace("{obj}", "it")
    req = InstructionRequest(request_id=f"{self.scan.scan_id}-{slot:03d}", dataset=self.scan.dataset,
                             label=obj.label, intent=intent, template_text=text, ambiguous=amb,
                             target_image=target.image, target_box_2d=box2d, start_image=start.image)
    return {"frames": frames, "obj": obj, "tpl": tpl, "words": words, "ambiguous": amb, "visible": visible,
            "heuristics": heur, "request": req, "hidden": hidden}

  def finish(self, d: dict, written) -> Sample | None:
    frames, obj = d["frames"], d["obj"]
    start = frames[0]
    point, how = None, "none"
    if written.ambiguous:
      if not d["visible"]:
        self.out.reasons["ambiguous-hidden"] += 1
        return None
      point, how = _point_on_mask(start.instance == obj.object_id), "point"
    has_depth = any(f.depth is not None for f in frames)
    size = start.image.shape[:2]

    def stack(name):
      if all(getattr(f, name) is None for f in frames):
        return None
      return np.stack([getattr(f, name) if getattr(f, name) is not None else np.zeros(size, np.int32)
                       for f in frames])

    sample = Sample(
        sample_id=d["request"].request_id, scene_id=self.scan.scan_id,
        images=np.stack([f.image for f in frames]), cam_to_world=np.stack([f.cam_to_world for f in frames]),
        intrinsics=np.stack([f.intrinsics for f in frames]),
        depth=np.stack([f.depth if f.depth is not None else np.zeros(size, np.float32) for f in frames])
        if has_depth else None,
        semantic=stack("semantic"), instance=stack("instance"),
        instruction={"text": written.text, **({"point": point} if point is not None else {})},
        target_object_id=int(obj.object_id), target_box=np.asarray(obj.box, np.float64),
        meta={"dataset": self.scan.dataset, "generator": GENERATOR, "generator_version": GENERATOR_VERSION,
              "scan_id": self.scan.scan_id, "intent": d["tpl"].intent, "template": d["tpl"].name,
              "target_label": obj.label, "target_words": d["words"], "ambiguous": bool(written.ambiguous),
              "ambiguous_by_label": d["ambiguous"], "disambiguation": how,
              "target_visible_in_start": d["visible"], "instruction_source": written.source,
              "instruction_reason": written.reason, "frame_ids": [f.frame_id for f in frames],
              "frame_indices": [f.index for f in frames], "heuristics": d["heuristics"]})
    return sample.validate()


def generate(scan: Scan, fused: FusedScene, report: FusionReport, cfg: GenConfig = GenConfig(),
             writer: InstructionWriter | None = None, seed: int = 0) -> tuple[list[Sample], GenReport]:
  """Samples of one scan (module docstring) and what happened while making them."""
  writer = writer or TemplateWriter()
  rng = scan_rng(seed, scan.scan_id)
  g = _Generator(scan, fused, report, cfg, rng)
  if not g.targets:
    g.out.reasons["no-target-object"] += 1
    return [], g.out
  n = cfg.samples_per_scene
  hidden_slots = set(rng.permutation(n)[:int(round(cfg.p_hidden * n))].tolist())
  unambiguous = [o for o in g.targets if not ins.ambiguous(g.lang_objs[o.object_id], g.lang, with_colour=False)]
  # Round robin over the objects in a shuffled order, so the samples spread over the scan's objects.
  pools = {False: [g.targets[i] for i in rng.permutation(len(g.targets))],
           True: [unambiguous[i] for i in rng.permutation(len(unambiguous))]}
  turn = {False: 0, True: 0}
  drafts = []
  for slot in range(n):
    hidden = slot in hidden_slots
    pool = pools[hidden]
    for _ in range(min(len(pool), 8)):  # a few objects per slot
      obj = pool[turn[hidden] % len(pool)]
      turn[hidden] += 1
      d = g.draft(slot, obj, hidden)
      if d is not None:
        drafts.append(d)
        break
    else:
      if not pool:
        g.out.reasons["no-unambiguous-target-for-hidden-start"] += 1
  written = writer.write([d["request"] for d in drafts]) if drafts else []
  if len(written) != len(drafts):
    raise ValueError(f"the instruction writer answered {len(written)} of {len(drafts)} requests")
  samples = []
  for d, w in zip(drafts, written):
    s = g.finish(d, w)
    if s is not None:
      samples.append(s)
      g.out.instruction_sources[w.source] += 1
  g.out.samples = len(samples)
  g.out.hidden = sum(not s.meta["target_visible_in_start"] for s in samples)
  return samples, g.out
