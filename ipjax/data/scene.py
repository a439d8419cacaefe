"""Procedural indoor scenes: the scene description, its occupancy grid and floor plan.

A `Scene` is an axis-aligned room interior `[0, size_x] x [0, size_y] x [0, height]` (metres, world
Z up, floor at z = 0) holding `SceneObject`s. Each object is a union of analytic primitives:

- box: centre, half extents along its own axes, yaw about world z;
- cylinder: vertical axis, centre (x, y), radius, z range;
- sphere: centre, radius.

Every object has an instance id (unique in the scene, > 0), a category (with a fixed semantic id, see
`CATEGORIES`), a colour name and RGB, a yaw and a "front" direction (its local +x axis; objects
without a front, such as round tables, say so), and an oriented 3D box in the `target_box` format of
`ipjax.data.schema`. The room's floor, ceiling and walls are objects too (ids 1..6), so renders label
every pixel.

`Scene.occupancy(voxel)` voxelises the scene at 5 cm (default) with interiors filled: a voxel is
occupied when it overlaps a primitive (its centre lies inside the primitive grown by half a voxel
per axis, so thin parts such as 4 cm window panes are never missed) or when its centre lies outside
the room's interior (a one-voxel shell of walls, floor and ceiling surrounds the interior). The
surface of the occupied voxels therefore covers every rendered surface, at most one voxel outside it.
`Scene.distance(points)` is the exact signed distance to the nearest solid, for collision checks.
`Occupancy` carries the grid, its world origin and the voxel size, and answers clearance queries
through a Euclidean distance transform.

Scenes round-trip through JSON (`to_json` / `from_json`, `save` / `load`); occupancy grids are
stored as compressed `.npz` (bit-packed, no pickle).
"""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import numpy as np

from ipjax.data.schema import axis_aligned_box

# Semantic ids (0 = nothing). Stable: stored data refers to them.
CATEGORIES = ("none", "floor", "wall", "ceiling", "table", "chair", "sofa", "bed", "cabinet", "bookshelf",
              "fridge", "tv", "lamp", "plant", "bin", "ball", "crate", "vase", "window", "door", "desk")
SEMANTIC_ID = {name: i for i, name in enumerate(CATEGORIES)}
STRUCTURE = ("floor", "ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1")  # instance ids 1..6
FIRST_OBJECT_ID = len(STRUCTURE) + 1

# Texture kinds of the renderer (solid textures in the primitive's local frame).
TEX_PLAIN, TEX_CHECKER, TEX_STRIPES, TEX_NOISE, TEX_PLANKS = range(5)


