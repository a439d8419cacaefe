"""A PNG contact sheet of a few samples, so a person can see the data.

    python -m ipjax.data.contact_sheet --data data/synth --split train --num 4 --out sheet.png

One row per sample: start frame (with the instruction's 2D point, if any), up to 5 context frames,
the target frame, its depth, instance and semantic masks (target outlined), and, when the scene is
stored beside the data (synthetic data), a top-down plan with the object footprints, the planned path
and the cameras (start green, context orange, target red; a tick shows the viewing direction).
The instruction, intent and whether the target is visible from the start are printed above the row.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from ipjax.data import records
from ipjax.data.schema import Sample, SampleError


def _colour_ids(ids: np.ndarray) -> np.ndarray:
  rng = np.random.default_rng(7)
  lut = rng.uniform(0.15, 1.0, (int(ids.max()) + 1, 3))
  lut[0] = 0.0
  return lut[ids]


def _plan(ax, sample: Sample, scene) -> None:
  from matplotlib.patches import Polygon, Rectangle
  sx, sy, _ = scene.size
  ax.add_patch(Rectangle((0, 0), sx, sy, facecolor=(0.95, 0.95, 0.95), edgecolor="black", linewidth=1.5))
  for o in scene.furniture():
    c, half, rot = o.local_box()
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half[:2]
    pts = corners @ rot[:2, :2].T + c[:2]
    hit = o.instance_id == sample.target_object_id
    ax.add_patch(Polygon(pts, closed=True, facecolor=o.rgb, edgecolor="red" if hit else "black",
                         linewidth=2.0 if hit else 0.5, alpha=0.9))
  path = sample.meta.get("path")
  if path:
    p = np.asarray(path)
    ax.plot(p[:, 0], p[:, 1], "--", color="0.3", linewidth=1)
  n = sample.num_frames
  for i in range(n):
    c2w = sample.cam_to_world[i]
    eye, fwd = c2w[:3, 3], c2w[:3, 2]
    colour = "green" if i == 0 else ("red" if i == n - 1 else "orange")
    ax.plot(eye[0], eye[1], "o", color=colour, markersize=5)
    f = fwd[:2] / max(np.linalg.norm(fwd[:2]), 1e-9) * 0.5
    ax.plot([eye[0], eye[0] + f[0]], [eye[1], eye[1] + f[1]], "-", color=colour, linewidth=1.5)
  ax.set_xlim(-0.2, sx + 0.2)
  ax.set_ylim(-0.2, sy + 0.2)
  ax.set_aspect("equal")


def make_sheet(samples: list[Sample], out: str, scenes: dict | None = None) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt

  cols = 7 + 3 + 1
  fig, axes = plt.subplots(len(samples), cols, figsize=(cols * 1.6, len(samples) * 1.75), squeeze=False)
  fig.subplots_adjust(left=0.01, right=0.99, top=1 - 0.5 / len(samples), bottom=0.02, wspace=0.05,
                      hspace=0.75)
  for r, s in enumerate(samples):
    row = axes[r]
    for ax in row:
      ax.set_xticks([])
      ax.set_yticks([])
      for side in ax.spines.values():
        side.set_visible(False)
    n = s.num_frames
    frames = [0] + list(range(1, n - 1)) + [None] * (6 - n + 1) + [n - 1]
    for c, f in enumerate(frames[:7]):
      if f is None:
        continue
      row[c].imshow(s.images[f])
      row[c].set_title("start" if f == 0 else ("target" if f == n - 1 else f"context {f}"), fontsize=7)
    if s.instruction.get("point") is not None:
      x, y = s.instruction["point"]
      row[0].plot([x], [y], "o", markersize=6, markerfacecolor="none", markeredgecolor="red",
                  markeredgewidth=2)
    t = n - 1
    if s.depth is not None:
      row[7].imshow(s.depth[t], cmap="viridis")
      row[7].set_title(f"depth {s.depth[t][s.depth[t] > 0].min():.1f}-{s.depth[t].max():.1f} m", fontsize=7)
    if s.instance is not None:
      row[8].imshow(_colour_ids(s.instance[t]))
      if s.target_object_id is not None:
        row[8].contour(s.instance[t] == s.target_object_id, levels=[0.5], colors="red", linewidths=1.2)
      row[8].set_title("instances", fontsize=7)
    if s.semantic is not None:
      row[9].imshow(_colour_ids(s.semantic[t]))
      row[9].set_title("semantic", fontsize=7)
    if scenes and s.scene_id in scenes:
      _plan(row[10], s, scenes[s.scene_id])
      row[10].set_title("plan", fontsize=7)
    m = s.meta
    vis = m.get("target_visible_in_start")
    head = f"{s.sample_id}  [{m.get('intent', '?')}/{m.get('template', '?')}"
    head += "" if vis is None else (", target visible at start" if vis else ", target hidden at start")
    how = m.get("disambiguation")
    head += f", disambiguation: {how}]" if how not in (None, "none") else "]"
    row[0].text(0, 1.25, f"{head}   {s.instruction_json()}", transform=row[0].transAxes, fontsize=8,
                ha="left", va="bottom")
  fig.savefig(out, dpi=110)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m ipjax.data.contact_sheet", description=__doc__.split("\n\n")[0])
  p.add_argument("--data", required=True, help="data directory (with manifest.json)")
  p.add_argument("--split", default="train")
  p.add_argument("--num", type=int, default=4, help="number of samples (rows)")
  p.add_argument("--start", type=int, default=0, help="index of the first sample")
  p.add_argument("--stride", type=int, default=1, help="take every stride-th sample")
  p.add_argument("--out", required=True, help="PNG path")
  a = p.parse_args(argv)
  try:
    src = records.open_split(a.data, a.split)
    idx = list(range(a.start, len(src), max(1, a.stride)))[:a.num]
    if not idx:
      raise ValueError(f"split {a.split!r} has {len(src)} samples; nothing from index {a.start}")
    samples = [src.get(i) for i in idx]
    scenes = {}
    scenes_dir = src.manifest.get("scenes_dir")
    if scenes_dir:
      from ipjax.data.scene import Scene
      for s in samples:
        path = os.path.join(a.data, scenes_dir, s.scene_id + ".json")
        if os.path.exists(path):
          scenes[s.scene_id] = Scene.load(path)
    make_sheet(samples, a.out, scenes)
  except (OSError, KeyError, ValueError, SampleError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(f"wrote {a.out} ({len(samples)} samples)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
