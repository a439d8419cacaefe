"""The procedural dataset: feasible cameras, visible targets, instructions, determinism, the CLI."""

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from ipjax import geometry
from ipjax.data import instructions, records, synthetic
from ipjax.data.floorplan import FloorPlan
from ipjax.data.render import render
from ipjax.data.schema import box_corners

CFG = synthetic.SynthConfig(width=64, height=48, samples_per_scene=6)


@pytest.fixture(scope="module")
def generated():
  return [synthetic.generate_scene(7, i, CFG) for i in range(3)]


def test_every_sample_is_valid_and_feasible(generated):
  n = 0
  for scene, occ, samples in generated:
    plan = FloorPlan(occ, CFG.robot_radius, CFG.max_eye_height)
    assert len(samples) == CFG.samples_per_scene
    for s in samples:
      n += 1
      s.validate()
      assert 2 <= s.num_frames <= 7 and s.frame_size == (48, 64)
      tid = s.target_object_id
      assert tid == scene.object(tid).instance_id and not scene.object(tid).is_structure
      for c2w in s.cam_to_world:
        eye = c2w[:3, 3]
        assert scene.distance(eye) >= CFG.robot_radius, (s.sample_id, eye)  # collision-free, analytic
        assert plan.is_free(eye[:2]) and not occ.occupied(eye)
      # The path between cameras stays on free floor.
      path = np.asarray(s.meta["path"])
      assert all(plan.segment_free(path[i], path[i + 1]) for i in range(len(path) - 1))
      np.testing.assert_allclose(path[0], s.cam_to_world[0, :2, 3], atol=1e-9)
      np.testing.assert_allclose(path[-1], s.cam_to_world[-1, :2, 3], atol=1e-9)
      # The target is visible in the target view, and its mask lies inside its projected 3D box.
      mask = s.instance[-1] == tid
      assert mask.mean() >= 0.01, (s.sample_id, mask.mean())
      w2c = geometry.cam_to_world_to_extrinsics(s.cam_to_world[-1])
      cam = geometry.transform_points(w2c, box_corners(s.target_box))
      assert np.all(cam[:, 2] > 0)
      uv = cam[:, :2] / cam[:, 2:] * np.diag(s.intrinsics[-1])[:2] + s.intrinsics[-1][:2, 2]
      eq = ConvexHull(uv).equations
      ii, jj = np.nonzero(mask)
      px = np.stack([jj + 0.5, ii + 0.5], -1)
      assert np.all(px @ eq[:, :2].T + eq[:, 2] <= 0.75), s.sample_id
      # Start visibility as recorded; the 2D point is on the target in the start image.
      seen = (s.instance[0] == tid).any()
      assert seen == s.meta["target_visible_in_start"]
      if "point" in s.instruction:
        x, y = s.instruction["point"]
        assert s.instance[0, int(y), int(x)] == tid
        assert s.meta["ambiguous"] and seen
      if s.meta["ambiguous"]:
        assert s.meta["disambiguation"] in ("point", "relation")
        assert ("point" in s.instruction) == (s.meta["disambiguation"] == "point")
      else:
        assert "point" not in s.instruction
      assert not instructions.is_egocentric(s.instruction["text"]), s.instruction["text"]
      assert s.meta["intent"] in instructions.INTENTS
      # Depth is positive where anything was hit (everything, inside a closed room).
      assert np.all(s.depth > 0)
  assert n == 18
  intents = {s.meta["intent"] for _, _, samples in generated for s in samples}
  assert intents == set(instructions.INTENTS)


def test_images_are_renders_of_the_stored_scene(generated):
  scene, _, samples = generated[0]
  s = samples[1]
  for f in range(s.num_frames):
    r = render(scene, s.cam_to_world[f], s.intrinsics[f], s.frame_size)
    np.testing.assert_array_equal(r.rgb, s.images[f])
    np.testing.assert_array_equal(r.instance, s.instance[f])
    np.testing.assert_array_equal(r.depth, s.depth[f])


