"""Shared figure pieces (ipjax.plots): top-down maps keep every camera in sight."""

import numpy as np

from ipjax import plots


def cam(x, y):
  c = np.eye(4)
  c[:3, 3] = [x, y, 1.0]
  return c


def test_fit_view_grows_to_near_cameras_and_pins_far_ones_to_the_edge():
  plt = plots.pyplot()
  fig, ax = plt.subplots()
  cams = [(cam(1.0, 1.0), None, "tab:blue", "start"), (cam(-2.5, 1.0), None, "tab:green", "near"),
          (cam(30.0, 40.0), None, "tab:red", "far")]
  plots.topdown(ax, cams, (0, 1), ("x", "y"))
  before = len(ax.lines)
  plots.fit_view(ax, cams, (0, 1), (-1, -1), (5, 4), reach=4.0)
  # The near camera (1.5 m left of the map) widens it; the far one does not stretch the room to a dot.
  assert ax.get_xlim() == (-2.8, 5.0) and ax.get_ylim() == (-1.0, 4.0)
  # ... but is drawn as an open marker at the map's corner, in its colour, with its coordinates.
  [edge] = ax.lines[before:]
  assert (edge.get_xdata()[0], edge.get_ydata()[0]) == (5.0, 4.0) and edge.get_markerfacecolor() == "none"
  assert edge.get_markeredgecolor() == "tab:red" and any(t.get_text() == "(30, 40)" for t in ax.texts)
  plt.close(fig)
