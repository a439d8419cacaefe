"""The built-in dataset: procedural indoor scenes turned into active-perception samples.

    python -m ipjax.data.synthetic --out data/synth --scenes 200 --samples-per-scene 8 --workers 2

Per scene (`ipjax.data.scenegen`): a furnished room, its 5 cm occupancy grid (interiors filled) and
floor plan. Per sample (paper section 5.1, HSSD-style):

1. target: a furniture object and one of its view templates (`ipjax.data.instructions`): the camera
   is placed at a sampled azimuth / elevation / distance around the template's look-at point, on a
   free floor cell (collision-free by at least the robot radius), and kept only if the target covers
   enough of a low-resolution probe render, is not mostly occluded, and is roughly centred;
2. start: a free floor cell 1-8 m (geodesic) from the target camera; in a share `p_hidden` of the
   samples the start camera looks away so that no target pixel is visible in the start frame;
3. path: Dijkstra on the floor plan from start to target, shortened; 0-5 context frames at increasing
   arc length along it, looking roughly along the path;
4. instruction: a phrasing of the template with the target's words; when those words fit another
   object the instruction is disambiguated by a 2D point (the target's mask pixel nearest its
   centroid in the start image) if the target is visible from the start, else by a landmark relation.

Everything is a function of (--seed, scene index), so reruns and any --workers give identical data.
Scenes are split train/val/test by index (no scene is in two splits). Output:

    OUT/manifest.json, OUT/<split>/chunk-<k>.array_record (+ .json index),
    OUT/scenes/<scene_id>.json (the scene, `Scene.load`), OUT/scenes/<scene_id>.occ.npz (`Occupancy.load`)

`load_scene(data_dir, scene_id)` returns both, and `ipjax.data.render.render` renders any camera.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import multiprocessing as mp
import os
import sys
import time

import numpy as np

from ipjax import geometry
from ipjax.data import instructions as ins
from ipjax.data import records
from ipjax.data.floorplan import FloorPlan, point_along, polyline_length
from ipjax.data.render import render
from ipjax.data.scene import Occupancy, Scene, SceneObject
from ipjax.data.scenegen import make_scene
from ipjax.data.schema import MAX_CONTEXT, Sample

GENERATOR = "ipjax.data.synthetic"
GENERATOR_VERSION = "1.0"
SCENES_DIR = "scenes"


@dataclasses.dataclass(frozen=True)
class SynthConfig:
  width: int = 128
  height: int = 96
  fov_deg: tuple[float, float] = (55.0, 70.0)  # horizontal FoV, sampled per sample
  samples_per_scene: int = 8
  max_context: int = MAX_CONTEXT
  p_hidden: float = 0.3  # share of samples whose target is not visible from the start frame
  robot_radius: float = 0.2
  eye_height: tuple[float, float] = (1.0, 1.7)
  max_eye_height: float = 2.0  # also the robot body height of the floor plan
  voxel: float = 0.05
  min_target_frac: float = 0.03  # of the target view's pixels
  min_start_frac: float = 0.004  # a "visible" target covers at least this much of the start view
  path_range: tuple[float, float] = (1.0, 8.0)  # geodesic start-to-target distance, metres
  probe: int = 4  # probe renders are this many times smaller
  # Start and context views look elsewhere unless they have this median depth (m) and furniture share.
  min_view_depth: float = 1.5
  min_view_furniture: float = 0.08
  max_tries: int = 30

  def __post_init__(self):
    if self.width < 8 or self.height < 8:
      raise ValueError(f"frames of {self.width}x{self.height} are too small (at least 8x8)")
    if not 0 <= self.max_context <= MAX_CONTEXT:
      raise ValueError(f"max_context must lie in [0, {MAX_CONTEXT}]")
    if not 0 <= self.p_hidden <= 1:
      raise ValueError("p_hidden must lie in [0, 1]")


def scene_id_of(seed: int, index: int) -> str:
  return f"synth{seed}-{index:05d}"


def scene_rng(seed: int, index: int) -> np.random.Generator:
  return np.random.default_rng(np.random.SeedSequence([seed, index]))


def split_of(index: int, n_scenes: int, val_frac: float, test_frac: float) -> str:
  """Train scenes first, then val, then test (by index), so a scene is in exactly one split."""
  n_test = int(round(n_scenes * test_frac))
  n_val = int(round(n_scenes * val_frac))
  if index >= n_scenes - n_test:
    return "test"
  if index >= n_scenes - n_test - n_val:
    return "val"
  return "train"


def intrinsics_for(fov_w_deg: float, hw: tuple[int, int]) -> np.ndarray:
  """Square pixels, centred principal point, horizontal FoV `fov_w_deg`."""
  h, w = hw
  f = float(geometry.focal_from_fov(math.radians(fov_w_deg), w))
  return geometry.intrinsics_matrix(f, f, w / 2, h / 2)


def _camera(eye, yaw, pitch) -> np.ndarray:
  fwd = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
  return geometry.look_at_cam_to_world(np.asarray(eye, np.float64), np.asarray(eye, np.float64) + fwd)


class _Context:
  """Per-scene state shared by its samples."""

  def __init__(self, scene: Scene, cfg: SynthConfig):
    self.scene, self.cfg = scene, cfg
    self.occ = scene.occupancy(cfg.voxel)
    self.plan = FloorPlan(self.occ, cfg.robot_radius, cfg.max_eye_height)
    self.hw = (cfg.height, cfg.width)
    self.probe_hw = (max(4, cfg.height // cfg.probe), max(4, cfg.width // cfg.probe))
    self.free_standing = np.array([o.instance_id for o in scene.furniture() if o.category not in ins.ON_WALL])

  def probe(self, c2w, k, only=None, with_depth=False):
    """Instance ids (and depth) of a low-resolution render, for cheap visibility checks."""
    s = self.probe_hw[1] / self.hw[1]
    kp = k.copy()
    kp[:2] *= np.array([[s], [self.probe_hw[0] / self.hw[0]]])
    r = render(self.scene, c2w, kp, self.probe_hw, shade=False, only=only)
    return (r.instance, r.depth) if with_depth else r.instance

  def open_view(self, inst: np.ndarray, depth: np.ndarray) -> bool:
    """A view that shows some of the room: not a bare wall, nor one thing right in front of the camera."""
    furniture = float(np.isin(inst, self.free_standing).mean())
    return float(np.median(depth)) >= self.cfg.min_view_depth and furniture >= self.cfg.min_view_furniture

  def collision_free(self, eye) -> bool:
    eye = np.asarray(eye)
    return bool(0.25 <= eye[2] <= self.cfg.max_eye_height and self.plan.is_free(eye[:2])
                and self.scene.distance(eye) >= self.cfg.robot_radius)


def _target_pose(ctx: _Context, target: SceneObject, tpl: ins.ViewTemplate, k: np.ndarray,
                 rng: np.random.Generator):
  centre, half, _ = target.local_box()
  look = centre + (np.array([0, 0, half[2]]) if tpl.look_at == "top" else 0.0)
  radius = float(np.linalg.norm(half))
  fov = 2 * math.atan(min(ctx.hw) / 2 / k[0, 0])
  fill = radius / math.tan(fov / 2) * 1.05
  tid = target.instance_id
  for _ in range(ctx.cfg.max_tries):
    dist = max(radius + 0.3, fill * float(rng.uniform(*tpl.distance)))
    if tpl.azimuth:
      az = target.yaw + math.radians(float(rng.uniform(*tpl.azimuth)))
    else:
      az = float(rng.uniform(0, 2 * math.pi))
    el = math.radians(float(rng.uniform(*tpl.elevation)))
    eye = look + dist * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    if not ctx.collision_free(eye):
      continue
    aim = look + rng.normal(0, 0.04 * radius, 3)
    c2w = geometry.look_at_cam_to_world(eye, aim)
    inst = ctx.probe(c2w, k)
    mask = inst == tid
    frac = float(mask.mean())
    if frac < ctx.cfg.min_target_frac:
      continue
    alone = float((ctx.probe(c2w, k, only={tid}) == tid).mean())
    if frac < 0.6 * alone or alone > 0.85:  # mostly occluded, or too close to see it whole
      continue
    ii, jj = np.nonzero(mask)
    cy, cx = (ii.mean() + 0.5) / inst.shape[0], (jj.mean() + 0.5) / inst.shape[1]
    if abs(cx - 0.5) > 0.3 or abs(cy - 0.5) > 0.3:
      continue
    return c2w, look
  return None


def _start_pose(ctx: _Context, target_id: int, target_c2w: np.ndarray, hidden: bool, k: np.ndarray,
                rng: np.random.Generator):
  """(c2w, full render, tree, start xy) of a start camera, or None."""
  plan, cfg = ctx.plan, ctx.cfg
  goal = target_c2w[:2, 3]
  try:
    tree = plan.distances_from(goal)
  except ValueError:
    return None
  dist = tree[0]
  cells = np.argwhere((dist >= cfg.path_range[0]) & (dist <= cfg.path_range[1]))
  if len(cells) == 0:
    return None
  target_centre = ctx.scene.object(target_id).center()
  for _ in range(cfg.max_tries // 3):
    xy = plan.cell_centre(cells[int(rng.integers(len(cells)))])
    eye = np.array([xy[0], xy[1], float(rng.uniform(*cfg.eye_height))])
    if not ctx.collision_free(eye):
      continue
    toward = math.atan2(target_centre[1] - eye[1], target_centre[0] - eye[0])
    for _ in range(4):
      if hidden:
        yaw = toward + math.pi + float(rng.uniform(-0.6, 0.6)) * math.pi
      else:
        yaw = toward + math.radians(float(rng.normal(0, 15)))
      pitch = math.radians(float(rng.uniform(-22, 3)))
      c2w = _camera(eye, yaw, pitch)
      inst, depth = ctx.probe(c2w, k, with_depth=True)
      seen = float((inst == target_id).mean())
      if hidden and seen > 0 or not hidden and seen < cfg.min_start_frac or not ctx.open_view(inst, depth):
        continue
      full = render(ctx.scene, c2w, k, ctx.hw)
      seen = float((full.instance == target_id).mean())
      if (hidden and seen == 0) or (not hidden and seen >= cfg.min_start_frac):
        return c2w, full, tree, xy
  return None


def _point_on_mask(mask: np.ndarray) -> list[float]:
  """The mask pixel nearest the mask's centroid, as (x, y) pixel-centre coordinates."""
  ii, jj = np.nonzero(mask)
  ci, cj = ii.mean(), jj.mean()
  n = int(np.argmin((ii - ci) ** 2 + (jj - cj) ** 2))
  return [float(jj[n] + 0.5), float(ii[n] + 0.5)]