def test_hidden_share_and_variety():
  hidden = synthetic.SynthConfig(width=48, height=36, samples_per_scene=4, p_hidden=1.0)
  visible = synthetic.SynthConfig(width=48, height=36, samples_per_scene=4, p_hidden=0.0)
  for cfg, want in ((hidden, False), (visible, True)):
    _, _, samples = synthetic.generate_scene(1, 0, cfg)
    assert [s.meta["target_visible_in_start"] for s in samples] == [want] * 4


def test_deterministic(generated):
  scene, occ, samples = synthetic.generate_scene(7, 1, CFG)
  scene0, occ0, samples0 = generated[1]
  assert scene.to_json() == scene0.to_json()
  np.testing.assert_array_equal(occ.grid, occ0.grid)
  assert [records.encode(s) for s in samples] == [records.encode(s) for s in samples0]
  # A different seed gives a different scene.
  other, _, _ = synthetic.generate_scene(8, 1, CFG)
  assert other.to_json() != scene.to_json()


def test_split_by_scene():
  splits = [synthetic.split_of(i, 20, 0.1, 0.2) for i in range(20)]
  assert splits.count("train") == 14 and splits.count("val") == 2 and splits.count("test") == 4


def run_cli(*args):
  return subprocess.run([sys.executable, "-m", "ipjax.data.synthetic", *args], capture_output=True, text=True,
                        timeout=600)


def test_cli_workers_resume_and_scene_files(tmp_path):
  a, b = str(tmp_path / "a"), str(tmp_path / "b")
  common = ["--scenes", "4", "--samples-per-scene", "2", "--width", "32", "--height", "24", "--seed", "3",
            "--val-frac", "0.25", "--test-frac", "0.25", "--scenes-per-shard", "1"]
  r1 = run_cli("--out", a, "--workers", "1", *common)
  r2 = run_cli("--out", b, "--workers", "2", *common)
  assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
  m = records.read_manifest(a)
  assert m["generator"] == synthetic.GENERATOR and m["generator_version"] == synthetic.GENERATOR_VERSION
  assert m["num_samples"] == 8 and m["splits"]["train"]["frame_sizes"] == [[24, 32]]
  scenes = {split: set(v["scenes"]) for split, v in m["splits"].items()}
  assert set(scenes) == {"train", "val", "test"}
  assert not (scenes["train"] & scenes["val"]) and not (scenes["train"] & scenes["test"])
  for split in scenes:
    sa, sb = records.open_split(a, split), records.open_split(b, split)
    assert [sa[i] for i in range(len(sa))] == [sb[i] for i in range(len(sb))]  # any --workers: same bytes
  sid = sorted(scenes["train"])[0]
  scene, occ = synthetic.load_scene(a, sid)
  np.testing.assert_array_equal(occ.grid, scene.occupancy(occ.voxel).grid)
  # Rerunning resumes (every chunk already done) and leaves the data unchanged.
  before = open(os.path.join(a, "train", "chunk-00000.array_record"), "rb").read()
  r3 = run_cli("--out", a, "--workers", "1", *common)
  assert r3.returncode == 0
  assert open(os.path.join(a, "train", "chunk-00000.array_record"), "rb").read() == before


def test_cli_bad_arguments(tmp_path):
  r = run_cli("--out", str(tmp_path), "--scenes", "0")
  assert r.returncode == 2
  assert r.stderr.strip().count("\n") == 0 and "must be positive" in r.stderr
  r = run_cli("--out", str(tmp_path), "--scenes", "2", "--width", "4")
  assert r.returncode == 2 and "too small" in r.stderr and "Traceback" not in r.stderr
  blocker = tmp_path / "file"
  blocker.write_text("x")
  r = run_cli("--out", str(blocker / "sub"), "--scenes", "1", "--workers", "1")
  assert r.returncode == 1 and r.stderr.startswith("error:") and "Traceback" not in r.stderr
