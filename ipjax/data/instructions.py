"""Object-centric target templates and templated, non-egocentric instructions.

A `ViewTemplate` is one reusable target-pose recipe (paper appendix A.3): which categories it applies
to, the look-at region of the object, the allowed viewing directions (azimuth relative to the
object's front, elevation above the look-at point), the distance range (in units of the distance at
which the object fills the view) and phrasings of the objective. Templates come in four intent
kinds: "object" (look at a thing), "viewpoint" (from a particular side or from above), "functional"
(a purpose: read the book titles, look out of the window) and "spatial" (the object is named by
its relation to another one).

Instructions never use ego-centric words ("turn", "your left", "ahead"): the same instruction is
paired with different start frames. "Its left side" is the object's own left (its local +y when
its front is +x).

Naming: `describe(target, scene, ...)` picks the words for the target. When another object in the
scene would match the same words the instruction is ambiguous and is disambiguated either by a 2D
point in the start image (when the target is visible there) or by a relation to a landmark that
names exactly one object.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ipjax.data.scene import Scene, SceneObject

INTENTS = ("object", "viewpoint", "functional", "spatial")
EGOCENTRIC = ("turn", "your", "you", "ahead", "forward", "backward", "rotate", "my left", "my right")


@dataclasses.dataclass(frozen=True)
class ViewTemplate:
  name: str
  intent: str
  texts: tuple[str, ...]  # with {obj}
  categories: tuple[str, ...] | None = None  # None: any category
  # Degrees from the object's front (counter-clockwise seen from above); None: any direction.
  azimuth: tuple[float, float] | None = None
  elevation: tuple[float, float] = (5.0, 30.0)  # degrees, camera above the look-at point
  distance: tuple[float, float] = (1.0, 1.5)  # multiples of the distance at which the object fills the view
  look_at: str = "centre"  # "centre" or "top" (centre of the top face)
  needs_front: bool = False
  exclude: tuple[str, ...] = ()  # categories it does not apply to

  def applies_to(self, obj: SceneObject) -> bool:
    if self.needs_front and not obj.has_front or obj.category in self.exclude:
      return False
    return self.categories is None or obj.category in self.categories


ON_WALL = ("door", "window")  # flush with a wall: seen only from the room side
RELATIONS = ("next to", "near", "beside", "close to")  # target to landmark
BY = "by"  # the relation to a landmark on the wall (ON_WALL) only
TEMPLATES: tuple[ViewTemplate, ...] = (
    ViewTemplate("look_at", "object", (
        "look at the {obj}", "get a clear view of the {obj}", "center the {obj} in the view",
        "find the {obj} and look at it", "bring the {obj} into full view", "show the {obj}")),
    ViewTemplate("close_up", "object", (
        "take a close look at the {obj}", "move close to the {obj} and inspect it",
        "get a close-up of the {obj}"),
        distance=(0.6, 0.85)),
    ViewTemplate("front", "viewpoint", (
        "view the {obj} from the front", "look at the front of the {obj}", "face the {obj} head-on",
        "look at the {obj} straight from its front side"), azimuth=(-25, 25), needs_front=True),
    ViewTemplate("left_side", "viewpoint", (
        "look at the {obj} from its left side", "view the left side of the {obj}"),
        azimuth=(65, 115), needs_front=True, exclude=ON_WALL),
    ViewTemplate("right_side", "viewpoint", (
        "look at the {obj} from its right side", "view the right side of the {obj}"),
        azimuth=(-115, -65), needs_front=True, exclude=ON_WALL),
    ViewTemplate("back", "viewpoint", (
        "view the {obj} from behind", "look at the back of the {obj}"),
        azimuth=(155, 205), needs_front=True, exclude=ON_WALL),
    ViewTemplate("above", "viewpoint", (
        "look down at the {obj} from above", "get a top-down view of the {obj}",
        "look at the {obj} from high above"), elevation=(50, 72), look_at="top", exclude=ON_WALL),
    ViewTemplate("on_top", "functional", (
        "see what is on top of the {obj}", "check what has been left on the {obj}"),
        categories=("table", "desk", "cabinet"), elevation=(35, 60), look_at="top"),
    ViewTemplate("sit", "functional", (
        "find out whether the {obj} is free to sit on", "check the seat of the {obj}"),
        categories=("chair", "sofa"), azimuth=(-35, 35), elevation=(20, 45), needs_front=True),
    ViewTemplate("bed_made", "functional", (
        "check whether the {obj} is made", "inspect the sheets on the {obj}"),
                 categories=("bed",), azimuth=(-35, 35), elevation=(25, 50)),
    ViewTemplate("watch", "functional", ("watch the {obj}", "look at the screen of the {obj}"),
                 categories=("tv",), azimuth=(-20, 20), elevation=(-5, 12), distance=(1.1, 1.6)),
    ViewTemplate("fridge_door", "functional", (
        "check whether the door of the {obj} is closed", "look at the handles of the {obj}"),
        categories=("fridge",), azimuth=(-30, 30), elevation=(0, 20)),
    ViewTemplate("cabinet_doors", "functional", (
        "check the doors of the {obj}", "look at the handles of the {obj}"),
                 categories=("cabinet",), azimuth=(-30, 30), elevation=(10, 35)),
    ViewTemplate("read_books", "functional", (
        "read the titles of the books on the {obj}", "see which books are on the {obj}"),
        categories=("bookshelf",), azimuth=(-20, 20), elevation=(-5, 12), distance=(0.7, 1.0)),
    ViewTemplate("lamp_on", "functional", (
        "check whether the {obj} is switched on", "look at the shade of the {obj}"),
                 categories=("lamp",), elevation=(0, 20), look_at="top", distance=(0.8, 1.2)),
    ViewTemplate("water_plant", "functional", (
        "check whether the {obj} needs water", "inspect the leaves of the {obj}"),
        categories=("plant",), elevation=(25, 50), look_at="top"),
    ViewTemplate("window_out", "functional", ("look out of the {obj}", "check the view through the {obj}"),
                 categories=("window",), azimuth=(-25, 25), elevation=(-5, 10), distance=(0.9, 1.4)),
    ViewTemplate("door_closed", "functional", (
        "check whether the {obj} is closed", "look at the handle of the {obj}"),
                 categories=("door",), azimuth=(-25, 25), elevation=(0, 15)),
    ViewTemplate("bin_full", "functional", ("check whether the {obj} is full", "look into the {obj}"),
                 categories=("bin",), elevation=(45, 70), look_at="top", distance=(0.8, 1.2)),
    ViewTemplate("pick_up", "functional", (
        "get close enough to pick up the {obj}", "move next to the {obj} to grab it"),
        categories=("ball", "crate", "vase"), elevation=(30, 55), distance=(0.6, 0.9)),
    ViewTemplate("near_landmark", "spatial", (
        "look at the {obj}", "get a clear view of the {obj}", "find the {obj}")),
    ViewTemplate("on_support", "spatial", ("look at the {obj}", "take a close look at the {obj}"),
                 categories=("vase",), elevation=(15, 40), distance=(0.8, 1.2)),
)


def templates_for(obj: SceneObject) -> list[ViewTemplate]:
  return [t for t in TEMPLATES if t.applies_to(obj)]


def base_words(obj: SceneObject, with_colour: bool = True) -> str:
  """The noun phrase naming an object by category (and colour, shape)."""
  if obj.category == "plant":
    return f"plant in the {obj.colour} pot" if with_colour else "potted plant"
  if obj.category == "window":
    return "window"
  if obj.category == "table" and obj.shape and with_colour:
    return f"{obj.shape} {obj.colour} table"
  return f"{obj.colour} {obj.category}" if with_colour else obj.category


def matches(a: SceneObject, b: SceneObject, with_colour: bool) -> bool:
  """Whether the words naming `a` also fit `b`."""
  return a.category == b.category and (not with_colour or base_words(a) == base_words(b))


def landmark_relation(target: SceneObject, scene: Scene, rng: np.random.Generator, require_unique: bool
                      ) -> tuple[str, int] | None:
  """A phrase ("next to the black sofa", "on the brown table") relating `target` to one landmark.

  The landmark is named by words that fit only it. With `require_unique` the relation must single out
  the target among the objects its own words fit (it is the candidate closest to the landmark by a
  margin). Returns (phrase, landmark id) or None.
  """
  candidates = [o for o in scene.furniture() if matches(target, o, True)]
  if target.support:
    host = scene.object(target.support)
    if sum(matches(host, o, True) for o in scene.furniture()) == 1:
      others_on = [o for o in candidates if o.support == host.instance_id and o is not target]
      if not others_on:
        return f"on the {base_words(host)}", host.instance_id
  centre = target.center()
  marks = []
  for o in scene.furniture():
    if o is target or o.category == target.category or o.support == target.instance_id:
      continue
    if sum(matches(o, p, True) for p in scene.furniture()) != 1:
      continue  # the landmark itself must be unambiguous
    d = float(np.linalg.norm((o.center() - centre)[:2]))
    if d > 2.0:
      continue
    if require_unique:
      others = [float(np.linalg.norm((c.center() - o.center())[:2])) for c in candidates if c is not target]
      if others and min(others) < d + 0.4:
        continue
    marks.append((d, o))
  if not marks:
    return None
  marks.sort(key=lambda m: m[0])
  d, mark = marks[int(rng.integers(min(2, len(marks))))]
  words = list(RELATIONS) + ([BY] if mark.category in ON_WALL else [])
  return f"{words[int(rng.integers(len(words)))]} the {base_words(mark)}", mark.instance_id


def ambiguous(target: SceneObject, scene: Scene, with_colour: bool = True) -> bool:
  return sum(matches(target, o, with_colour) for o in scene.furniture()) > 1


def compose(template: ViewTemplate, phrase: str, rng: np.random.Generator) -> str:
  text = template.texts[int(rng.integers(len(template.texts)))].format(obj=phrase)
  return text[0].upper() + text[1:] if rng.random() < 0.5 else text


def is_egocentric(text: str) -> bool:
  words = " " + text.lower().replace(",", " ").replace(".", " ") + " "
  return any(f" {w} " in words for w in EGOCENTRIC)


def phrasing_corpus() -> list[str]:
  """Every word the generator writes, in the templates' sentences: what a tokenizer for the built-in
  dataset learns its vocabulary from (`ipjax.vlm.tiny.word_tokenizer`).

  Each template sentence with each category named by each colour (and shape), lower- and upper-case
  first letter as `compose` writes them, plus the landmark relations ("on the ...", "next to the ...").
  """
  from ipjax.data.scenegen import COLOURS, FREE_CATEGORIES, WALL_CATEGORIES
  categories = (*WALL_CATEGORIES, *FREE_CATEGORIES, "vase", "door", "window")
  nouns = [f"{c} {k}" for c in COLOURS for k in categories]
  nouns += [f"{s} {c} table" for s in ("round", "rectangular") for c in COLOURS]
  nouns += [f"plant in the {c} pot" for c in COLOURS] + ["potted plant", "window", *categories]
  nouns += [f"{n} {r} the {m}" for n in ("vase", "chair") for r in (*RELATIONS, BY, "on") for m in nouns[:24]]
  out = []
  for t in TEMPLATES:
    for i, text in enumerate(t.texts):
      for n in nouns[i::len(t.texts)]:
        line = text.format(obj=n)
        out += [line, line[0].upper() + line[1:]]
  return out