def make_sample(ctx: _Context, index: int, rng: np.random.Generator) -> Sample | None:
  """One sample of the scene (None when this attempt found no feasible target / start / wording)."""
  scene, cfg = ctx.scene, ctx.cfg
  targets = [o for o in scene.furniture()]
  target = targets[int(rng.integers(len(targets)))]
  options = ins.templates_for(target)
  tpl = options[int(rng.integers(len(options)))]
  if tpl.name == "on_support" and not target.support:
    tpl = ins.TEMPLATES[0]
  fov = float(rng.uniform(*cfg.fov_deg))
  k = intrinsics_for(fov, ctx.hw)
  found = _target_pose(ctx, target, tpl, k, rng)
  if found is None:
    return None
  target_c2w, look = found
  hidden = bool(rng.random() < cfg.p_hidden)
  start = _start_pose(ctx, target.instance_id, target_c2w, hidden, k, rng)
  if start is None:
    return None
  start_c2w, start_render, tree, start_xy = start
  path = ctx.plan.path(start_xy, target_c2w[:2, 3], tree)
  if path is None:
    return None
  length = polyline_length(path)

  # Words: colour whenever another object of the category exists; disambiguate when still ambiguous.
  with_colour = sum(o.category == target.category for o in scene.furniture()) > 1 or rng.random() < 0.5
  words = ins.base_words(target, with_colour)
  amb = ins.ambiguous(target, scene, with_colour)
  visible = bool((start_render.instance == target.instance_id).any())
  point, relation, landmark, how = None, None, None, "none"
  if tpl.intent == "spatial":
    rel = ins.landmark_relation(target, scene, rng, require_unique=amb)
    if rel is None:
      return None
    relation, landmark = rel
    how = "relation" if amb else "none"
  elif amb:
    if visible:
      point, how = _point_on_mask(start_render.instance == target.instance_id), "point"
    else:
      rel = ins.landmark_relation(target, scene, rng, require_unique=True)
      if rel is None:
        return None
      relation, landmark = rel
      how = "relation"
  phrase = words if relation is None else f"{words} {relation}"
  text = ins.compose(tpl, phrase, rng)

  # Context frames along the path, in order, looking roughly along it.
  n_ctx = int(rng.integers(0, cfg.max_context + 1))
  h0, h1 = start_c2w[2, 3], target_c2w[2, 3]
  cams = [start_c2w]
  for s in np.sort(rng.uniform(0.1, 0.92, n_ctx)) * length:
    xy, heading = point_along(path, s)
    z = float(np.clip(h0 + (h1 - h0) * s / max(length, 1e-9) + rng.normal(0, 0.05), 0.3, cfg.max_eye_height))
    eye = np.array([xy[0], xy[1], z])
    if not ctx.collision_free(eye):
      return None
    for attempt in range(4):  # roughly along the path, turning further away from a close wall each try
      yaw = math.atan2(heading[1], heading[0]) + math.radians(float(rng.normal(0, 30 + 25 * attempt)))
      pitch = math.radians(float(rng.normal(-8, 7)))
      cam = _camera(eye, yaw, pitch)
      if ctx.open_view(*ctx.probe(cam, k, with_depth=True)):
        break
    cams.append(cam)
  cams.append(target_c2w)
  renders = [start_render] + [render(scene, c, k, ctx.hw) for c in cams[1:]]
  if not (renders[-1].instance == target.instance_id).any():
    return None
  sample = Sample(
      sample_id=f"{scene.scene_id}-{index:03d}", scene_id=scene.scene_id,
      images=np.stack([r.rgb for r in renders]),
      cam_to_world=np.stack(cams), intrinsics=np.tile(k, (len(cams), 1, 1)),
      depth=np.stack([r.depth for r in renders]),
      semantic=np.stack([r.semantic for r in renders]), instance=np.stack([r.instance for r in renders]),
      instruction={"text": text, **({"point": point} if point is not None else {})},
      target_object_id=target.instance_id, target_box=target.box(),
      meta={"dataset": "synthetic", "generator": GENERATOR, "generator_version": GENERATOR_VERSION,
            "intent": tpl.intent, "template": tpl.name, "target_category": target.category,
            "target_colour": target.colour, "target_words": words, "ambiguous": amb, "disambiguation": how,
            "landmark_id": landmark, "target_visible_in_start": visible, "look_at": look.tolist(),
            "path": path.tolist(), "path_length": length, "fov_w_deg": fov},
  )
  return sample.validate()


