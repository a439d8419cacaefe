"""Score a model and baselines on a test split the way the paper does (section 6, appendices D-E).

Over 500 lines on purpose: the whole protocol in one place (cases, methods and baselines, the words
control, refinement, tables, intervals and plots), so every number in a results table has one code path.

    python -m ipjax.evaluate --checkpoint runs/tiny/model --kv data/synthetic_tiny_kv \\
        --data data/synthetic_tiny --split test --baseline start --baseline nbv --out eval/tiny

Methods: the model (`--checkpoint`, with precomputed KV from `--kv` or the VLM on the fly from `--vlm`)
and any baselines (`--baseline start|nbv|face`, `ipjax.baselines`); `--other-instruction` adds the model
given another case's instruction, a control for how much it uses the language; `--refine` adds the
model's views refined against its own predicted geometry (`ipjax.refine`, method `model_refined`); a model
with K > 1 target hypotheses is its top-scoring one (`model`) and adds `model_best_of_k`, its hypothesis of
highest F1 against the ground truth, ties by e_r (`BestOfK`, an oracle bound). Cases
are grouped by scene, so each scene's occupancy grid, surface voxels and distance transform are built
once (`metrics.SceneGrid`); per case every method predicts one camera-to-world pose in the world frame (the
model's normalised output times the loader's `scale`, composed with the start camera), the predicted
view is rendered with the synthetic renderer at the sample's resolution and intrinsics (the robot's
camera, for every method; an ingested scan's view is traced through its fused grid instead,
`ipjax.data.ingest.fuse.FusedScene.render`, so the target's visibility counts its fused voxels), and the
metrics are computed (`ipjax.metrics`): e_t (m), e_r (deg),
voxel-matching F1 (k = 2), constraint violation (target not visible in the render, or a collision), and
the method's runtime (the model: VLM KV when computed on the fly plus the geometric forward, compilation
excluded; baselines: their wall time). The model gets as many observed frames as it was trained with
(`--max-frames` to change it; extra context frames are subsampled evenly, as the loader does).

Writes into OUT: `<method>/cases.jsonl` (one line per case), `<method>/summary.json` (means with
95% bootstrap intervals, 10,000 resamples), `model/paired.json` (the model minus every other method,
case by case, with bootstrap intervals of the mean difference; printed under the table), `table.md` /
`table.json` (every method evaluated into OUT so far, laid out like the paper's Table 3), `metrics.png`
(one panel per metric, intervals as error bars) and `cases.png` (the first cases: start, target and
each method's rendered view).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import sys
import textwrap
import time
from collections.abc import Callable

import numpy as np

from ipjax import compile_cache, metrics
from ipjax.baselines import BASELINES, Case

PROG = "ipjax.evaluate"
# f1_feasible: F1 over the cases whose predicted camera is feasible (NaN elsewhere, so the interval and its
# n count those cases only; metrics module docstring).
TABLE_METRICS = (("e_t", "e_t (m) ↓", 1.0, 2), ("e_r", "e_r (deg) ↓", 1.0, 2), ("f1", "F1 ↑", 1.0, 4),
                 ("f1_feasible", "F1 feasible ↑", 1.0, 4), ("violation", "CV (%) ↓", 100.0, 1),
                 ("time_s", "Time (s) ↓", 1.0, 3))


class EvalError(ValueError):
  """Stops the evaluation with one clear line."""


# ================================================================================ the model as a method

class ModelMethod:
  """The trained model behind the method interface (precomputed KV by sample id, or the VLM)."""

  name = "model"

  def __init__(self, predictor, kv_dir: str | None = None, max_frames: int | None = None,
               label: str = "I-Perceive (ipjax)"):
    from ipjax.data.kv_store import KVStore
    self.predictor, self.label = predictor, label
    # Observed frames per case: the training setting unless given (extra context subsampled evenly).
    self.max_frames = max_frames or predictor.settings.max_frames
    self.kv = None
    if kv_dir is not None:
      try:
        self.kv = KVStore(kv_dir)
      except (FileNotFoundError, ValueError) as e:
        raise EvalError(f"--kv {kv_dir}: {e}") from None
      want = tuple(predictor.cfg.vlm_layers)
      if self.kv.layers and self.kv.layers != want:
        raise EvalError(f"--kv {kv_dir}: holds VLM layers {list(self.kv.layers)}, the model reads "
                        f"{list(want)}")
    elif predictor.needs_kv and predictor.vlm is None:
      raise EvalError("the model fuses VLM keys and values: give --kv (precomputed) or --vlm (computed on "
                      "the fly)")
    self.includes_vlm = self.kv is None and predictor.needs_kv

  def __call__(self, case: Case, instruction_of=None, refine=None) -> tuple[np.ndarray, dict]:
    """The model's pose for the case; `instruction_of` (a Sample): with that sample's instruction instead
    (precomputed KV: its instruction keys and values as stored; --vlm: its text encoded now); `refine` (an
    `ipjax.refine.RefineConfig`): moved against the model's own predicted geometry."""
    s = case.sample
    kvs = [self.kv.get(s.sample_id)] if self.kv is not None else None
    if instruction_of is not None:
      s = dataclasses.replace(s, instruction=instruction_of.instruction)
      if kvs is not None:
        donor = self.kv.get(instruction_of.sample_id)
        kvs = [dataclasses.replace(kvs[0], text_k=donor.text_k, text_v=donor.text_v)]
    [p] = self.predictor.predict_samples([s], kvs=kvs, max_frames=self.max_frames, refine=refine)
    t = p["timings"]
    info = {"time_s": t["vlm"] + t["geometric"], "vlm_s": t["vlm"], "geometric_s": t["geometric"],
            "compile_s": t["compile"], "fov_pred_deg": list(p["fov_deg"]), "scale": p["scale"]}
    if "refine" in p:  # the refinement's own seconds count in the method's time (the paper's runtime rule)
      info["time_s"] += p["refine"]["seconds"]
      info["refine"] = p["refine"]
    if "hypotheses" in p:  # K > 1: every hypothesis, ranked (world frame); BestOfK reads the plain call's
      info["hypotheses"] = [{"rank": h["rank"], "score": h["score"], "cam_to_world": h["cam_to_world"].tolist()}
                            for h in p["hypotheses"]]
      if instruction_of is None and refine is None:
        self.last_hypotheses = (case.sample.sample_id, dict(info))  # a copy: the evaluator pops time_s
    return p["cam_to_world"], info


