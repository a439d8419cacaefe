"""Figures shared by predict, evaluate and closed_loop (matplotlib, Agg backend, PNG files).

Top-down views draw each camera as its centre, a frustum wedge (the horizontal field of view) and an
arrow along its viewing direction, projected onto two world axes: (x, z) of the start camera for
predictions in the start frame (OpenCV: x right, z forward), (x, y) for the Z-up synthetic scenes.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np


def pyplot():
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  return plt


def draw_camera(ax, c2w: np.ndarray, fov_w_rad: float | None, axes: tuple[int, int], color: str,
                label: str | None, length: float = 0.5) -> None:
  """One camera on a top-down axis: centre, wedge of the horizontal FoV (when finite) and the optical axis."""
  c2w = np.asarray(c2w, np.float64)
  a, b = axes
  centre = c2w[:3, 3]
  fwd = c2w[:3, :3] @ np.array([0.0, 0.0, 1.0])
  ax.plot(centre[a], centre[b], "o", color=color, ms=5, label=label)
  tip = (centre[a] + length * fwd[a], centre[b] + length * fwd[b])
  ax.plot(*tip, alpha=0.0)  # so the axis limits include the arrow's tip
  ax.annotate("", xy=tip, xytext=(centre[a], centre[b]),
              arrowprops=dict(arrowstyle="->", color=color, lw=1.5))
  if fov_w_rad is not None and math.isfinite(fov_w_rad) and 0 < fov_w_rad < math.pi:
    t = math.tan(fov_w_rad / 2)
    for side in (-1.0, 1.0):
      d = c2w[:3, :3] @ np.array([side * t, 0.0, 1.0])
      d = d / max(np.linalg.norm(d[[a, b]]), 1e-9)
      ax.plot([centre[a], centre[a] + length * d[a]], [centre[b], centre[b] + length * d[b]], "-",
              color=color, lw=0.8, alpha=0.7)


def topdown(ax, cameras: Sequence[tuple[np.ndarray, float | None, str, str | None]], axes: tuple[int, int],
            axis_names: tuple[str, str], invert_second: bool = False, length: float | None = None) -> None:
  """cameras: (c2w, horizontal FoV in radians or None, colour, legend label or None)."""
  centres = np.array([np.asarray(c[0])[:3, 3] for c in cameras])
  span = float(np.ptp(centres[:, list(axes)], axis=0).max()) if len(centres) > 1 else 1.0
  length = length or max(0.15 * span, 0.2)
  for c2w, fov, color, label in cameras:
    draw_camera(ax, c2w, fov, axes, color, label, length)
  ax.set_aspect("equal", adjustable="datalim")
  ax.set_xlabel(axis_names[0])
  ax.set_ylabel(axis_names[1])
  if invert_second:
    ax.invert_yaxis()
  ax.grid(alpha=0.3)
  handles, labels = ax.get_legend_handles_labels()
  if labels:
    ax.legend(fontsize=7, loc="best", framealpha=0.5)


def room_outline(ax, size: Sequence[float], boxes: Sequence[tuple[np.ndarray, np.ndarray]] = (),
                 highlight: int | None = None, origin: Sequence[float] = (0.0, 0.0)) -> None:
  """The room rectangle origin + [0, sx] x [0, sy] and furniture footprints (world x-y; boxes as (lo, hi)
  bounds)."""
  import matplotlib.patches as patches
  ax.add_patch(patches.Rectangle((origin[0], origin[1]), size[0], size[1], fill=False, color="k", lw=1))
  for k, (lo, hi) in enumerate(boxes):
    ax.add_patch(patches.Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=True,
                                   color="tab:orange" if k == highlight else "0.8", alpha=0.6, lw=0))


def fit_view(ax, cameras: Sequence[tuple[np.ndarray, float | None, str, str | None]], axes: tuple[int, int],
             lo: Sequence[float], hi: Sequence[float], reach: float) -> None:
  """Axis limits: the box [lo, hi] grown to hold every camera centre within `reach` of it (so a prediction
  just outside the room stays on the map); a centre further out is drawn at the map's edge as an open
  marker of its colour with its coordinates, instead of silently falling off the map."""
  a, b = axes
  centres = np.array([np.asarray(c[0], np.float64)[:3, 3][[a, b]] for c in cameras]).reshape(-1, 2)
  lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
  inside = np.all((centres >= lo - reach) & (centres <= hi + reach), axis=1)
  if inside.any():
    lo = np.minimum(lo, centres[inside].min(0) - 0.3)
    hi = np.maximum(hi, centres[inside].max(0) + 0.3)
  ax.set_xlim(lo[0], hi[0])
  ax.set_ylim(lo[1], hi[1])
  for (c2w, _, color, _), p, ok in zip(cameras, centres, inside):
    if ok:
      continue
    q = np.clip(p, lo, hi)
    ax.plot(q[0], q[1], "o", ms=7, mfc="none", mec=color, mew=1.5, clip_on=False)
    ax.annotate(f"({p[0]:.0f}, {p[1]:.0f})", q, fontsize=5, color=color, textcoords="offset points",
                xytext=(-12 if q[0] >= hi[0] else 2, -8 if q[1] >= hi[1] else 3), annotation_clip=False)


def save(fig, path: str) -> None:
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=110, bbox_inches="tight")
  pyplot().close(fig)