def generate_scene(seed: int, index: int, cfg: SynthConfig) -> tuple[Scene, Occupancy, list[Sample]]:
  """The scene `index` of `seed`, its occupancy and `cfg.samples_per_scene` samples (deterministic)."""
  rng = scene_rng(seed, index)
  scene = make_scene(rng, scene_id_of(seed, index), seed=seed)
  ctx = _Context(scene, cfg)
  samples: list[Sample] = []
  attempts = 0
  while len(samples) < cfg.samples_per_scene and attempts < cfg.samples_per_scene * 12:
    attempts += 1
    s = make_sample(ctx, len(samples), rng)
    if s is not None:
      samples.append(s)
  return scene, ctx.occ, samples


def load_scene(data_dir: str, scene_id: str) -> tuple[Scene, Occupancy]:
  """The scene description and occupancy grid stored beside a generated dataset."""
  base = os.path.join(data_dir, SCENES_DIR, scene_id)
  if not os.path.exists(base + ".json"):
    raise FileNotFoundError(f"{data_dir}: no scene {scene_id!r} in {SCENES_DIR}/")
  return Scene.load(base + ".json"), Occupancy.load(base + ".occ.npz")


# ------------------------------------------------------------------------------------------------- CLI

def _run_chunk(args) -> tuple[str, int, int]:
  out, split, chunk, indices, seed, cfg, image_format = args
  shard = f"chunk-{chunk:05d}"
  index_path = os.path.join(out, split, shard + ".json")
  if os.path.exists(index_path):  # done by an earlier run: resume
    return split, len(indices), -1
  os.makedirs(os.path.join(out, SCENES_DIR), exist_ok=True)
  n = 0
  with records.ShardWriter(out, split, shard, image_format=image_format) as w:
    for i in indices:
      scene, occ, samples = generate_scene(seed, i, cfg)
      scene.save(os.path.join(out, SCENES_DIR, scene.scene_id + ".json"))
      occ.save(os.path.join(out, SCENES_DIR, scene.scene_id + ".occ.npz"))
      for s in samples:
        w.write(s)
      n += len(samples)
  return split, len(indices), n


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m ipjax.data.synthetic", description=__doc__.split("\n\n")[0])
  p.add_argument("--out", required=True, help="output data directory")
  p.add_argument("--scenes", type=int, required=True, help="number of scenes")
  p.add_argument("--samples-per-scene", type=int, default=8)
  p.add_argument("--width", type=int, default=128)
  p.add_argument("--height", type=int, default=96)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--val-frac", type=float, default=0.1)
  p.add_argument("--test-frac", type=float, default=0.1)
  p.add_argument("--max-context", type=int, default=MAX_CONTEXT)
  p.add_argument("--p-hidden", type=float, default=0.3,
                 help="share of samples whose target is hidden at the start")
  p.add_argument("--scenes-per-shard", type=int, default=16)
  p.add_argument("--image-format", choices=("png", "jpeg"), default="png")
  p.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)))
  a = p.parse_args(argv)
  try:
    if a.scenes < 1 or a.samples_per_scene < 1 or a.scenes_per_shard < 1 or a.workers < 1:
      raise ValueError("--scenes, --samples-per-scene, --scenes-per-shard and --workers must be positive")
    if not (0 <= a.val_frac and 0 <= a.test_frac and a.val_frac + a.test_frac < 1):
      raise ValueError("--val-frac and --test-frac must be non-negative and sum to less than 1")
    cfg = SynthConfig(width=a.width, height=a.height, samples_per_scene=a.samples_per_scene,
                      max_context=a.max_context, p_hidden=a.p_hidden)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2

  try:
    generate(a.out, a.scenes, cfg, seed=a.seed, val_frac=a.val_frac, test_frac=a.test_frac,
             scenes_per_shard=a.scenes_per_shard, image_format=a.image_format, workers=a.workers)
  except OSError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