class BestOfK:
  """A model with K > 1 target hypotheses (IPerceiveConfig.target_hypotheses) judged by its best one: per case
  the hypothesis of highest F1 against the ground-truth view, ties (such as several at F1 0) broken by the
  smaller e_r. An oracle (it looks at the ground truth), so an upper bound for a chooser better than the
  model's own scores, not a method a robot could run; the model's own pick is the `model` row. Its time is
  the model's (one forward gives every hypothesis)."""

  name = "model_best_of_k"

  def __init__(self, model: ModelMethod):
    self.model, self.k = model, model.predictor.cfg.target_hypotheses
    self.label, self.includes_vlm = f"{model.label}, best of {self.k} (oracle)", model.includes_vlm

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    s = case.sample
    last = getattr(self.model, "last_hypotheses", None)
    if last is not None and last[0] == s.sample_id:  # the model row's forward of this same case
      info = last[1]
    else:
      info = self.model(case)[1]
    start = s.cam_to_world[0][:3, 3]
    vis_gt = case.grid.visible(s.cam_to_world[-1], s.intrinsics[-1], s.frame_size, reachable_from=start)
    judged = []
    for h in info["hypotheses"]:
      c2w = np.asarray(h["cam_to_world"], np.float64)
      if not np.all(np.isfinite(c2w)):
        judged.append((-1.0, math.inf))
        continue
      vis = case.grid.visible(c2w, s.intrinsics[-1], s.frame_size, reachable_from=start)
      judged.append((metrics.voxel_f1(vis_gt, vis)["f1"], float(metrics.rotation_error_deg(c2w, s.cam_to_world[-1]))))
    best = min(range(len(judged)), key=lambda j: (-judged[j][0], judged[j][1]))
    chosen = info["hypotheses"][best]
    return np.asarray(chosen["cam_to_world"], np.float64), {
        "time_s": info["time_s"], "chosen_rank": chosen["rank"], "chosen_score": chosen["score"],
        "f1_by_rank": [f for f, _ in judged], "e_r_by_rank": [e for _, e in judged]}


