"""Random room layouts: `make_scene(rng, scene_id)` -> Scene.

A room of 4-7 x 3.5-6 m and 2.5-3 m height with a textured floor (planks or tiles), walls and
ceiling; a door and 0-2 windows on the walls; 5-11 pieces of furniture from 15 categories built from
boxes, cylinders and spheres (tables rectangular or round, chairs, sofas, beds, cabinets, bookshelves
with rows of books, fridges, TVs on stands, desks, floor lamps, potted plants, bins, balls, crates),
wall furniture backed against a wall and facing into the room, chairs often facing a table, and
vases on some tables, desks and cabinets. Categories repeat on purpose, so instructions can be
ambiguous and need a spatial phrase or a 2D point. Footprints never overlap and keep a margin, and
the door's approach stays free.

Objects are built in a local frame (origin at the centre of the footprint on the supporting surface,
front along +x) and placed with a yaw; `Primitive` boxes carry the object's yaw.
"""

from __future__ import annotations

import math

import numpy as np

from ipjax.data.scene import (FIRST_OBJECT_ID, STRUCTURE, TEX_CHECKER, TEX_NOISE, TEX_PLAIN, TEX_PLANKS,
                              TEX_STRIPES, Primitive, Scene, SceneObject)

COLOURS = {
    "red": (0.78, 0.15, 0.13), "green": (0.20, 0.58, 0.24), "blue": (0.16, 0.32, 0.76),
    "yellow": (0.92, 0.80, 0.20), "orange": (0.93, 0.50, 0.12), "purple": (0.50, 0.24, 0.62),
    "pink": (0.93, 0.56, 0.70), "white": (0.90, 0.90, 0.87), "black": (0.13, 0.13, 0.14),
    "grey": (0.52, 0.52, 0.54), "brown": (0.46, 0.28, 0.15), "teal": (0.10, 0.55, 0.56),
}
FLOORS = [("brown", (0.55, 0.38, 0.22), TEX_PLANKS, 0.18), ("beige", (0.78, 0.68, 0.52), TEX_PLANKS, 0.15),
          ("grey", (0.55, 0.55, 0.56), TEX_CHECKER, 0.5), ("white", (0.82, 0.80, 0.76), TEX_CHECKER, 0.4)]
WALLS = [("beige", (0.86, 0.80, 0.68)), ("light grey", (0.80, 0.80, 0.80)), ("pale blue", (0.70, 0.78, 0.86)),
         ("pale green", (0.74, 0.83, 0.72)), ("cream", (0.92, 0.89, 0.78))]
WALL_CATEGORIES = ("sofa", "bed", "cabinet", "bookshelf", "fridge", "tv", "desk")
FREE_CATEGORIES = ("table", "chair", "lamp", "plant", "bin", "ball", "crate")
# How likely each category is among the furniture of a room.
WEIGHTS = {"table": 1.3, "chair": 2.2, "sofa": 0.8, "bed": 0.5, "cabinet": 1.0, "bookshelf": 0.8,
           "fridge": 0.4, "tv": 0.6, "desk": 0.6, "lamp": 0.8, "plant": 1.0, "bin": 0.6, "ball": 0.6,
           "crate": 0.8}
WALL_SIDES = ("wall_x0", "wall_x1", "wall_y0", "wall_y1")


class _Builder:
  """Collects primitives in an object's local frame (+x front, z up from the support surface)."""

  def __init__(self, rng: np.random.Generator):
    self.rng = rng
    self.parts: list[tuple] = []

  def box(self, lo, hi, rgb, texture=TEX_PLAIN, scale=0.2):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    self.parts.append(("box", (lo + hi) / 2, (hi - lo) / 2, rgb, texture, scale))

  def cyl(self, xy, r, z0, z1, rgb, texture=TEX_PLAIN, scale=0.2):
    self.parts.append(("cylinder", (xy[0], xy[1], (z0 + z1) / 2), (r, z0, z1), rgb, texture, scale))

  def sphere(self, c, r, rgb, texture=TEX_PLAIN, scale=0.2):
    self.parts.append(("sphere", tuple(c), (r,), rgb, texture, scale))

  def place(self, x, y, z, yaw) -> list[Primitive]:
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for kind, centre, size, rgb, tex, scale in self.parts:
      cx, cy = x + c * centre[0] - s * centre[1], y + s * centre[0] + c * centre[1]
      seed = int(self.rng.integers(1 << 30))
      if kind == "box":
        out.append(Primitive("box", (cx, cy, z + centre[2]), (*map(float, size), float(yaw)), tuple(rgb), tex,
                             scale, seed))
      elif kind == "cylinder":
        r, z0, z1 = size
        out.append(Primitive("cylinder", (cx, cy, z + centre[2]), (r, z + z0, z + z1), tuple(rgb), tex, scale,
                             seed))
      else:
        out.append(Primitive("sphere", (cx, cy, z + centre[2]), size, tuple(rgb), tex, scale, seed))
    return out