@dataclasses.dataclass
class Primitive:
  """One analytic solid. `params` by kind: box (hx, hy, hz, yaw); cylinder (radius, z0, z1); sphere (radius,).

  For a cylinder `center` is (x, y, (z0 + z1) / 2). Material: `rgb` in [0, 1], a texture kind and
  scale (metres per pattern period) and a seed for its noise.
  """

  kind: str
  center: tuple[float, float, float]
  params: tuple[float, ...]
  rgb: tuple[float, float, float]
  texture: int = TEX_PLAIN
  tex_scale: float = 0.2
  tex_seed: int = 0

  def bounds(self) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds (lo [3], hi [3])."""
    c = np.asarray(self.center, np.float64)
    if self.kind == "box":
      hx, hy, hz, yaw = self.params
      ex = abs(math.cos(yaw)) * hx + abs(math.sin(yaw)) * hy
      ey = abs(math.sin(yaw)) * hx + abs(math.cos(yaw)) * hy
      h = np.array([ex, ey, hz])
    elif self.kind == "cylinder":
      r, z0, z1 = self.params
      return np.array([c[0] - r, c[1] - r, z0]), np.array([c[0] + r, c[1] + r, z1])
    elif self.kind == "sphere":
      h = np.full(3, self.params[0])
    else:
      raise ValueError(f"unknown primitive kind {self.kind!r}")
    return c - h, c + h

  def contains(self, points: np.ndarray, grow: float = 0.0) -> np.ndarray:
    """Whether points [..., 3] (world) lie inside (closed set), the solid grown by `grow` metres per axis."""
    p = np.asarray(points, np.float64) - np.asarray(self.center, np.float64)
    if self.kind == "box":
      hx, hy, hz, yaw = self.params
      c, s = math.cos(yaw), math.sin(yaw)
      lx = c * p[..., 0] + s * p[..., 1]
      ly = -s * p[..., 0] + c * p[..., 1]
      return (np.abs(lx) <= hx + grow) & (np.abs(ly) <= hy + grow) & (np.abs(p[..., 2]) <= hz + grow)
    if self.kind == "cylinder":
      r, z0, z1 = self.params
      z = p[..., 2] + self.center[2]
      r = r + grow * math.sqrt(2)
      return (p[..., 0] ** 2 + p[..., 1] ** 2 <= r * r) & (z >= z0 - grow) & (z <= z1 + grow)
    return np.sum(p * p, axis=-1) <= (self.params[0] + grow * math.sqrt(3)) ** 2

  def distance(self, points: np.ndarray) -> np.ndarray:
    """Signed Euclidean distance [...] from points [..., 3] to the surface (negative inside)."""
    p = np.asarray(points, np.float64) - np.asarray(self.center, np.float64)
    if self.kind == "box":
      hx, hy, hz, yaw = self.params
      c, s = math.cos(yaw), math.sin(yaw)
      q = np.stack([c * p[..., 0] + s * p[..., 1], -s * p[..., 0] + c * p[..., 1], p[..., 2]], -1)
      q = np.abs(q) - np.array([hx, hy, hz])
      return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)
    if self.kind == "cylinder":
      r, z0, z1 = self.params
      q = np.stack([np.hypot(p[..., 0], p[..., 1]) - r, np.abs(p[..., 2]) - (z1 - z0) / 2], -1)
      return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(-1), 0.0)
    return np.linalg.norm(p, axis=-1) - self.params[0]


@dataclasses.dataclass
class SceneObject:
  """A piece of furniture (or room structure): primitives plus what instructions may say about it."""

  instance_id: int
  category: str
  colour: str
  rgb: tuple[float, float, float]
  yaw: float
  primitives: list[Primitive]
  has_front: bool = True
  shape: str = ""  # a shape word for instructions ("round", "tall"...), or ""
  support: int = 0  # instance id of the object it stands on (0: the floor)
  # Material of the room surfaces (structure objects have no primitives; furniture uses its primitives').
  texture: int = TEX_PLAIN
  tex_scale: float = 0.3
  tex_seed: int = 0

  @property
  def semantic_id(self) -> int:
    return SEMANTIC_ID[self.category]

  @property
  def is_structure(self) -> bool:
    return self.category in ("floor", "wall", "ceiling")

  def front(self) -> np.ndarray:
    """Unit world direction [3] the object faces (its local +x)."""
    return np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])

  def local_box(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(centre [3], half extents [3] along the object's yawed axes, rotation [3, 3] object-to-world)."""
    c, s = math.cos(self.yaw), math.sin(self.yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for prim in self.primitives:
      # Corners of each primitive's world bounds, expressed in the object frame. Exact for boxes that
      # share the object's yaw and for cylinders/spheres, which is how objects are built.
      plo, phi = _local_bounds(prim, self.yaw)
      lo, hi = np.minimum(lo, plo), np.maximum(hi, phi)
    centre_local = (lo + hi) / 2
    return rot @ centre_local, (hi - lo) / 2, rot

  def box(self) -> np.ndarray:
    """The oriented 3D box [10] (schema.target_box format)."""
    centre, half, _ = self.local_box()
    half_yaw = self.yaw / 2
    return np.concatenate([centre, 2 * half, [0.0, 0.0, math.sin(half_yaw), math.cos(half_yaw)]])

  def bounds(self) -> tuple[np.ndarray, np.ndarray]:
    los, his = zip(*(p.bounds() for p in self.primitives))
    return np.min(los, axis=0), np.max(his, axis=0)

  def center(self) -> np.ndarray:
    return self.local_box()[0]

  def description(self) -> str:
    """"red chair", "round white table"."""
    words = [self.shape, self.colour, self.category] if self.shape else [self.colour, self.category]
    return " ".join(w for w in words if w)


def _local_bounds(prim: Primitive, yaw: float) -> tuple[np.ndarray, np.ndarray]:
  """Bounds of a primitive in the frame rotated by `yaw` about z (world origin)."""
  c, s = math.cos(yaw), math.sin(yaw)
  inv = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
  centre = inv @ np.asarray(prim.center, np.float64)
  if prim.kind == "box":
    hx, hy, hz, pyaw = prim.params
    d = pyaw - yaw
    ex = abs(math.cos(d)) * hx + abs(math.sin(d)) * hy
    ey = abs(math.sin(d)) * hx + abs(math.cos(d)) * hy
    h = np.array([ex, ey, hz])
    return centre - h, centre + h
  if prim.kind == "cylinder":
    r, z0, z1 = prim.params
    return np.array([centre[0] - r, centre[1] - r, z0]), np.array([centre[0] + r, centre[1] + r, z1])
  r = prim.params[0]
  return centre - r, centre + r


@dataclasses.dataclass
class Scene:
  """A room and its objects. `objects[k].instance_id` are unique; structure is ids 1..6."""

  scene_id: str
  size: tuple[float, float, float]  # interior (size_x, size_y, height), metres
  objects: list[SceneObject]
  light: tuple[float, float, float]  # a point light under the ceiling (world)
  seed: int = 0

  def object(self, instance_id: int) -> SceneObject:
    for o in self.objects:
      if o.instance_id == instance_id:
        return o
    raise KeyError(f"scene {self.scene_id}: no object with instance id {instance_id}")

  def furniture(self) -> list[SceneObject]:
    """Every object but the room structure."""
    return [o for o in self.objects if not o.is_structure]

  def primitives(self) -> list[tuple[int, Primitive]]:
    """(instance id, primitive) of every non-structure primitive (the room itself is handled analytically)."""
    return [(o.instance_id, p) for o in self.furniture() for p in o.primitives]

  def distance(self, points: np.ndarray) -> np.ndarray:
    """Signed distance [...] (metres) from points [..., 3] to the nearest solid: furniture or the room's
    surfaces (negative inside furniture or outside the room)."""
    p = np.asarray(points, np.float64)
    room = np.min(np.concatenate([p, np.asarray(self.size) - p], axis=-1), axis=-1)
    out = room
    for _, prim in self.primitives():
      out = np.minimum(out, prim.distance(p))
    return out

  def occupancy(self, voxel: float = 0.05) -> "Occupancy":
    """Filled-interior occupancy at `voxel` metres, with a one-voxel room shell (module docstring)."""
    sx, sy, sz = self.size
    origin = np.array([-voxel, -voxel, -voxel])
    shape = tuple(int(math.ceil(s / voxel)) + 2 for s in (sx, sy, sz))
    grid = np.zeros(shape, bool)
    axes = [origin[a] + (np.arange(shape[a]) + 0.5) * voxel for a in range(3)]
    inside = [(axes[a] > 0) & (axes[a] < self.size[a]) for a in range(3)]
    grid |= ~(inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :])
    for _, prim in self.primitives():
      lo, hi = prim.bounds()
      i0 = np.clip(np.floor((lo - origin) / voxel).astype(int), 0, np.array(shape))
      i1 = np.clip(np.ceil((hi - origin) / voxel).astype(int) + 1, 0, np.array(shape))
      if np.any(i1 <= i0):
        continue
      xs, ys, zs = (axes[a][i0[a]:i1[a]] for a in range(3))
      pts = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)
      grid[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]] |= prim.contains(pts, grow=voxel / 2)
    return Occupancy(grid, origin, voxel)

  def instance_voxels(self, instance_id: int, occ: "Occupancy") -> np.ndarray:
    """Bool grid [occ.shape] of the voxels object `instance_id` overlaps (same rule as `occupancy`)."""
    out = np.zeros(occ.grid.shape, bool)
    centres = occ.voxel_centres()
    for prim in self.object(instance_id).primitives:
      out |= prim.contains(centres, grow=occ.voxel / 2)
    return out

  # ---------------------------------------------------------------------------------------------- I/O
  def to_json(self) -> dict[str, Any]:
    return {"scene_id": self.scene_id, "size": list(self.size), "light": list(self.light), "seed": self.seed,
            "objects": [{**{k: v for k, v in dataclasses.asdict(o).items() if k != "primitives"},
                         "primitives": [dataclasses.asdict(p) for p in o.primitives]} for o in self.objects]}

  @classmethod
  def from_json(cls, d: dict[str, Any]) -> "Scene":
    objects = []
    for o in d["objects"]:
      prims = [Primitive(kind=p["kind"], center=tuple(p["center"]), params=tuple(p["params"]),
                         rgb=tuple(p["rgb"]), texture=p["texture"], tex_scale=p["tex_scale"],
                         tex_seed=p["tex_seed"])
               for p in o["primitives"]]
      objects.append(SceneObject(instance_id=o["instance_id"], category=o["category"], colour=o["colour"],
                                 rgb=tuple(o["rgb"]), yaw=o["yaw"], primitives=prims,
                                 has_front=o["has_front"],
                                 shape=o["shape"], support=o["support"], texture=o["texture"],
                                 tex_scale=o["tex_scale"], tex_seed=o["tex_seed"]))
    return cls(scene_id=d["scene_id"], size=tuple(d["size"]), objects=objects, light=tuple(d["light"]),
               seed=d.get("seed", 0))

  def save(self, path: str) -> None:
    with open(path, "w") as f:
      json.dump(self.to_json(), f, separators=(",", ":"))

  @classmethod
  def load(cls, path: str) -> "Scene":
    with open(path) as f:
      return cls.from_json(json.load(f))