class RefinedModel:
  """The model's prediction moved against its own predicted geometry (`ipjax.refine`), beside the model."""

  name = "model_refined"

  def __init__(self, model: ModelMethod, cfg):
    self.model, self.cfg = model, cfg
    self.label, self.includes_vlm = f"{model.label}, refined", model.includes_vlm

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    return self.model(case, refine=self.cfg)


class OtherInstruction:
  """The model given another case's instruction, the case half the split away (so, as the split is
  ordered by scene, almost always another scene's): a control for how much of the prediction comes from
  the language. A model that grounds the instruction does worse here; one that ignores it does not."""

  name = "model_other_instruction"

  def __init__(self, model: ModelMethod, data_dir: str, split: str):
    from ipjax.data import records
    self.model, self.label = model, f"{model.label}, another case's instruction"
    self.includes_vlm = model.includes_vlm
    self.source = records.open_split(data_dir, split)
    from ipjax.precompute import PROMPT_VERSIONS
    stored = model.kv.manifest if model.kv is not None else {}
    if stored.get("prompt") == PROMPT_VERSIONS["instruction_first"] and not stored.get("oracle"):
      raise EvalError("--other-instruction: the --kv was stored with the instruction before the frames, so the "
                      "frames' KV holds each case's own words and swapping the instruction's KV changes only "
                      "half of what the words reach; give --vlm instead (the VLM re-encodes every case with "
                      "the other instruction)")
    if len(self.source) < 2:
      raise EvalError(f"--other-instruction needs 2 or more cases in split {split!r}")
    self.index = {self.source.sample_id(i): i for i in range(len(self.source))}

  def donor(self, sample_id: str):
    n = len(self.source)
    return self.source.get((self.index[sample_id] + n // 2) % n)

  def __call__(self, case: Case) -> tuple[np.ndarray, dict]:
    donor = self.donor(case.sample.sample_id)
    c2w, info = self.model(case, instruction_of=donor)
    return c2w, {**info, "instruction_of": donor.sample_id}


# ================================================================================ scoring

def score(case: Case, c2w: np.ndarray, vis_gt: np.ndarray, keep_render: bool = False) -> tuple[dict, object]:
  """Every metric of one predicted pose against the case's target frame; (row, render or None)."""
  from ipjax.data.ingest.fuse import render_view
  s = case.sample
  gt, k, hw = s.cam_to_world[-1], s.intrinsics[-1], s.frame_size
  if not np.all(np.isfinite(c2w)):  # a diverged prediction: a failure on every count, never a crash
    row = {"e_t": math.nan, "e_r": math.nan, "f1": 0.0, "f1_feasible": math.nan, "precision": 0.0,
           "recall": 0.0, "n_vis_gt": len(vis_gt), "n_vis_pred": 0, "feasible": False, "target_fraction": 0.0,
           "in_collision": True, "violation": True, "non_finite": True}
    return row, None
  start = s.cam_to_world[0][:3, 3]
  feasible = case.grid.feasible(c2w[:3, 3], reachable_from=start)
  vis = case.grid.visible(c2w, k, hw, reachable_from=start)  # empty when infeasible: F1 0
  f1 = metrics.voxel_f1(vis_gt, vis)
  r = render_view(case.scene, c2w, k, hw, shade=keep_render)
  frac = metrics.target_fraction(r.instance, s.target_object_id) if s.target_object_id is not None else 0.0
  collide = case.grid.in_collision(c2w[:3, 3])
  row = {"e_t": float(metrics.translation_error(c2w, gt)), "e_r": float(metrics.rotation_error_deg(c2w, gt)),
         "f1": f1["f1"], "f1_feasible": f1["f1"] if feasible else math.nan, "precision": f1["precision"],
         "recall": f1["recall"], "n_vis_gt": f1["n_gt"], "n_vis_pred": f1["n_pred"], "feasible": feasible,
         "target_fraction": frac, "in_collision": collide,
         "violation": metrics.constraint_violation(frac, collide)}
  return row, (r if keep_render else None)


def cases_by_scene(source, limit: int | None) -> "collections.OrderedDict[str, list[int]]":
  groups: collections.OrderedDict[str, list[int]] = collections.OrderedDict()
  for i in range(len(source) if limit is None else min(limit, len(source))):
    groups.setdefault(source.scene_id(i), []).append(i)
  return groups


def run(methods: dict[str, Callable], data_dir: str, split: str, out_dir: str, limit: int | None = None,
        n_plots: int = 6, progress: bool = True) -> dict[str, dict]:
  """Evaluates every method on the split; writes OUT (module docstring); returns {method: summary}."""
  from tqdm import tqdm

  from ipjax.data import records
  from ipjax.data.ingest.fuse import load_scene
  try:
    source = records.open_split(data_dir, split)
  except (FileNotFoundError, KeyError, ValueError) as e:
    raise EvalError(f"--data {data_dir}: {str(e).strip(chr(39))}") from None
  groups = cases_by_scene(source, limit)
  n = sum(len(v) for v in groups.values())
  if n == 0:
    raise EvalError(f"--data {data_dir}: split {split!r} has no samples")
  os.makedirs(out_dir, exist_ok=True)
  rows: dict[str, list[dict]] = {m: [] for m in methods}
  gallery = []
  bar = tqdm(total=n * len(methods), desc="evaluate", unit="pred", disable=not progress, dynamic_ncols=True)
  for scene_id, idx in groups.items():
    try:
      scene, occ = load_scene(data_dir, scene_id)
    except FileNotFoundError as e:
      raise EvalError(str(e)) from None
    grid = metrics.SceneGrid(occ)  # once per scene
    for i in idx:
      sample = source.get(i)
      case = Case(sample, scene, grid)
      vis_gt = grid.visible(sample.cam_to_world[-1], sample.intrinsics[-1], sample.frame_size,
                            reachable_from=sample.cam_to_world[0][:3, 3])
      keep = len(gallery) < n_plots
      shots = {}
      for name, method in methods.items():
        t0 = time.perf_counter()
        c2w, info = method(case)
        wall = time.perf_counter() - t0
        row, r = score(case, np.asarray(c2w, np.float64), vis_gt, keep_render=keep)
        row = {"method": name, "sample_id": sample.sample_id, "scene_id": scene_id,
               "num_context": sample.num_context, "instruction": sample.instruction["text"],
               "target_visible_in_start": sample.meta.get("target_visible_in_start"),
               **row, "time_s": info.pop("time_s", wall), **info,
               "cam_to_world": np.asarray(c2w).tolist(), "gt_cam_to_world": sample.cam_to_world[-1].tolist()}
        rows[name].append(row)
        if keep:
          rgb = r.rgb if r is not None else np.zeros(sample.frame_size + (3,), np.uint8)
          shots[name] = (rgb, row, np.nan_to_num(np.asarray(c2w, np.float64)))
        bar.update(1)
      if keep:
        gallery.append((sample, scene, shots))
  bar.close()
  summaries = {}
  for name, method in methods.items():
    d = os.path.join(out_dir, name)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "cases.jsonl"), "w") as f:
      for row in rows[name]:
        f.write(json.dumps(row) + "\n")
    summaries[name] = summarize(rows[name], label=getattr(method, "label", name), data_dir=data_dir,
                                split=split, time_includes_vlm=getattr(method, "includes_vlm", None))
    with open(os.path.join(d, "summary.json"), "w") as f:
      json.dump(summaries[name], f, indent=2)
  if "model" in rows:
    paired = {name: paired_differences(rows["model"], rows[name]) for name in rows if name != "model"}
    with open(os.path.join(out_dir, "model", "paired.json"), "w") as f:
      json.dump(paired, f, indent=2)
  write_table(out_dir)
  plot_metrics(out_dir)
  if gallery:
    plot_cases(os.path.join(out_dir, "cases.png"), gallery, list(methods))
  return summaries