def _shade(rgb, k):
  return tuple(float(min(1.0, c * k)) for c in rgb)


def _pick_colour(rng, allowed):
  name = allowed[int(rng.integers(len(allowed)))]
  return name, COLOURS[name]


def build(category: str, rng: np.random.Generator) -> tuple[_Builder, str, tuple, str, bool, float]:
  """(builder, colour name, rgb, shape word, has_front, top height) of a random object of `category`."""
  b = _Builder(rng)
  u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
  shape, has_front = "", True
  if category == "table":
    colour, rgb = _pick_colour(rng, ["brown", "white", "black", "grey", "green", "blue", "red"])
    h = u(0.70, 0.78)
    if rng.random() < 0.4:
      r = u(0.40, 0.60)
      b.cyl((0, 0), r, h - 0.04, h, rgb, TEX_STRIPES, 0.25)
      b.cyl((0, 0), 0.045, 0.03, h - 0.04, _shade(rgb, 0.7))
      b.cyl((0, 0), 0.28, 0.0, 0.03, _shade(rgb, 0.7))
      shape, has_front = "round", False
    else:
      lx, ly = u(0.45, 0.9), u(0.30, 0.50)
      b.box((-lx, -ly, h - 0.04), (lx, ly, h), rgb, TEX_STRIPES, 0.3)
      for sx in (-1, 1):
        for sy in (-1, 1):
          x, y = sx * (lx - 0.06), sy * (ly - 0.06)
          b.box((x - 0.03, y - 0.03, 0), (x + 0.03, y + 0.03, h - 0.04), _shade(rgb, 0.75))
      shape, has_front = "rectangular", False
    top = h
  elif category == "desk":
    colour, rgb = _pick_colour(rng, ["brown", "white", "black", "grey"])
    h, lx, ly = u(0.72, 0.76), u(0.30, 0.40), u(0.55, 0.8)
    b.box((-lx, -ly, h - 0.04), (lx, ly, h), rgb, TEX_STRIPES, 0.3)
    for sy in (-1, 1):
      b.box((-lx, sy * ly - 0.025, 0), (lx, sy * ly + 0.025, h - 0.04), _shade(rgb, 0.8))
    b.box((-lx, -ly, 0.3), (-lx + 0.03, ly, h - 0.04), _shade(rgb, 0.7))
    top = h
  elif category == "chair":
    colour, rgb = _pick_colour(rng, ["red", "blue", "green", "black", "white", "yellow", "orange", "brown",
                                     "teal"])
    s, hs = u(0.20, 0.25), u(0.43, 0.48)
    b.box((-s, -s, hs - 0.05), (s, s, hs), rgb, TEX_NOISE, 0.15)
    b.box((-s, -s, hs), (-s + 0.05, s, hs + u(0.38, 0.5)), rgb, TEX_NOISE, 0.15)
    for sx in (-1, 1):
      for sy in (-1, 1):
        x, y = sx * (s - 0.03), sy * (s - 0.03)
        b.box((x - 0.02, y - 0.02, 0), (x + 0.02, y + 0.02, hs - 0.05), _shade(rgb, 0.6))
    top = hs
  elif category == "sofa":
    colour, rgb = _pick_colour(rng, ["red", "blue", "green", "grey", "brown", "purple", "teal", "yellow"])
    ly, lx = u(0.75, 1.15), u(0.40, 0.48)
    b.box((-lx, -ly, 0.08), (lx, ly, 0.42), rgb, TEX_NOISE, 0.2)
    b.box((-lx, -ly, 0.08), (-lx + 0.2, ly, u(0.80, 0.9)), rgb, TEX_NOISE, 0.2)
    for sy in (-1, 1):
      b.box((-lx, sy * ly - 0.08, 0.08), (lx, sy * ly + 0.08, 0.62), _shade(rgb, 0.85), TEX_NOISE, 0.2)
    b.box((-lx + 0.05, -ly + 0.05, 0.0), (lx - 0.05, ly - 0.05, 0.08), COLOURS["black"])
    top = 0.42
  elif category == "bed":
    colour, rgb = _pick_colour(rng, ["blue", "white", "grey", "pink", "green", "purple", "red"])
    lx, ly = u(0.95, 1.05), u(0.45, 0.8)
    frame = COLOURS["brown"]
    b.box((-lx, -ly, 0.0), (lx, ly, 0.30), frame, TEX_STRIPES, 0.3)
    b.box((-lx + 0.03, -ly + 0.03, 0.30), (lx - 0.03, ly - 0.03, 0.52), rgb, TEX_CHECKER, 0.25)
    b.box((-lx - 0.06, -ly, 0.0), (-lx, ly, u(0.9, 1.1)), frame, TEX_STRIPES, 0.3)
    b.box((-lx + 0.05, -ly + 0.12, 0.52), (-lx + 0.40, ly - 0.12, 0.64), COLOURS["white"])
    top = 0.52
  elif category == "cabinet":
    colour, rgb = _pick_colour(rng, ["brown", "white", "grey", "blue", "green", "black"])
    lx, ly, h = u(0.20, 0.30), u(0.30, 0.60), u(0.6, 1.1)
    b.box((-lx, -ly, 0), (lx, ly, h), rgb, TEX_STRIPES, 0.35)
    b.box((lx, -0.005, 0.05), (lx + 0.01, 0.005, h - 0.05), _shade(rgb, 0.5))  # door seam
    for sy in (-1, 1):
      b.box((lx, sy * 0.05 - 0.015, h * 0.6), (lx + 0.03, sy * 0.05 + 0.015, h * 0.6 + 0.12), COLOURS["grey"])
    top = h
  elif category == "bookshelf":
    colour, rgb = _pick_colour(rng, ["brown", "white", "black"])
    lx, ly, h = 0.15, u(0.40, 0.60), u(1.6, 2.0)
    b.box((-lx, -ly, 0), (-lx + 0.02, ly, h), rgb, TEX_STRIPES, 0.4)
    for sy in (-1, 1):
      b.box((-lx, sy * ly - 0.02 * (sy > 0), 0), (lx, sy * ly + 0.02 * (sy < 0), h), rgb, TEX_STRIPES, 0.4)
    rows = int(rng.integers(3, 5))
    for k in range(rows + 1):
      z = k * (h - 0.03) / rows
      b.box((-lx, -ly, z), (lx, ly, z + 0.03), rgb, TEX_STRIPES, 0.4)
      if k < rows and rng.random() < 0.85:
        book = COLOURS[list(COLOURS)[int(rng.integers(len(COLOURS)))]]
        width = u(0.4, 0.95) * (2 * ly - 0.04)
        y0 = -ly + 0.02 + u(0, 2 * ly - 0.04 - width)
        top_z = z + 0.03 + u(0.55, 0.85) * (h / rows - 0.03)
        b.box((-lx + 0.03, y0, z + 0.03), (lx - 0.02, y0 + width, top_z), book, TEX_STRIPES, 0.035)
    top = h
  elif category == "fridge":
    colour, rgb = _pick_colour(rng, ["white", "grey", "black"])
    lx, ly, h = u(0.30, 0.35), u(0.30, 0.40), u(1.6, 1.9)
    b.box((-lx, -ly, 0), (lx, ly, h), rgb, TEX_PLAIN, 0.5)
    b.box((lx, -ly, h * 0.62), (lx + 0.01, ly, h * 0.62 + 0.01), _shade(rgb, 0.4))
    b.box((lx, ly - 0.1, h * 0.3), (lx + 0.04, ly - 0.07, h * 0.55), COLOURS["grey"])
    b.box((lx, ly - 0.1, h * 0.66), (lx + 0.04, ly - 0.07, h * 0.85), COLOURS["grey"])
    top = h
  elif category == "tv":
    colour, rgb = _pick_colour(rng, ["black", "grey", "white"])
    w, hs = u(0.45, 0.7), u(0.42, 0.55)
    b.box((-0.2, -w - 0.1, 0), (0.2, w + 0.1, hs), COLOURS["brown"], TEX_STRIPES, 0.3)  # stand
    b.box((-0.04, -w, hs + 0.05), (0.0, w, hs + 0.05 + 1.15 * w), rgb)  # frame
    b.box((0.0, -w + 0.03, hs + 0.08), (0.005, w - 0.03, hs + 0.02 + 1.15 * w), (0.05, 0.07, 0.12), TEX_NOISE,
          0.1)  # screen
    b.box((-0.03, -0.03, hs), (0.03, 0.03, hs + 0.05), rgb)
    top = hs + 0.05 + 1.15 * w
  elif category == "lamp":
    colour, rgb = _pick_colour(rng, ["white", "yellow", "orange", "black", "red"])
    h = u(1.3, 1.7)
    b.cyl((0, 0), 0.15, 0.0, 0.03, COLOURS["black"])
    b.cyl((0, 0), 0.018, 0.03, h - 0.15, COLOURS["grey"])
    if rng.random() < 0.6:
      b.cyl((0, 0), u(0.16, 0.22), h - 0.25, h, rgb, TEX_NOISE, 0.1)
    else:
      b.sphere((0, 0, h - 0.12), 0.15, rgb)
    shape, has_front, top = "tall", False, h
  elif category == "plant":
    colour, rgb = _pick_colour(rng, ["white", "orange", "black", "grey", "blue"])
    r, h = u(0.13, 0.22), u(0.28, 0.42)
    b.cyl((0, 0), r, 0, h, rgb, TEX_STRIPES, 0.08)
    leaves = (0.15, 0.45, 0.16)
    rr = u(1.6, 2.2) * r
    b.sphere((0, 0, h + rr * 0.85), rr, leaves, TEX_NOISE, 0.06)
    if rng.random() < 0.5:
      b.sphere((rr * 0.45, rr * 0.3, h + rr * 1.5), rr * 0.6, _shade(leaves, 1.2), TEX_NOISE, 0.05)
    has_front, top = False, h + 1.8 * rr
  elif category == "bin":
    colour, rgb = _pick_colour(rng, ["grey", "black", "blue", "green", "white", "red"])
    r, h = u(0.14, 0.2), u(0.35, 0.5)
    b.cyl((0, 0), r, 0, h, rgb, TEX_STRIPES, 0.05)
    b.cyl((0, 0), r + 0.01, h - 0.03, h, _shade(rgb, 0.7))
    has_front, top = False, h
  elif category == "ball":
    colour, rgb = _pick_colour(rng, ["red", "blue", "yellow", "orange", "green", "white", "purple", "pink"])
    r = u(0.10, 0.2)
    b.sphere((0, 0, r), r, rgb, TEX_CHECKER, r * 0.9)
    has_front, top = False, 2 * r
  elif category == "crate":
    colour, rgb = _pick_colour(rng, ["brown", "orange", "blue", "green", "grey"])
    s = u(0.15, 0.3)
    b.box((-s, -s, 0), (s, s, 2 * s), rgb, TEX_CHECKER if rng.random() < 0.5 else TEX_STRIPES, s * 0.6)
    has_front, top = False, 2 * s
  elif category == "vase":
    colour, rgb = _pick_colour(rng, ["red", "blue", "white", "green", "yellow", "purple", "teal"])
    r, h = u(0.05, 0.09), u(0.18, 0.32)
    b.cyl((0, 0), r, 0, h, rgb, TEX_STRIPES, 0.05)
    has_front, top = False, h
  else:
    raise ValueError(f"no builder for category {category!r}")
  return b, colour, rgb, shape, has_front, top