def structure_box(size: tuple[float, float, float], name: str, thickness: float = 0.05) -> np.ndarray:
  """target_box [10] of a room surface (a slab of `thickness` just outside the interior)."""
  sx, sy, sz = size
  t = thickness
  lo, hi = {"floor": ([0, 0, -t], [sx, sy, 0]), "ceiling": ([0, 0, sz], [sx, sy, sz + t]),
            "wall_x0": ([-t, 0, 0], [0, sy, sz]), "wall_x1": ([sx, 0, 0], [sx + t, sy, sz]),
            "wall_y0": ([0, -t, 0], [sx, 0, sz]), "wall_y1": ([0, sy, 0], [sx, sy + t, sz])}[name]
  return axis_aligned_box(lo, hi)


@dataclasses.dataclass
class Occupancy:
  """Voxel grid (True = occupied) with voxel [i, j, k] covering origin + [i, i+1) * voxel (per axis)."""

  grid: np.ndarray  # bool [X, Y, Z]
  origin: np.ndarray  # [3] world position of the grid's corner
  voxel: float

  _edt: np.ndarray | None = dataclasses.field(default=None, repr=False)

  @property
  def shape(self) -> tuple[int, int, int]:
    return tuple(self.grid.shape)

  def voxel_centres(self) -> np.ndarray:
    """World centres [X, Y, Z, 3]."""
    axes = [self.origin[a] + (np.arange(self.grid.shape[a]) + 0.5) * self.voxel for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

  def index(self, points: np.ndarray) -> np.ndarray:
    """Integer voxel indices [..., 3] of world points [..., 3] (may lie outside the grid)."""
    return np.floor((np.asarray(points, np.float64) - self.origin) / self.voxel).astype(np.int64)

  def inside(self, points: np.ndarray) -> np.ndarray:
    idx = self.index(points)
    return np.all((idx >= 0) & (idx < np.array(self.grid.shape)), axis=-1)

  def occupied(self, points: np.ndarray) -> np.ndarray:
    """Whether points [..., 3] fall in an occupied voxel (outside the grid counts as occupied)."""
    idx = self.index(points)
    ok = np.all((idx >= 0) & (idx < np.array(self.grid.shape)), axis=-1)
    idx = np.clip(idx, 0, np.array(self.grid.shape) - 1)
    return ~ok | self.grid[idx[..., 0], idx[..., 1], idx[..., 2]]

  def distance_field(self) -> np.ndarray:
    """Metres [X, Y, Z] from each free voxel centre to the nearest occupied voxel centre (0 if occupied)."""
    if self._edt is None:
      from scipy.ndimage import distance_transform_edt
      self._edt = distance_transform_edt(~self.grid, sampling=self.voxel)
    return self._edt

  def clearance(self, points: np.ndarray) -> np.ndarray:
    """Lower bound [...] on the distance (m) from points [..., 3] to occupied voxels (0 outside the grid).

    The distance between voxel centres minus a voxel diagonal: any point of the query's voxel to any
    point of an occupied one.
    """
    idx = self.index(points)
    ok = np.all((idx >= 0) & (idx < np.array(self.grid.shape)), axis=-1)
    idx = np.clip(idx, 0, np.array(self.grid.shape) - 1)
    d = self.distance_field()[idx[..., 0], idx[..., 1], idx[..., 2]] - self.voxel * math.sqrt(3)
    return np.where(ok, np.maximum(d, 0.0), 0.0)

  def save(self, path: str) -> None:
    np.savez_compressed(path, bits=np.packbits(self.grid.ravel()), shape=np.array(self.grid.shape),
                        origin=self.origin, voxel=np.array(self.voxel))

  @classmethod
  def load(cls, path: str) -> "Occupancy":
    with np.load(path, allow_pickle=False) as z:
      shape = tuple(int(s) for s in z["shape"])
      grid = np.unpackbits(z["bits"], count=int(np.prod(shape))).astype(bool).reshape(shape)
      return cls(grid, np.asarray(z["origin"], np.float64), float(z["voxel"]))