def summarize(rows: list[dict], label: str, data_dir: str, split: str, time_includes_vlm=None) -> dict:
  """Mean and 95% percentile bootstrap interval of every table metric over the cases."""
  out = {"label": label, "data": os.path.abspath(data_dir), "split": split, "n": len(rows),
         "time_includes_vlm": time_includes_vlm,
         "constants": {"k": metrics.K_MATCH, "vis_width": metrics.VIS_WIDTH, "max_range_m": metrics.MAX_RANGE,
                       "depth_tol_voxels": metrics.DEPTH_TOL_VOXELS,
                       "collision_radius_m": metrics.COLLISION_RADIUS,
                       "target_visible_fraction": metrics.TARGET_VISIBLE_FRACTION,
                       "bootstrap_resamples": metrics.BOOTSTRAP_RESAMPLES, "level": metrics.BOOTSTRAP_LEVEL}}
  for key, _, mult, _ in TABLE_METRICS:
    ci = metrics.bootstrap_ci([float(r[key]) * mult for r in rows])
    out[key] = ci
  out["precision"] = metrics.bootstrap_ci([r["precision"] for r in rows])
  out["recall"] = metrics.bootstrap_ci([r["recall"] for r in rows])
  out["non_finite"] = int(sum(bool(r.get("non_finite")) for r in rows))
  out["feasible_pct"] = 100.0 * float(np.mean([bool(r["feasible"]) for r in rows]))
  out["collision_rate_pct"] = 100.0 * float(np.mean([r["in_collision"] for r in rows]))
  out["target_missed_pct"] = 100.0 * float(np.mean([r["target_fraction"] < metrics.TARGET_VISIBLE_FRACTION
                                                   for r in rows]))
  return out