def _footprint(prims: list[Primitive]) -> tuple[np.ndarray, np.ndarray]:
  los, his = zip(*(p.bounds() for p in prims))
  return np.min(los, axis=0)[:2], np.max(his, axis=0)[:2]


def _overlaps(lo, hi, taken, margin):
  for tlo, thi in taken:
    if np.all(lo - margin < thi) and np.all(tlo < hi + margin):
      return True
  return False


def make_scene(rng: np.random.Generator, scene_id: str, seed: int = 0) -> Scene:
  """A random furnished room (module docstring)."""
  sx, sy, sz = float(rng.uniform(4.0, 7.0)), float(rng.uniform(3.5, 6.0)), float(rng.uniform(2.5, 3.0))
  size = (sx, sy, sz)
  floor = FLOORS[int(rng.integers(len(FLOORS)))]
  wall = WALLS[int(rng.integers(len(WALLS)))]
  objects: list[SceneObject] = []
  for k, name in enumerate(STRUCTURE):
    if name == "floor":
      rgb, tex, scale, colour = floor[1], floor[2], floor[3], floor[0]
    elif name == "ceiling":
      rgb, tex, scale, colour = (0.93, 0.93, 0.92), TEX_PLAIN, 0.5, "white"
    else:
      rgb, tex, scale, colour = wall[1], (TEX_STRIPES if rng.random() < 0.3 else TEX_NOISE), 0.35, wall[0]
    cat = "wall" if name.startswith("wall") else name
    objects.append(SceneObject(instance_id=k + 1, category=cat, colour=colour, rgb=rgb, yaw=0.0,
                               primitives=[], has_front=False, shape=name, texture=tex, tex_scale=scale,
                               tex_seed=int(rng.integers(1 << 30))))
  next_id = FIRST_OBJECT_ID
  taken: list[tuple[np.ndarray, np.ndarray]] = []  # 2D footprints that block the floor
  wall_slots: dict[str, list[tuple[float, float]]] = {w: [] for w in WALL_SIDES}

  def wall_frame(side):
    """(length of the wall, function (s, depth) -> (x, y), yaw facing into the room)."""
    if side == "wall_x0":
      return sy, (lambda s, d: (d, s)), 0.0
    if side == "wall_x1":
      return sy, (lambda s, d: (sx - d, s)), math.pi
    if side == "wall_y0":
      return sx, (lambda s, d: (s, d)), math.pi / 2
    return sx, (lambda s, d: (s, sy - d)), -math.pi / 2

  def free_slot(side, half, length):
    for _ in range(20):
      s = float(rng.uniform(half + 0.1, length - half - 0.1)) if length > 2 * half + 0.2 else None
      if s is None:
        return None
      if all(abs(s - c) > half + h2 + 0.1 for c, h2 in wall_slots[side]):
        return s
    return None

  # Openings: a door (its approach kept clear) and 0-2 windows.
  for kind in ["door"] + ["window"] * int(rng.integers(0, 3)):
    side = WALL_SIDES[int(rng.integers(4))]
    length, at, yaw = wall_frame(side)
    half = 0.45 if kind == "door" else float(rng.uniform(0.4, 0.75))
    s = free_slot(side, half, length)
    if s is None:
      continue
    wall_slots[side].append((s, half))
    b = _Builder(rng)
    if kind == "door":
      colour, rgb = _pick_colour(rng, ["brown", "white", "grey"])
      b.box((0.0, -half, 0.0), (0.04, half, 2.05), rgb, TEX_STRIPES, 0.4)
      b.box((0.04, -half + 0.08, 0.95), (0.08, -half + 0.2, 1.0), COLOURS["grey"])
      z0 = 0.0
    else:
      colour, rgb = "blue", (0.62, 0.80, 0.95)
      height = float(rng.uniform(0.9, 1.3))
      b.box((0.0, -half, 0.0), (0.04, half, height), rgb, TEX_NOISE, 0.3)
      b.box((0.0, -half - 0.04, -0.04), (0.06, half + 0.04, 0.0), COLOURS["white"])
      b.box((0.0, -half - 0.04, height), (0.06, half + 0.04, height + 0.04), COLOURS["white"])
      b.box((0.0, -0.02, 0.0), (0.05, 0.02, height), COLOURS["white"])
      z0 = float(rng.uniform(0.85, sz - height - 0.25))
    x, y = at(s, 0.0)
    prims = b.place(x, y, z0, yaw)
    objects.append(SceneObject(next_id, kind, colour, rgb, yaw, prims, has_front=True))
    next_id += 1
    if kind == "door":  # keep 1 m in front of the door free
      lo, hi = _footprint(prims)
      fx, fy = math.cos(yaw), math.sin(yaw)
      far = np.array([x + fx * 1.0, y + fy * 1.0])
      taken.append((np.minimum(lo, far - half * abs(fy) - 0.05), np.maximum(hi, far + half * abs(fy) + 0.05)))

  # Furniture.
  cats = list(WEIGHTS)
  p = np.array([WEIGHTS[c] for c in cats])
  n = int(rng.integers(5, 12))
  chosen = [str(c) for c in rng.choice(cats, size=n, p=p / p.sum())]
  # Rooms rarely hold more than one bed or fridge.
  for single in ("bed", "fridge", "tv"):
    while chosen.count(single) > 1:
      chosen.remove(single)
  chosen.sort(key=lambda c: c not in WALL_CATEGORIES)  # wall pieces first, then the free ones
  tables: list[SceneObject] = []
  surfaces: list[tuple[SceneObject, float]] = []
  for cat in chosen:
    b, colour, rgb, shape, has_front, top = build(cat, rng)
    local = b.place(0, 0, 0, 0.0)
    llo, lhi = _footprint(local)
    placed = None
    for _ in range(30):
      if cat in WALL_CATEGORIES:
        side = WALL_SIDES[int(rng.integers(4))]
        length, at, yaw = wall_frame(side)
        half = float(max(-llo[1], lhi[1]))
        s = free_slot(side, half, length)
        if s is None:
          continue
        x, y = at(s, -float(llo[0]) + 0.03)
      elif cat == "chair" and tables and rng.random() < 0.65:
        t = tables[int(rng.integers(len(tables)))]
        ang = float(rng.uniform(0, 2 * math.pi)) if t.shape == "round" else \
            t.yaw + math.pi / 2 * int(rng.integers(4))
        tlo, thi = t.bounds()
        reach = 0.5 * float(np.linalg.norm(thi[:2] - tlo[:2])) * (0.8 if t.shape == "round" else 0.75) + 0.32
        tc = (tlo[:2] + thi[:2]) / 2
        x, y = float(tc[0] + reach * math.cos(ang)), float(tc[1] + reach * math.sin(ang))
        yaw = ang + math.pi + float(rng.normal(0, 0.15))  # facing the table
      else:
        if rng.random() < 0.5:
          yaw = float(rng.uniform(-math.pi, math.pi))
        else:
          yaw = math.pi / 2 * int(rng.integers(4))
        x, y = float(rng.uniform(0.4, sx - 0.4)), float(rng.uniform(0.4, sy - 0.4))
      prims = b.place(x, y, 0.0, yaw)
      lo, hi = _footprint(prims)
      if np.any(lo < 0.02) or hi[0] > sx - 0.02 or hi[1] > sy - 0.02:
        continue
      margin = 0.05 if cat == "chair" else 0.35
      if _overlaps(lo, hi, taken, margin):
        continue
      placed = (prims, yaw, lo, hi, x, y)
      if cat in WALL_CATEGORIES:
        wall_slots[side].append((s, half))
      break
    if placed is None:
      continue
    prims, yaw, lo, hi, x, y = placed
    obj = SceneObject(next_id, cat, colour, rgb, float(yaw), prims, has_front=has_front, shape=shape)
    next_id += 1
    objects.append(obj)
    taken.append((lo, hi))
    if cat == "table":
      tables.append(obj)
    if cat in ("table", "desk", "cabinet") and top < 1.2:
      surfaces.append((obj, top))

  # Vases on some surfaces.
  for host, top in surfaces:
    if rng.random() < 0.45:
      b, colour, rgb, shape, has_front, _ = build("vase", rng)
      hlo, hhi = host.bounds()
      x, y = (float(rng.uniform(hlo[a] + 0.15, hhi[a] - 0.15)) if hhi[a] - hlo[a] > 0.3
              else float((hlo[a] + hhi[a]) / 2) for a in (0, 1))
      prims = b.place(x, y, top, 0.0)
      objects.append(SceneObject(next_id, "vase", colour, rgb, 0.0, prims, has_front=False,
                                 support=host.instance_id))
      next_id += 1

  light = (sx / 2 + float(rng.uniform(-0.5, 0.5)), sy / 2 + float(rng.uniform(-0.5, 0.5)), sz - 0.1)
  return Scene(scene_id=scene_id, size=size, objects=objects, light=light, seed=seed)
