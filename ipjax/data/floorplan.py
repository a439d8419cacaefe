"""The floor plan of a scene and collision-free paths on it.

A robot is a vertical cylinder of `radius` up to `body_height`: a floor cell (one occupancy column,
5 cm) is free when no occupied voxel between 5 cm and `body_height` lies within `radius` of it
(2D Euclidean distance transform of the blocked columns). Any camera standing on a free cell at a
height in [0, body_height] is therefore at least `radius` away from every obstacle.

Paths: Dijkstra on the 8-connected graph of free cells (scipy.sparse.csgraph), then shortened by
string pulling (a vertex is dropped when the straight segment that skips it stays on free cells).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from ipjax.data.scene import Occupancy


class FloorPlan:
  def __init__(self, occ: Occupancy, radius: float = 0.2, body_height: float = 2.0):
    self.occ, self.radius, self.body_height = occ, radius, body_height
    v = occ.voxel
    z = occ.origin[2] + (np.arange(occ.grid.shape[2]) + 0.5) * v
    band = (z >= 0.05) & (z <= body_height)
    blocked = occ.grid[:, :, band].any(axis=2)
    # [X, Y] metres to the nearest blocked column.
    self.distance = distance_transform_edt(~blocked, sampling=v)
    self.free = self.distance >= radius + v * math.sqrt(2) / 2
    self._graph = None

  # -------------------------------------------------------------------------------------------- cells
  def cell(self, xy) -> np.ndarray:
    xy = np.asarray(xy, np.float64)
    return np.floor((xy - self.occ.origin[:2]) / self.occ.voxel).astype(np.int64)

  def cell_centre(self, ij) -> np.ndarray:
    return self.occ.origin[:2] + (np.asarray(ij, np.float64) + 0.5) * self.occ.voxel

  def is_free(self, xy) -> np.ndarray:
    ij = self.cell(xy)
    shape = np.array(self.free.shape)
    ok = np.all((ij >= 0) & (ij < shape), axis=-1)
    ij = np.clip(ij, 0, shape - 1)
    return ok & self.free[ij[..., 0], ij[..., 1]]

  def segment_free(self, a, b) -> bool:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / (self.occ.voxel / 2))) + 1)
    pts = a + (b - a) * np.linspace(0, 1, n)[:, None]
    return bool(np.all(self.is_free(pts)))

  def free_cells(self) -> np.ndarray:
    """[N, 2] indices of the free cells."""
    return np.argwhere(self.free)

  # -------------------------------------------------------------------------------------------- paths
  def _build_graph(self):
    nx, ny = self.free.shape
    ids = np.full(self.free.shape, -1, np.int64)
    cells = np.argwhere(self.free)
    ids[cells[:, 0], cells[:, 1]] = np.arange(len(cells))
    rows, cols, w = [], [], []
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):  # each undirected neighbour pair once
      a = ids[0:nx - dx, max(0, -dy):ny - max(0, dy)]
      b = ids[dx:nx, max(0, dy):ny + min(0, dy)]
      ok = (a >= 0) & (b >= 0)
      rows.append(a[ok])
      cols.append(b[ok])
      w.append(np.full(int(ok.sum()), self.occ.voxel * math.hypot(dx, dy)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    n = len(cells)
    self._graph = coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                             shape=(n, n)).tocsr()
    self._ids, self._cells = ids, cells

  def distances_from(self, xy) -> tuple[np.ndarray, np.ndarray]:
    """(geodesic distance [X, Y] in metres from the cell of `xy` (inf where unreachable), predecessor ids)."""
    if self._graph is None:
      self._build_graph()
    ij = self.cell(xy)
    src = self._ids[ij[0], ij[1]]
    if src < 0:
      raise ValueError(f"{np.round(xy, 3).tolist()} is not on a free floor cell")
    dist, pred = dijkstra(self._graph, indices=int(src), return_predecessors=True)
    out = np.full(self.free.shape, np.inf)
    out[self._cells[:, 0], self._cells[:, 1]] = dist
    return out, pred

  def path(self, start_xy, goal_xy, tree=None) -> np.ndarray | None:
    """Collision-free polyline [N, 2] (world xy) from start to goal, or None when they are not connected.

    `tree` = `distances_from(goal_xy)` may be passed to reuse one Dijkstra run for many starts.
    """
    dist, pred = tree if tree is not None else self.distances_from(goal_xy)
    s = self.cell(start_xy)
    node = self._ids[s[0], s[1]]
    if node < 0 or not np.isfinite(dist[s[0], s[1]]):
      return None
    chain = [node]
    while pred[chain[-1]] >= 0:
      chain.append(int(pred[chain[-1]]))
    pts = self.cell_centre(self._cells[chain])
    pts[0], pts[-1] = np.asarray(start_xy)[:2], np.asarray(goal_xy)[:2]
    return self._shorten(pts)

  def _shorten(self, pts: np.ndarray) -> np.ndarray:
    """Greedy string pulling: extend each straight run while it stays on free cells."""
    out, i, j = [pts[0]], 0, 1
    while j < len(pts) - 1:
      if self.segment_free(pts[i], pts[j + 1]):
        j += 1
      else:
        out.append(pts[j])
        i, j = j, j + 1
    out.append(pts[-1])
    return np.asarray(out)


def polyline_length(pts: np.ndarray) -> float:
  return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=-1)))


def point_along(pts: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
  """(point [2], unit heading [2]) at arc length s along the polyline."""
  seg = np.diff(pts, axis=0)
  lens = np.linalg.norm(seg, axis=-1)
  cum = np.concatenate([[0.0], np.cumsum(lens)])
  s = float(np.clip(s, 0.0, cum[-1]))
  k = int(np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1))
  frac = 0.0 if lens[k] == 0 else (s - cum[k]) / lens[k]
  heading = seg[k] / max(lens[k], 1e-12)
  return pts[k] + frac * seg[k], heading