PAIRED_METRICS = (("e_r", "e_r (deg)", 2), ("e_t", "e_t (m)", 2), ("f1", "F1", 4))


def paired_differences(model_rows: list[dict], other_rows: list[dict]) -> dict:
  """Per-case differences model - other on the same cases, with their 95% bootstrap interval: an
  interval that excludes 0 says the two differ on these cases (the paired test the table's per-method
  intervals cannot give, since the cases' difficulty is shared)."""
  other = {r["sample_id"]: r for r in other_rows}
  pairs = [(m, other[m["sample_id"]]) for m in model_rows if m["sample_id"] in other]
  return {key: metrics.bootstrap_ci([float(m[key]) - float(o[key]) for m, o in pairs]) for key, _, _ in PAIRED_METRICS}


def format_paired(out_dir: str, summaries: dict[str, dict]) -> str:
  path = os.path.join(out_dir, "model", "paired.json")
  if not os.path.isfile(path):
    return ""
  with open(path) as f:
    paired = json.load(f)
  paired = {k: v for k, v in paired.items() if k in summaries}
  if not paired:
    return ""
  lines = ["Paired differences, model minus each other method on the same cases (mean [95% bootstrap "
           "interval]; an interval excluding 0 is a difference):", "",
           "| vs | " + " | ".join(t for _, t, _ in PAIRED_METRICS) + " |", "|" + "---|" * (len(PAIRED_METRICS) + 1)]
  for name, d in paired.items():
    cells = [f"{d[k]['mean']:+.{dg}f} [{d[k]['lo']:+.{dg}f}, {d[k]['hi']:+.{dg}f}]" for k, _, dg in PAIRED_METRICS]
    lines.append(f"| {summaries[name]['label']} | " + " | ".join(cells) + " |")
  return "\n" + "\n".join(lines) + "\n"


# ================================================================================ table and plots

def load_summaries(out_dir: str) -> dict[str, dict]:
  order = {"model": 0, "nbv": 1, "start": 2}
  found = {}
  for name in sorted(os.listdir(out_dir), key=lambda n: (order.get(n, 0.5), n)):
    path = os.path.join(out_dir, name, "summary.json")
    if os.path.isfile(path):
      with open(path) as f:
        found[name] = json.load(f)
  return found


NO_VALUE = {"mean": math.nan, "lo": math.nan, "hi": math.nan, "half_width": math.nan, "n": 0}