def generate(out: str, scenes: int, cfg: SynthConfig = SynthConfig(), *, seed: int = 0, val_frac: float = 0.1,
             test_frac: float = 0.1, scenes_per_shard: int = 16, image_format: str = "png",
             workers: int = 1) -> dict:
  """Writes `scenes` scenes' samples, their scene files and the manifest into `out`; returns the manifest.
  What `python -m ipjax.data.synthetic` runs."""
  from tqdm import tqdm

  os.makedirs(out, exist_ok=True)
  by_split: dict[str, list[int]] = {}
  for i in range(scenes):
    by_split.setdefault(split_of(i, scenes, val_frac, test_frac), []).append(i)
  tasks, chunk = [], 0
  for split, idx in by_split.items():
    for k in range(0, len(idx), scenes_per_shard):
      tasks.append((out, split, chunk, idx[k:k + scenes_per_shard], seed, cfg, image_format))
      chunk += 1
  t0 = time.time()
  with tqdm(total=scenes, unit="scene", desc="synthetic") as bar:
    if workers == 1:
      for _split, n_scenes, _n in map(_run_chunk, tasks):
        bar.update(n_scenes)
    else:
      with mp.get_context("spawn").Pool(min(workers, len(tasks))) as pool:
        for _split, n_scenes, _n in pool.imap_unordered(_run_chunk, tasks):
          bar.update(n_scenes)
  manifest = records.write_manifest(
      out, GENERATOR, GENERATOR_VERSION,
      extra={"scenes_dir": SCENES_DIR, "seed": seed,
             "config": {**dataclasses.asdict(cfg), "val_frac": val_frac, "test_frac": test_frac}})
  counts = ", ".join(f"{s} {v['num_samples']}" for s, v in manifest["splits"].items())
  print(f"wrote {manifest['num_samples']} samples ({counts}) from {scenes} scenes to {out} "
        f"in {time.time() - t0:.1f} s")
  return manifest

if __name__ == "__main__":
  sys.exit(main())
