"""The cases both rankings judge (paper appendix E): the methods, their rendered views, anonymised orders.

An evaluation directory (`python -m ipjax.evaluate --out DIR`) holds `<method>/cases.jsonl` with each
case's predicted camera-to-world pose and `<method>/summary.json` with the data directory and split.
`prepare` gathers the methods of one or more such directories, keeps the cases every method has, and
renders each method's predicted view once with the evaluator's renderer at the sample's resolution and
intrinsics (the robot's camera), beside the sample's own start, context and recorded target frames:

  OUT/views/<sample_id>/start.png, context_<i>.png, target.png, <method key>-<pose hash>.png
  OUT/cases.json        the methods (key, label, source) and per case its instruction and view paths

A predicted camera no robot can take (`ipjax.metrics`: outside the free space the start camera stands
in, or a non-finite pose) is drawn black: it observes nothing, as its F1 says. Method keys are the
evaluator's method names, prefixed with the directory's name when several directories are given.

Candidates are anonymised as A, B, C, ... in an order drawn from a hash of (seed, who ranks, run, sample
id), so an order is reproducible, differs between cases, runs and raters, and is recorded with every
ranking.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import string

import numpy as np

CASES_FILE = "cases.json"
VIEWS_DIR = "views"
LABELS = string.ascii_uppercase


class RankError(ValueError):
  """Stops a ranking command with one clear line."""


@dataclasses.dataclass(frozen=True)
class Method:
  key: str  # unique over the compared directories; file name of its views
  label: str  # the evaluator's label (never shown to a judge or rater)
  eval_dir: str
  name: str  # the method's folder in eval_dir


@dataclasses.dataclass(frozen=True)
class RankCase:
  index: int
  sample_id: str
  instruction: str
  start: str  # view paths relative to OUT/views
  context: tuple[str, ...]
  target: str
  candidates: dict[str, str]  # method key -> its view


def find_methods(eval_dirs: list[str], only: list[str] | None = None) -> list[Method]:
  """The methods evaluated into each directory (folders with cases.jsonl), or only those keyed `only`."""
  methods = []
  for d in eval_dirs:
    if not os.path.isdir(d):
      raise RankError(f"--eval {d}: no such directory")
    names = sorted(n for n in os.listdir(d) if os.path.isfile(os.path.join(d, n, "cases.jsonl")))
    if not names:
      raise RankError(f"--eval {d}: no evaluated method (no <method>/cases.jsonl: run ipjax.evaluate)")
    prefix = f"{os.path.basename(os.path.normpath(d))}." if len(eval_dirs) > 1 else ""
    for n in names:
      summary = read_json(os.path.join(d, n, "summary.json"))
      methods.append(Method(prefix + n, summary.get("label", n), d, n))
  keys = [m.key for m in methods]
  if len(set(keys)) != len(keys):
    raise RankError(f"--eval: two directories share a name, so their methods collide: {sorted(keys)}")
  if only:
    missing = sorted(set(only) - set(keys))
    if missing:
      raise RankError(f"--methods: {', '.join(missing)} not among the evaluated methods {keys}")
    methods = [m for m in methods if m.key in only]
  if len(methods) < 2:
    raise RankError(f"ranking needs 2 or more methods, found {[m.key for m in methods]}")
  if len(methods) > len(LABELS):
    raise RankError(f"at most {len(LABELS)} methods can be ranked at once, found {len(methods)}")
  return methods


def read_json(path: str) -> dict:
  try:
    with open(path) as f:
      return json.load(f)
  except FileNotFoundError:
    raise RankError(f"{path}: missing") from None
  except json.JSONDecodeError as e:
    raise RankError(f"{path}: not JSON ({e})") from None


def read_rows(method: Method) -> dict[str, dict]:
  """The method's rows by sample id, in the evaluator's order."""
  path = os.path.join(method.eval_dir, method.name, "cases.jsonl")
  rows = {}
  with open(path) as f:
    for n, line in enumerate(f, 1):
      try:
        row = json.loads(line)
        rows[row["sample_id"]] = row
      except (json.JSONDecodeError, KeyError):
        raise RankError(f"{path}: line {n} is not an evaluator row") from None
  return rows


def data_of(methods: list[Method]) -> tuple[str, str]:
  """The (data directory, split) every method was evaluated on."""
  seen = {}
  for m in methods:
    s = read_json(os.path.join(m.eval_dir, m.name, "summary.json"))
    seen[m.key] = (s["data"], s["split"])
  if len(set(seen.values())) != 1:
    raise RankError(f"--eval: the methods were evaluated on different data: {seen}")
  return next(iter(seen.values()))


def prepare(eval_dirs: list[str], out_dir: str, only: list[str] | None = None, limit: int | None = None,
            progress: bool = True) -> tuple[list[Method], list[RankCase]]:
  """Finds the methods, renders the views not yet on disk and writes OUT/cases.json (module docstring)."""
  from tqdm import tqdm

  from ipjax import metrics
  from ipjax.data import records
  from ipjax.data.ingest.fuse import load_scene, render_view  # synthetic scenes and ingested scans alike
  methods = find_methods(eval_dirs, only)
  data_dir, split = data_of(methods)
  rows = {m.key: read_rows(m) for m in methods}
  ids = [sid for sid in rows[methods[0].key] if all(sid in rows[m.key] for m in methods)]
  if not ids:
    raise RankError("--eval: the methods share no evaluated case")
  ids = ids[:limit] if limit else ids
  try:
    source = records.open_split(data_dir, split)
  except (FileNotFoundError, KeyError, ValueError) as e:
    raise RankError(f"the evaluated data {data_dir} ({split}): {e}") from None
  where = {source.sample_id(i): i for i in range(len(source))}
  absent = [sid for sid in ids if sid not in where]
  if absent:
    raise RankError(f"{data_dir} ({split}) has no sample {absent[0]!r}: the data changed since evaluating")
  views = os.path.join(out_dir, VIEWS_DIR)
  grids: dict[str, tuple] = {}
  cases = []
  for n, sid in enumerate(tqdm(ids, desc="views", unit="case", disable=not progress, dynamic_ncols=True)):
    sample = source.get(where[sid])
    folder = os.path.join(views, safe_name(sid))
    os.makedirs(folder, exist_ok=True)
    own = {"start": sample.images[0], "target": sample.images[-1]}
    own.update({f"context_{i}": im for i, im in enumerate(sample.images[1:-1], 1)})
    for name, rgb in own.items():
      write_png(os.path.join(folder, f"{name}.png"), rgb, overwrite=False)
    candidates = {}
    for m in methods:
      c2w = np.asarray(rows[m.key][sid]["cam_to_world"], np.float64)
      # Named by the pose too: a re-evaluated method gets a new view, never a stale one.
      pose_hash = hashlib.sha256(np.ascontiguousarray(c2w).tobytes()).hexdigest()[:12]
      path = os.path.join(folder, f"{safe_name(m.key)}-{pose_hash}.png")
      candidates[m.key] = os.path.relpath(path, views)
      if os.path.isfile(path):
        continue
      if sample.scene_id not in grids:
        scene, occ = load_scene(data_dir, sample.scene_id)
        grids = {sample.scene_id: (scene, metrics.SceneGrid(occ))}  # cases come grouped by scene
      scene, grid = grids[sample.scene_id]
      rgb = np.zeros(sample.frame_size + (3,), np.uint8)
      if np.all(np.isfinite(c2w)) and grid.feasible(c2w[:3, 3], reachable_from=sample.cam_to_world[0][:3, 3]):
        rgb = render_view(scene, c2w, sample.intrinsics[-1], sample.frame_size).rgb
      write_png(path, rgb)
    rel = lambda name: os.path.join(safe_name(sid), f"{name}.png")  # noqa: E731
    cases.append(RankCase(n, sid, sample.instruction["text"], rel("start"),
                          tuple(rel(f"context_{i}") for i in range(1, sample.num_frames - 1)), rel("target"),
                          candidates))
  write_cases(out_dir, methods, cases, data_dir, split)
  return methods, cases


def write_cases(out_dir: str, methods: list[Method], cases: list[RankCase], data_dir: str,
                split: str) -> None:
  os.makedirs(out_dir, exist_ok=True)
  doc = {"data": data_dir, "split": split, "methods": [dataclasses.asdict(m) for m in methods],
         "cases": [dataclasses.asdict(c) for c in cases]}
  tmp = os.path.join(out_dir, CASES_FILE + ".tmp")
  with open(tmp, "w") as f:
    json.dump(doc, f, indent=1)
  os.replace(tmp, os.path.join(out_dir, CASES_FILE))


def load_cases(out_dir: str) -> tuple[list[Method], list[RankCase]]:
  """What `prepare` wrote into OUT."""
  doc = read_json(os.path.join(out_dir, CASES_FILE))
  methods = [Method(**m) for m in doc["methods"]]
  cases = [RankCase(**{**c, "context": tuple(c["context"])}) for c in doc["cases"]]
  return methods, cases


def safe_name(text: str) -> str:
  """A file name for a sample id or method key (letters, digits, '-', '_' and '.' kept)."""
  keep = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in text)
  return keep.lstrip(".") or "_"


def write_png(path: str, rgb: np.ndarray, overwrite: bool = True) -> None:
  import cv2
  if not overwrite and os.path.isfile(path):
    return
  tmp = path + ".tmp.png"
  if not cv2.imwrite(tmp, np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., ::-1])):
    raise RankError(f"{path}: cannot write")
  os.replace(tmp, path)


def shuffled(keys: list[str], *seed_parts) -> dict[str, str]:
  """{label: method key}: the keys in an order drawn from a hash of `seed_parts` (module docstring)."""
  digest = hashlib.sha256("|".join(str(p) for p in seed_parts).encode()).digest()
  order = np.random.default_rng(int.from_bytes(digest[:8], "little")).permutation(len(keys))
  return {LABELS[i]: keys[j] for i, j in enumerate(order)}


def unshuffle(ranking: list[str], order: dict[str, str]) -> dict:
  """A ranking of labels (best first) undone through its order ({label: method key}): {"ranking" (labels),
  "methods" (keys, best first), "ranks" ({key: rank}, 1 the best)}."""
  methods = [order[lab] for lab in ranking]
  return {"ranking": list(ranking), "methods": methods, "ranks": {k: i + 1 for i, k in enumerate(methods)}}