def format_ci(c: dict, digits: int) -> str:
  """A table cell: mean ± the larger half-width of the interval (the paper's layout), or n/a."""
  return f"{c['mean']:.{digits}f} ± {c['half_width']:.{digits}f}" if math.isfinite(c["mean"]) else "n/a"


def format_table(summaries: dict[str, dict]) -> str:
  head = "| Method | " + " | ".join(t for _, t, _, _ in TABLE_METRICS) + " | N |"
  lines = [head, "|" + "---|" * (len(TABLE_METRICS) + 2)]
  for name, s in summaries.items():
    cells = []
    for key, _, _, digits in TABLE_METRICS:
      c = s.get(key, NO_VALUE)  # a summary written before a metric existed
      cells.append(format_ci(c, digits) + (f" ({c['n']})" if key == "f1_feasible" and key in s else ""))
    lines.append(f"| {s['label']} | " + " | ".join(cells) + f" | {s['n']} |")
  splits = sorted({f"{s['data']} ({s['split']})" for s in summaries.values()})
  notes = [f"Mean ± conservative half-width of the 95% percentile bootstrap interval "
           f"({metrics.BOOTSTRAP_RESAMPLES} resamples) over test cases; data: {', '.join(splits)}.",
           f"F1: voxel matching with k = {metrics.K_MATCH} voxels; CV: target under "
           f"{100 * metrics.TARGET_VISIBLE_FRACTION:.1f}% of the rendered view or the camera within "
           f"{metrics.COLLISION_RADIUS} m of occupied space.",
           "A predicted camera outside the free space the start camera stands in (outside the room, below "
           "the floor, inside furniture) sees nothing: F1 0. F1 feasible: the mean over the other cases "
           "(their number in brackets)."]
  vlm = [s["label"] for s in summaries.values() if s.get("time_includes_vlm") is False]
  if vlm:
    notes.append(f"Time of {', '.join(vlm)}: the geometric forward only (VLM KV precomputed).")
  return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


def write_table(out_dir: str) -> str:
  summaries = load_summaries(out_dir)
  text = format_table(summaries) + format_paired(out_dir, summaries)
  with open(os.path.join(out_dir, "table.md"), "w") as f:
    f.write(text)
  with open(os.path.join(out_dir, "table.json"), "w") as f:
    json.dump(summaries, f, indent=2)
  return text


def plot_metrics(out_dir: str) -> None:
  from ipjax import plots
  summaries = load_summaries(out_dir)
  plt = plots.pyplot()
  fig, axes = plt.subplots(1, len(TABLE_METRICS), figsize=(3.0 * len(TABLE_METRICS), 3.0))
  names = list(summaries)
  colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
  for ax, (key, title, _, _) in zip(axes, TABLE_METRICS):
    cis = [summaries[n].get(key, NO_VALUE) for n in names]
    means = [c["mean"] for c in cis]
    err = [[max(c["mean"] - c["lo"], 0) for c in cis], [max(c["hi"] - c["mean"], 0) for c in cis]]
    ax.bar(range(len(names)), means, yerr=err, capsize=3, color=colours[:len(names)])
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels([summaries[n]["label"] for n in names], rotation=30, ha="right", fontsize=7)
    ax.set_title(title, fontsize=9)
    ax.grid(axis="y", alpha=0.3)
  plots.save(fig, os.path.join(out_dir, "metrics.png"))


