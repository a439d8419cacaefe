"""Sample schema: a good sample validates, each kind of bad field is named in the error."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ipjax.data.schema import Sample, SampleError, axis_aligned_box, box_corners


def make_sample(seed=0, frames=4, h=24, w=32, sample_id="s0", scene_id="scene0", point=True, dense=True):
  """A random but valid sample (shared by the data tests)."""
  rng = np.random.default_rng(seed)
  c2w = np.tile(np.eye(4), (frames, 1, 1))
  c2w[:, :3, :3] = Rotation.random(frames, random_state=rng).as_matrix()
  c2w[:, :3, 3] = rng.normal(size=(frames, 3))
  k = np.tile(np.array([[30.0, 0, w / 2], [0, 31.0, h / 2], [0, 0, 1]]), (frames, 1, 1))
  ins = {"text": "look at the red chair from its left side"}
  if point:
    ins["point"] = [float(rng.uniform(0, w)), float(rng.uniform(0, h))]
  return Sample(
      sample_id=sample_id, scene_id=scene_id,
      images=rng.integers(0, 256, (frames, h, w, 3), dtype=np.uint8),
      cam_to_world=c2w, intrinsics=k, instruction=ins,
      depth=rng.uniform(0.2, 9.0, (frames, h, w)).astype(np.float32) if dense else None,
      semantic=rng.integers(0, 20, (frames, h, w)).astype(np.int32) if dense else None,
      instance=rng.integers(0, 300, (frames, h, w)).astype(np.int32) if dense else None,
      target_object_id=7, target_box=axis_aligned_box([0, 0, 0], [1.0, 0.5, 0.8]),
      meta={"intent": "object", "dataset": "test"})


def test_good_sample_validates_and_accessors():
  s = make_sample(frames=5)
  assert s.validate() is s
  assert (s.num_frames, s.num_observed, s.num_context, s.frame_size) == (5, 4, 3, (24, 32))
  np.testing.assert_array_equal(s.observed_images(), s.images[:4])
  make_sample(frames=2, dense=False, point=False).validate()  # start + target only, no optional fields
  make_sample(frames=7).validate()


def test_instruction_json_is_compact_and_resolution_free():
  s = make_sample()
  s.instruction = {"text": "look at the chair", "point": [16.0, 6.0]}  # centre x, a quarter down
  assert s.instruction_json() == '{"text":"look at the chair","point":[500,250]}'
  s.instruction = {"text": "look at the chair"}
  assert json.loads(s.instruction_json()) == {"text": "look at the chair"}


@pytest.mark.parametrize("field, mutate, expect", [
    ("images", lambda s: setattr(s, "images", s.images.astype(np.float32)), "uint8"),
    ("images", lambda s: setattr(s, "images", s.images[..., :2]), "[F, H, W, 3]"),
    ("images", lambda s: setattr(s, "images", np.concatenate([s.images] * 2)), "frames"),
    ("images", lambda s: setattr(s, "images", s.images[:1]), "frames"),
    ("cam_to_world", lambda s: s.cam_to_world.__setitem__((2, 0, 3), np.nan),
     "non-finite value at index [2, 0, 3]"),
    ("cam_to_world", lambda s: s.cam_to_world.__setitem__((1, 0, 0), 2.0), "frame 1"),
    ("cam_to_world", lambda s: setattr(s, "cam_to_world", s.cam_to_world[:, :3]), "shape"),
    ("cam_to_world", lambda s: s.cam_to_world.__setitem__((0, slice(None, 3), 0), -s.cam_to_world[0, :3, 0]),
     "det +1"),
    ("intrinsics", lambda s: s.intrinsics.__setitem__((0, 0, 0), -1.0), "positive"),
    ("intrinsics", lambda s: s.intrinsics.__setitem__((0, 2, 2), 2.0), "last row"),
    ("depth", lambda s: s.depth.__setitem__((0, 1, 1), np.inf), "non-finite"),
    ("depth", lambda s: s.depth.__setitem__((0, 1, 1), -1.0), "negative"),
    ("depth", lambda s: setattr(s, "depth", s.depth[:, :-1]), "shape"),
    ("semantic", lambda s: setattr(s, "semantic", s.semantic.astype(np.float32)), "integer"),
    ("instance", lambda s: s.instance.__setitem__((0, 0, 0), 70000), "65535"),
    ("instruction", lambda s: setattr(s, "instruction", "look"), "dict"),
    ("instruction", lambda s: s.instruction.update(extra=1), "unknown keys"),
    ("instruction.text", lambda s: s.instruction.pop("text"), "non-empty"),
    ("instruction.text", lambda s: s.instruction.update(text="  "), "non-empty"),
    ("instruction.point", lambda s: s.instruction.update(point=[1.0]), "[x, y]"),
    ("instruction.point", lambda s: s.instruction.update(point=["a", "b"]), "[x, y]"),
    ("instruction.point", lambda s: s.instruction.update(point=[40.0, 3.0]), "outside"),
    ("target_object_id", lambda s: setattr(s, "target_object_id", -3), "non-negative"),
    ("target_box", lambda s: s.target_box.__setitem__(4, 0.0), "positive"),
    ("target_box", lambda s: s.target_box.__setitem__(9, 2.0), "unit norm"),
    ("target_box", lambda s: setattr(s, "target_box", s.target_box[:7]), "shape"),
    ("sample_id", lambda s: setattr(s, "sample_id", ""), "non-empty"),
    ("scene_id", lambda s: setattr(s, "scene_id", None), "non-empty"),
    ("meta", lambda s: s.meta.update(x=object()), "JSON"),
])
def test_bad_fields_are_named(field, mutate, expect):
  s = make_sample(sample_id="bad-one")
  mutate(s)
  with pytest.raises(SampleError) as info:
    s.validate()
  assert info.value.field == field
  assert expect in info.value.message
  sid = "bad-one" if field != "sample_id" else ""
  assert info.value.sample_id == sid and f"sample {sid!r}" in str(info.value)


def test_box_corners():
  box = axis_aligned_box([0.0, 1.0, 2.0], [1.0, 3.0, 2.5])
  np.testing.assert_allclose(box, [0.5, 2.0, 2.25, 1.0, 2.0, 0.5, 0, 0, 0, 1])
  c = box_corners(box)
  np.testing.assert_allclose(c.min(0), [0, 1, 2])
  np.testing.assert_allclose(c.max(0), [1, 3, 2.5])
  assert len({tuple(x) for x in c}) == 8
  # 90 degrees about z swaps the x and y extents.
  s = np.sqrt(0.5)
  rot = box.copy()
  rot[6:] = [0, 0, s, s]
  c = box_corners(rot)
  np.testing.assert_allclose(c.max(0) - c.min(0), [2.0, 1.0, 0.5], atol=1e-12)


def test_errors_survive_pickling():
  # Worker processes send errors to the main process by pickling them.
  import pickle
  e = pickle.loads(pickle.dumps(SampleError("s-1", "depth", "negative depth")))
  assert (e.sample_id, e.field, e.message) == ("s-1", "depth", "negative depth")
  assert str(e) == "sample 's-1': field 'depth': negative depth"
  from ipjax.data.kv_store import KVError
  k = pickle.loads(pickle.dumps(KVError("s-2", "no KV entry")))
  assert k.sample_id == "s-2" and str(k) == "sample 's-2': field 'kv': no KV entry"
