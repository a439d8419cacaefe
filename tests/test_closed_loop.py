"""The closed-loop protocol: the shared execution wrapper, the growing context, and the outputs."""

import json
import os

import numpy as np
import pytest

from ipjax import closed_loop as CL
from ipjax import geometry
from ipjax import metrics as M
from ipjax.baselines import MAX_EYE_HEIGHT, MIN_EYE_HEIGHT, StartPose
from ipjax.data import records
from ipjax.data.synthetic import load_scene
from ipjax.evaluate import ModelMethod
from tests import eval_helpers as H
from tests.test_metrics import CRATE, scene_with


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  return H.session_dirs(tmp_path_factory)


@pytest.fixture(scope="module")
def room():
  scene = scene_with(CRATE)
  grid = M.SceneGrid(scene.occupancy())
  return scene, grid, CL.ExecutionWrapper(grid)


def test_collision_correction_moves_to_the_nearest_free_position(room):
  _, grid, wrapper = room
  inside = geometry.look_at_cam_to_world(np.array([2.0, 1.0, 0.3]), np.array([3.0, 1.0, 0.3]))  # in the crate
  fixed, corrected = wrapper.correct(inside)
  assert corrected and wrapper.feasible(fixed[:3, 3])
  np.testing.assert_array_equal(fixed[:3, :3], inside[:3, :3])  # orientation kept
  # Nearest by brute force over every feasible voxel centre.
  occ = grid.occ
  centres = occ.voxel_centres().reshape(-1, 3)
  ok = ((grid.edt.reshape(-1) - occ.voxel / 2 >= M.COLLISION_RADIUS + 0.05)
        & (centres[:, 2] >= MIN_EYE_HEIGHT) & (centres[:, 2] <= MAX_EYE_HEIGHT))
  best = np.min(np.linalg.norm(occ.index(centres[ok]) - occ.index(inside[:3, 3]), axis=1))
  assert np.linalg.norm(occ.index(fixed[:3, 3]) - occ.index(inside[:3, 3])) == pytest.approx(best)
  free = geometry.look_at_cam_to_world(np.array([4.5, 2.5, 1.2]), np.array([5.0, 3.0, 1.2]))
  same, corrected = wrapper.correct(free)
  assert not corrected and same is free
  nan_pose = np.full((4, 4), np.nan)
  fixed, corrected = wrapper.correct(nan_pose)
  assert corrected and np.isfinite(fixed).all() and wrapper.feasible(fixed[:3, 3])


def test_exploration_turns_a_repeated_view(room):
  _, _, wrapper = room
  wrapper.reset()
  view = geometry.look_at_cam_to_world(np.array([4.5, 2.5, 1.2]), np.array([5.0, 3.0, 1.2]))
  ex = wrapper(view, [view])
  assert ex.explored and not ex.corrected
  np.testing.assert_array_equal(ex.scored, view)  # the iteration is scored on the proposal itself
  np.testing.assert_allclose(ex.observed[:3, 3], view[:3, 3])
  assert M.rotation_error_deg(ex.observed, view) == pytest.approx(wrapper.explore_deg, abs=1e-6)
  # A turn about the up axis keeps how far the camera looks up or down.
  assert ex.observed[2, 2] == pytest.approx(view[2, 2], abs=1e-12)
  new = wrapper(view, [geometry.look_at_cam_to_world(np.array([1.0, 3.0, 1.2]), np.array([1.0, 0.0, 1.2]))])
  assert not new.explored and new.observed is new.scored


def test_episodes_of_an_oracle_and_the_start_pose(dirs):
  src = records.open_split(dirs["data"], "test")
  sample = src.get(0)
  scene, occ = load_scene(dirs["data"], sample.scene_id)
  grid = M.SceneGrid(occ)
  wrapper = CL.ExecutionWrapper(grid)
  seen = []

  def oracle(case):
    seen.append((case.sample.num_observed, case.sample.images[-1].copy()))
    return case.sample.cam_to_world[-1], {}

  ep = CL.run_case(oracle, sample, scene, grid, 3, wrapper)
  assert [n for n, _ in seen] == [1, 2, 3]  # start alone, then one more gathered view per iteration
  assert all(np.array_equal(t, sample.images[-1]) for _, t in seen)
  assert ep["f1"][1:] == [1.0, 1.0, 1.0] and ep["cv"][1:] == [False] * 3
  assert ep["explored"] == [False, True, True]  # it keeps proposing the view it already has
  start = CL.run_case(StartPose(), sample, scene, grid, 2, wrapper)
  assert start["f1"] == [ep["f1"][0]] * 3 and start["explored"] == [True, True]
  # The context never exceeds 5 views: the newest are kept.
  views = [CL.View(np.full(sample.images[0].shape, k, np.uint8), sample.depth[0], sample.cam_to_world[0])
           for k in range(7)]
  s = CL.loop_sample(sample, views)
  assert s.num_observed == 6 and [int(im[0, 0, 0]) for im in s.images[1:-1]] == [2, 3, 4, 5, 6]


@pytest.mark.slow
def test_closed_loop_run_with_the_model(dirs, tmp_path):
  out = str(tmp_path / "loop")
  model = ModelMethod(H.shared_predictor(dirs["ckpt"], dirs["vlm"]))
  report = CL.run({"model": model, "start": StartPose()}, dirs["data"], "test", out, steps=2, cases="all",
                  oracle=model, progress=False)
  m, st = report["methods"]["model"], report["methods"]["start"]
  assert m["n"] == st["n"] == 4
  assert m["f1_per_iteration"][0] == st["f1_per_iteration"][0]  # iteration 0 is the start view for everyone
  assert len(m["f1_per_iteration"]) == 3 and "oracle_full_context_f1" in report
  with open(os.path.join(out, "closed_loop.json")) as f:
    assert json.load(f)["steps"] == 2
  with open(os.path.join(out, "closed_loop.md")) as f:
    table = f.read()
  assert "| 2 |" in table and "Start pose F1" in table
  for name in ("f1_per_iteration.png", "sequence_model.png", "sequence_start.png"):
    assert os.path.getsize(os.path.join(out, name)) > 5_000
  # Each episode's F1 is the metric of the pose it scored.
  ep = m["episodes"][0]
  s = records.open_split(dirs["data"], "test").get(0)
  scene, occ = load_scene(dirs["data"], s.scene_id)
  grid = M.SceneGrid(occ)
  vis_gt = grid.visible(s.cam_to_world[-1], s.intrinsics[-1], s.frame_size)
  for t in range(3):
    vis = grid.visible(np.asarray(ep["scored_cam_to_world"][t]), s.intrinsics[-1], s.frame_size)
    assert ep["f1"][t] == M.voxel_f1(vis_gt, vis)["f1"]


@pytest.mark.parametrize("argv, message", [
    (["--checkpoint", "c", "--out", "x"], "--vlm is required"),
    (["--out", "x"], "nothing to run"),
    (["--baseline", "start", "--out", "x", "--split", "nope"], "no split"),
])
def test_cli_errors_are_one_line(dirs, tmp_path, capsys, argv, message):
  argv = ["--data", dirs["data"], *[str(tmp_path / a) if a in ("x", "c") else a for a in argv]]
  assert CL.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith("ipjax.closed_loop: error:") and message in err