def plot_cases(path: str, gallery, methods: list[str]) -> None:
  """One row per case: start, ground-truth target, each method's rendered view, a top-down map."""
  from ipjax import plots
  from ipjax.data.ingest.fuse import FusedScene
  plt = plots.pyplot()
  cols = 3 + len(methods)
  # Constrained layout leaves room for the wrapped instruction above each row and the map's labels.
  fig, axes = plt.subplots(len(gallery), cols, figsize=(2.6 * cols, 2.6 * len(gallery)), squeeze=False,
                           layout="constrained")
  colours = {"gt": "tab:green", "start": "tab:blue"}
  palette = ["tab:red", "tab:purple", "tab:brown", "tab:olive"]
  for r, (sample, scene, shots) in enumerate(gallery):
    ax = axes[r]
    ax[0].imshow(sample.images[0])
    ax[0].set_title(f"start ({sample.num_context} ctx)", fontsize=7)
    ax[1].imshow(sample.images[-1])
    text = textwrap.wrap(sample.instruction["text"], 44)  # whole, on up to 3 lines
    if len(text) > 3:
      text = text[:2] + [textwrap.shorten(" ".join(text[2:]), 44, placeholder=" ...")]
    ax[1].set_title("target (GT): " + "\n".join(text), fontsize=6)
    for c, name in enumerate(methods):
      rgb, row, _ = shots[name]
      ax[2 + c].imshow(rgb)
      ax[2 + c].set_title(f"{name}: F1 {row['f1']:.2f}" + (" CV" if row["violation"] else ""), fontsize=7)
    for a in ax[:-1]:
      a.axis("off")
    k = sample.intrinsics[0]
    fov = 2 * math.atan(sample.frame_size[1] / 2 / k[0, 0])
    if isinstance(scene, FusedScene):  # an ingested scan: its grid's extent and object boxes, seen from above
      plane, (lo, hi), ids, boxes = scene.map_axes(), scene.extent(), *scene.footprints()
      lo, hi = lo[list(plane)], hi[list(plane)]
    else:
      plane, lo, hi = (0, 1), np.zeros(2), np.asarray(scene.size[:2], np.float64)
      ids, boxes = [o.instance_id for o in scene.furniture()], [o.bounds() for o in scene.furniture()]
    target = ids.index(sample.target_object_id) if sample.target_object_id in ids else None
    plots.room_outline(ax[-1], hi - lo, boxes, highlight=target, origin=lo)
    cams = [(sample.cam_to_world[0], fov, colours["start"], "start" if r == 0 else None),
            (sample.cam_to_world[-1], fov, colours["gt"], "GT" if r == 0 else None)]
    cams += [(shots[n][2], fov, palette[c % len(palette)], n if r == 0 else None)
             for c, n in enumerate(methods) if n != "start"]  # the start baseline is the start camera
    plots.topdown(ax[-1], cams, plane, ("xyz"[plane[0]] + " (m)", "xyz"[plane[1]] + " (m)"), length=0.5)
    ax[-1].set_aspect("equal", adjustable="box")
    # The room and every camera within a room's size of it; cameras further out sit on the map's edge.
    plots.fit_view(ax[-1], cams, plane, lo - 1, hi + 1, reach=float(np.max(hi - lo)))
    ax[-1].tick_params(labelsize=6)
  plots.save(fig, path)


# ================================================================================ command line

def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--data", required=True,
                 help="data directory with scenes/ (ipjax.data.synthetic or ipjax.data.ingest output)")
  p.add_argument("--split", default="test")
  p.add_argument("--checkpoint", default=None, help="model checkpoint directory (WORKDIR/model)")
  p.add_argument("--kv", default=None, help="precomputed VLM KV of the data (python -m ipjax.precompute)")
  p.add_argument("--vlm", default=None, help="local Qwen3-VL folder (Hugging Face, or converted by "
                                             "python -m convert.qwen3vl): compute the KV on the fly instead")
  p.add_argument("--vlm-backend", default=None, choices=("flax", "torch"),
                 help="flax: the Flax VLM inside the jitted forward, no torch; torch: transformers (default: "
                      "flax for a converted --vlm, torch for a Hugging Face folder)")
  p.add_argument("--baseline", action="append", default=[], choices=sorted(BASELINES),
                 help="a baseline to evaluate too (repeatable)")
  p.add_argument("--out", required=True, help="output directory (runs may share it: the table gathers all)")
  p.add_argument("--name", default="I-Perceive (ipjax)", help="the model's label in the table")
  p.add_argument("--other-instruction", action="store_true",
                 help="also evaluate the model given another case's instruction (a language control)")
  p.add_argument("--refine", action="store_true",
                 help="also evaluate the model's views refined against its own predicted geometry "
                      "(model_refined)")
  p.add_argument("--body-radius", type=float, default=metrics.COLLISION_RADIUS,
                 help="metres the refinement keeps the camera from predicted surfaces")
  p.add_argument("--limit", type=int, default=None, help="evaluate only the first N cases")
  p.add_argument("--max-frames", type=int, default=None,
                 help="observed frames given to the model, extra context frames subsampled evenly (default: "
                      "what the model was trained with, from the run's config; all when unknown)")
  p.add_argument("--plots", type=int, default=6, help="cases drawn in cases.png")
  p.add_argument("--image-width", type=int, default=None, help="override the checkpoint's image width")
  p.add_argument("--threads", type=int, default=0, help="torch CPU threads for the VLM (0: torch's default)")
  p.add_argument("--quiet", action="store_true", help="no progress bar")
  compile_cache.add_arguments(p)
  return p


