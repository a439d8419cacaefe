"""Closed-loop active perception in the synthetic scenes (paper section 6.3, appendix F).

    python -m ipjax.closed_loop --checkpoint runs/tiny/model --vlm data/tiny_vlm \\
        --data data/synthetic_tiny --split test --baseline start --baseline nbv --steps 5 \\
        --out eval/closed_loop

Protocol, per test case (by default those whose target is out of view at the start, as in the paper):
the context frames are removed, so every method starts from the start image alone. Iteration 0
scores the start view itself. At iteration t = 1..steps the method predicts a target pose from the
start image, the instruction and the views gathered so far; the pose goes through one execution
wrapper shared by every method (`ExecutionWrapper`):

1. collision correction: a camera centre that collides (the metrics' sphere test), is outside the
   room or outside the robot's height band moves to the nearest free position (keeping its
   orientation); the corrected pose is what the robot executes and what iteration t scores;
2. exploration: when that pose adds no new view (within `repeat_m` and `repeat_deg` of a view
   already gathered), the robot turns in place about the world's up axis by `explore_deg` (growing
   with each repeat) before it looks, so a new view enters the context.

The view actually seen (rendered by the synthetic renderer, RGB and depth; on an ingested scan traced
through its fused grid, `FusedScene.render`, a shaded grid view rather than a photograph) is appended to the
context (the newest 5 are kept), and the next iteration starts. The model's new frames need new VLM
keys and values, computed on the fly with `--vlm`. Reported: voxel-matching F1 (and CV) per iteration
with 95% bootstrap intervals, how often the wrapper corrected or explored, and for the model the
open-loop F1 with the dataset's full context ("oracle" context) as a reference.

Writes OUT/closed_loop.json, OUT/closed_loop.md, OUT/f1_per_iteration.png and OUT/sequence_<method>.png
(the first case: every view seen, with the F1 of the pose scored at that iteration).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from collections.abc import Callable

import numpy as np

from ipjax import compile_cache, metrics
from ipjax.baselines import BASELINES, MAX_EYE_HEIGHT, MIN_EYE_HEIGHT, Case
from ipjax.data.ingest.fuse import render_view
from ipjax.data.schema import MAX_CONTEXT, Sample

PROG = "ipjax.closed_loop"


class LoopError(ValueError):
  """Stops the run with one clear line."""


# ================================================================================ the execution wrapper

@dataclasses.dataclass
class Executed:
  scored: np.ndarray  # [4, 4] the collision-corrected proposal: what this iteration is scored on
  observed: np.ndarray  # [4, 4] the view the robot takes (scored, or turned in place to explore)
  corrected: bool
  explored: bool


class ExecutionWrapper:
  """Collision correction and rule-based exploration, the same for every method (module docstring)."""

  def __init__(self, grid: metrics.SceneGrid, radius: float = metrics.COLLISION_RADIUS, margin: float = 0.05,
               repeat_m: float = 0.25, repeat_deg: float = 20.0, explore_deg: float = 60.0):
    from scipy.ndimage import distance_transform_edt
    self.grid, self.radius = grid, radius
    self.repeat_m, self.repeat_deg, self.explore_deg = repeat_m, repeat_deg, explore_deg
    occ = grid.occ
    z = occ.origin[2] + (np.arange(occ.grid.shape[2]) + 0.5) * occ.voxel
    band = (z >= MIN_EYE_HEIGHT) & (z <= MAX_EYE_HEIGHT)
    free = (grid.edt - occ.voxel / 2 >= radius + margin) & band[None, None, :]
    if not free.any():
      raise LoopError("the scene has no free space for the camera")
    # For every voxel, the nearest free voxel (computed once per scene).
    self._nearest = distance_transform_edt(~free, return_distances=False, return_indices=True)
    self.repeats = 0

  def reset(self) -> None:
    """A new episode (the grid work is kept)."""
    self.repeats = 0

  def feasible(self, centre: np.ndarray) -> bool:
    in_band = MIN_EYE_HEIGHT <= centre[2] <= MAX_EYE_HEIGHT
    return bool(in_band and not self.grid.in_collision(centre, self.radius))

  def correct(self, c2w: np.ndarray) -> tuple[np.ndarray, bool]:
    if np.all(np.isfinite(c2w)) and self.feasible(c2w[:3, 3]):
      return c2w, False
    occ = self.grid.occ
    out = np.eye(4)
    if np.all(np.isfinite(c2w[:3, :3])):
      out[:3, :3] = c2w[:3, :3]
    centre = np.nan_to_num(c2w[:3, 3], nan=0.0, posinf=1e3, neginf=-1e3)
    idx = np.clip(occ.index(centre), 0, np.array(occ.grid.shape) - 1)
    j = self._nearest[:, idx[0], idx[1], idx[2]]
    out[:3, 3] = occ.origin + (j + 0.5) * occ.voxel
    return out, True

  def _repeats(self, c2w: np.ndarray, visited: list[np.ndarray]) -> bool:
    for v in visited:
      if (np.linalg.norm(c2w[:3, 3] - v[:3, 3]) < self.repeat_m
          and metrics.rotation_error_deg(c2w, v) < self.repeat_deg):
        return True
    return False

  def __call__(self, proposal: np.ndarray, visited: list[np.ndarray]) -> Executed:
    scored, corrected = self.correct(np.asarray(proposal, np.float64))
    observed, explored = scored, False
    if self._repeats(scored, visited):
      self.repeats += 1
      for k in range(6):  # turn until the view is new (or give up after a full circle)
        yaw = math.radians(self.explore_deg * (self.repeats + k))
        c, s = math.cos(yaw), math.sin(yaw)
        turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # about world z (up)
        observed = scored.copy()
        observed[:3, :3] = turn @ scored[:3, :3]
        if not self._repeats(observed, visited):
          break
      explored = True
    return Executed(scored, observed, corrected, explored)


# ================================================================================ the loop

@dataclasses.dataclass
class View:
  rgb: np.ndarray
  depth: np.ndarray
  c2w: np.ndarray


def loop_sample(sample: Sample, context: list[View]) -> Sample:
  """The case as the method sees it at this iteration: the start frame, the gathered views, and the
  target frame last (supervision only: methods never read it)."""
  start_depth = sample.depth[0] if sample.depth is not None else None
  views = [View(sample.images[0], start_depth, sample.cam_to_world[0])]
  views += context[-MAX_CONTEXT:]
  k = sample.intrinsics[0]
  depth = None
  if sample.depth is not None:
    depth = np.stack([v.depth for v in views] + [sample.depth[-1]]).astype(np.float32)
  return dataclasses.replace(
      sample, sample_id=f"{sample.sample_id}-loop{len(context)}",
      images=np.stack([v.rgb for v in views] + [sample.images[-1]]),
      cam_to_world=np.stack([v.c2w for v in views] + [sample.cam_to_world[-1]]),
      intrinsics=np.tile(k, (len(views) + 1, 1, 1)), depth=depth, semantic=None, instance=None)


def f1_of(case: Case, c2w: np.ndarray, vis_gt: np.ndarray) -> tuple[float, bool]:
  s = case.sample
  vis = case.grid.visible(c2w, s.intrinsics[-1], s.frame_size, reachable_from=s.cam_to_world[0][:3, 3])
  r = render_view(case.scene, c2w, s.intrinsics[-1], s.frame_size, shade=False)
  frac = metrics.target_fraction(r.instance, s.target_object_id)
  cv = metrics.constraint_violation(frac, case.grid.in_collision(c2w[:3, 3]))
  return metrics.voxel_f1(vis_gt, vis)["f1"], cv


def run_case(method: Callable, sample: Sample, scene, grid: metrics.SceneGrid, steps: int,
             wrapper: ExecutionWrapper) -> dict:
  """One closed-loop episode: F1 / CV per iteration (0 = the start view), wrapper flags, the views seen."""
  wrapper.reset()
  base = Case(sample, scene, grid)
  vis_gt = grid.visible(sample.cam_to_world[-1], sample.intrinsics[-1], sample.frame_size,
                        reachable_from=sample.cam_to_world[0][:3, 3])
  f1, cv = f1_of(base, sample.cam_to_world[0], vis_gt)
  out = {"f1": [f1], "cv": [cv], "corrected": [], "explored": [], "scored": [sample.cam_to_world[0].tolist()],
         "views": [sample.images[0]]}
  context: list[View] = []
  k, hw = sample.intrinsics[0], sample.frame_size
  for _ in range(steps):
    s = loop_sample(sample, context)
    proposal, _ = method(Case(s, scene, grid))
    ex = wrapper(np.asarray(proposal, np.float64), [sample.cam_to_world[0]] + [v.c2w for v in context])
    f1, cv = f1_of(base, ex.scored, vis_gt)
    r = render_view(scene, ex.observed, k, hw)
    context.append(View(r.rgb, r.depth, ex.observed))
    out["f1"].append(f1)
    out["cv"].append(cv)
    out["corrected"].append(ex.corrected)
    out["explored"].append(ex.explored)
    out["scored"].append(ex.scored.tolist())
    out["views"].append(r.rgb)
  return out


def run(methods: dict[str, Callable], data_dir: str, split: str, out_dir: str, steps: int = 5,
        cases: str = "hidden", limit: int | None = None, oracle: Callable | None = None,
        progress: bool = True) -> dict:
  """Every method on every selected case (grouped by scene); writes OUT (module docstring)."""
  from tqdm import tqdm

  from ipjax.data import records
  from ipjax.data.ingest.fuse import load_scene
  from ipjax.evaluate import cases_by_scene
  try:
    source = records.open_split(data_dir, split)
  except (FileNotFoundError, KeyError, ValueError) as e:
    raise LoopError(f"--data {data_dir}: {str(e).strip(chr(39))}") from None
  picked = []
  for scene_id, idx in cases_by_scene(source, None).items():
    for i in idx:
      s = source.get(i)
      if cases == "all" or not s.meta.get("target_visible_in_start", True):
        picked.append((scene_id, i))
  picked = picked[:limit] if limit else picked
  if not picked:
    raise LoopError(f"--data {data_dir}: no {'hidden-target ' if cases == 'hidden' else ''}cases in split "
                    f"{split!r}" + (" (try --cases all)" if cases == "hidden" else ""))
  os.makedirs(out_dir, exist_ok=True)
  episodes: dict[str, list[dict]] = {m: [] for m in methods}
  oracle_f1 = []
  bar = tqdm(total=len(picked) * len(methods), desc="closed loop", unit="episode", disable=not progress,
             dynamic_ncols=True)
  scene_cache: dict = {}
  for scene_id, i in picked:
    if scene_id not in scene_cache:  # one grid per scene
      scene_cache.clear()
      try:
        scene, occ = load_scene(data_dir, scene_id)
      except FileNotFoundError as e:
        raise LoopError(str(e)) from None
      grid = metrics.SceneGrid(occ)
      scene_cache[scene_id] = (scene, grid, ExecutionWrapper(grid))
    scene, grid, wrapper = scene_cache[scene_id]
    sample = source.get(i)
    for name, method in methods.items():
      ep = run_case(method, sample, scene, grid, steps, wrapper)
      ep["sample_id"] = sample.sample_id
      episodes[name].append(ep)
      bar.update(1)
    if oracle is not None:
      c2w, _ = oracle(Case(sample, scene, grid))
      vis_gt = grid.visible(sample.cam_to_world[-1], sample.intrinsics[-1], sample.frame_size,
                            reachable_from=sample.cam_to_world[0][:3, 3])
      oracle_f1.append(f1_of(Case(sample, scene, grid), np.asarray(c2w, np.float64), vis_gt)[0])
  bar.close()
  report = summarize(episodes, methods, oracle_f1, steps, data_dir, split, cases)
  write_outputs(out_dir, report, episodes, methods)
  return report


def summarize(episodes, methods, oracle_f1, steps, data_dir, split, cases) -> dict:
  out = {"data": os.path.abspath(data_dir), "split": split, "cases": cases, "steps": steps, "methods": {}}
  for name, eps in episodes.items():
    f1 = np.array([e["f1"] for e in eps])  # [cases, steps + 1]
    cv = np.array([e["cv"] for e in eps], np.float64)
    out["methods"][name] = {
        "label": getattr(methods[name], "label", name), "n": len(eps),
        "f1_per_iteration": [metrics.bootstrap_ci(f1[:, t]) for t in range(steps + 1)],
        "cv_pct_per_iteration": [metrics.bootstrap_ci(100 * cv[:, t]) for t in range(steps + 1)],
        "corrected_pct": 100 * float(np.mean([e["corrected"] for e in eps])) if steps else 0.0,
        "explored_pct": 100 * float(np.mean([e["explored"] for e in eps])) if steps else 0.0,
        "episodes": [{"sample_id": e["sample_id"], "f1": e["f1"], "cv": e["cv"], "corrected": e["corrected"],
                      "explored": e["explored"], "scored_cam_to_world": e["scored"]} for e in eps]}
  if oracle_f1:
    out["oracle_full_context_f1"] = metrics.bootstrap_ci(oracle_f1)
  return out


def format_table(report: dict) -> str:
  names = list(report["methods"])
  lines = ["| Iteration | " + " | ".join(report["methods"][n]["label"] + " F1 ↑" for n in names) + " |",
           "|" + "---|" * (len(names) + 1)]
  for t in range(report["steps"] + 1):
    cells = [f"{report['methods'][n]['f1_per_iteration'][t]['mean']:.4f} ± "
             f"{report['methods'][n]['f1_per_iteration'][t]['half_width']:.4f}" for n in names]
    lines.append(f"| {t} | " + " | ".join(cells) + " |")
  notes = [f"{report['cases']} cases of {report['data']} ({report['split']}): "
           + ", ".join(f"{m['label']} n = {m['n']}, corrected {m['corrected_pct']:.0f}%, explored "
                       f"{m['explored_pct']:.0f}%" for m in (report["methods"][n] for n in names)) + ".",
           "Iteration 0 is the start view; mean ± half-width of the 95% bootstrap interval."]
  if "oracle_full_context_f1" in report:
    o = report["oracle_full_context_f1"]
    notes.append(f"Model with the dataset's full context (open loop): F1 {o['mean']:.4f} ± "
                 f"{o['half_width']:.4f}.")
  return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


def write_outputs(out_dir: str, report: dict, episodes: dict, methods: dict) -> None:
  from ipjax import plots
  with open(os.path.join(out_dir, "closed_loop.json"), "w") as f:
    json.dump(report, f, indent=1)
  with open(os.path.join(out_dir, "closed_loop.md"), "w") as f:
    f.write(format_table(report))
  plt = plots.pyplot()
  fig, ax = plt.subplots(figsize=(5, 3.5))
  steps = report["steps"]
  for name, m in report["methods"].items():
    mean = [c["mean"] for c in m["f1_per_iteration"]]
    lo = [c["lo"] for c in m["f1_per_iteration"]]
    hi = [c["hi"] for c in m["f1_per_iteration"]]
    ax.plot(range(steps + 1), mean, "o-", label=m["label"])
    ax.fill_between(range(steps + 1), lo, hi, alpha=0.2)
  if "oracle_full_context_f1" in report:
    ax.axhline(report["oracle_full_context_f1"]["mean"], ls="--", color="k", lw=1,
               label="model, full context")
  ax.set_xlabel("iteration")
  ax.set_ylabel("voxel-matching F1")
  ax.grid(alpha=0.3)
  ax.legend(fontsize=7)
  plots.save(fig, os.path.join(out_dir, "f1_per_iteration.png"))
  for name, eps in episodes.items():
    ep = eps[0]
    n = len(ep["views"])
    fig, axes = plt.subplots(1, n, figsize=(2.4 * n, 2.2), squeeze=False)
    for t, (a, im) in enumerate(zip(axes[0], ep["views"])):
      a.imshow(im)
      flags = ""
      if t:
        flags = (" corr" if ep["corrected"][t - 1] else "") + (" expl" if ep["explored"][t - 1] else "")
      a.set_title(f"it {t}: F1 {ep['f1'][t]:.2f}{flags}", fontsize=7)
      a.axis("off")
    fig.suptitle(f"{report['methods'][name]['label']}: {ep['sample_id']}", fontsize=8)
    plots.save(fig, os.path.join(out_dir, f"sequence_{name}.png"))


# ================================================================================ command line

def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--data", required=True,
                 help="data directory with scenes/ (ipjax.data.synthetic or ipjax.data.ingest output)")
  p.add_argument("--split", default="test")
  p.add_argument("--checkpoint", default=None, help="model checkpoint directory (WORKDIR/model)")
  p.add_argument("--vlm", default=None, help="local Qwen3-VL folder, Hugging Face or converted by python -m "
                                             "convert.qwen3vl (KV of new views, on the fly)")
  p.add_argument("--vlm-backend", default=None, choices=("flax", "torch"),
                 help="flax: the Flax VLM inside the jitted forward, no torch; torch: transformers (default: "
                      "flax for a converted --vlm, torch for a Hugging Face folder)")
  p.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES), help="repeatable")
  p.add_argument("--steps", type=int, default=5, help="iterations after the start view")
  p.add_argument("--cases", choices=("hidden", "all"), default="hidden",
                 help="hidden: only cases whose target is out of view at the start (the paper's setting)")
  p.add_argument("--limit", type=int, default=None, help="at most this many cases")
  p.add_argument("--out", required=True)
  p.add_argument("--name", default="I-Perceive (ipjax)", help="the model's label")
  p.add_argument("--threads", type=int, default=0, help="torch CPU threads for the VLM (0: torch's default)")
  p.add_argument("--quiet", action="store_true")
  compile_cache.add_arguments(p)
  return p


def main(argv=None) -> int:
  from ipjax.data.kv_store import KVError
  from ipjax.data.schema import SampleError
  from ipjax.evaluate import EvalError, ModelMethod
  from ipjax.inference import CheckpointError, InputError, Predictor
  a = build_parser().parse_args(argv)
  compile_cache.enable(a.compile_cache, a.no_compile_cache)
  try:
    if not a.checkpoint and not a.baseline:
      raise LoopError("nothing to run: give --checkpoint and/or --baseline")
    if a.steps < 0 or (a.limit is not None and a.limit < 1):
      raise LoopError("--steps must be >= 0 and --limit positive")
    methods: dict[str, Callable] = {}
    oracle = None
    if a.checkpoint:
      if not a.vlm:
        raise LoopError("--vlm is required with --checkpoint: the views gathered in the loop need new VLM KV")
      from ipjax.inference import vlm_backend
      from ipjax.predict import UsageError, check_vlm_backend
      try:
        backend = check_vlm_backend(a, vlm_backend)
      except UsageError as e:
        raise LoopError(str(e)) from None
      if a.threads and backend != "flax":
        import torch
        torch.set_num_threads(a.threads)
      predictor = Predictor.from_checkpoint(a.checkpoint, vlm_path=a.vlm, vlm_backend=backend)
      methods["model"] = oracle = ModelMethod(predictor, label=a.name)
    for b in a.baseline:
      methods[b] = BASELINES[b]()
    report = run(methods, a.data, a.split, a.out, a.steps, a.cases, a.limit, oracle, progress=not a.quiet)
  except (LoopError, EvalError, CheckpointError, InputError, SampleError, KVError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  print(format_table(report))
  return 0


if __name__ == "__main__":
  sys.exit(main())