def main(argv=None) -> int:
  from ipjax.data.kv_store import KVError
  from ipjax.data.schema import SampleError
  from ipjax.inference import InputError
  a = build_parser().parse_args(argv)
  compile_cache.enable(a.compile_cache, a.no_compile_cache)
  try:
    if not a.checkpoint and not a.baseline:
      raise EvalError("nothing to evaluate: give --checkpoint and/or --baseline")
    if a.kv and a.vlm:
      raise EvalError("give --kv or --vlm, not both")
    if a.limit is not None and a.limit < 1:
      raise EvalError("--limit must be positive")
    methods: dict[str, Callable] = {}
    if a.other_instruction and not a.checkpoint:
      raise EvalError("--other-instruction needs --checkpoint")
    if a.refine and not a.checkpoint:
      raise EvalError("--refine needs --checkpoint")
    if a.checkpoint:
      methods["model"] = make_model_method(a)
      if methods["model"].predictor.cfg.target_hypotheses > 1:  # the top-1 is "model"; the best of K beside it
        methods[BestOfK.name] = BestOfK(methods["model"])
      if a.other_instruction:
        methods[OtherInstruction.name] = OtherInstruction(methods["model"], a.data, a.split)
      if a.refine:
        from ipjax.refine import RefineConfig
        methods[RefinedModel.name] = RefinedModel(methods["model"], RefineConfig(radius=a.body_radius))
    for b in a.baseline:
      methods[b] = BASELINES[b]()
    summaries = run(methods, a.data, a.split, a.out, a.limit, a.plots, progress=not a.quiet)
  except (EvalError, SampleError, KVError, InputError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  with open(os.path.join(a.out, "table.md")) as f:
    print(f.read())
  for name, s in summaries.items():
    print(f"{name}: {s['n']} cases -> {os.path.join(a.out, name, 'cases.jsonl')}")
  return 0


def make_model_method(a: argparse.Namespace) -> ModelMethod:
  from ipjax.data.schema import SampleError
  from ipjax.inference import (CheckpointError, InputError, Predictor, load_model, load_vlm, read_settings,
                               vlm_backend)
  from ipjax.predict import UsageError, check_vlm_backend
  try:
    try:
      backend = check_vlm_backend(a, vlm_backend)
    except UsageError as e:
      raise EvalError(str(e)) from None
    if a.threads and backend != "flax":
      import torch
      torch.set_num_threads(a.threads)
    settings = read_settings(a.checkpoint) if os.path.isdir(a.checkpoint) else None
    if settings is None:
      raise CheckpointError(f"{a.checkpoint}: no such checkpoint directory")
    if settings.source == "defaults":
      from ipjax.inference import DEFAULTS_NOTE
      print(DEFAULTS_NOTE, file=sys.stderr)
    if a.image_width:
      settings = dataclasses.replace(settings, image_width=a.image_width)
    model, cfg = load_model(a.checkpoint)
    vlm = load_vlm(a.vlm, cfg, settings, backend=backend) if a.vlm else None
    return ModelMethod(Predictor(model, cfg, settings, vlm), kv_dir=a.kv, max_frames=a.max_frames,
                       label=a.name)
  except (CheckpointError, InputError, SampleError) as e:
    raise EvalError(f"--checkpoint {a.checkpoint}: {e}") from None


if __name__ == "__main__":
  sys.exit(main())
