"""The evaluator and the baselines: plumbing checked with a ground-truth oracle and hand-computed
start-pose errors, the box-aware NBV's choice by brute force, outputs and CLI errors."""

import dataclasses
import json
import math
import os

import numpy as np
import pytest

from ipjax import evaluate, geometry
from ipjax import metrics as M
from ipjax.baselines import (MAX_EYE_HEIGHT, MIN_EYE_HEIGHT, BoxNBV, Case, FaceTarget, StartPose,
                             box_surface_voxels)
from ipjax.data import records
from ipjax.data.synthetic import load_scene
from tests import eval_helpers as H
from tests.test_metrics import CRATE, scene_with


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  return H.session_dirs(tmp_path_factory)


class Oracle:
  """Returns the ground-truth target pose: every metric must come out perfect."""
  name, label = "oracle", "GT oracle"

  def __call__(self, case):
    return case.sample.cam_to_world[-1], {}


@pytest.fixture(scope="module")
def evaluated(dirs, tmp_path_factory):
  out = str(tmp_path_factory.mktemp("evaluate"))
  model = evaluate.ModelMethod(H.shared_predictor(dirs["ckpt"], dirs["vlm"]), kv_dir=dirs["kv"])
  methods = {"model": model, "start": StartPose(), "nbv": BoxNBV(), "oracle": Oracle()}
  summaries = evaluate.run(methods, dirs["data"], "test", out, n_plots=2, progress=False)
  rows = {}
  for name in methods:
    with open(os.path.join(out, name, "cases.jsonl")) as f:
      rows[name] = [json.loads(line) for line in f]
  return out, summaries, rows


def test_oracle_is_perfect_and_start_pose_errors_are_hand_computed(evaluated, dirs):
  _, summaries, rows = evaluated
  src = records.open_split(dirs["data"], "test")
  assert len(rows["oracle"]) == len(src) == 4
  for r in rows["oracle"]:
    assert r["e_t"] == 0.0 and r["e_r"] == 0.0 and r["f1"] == 1.0 and not r["violation"]
  by_id = {src.sample_id(i): src.get(i) for i in range(len(src))}
  for r in rows["start"]:
    s = by_id[r["sample_id"]]
    c0, ct = s.cam_to_world[0], s.cam_to_world[-1]
    assert r["e_t"] == pytest.approx(np.linalg.norm(c0[:3, 3] - ct[:3, 3]), abs=1e-12)
    cos = (np.trace(c0[:3, :3].T @ ct[:3, :3]) - 1) / 2
    assert r["e_r"] == pytest.approx(math.degrees(math.acos(np.clip(cos, -1, 1))), abs=1e-6)
    assert r["target_visible_in_start"] == s.meta["target_visible_in_start"]
    assert (r["target_fraction"] > 0) == s.meta["target_visible_in_start"]  # the start view is frame 0
  o = summaries["oracle"]
  assert o["f1"]["mean"] == 1.0 and o["violation"]["mean"] == 0.0 and o["e_t"]["half_width"] == 0.0
  for name, s in summaries.items():  # the summary is the bootstrap of the per-case rows
    assert s["f1"] == M.bootstrap_ci([r["f1"] for r in rows[name]])
    assert s["violation"]["mean"] == pytest.approx(100 * np.mean([r["violation"] for r in rows[name]]))


def test_model_rows_are_the_predictors_world_poses(evaluated, dirs):
  from ipjax.data.kv_store import KVStore
  _, _, rows = evaluated
  predictor = H.shared_predictor(dirs["ckpt"], dirs["vlm"])
  src = records.open_split(dirs["data"], "test")
  store = KVStore(dirs["kv"])
  for i, r in enumerate(rows["model"]):
    s = src.get(i)
    assert r["sample_id"] == s.sample_id
    [p] = predictor.predict_samples([s], kvs=[store.get(s.sample_id)])
    np.testing.assert_allclose(r["cam_to_world"], p["cam_to_world"], rtol=1e-5, atol=1e-6)
    assert r["e_t"] == pytest.approx(M.translation_error(p["cam_to_world"], s.cam_to_world[-1]), rel=1e-5)
    assert r["time_s"] == pytest.approx(r["geometric_s"]) and r["vlm_s"] == 0.0  # KV precomputed


def test_model_errors_agree_with_the_trainers_on_loader_batches(evaluated, dirs):
  """Independent path: the training loader, the trainer's adapter and its own pose errors (normalised
  units, times the batch scale) give the evaluator's e_t and e_r, for the model and the start pose."""
  import jax

  from ipjax.data.pipeline import device_batch, make_loader
  from ipjax.inference import MODEL_KEYS, load_model
  from ipjax.model.inputs import model_inputs
  from ipjax.train import pose_errors
  _, _, rows = evaluated
  model, _ = load_model(dirs["ckpt"])
  forward = jax.jit(lambda b: model(*model_inputs(b, 14))["target_pose_enc"])
  cfg = dict(sources=[dict(path=dirs["data"], kv=dirs["kv"])], batch_size=1, max_frames=2, image_width=112,
             load_kv=True, max_image_tokens=4, max_text_tokens=128, augment=False, shuffle=False,
             repeat=False, num_workers=0)
  by_id = {r["sample_id"]: r for r in rows["model"]}
  by_start_id = {r["sample_id"]: r for r in rows["start"]}
  with make_loader(cfg, "test") as loader:
    for batch in loader:
      b = device_batch(batch)
      e = pose_errors(forward({k: b[k] for k in MODEL_KEYS}), b)
      r = by_id[str(batch["sample_id"][0])]
      assert r["e_r"] == pytest.approx(float(e["target_r_err_deg"]), abs=1e-3)
      metres = float(e["target_t_err"]) * float(batch["scale"][0])
      assert r["e_t"] == pytest.approx(metres, rel=1e-4, abs=1e-5)
      start = by_start_id[str(batch["sample_id"][0])]  # the trainer's start-pose reference
      assert start["e_r"] == pytest.approx(float(e["start_r_err_deg"]), abs=1e-3)
      start_metres = float(e["start_t_err"]) * float(batch["scale"][0])
      assert start["e_t"] == pytest.approx(start_metres, rel=1e-4, abs=1e-5)


def test_outputs_table_and_plots(evaluated, dirs, capsys):
  out, _, _ = evaluated
  with open(os.path.join(out, "table.md")) as f:
    table = f.read()
  for label in ("I-Perceive (ipjax)", "Start pose", "NBV (box-aware)", "GT oracle"):
    assert label in table
  assert "| 1.0000 ± 0.0000 |" in table  # the oracle's F1
  for name in ("metrics.png", "cases.png"):
    assert os.path.getsize(os.path.join(out, name)) > 10_000
  # A later run into the same directory adds to the table; the CLI prints it.
  argv = ["--data", dirs["data"], "--baseline", "start", "--out", out, "--limit", "2", "--quiet"]
  assert evaluate.main(argv) == 0
  printed = capsys.readouterr().out
  assert "GT oracle" in printed and "| 2 |" in printed  # the start baseline now has 2 cases


def test_nbv_picks_the_best_feasible_candidate():
  class Small(BoxNBV):
    AZIMUTHS, ELEVATIONS_DEG, DISTANCES = 4, (0.0, 40.0), (0.8, 1.8)

  scene = scene_with(CRATE)
  grid = M.SceneGrid(scene.occupancy())
  f = 32 / math.tan(math.radians(30))
  k = geometry.intrinsics_matrix(f, f, 32, 24)
  start = geometry.look_at_cam_to_world(np.array([5.0, 3.0, 1.5]), np.array([5.5, 3.5, 1.5]))
  from ipjax.data.schema import Sample
  sample = Sample("t-000", "t", np.zeros((2, 48, 64, 3), np.uint8), np.stack([start, start]),
                  np.stack([k, k]), {"text": "look at the crate"}, target_object_id=CRATE.instance_id,
                  target_box=CRATE.box())
  nbv = Small()
  chosen, info = nbv(Case(sample, scene, grid))
  points = box_surface_voxels(grid, CRATE.box())
  assert len(points) > 100
  scores = []
  for c2w in nbv.candidates(CRATE.box()):
    ok = MIN_EYE_HEIGHT <= c2w[2, 3] <= MAX_EYE_HEIGHT and not grid.in_collision(c2w[:3, 3])
    scores.append(nbv.score(grid, c2w, k, (48, 64), points) if ok else -1.0)
  best = int(np.argmax(scores))
  np.testing.assert_array_equal(chosen, nbv.candidates(CRATE.box())[best])
  assert info["nbv_score"] == max(scores) > 0.3  # a free-standing box shows about half its surface
  assert info["nbv_feasible"] == sum(s >= 0 for s in scores)
  # It looks at the box centre, from outside the box, without collision.
  axis = chosen[:3, 2]
  to_centre = CRATE.box()[:3] - chosen[:3, 3]
  unit = to_centre / np.linalg.norm(to_centre)
  assert np.linalg.norm(np.cross(axis, unit)) < 1e-9 and axis @ unit > 0
  assert not grid.in_collision(chosen[:3, 3])


def test_face_target_turns_in_place_towards_the_box_centre():
  scene = scene_with(CRATE)
  grid = M.SceneGrid(scene.occupancy())
  f = 32 / math.tan(math.radians(30))
  k = geometry.intrinsics_matrix(f, f, 32, 24)
  eye = np.array([5.0, 3.0, 1.5])
  start = geometry.look_at_cam_to_world(eye, 2 * eye - CRATE.box()[:3])  # facing away from the crate
  from ipjax.data.schema import Sample
  sample = Sample("t-000", "t", np.zeros((2, 48, 64, 3), np.uint8), np.stack([start, start]),
                  np.stack([k, k]), {"text": "look at the crate"}, target_object_id=CRATE.instance_id,
                  target_box=CRATE.box())
  c2w, _ = FaceTarget()(Case(sample, scene, grid))
  np.testing.assert_allclose(c2w[:3, 3], start[:3, 3])
  centre = geometry.invert_rigid(c2w) @ np.append(CRATE.box()[:3], 1.0)
  u, v = k[0, 0] * centre[0] / centre[2] + k[0, 2], k[1, 1] * centre[1] / centre[2] + k[1, 2]
  assert centre[2] > 0 and abs(u - k[0, 2]) < 1e-6 and abs(v - k[1, 2]) < 1e-6  # the centre at the image centre
  assert float(M.rotation_error_deg(c2w, start)) > 90


def test_nbv_sees_the_target_on_generated_data(evaluated):
  _, _, rows = evaluated
  for r in rows["nbv"]:
    assert not r["in_collision"] and r["target_fraction"] > 0 and r["nbv_feasible"] > 0


def test_other_instruction_control_swaps_in_the_instruction_half_the_split_away(evaluated, dirs, tmp_path):
  from ipjax.data.kv_store import KVStore
  _, _, rows = evaluated
  model = evaluate.ModelMethod(H.shared_predictor(dirs["ckpt"], dirs["vlm"]), kv_dir=dirs["kv"])
  control = evaluate.OtherInstruction(model, dirs["data"], "test")
  src, store = records.open_split(dirs["data"], "test"), KVStore(dirs["kv"])
  own = {r["sample_id"]: np.asarray(r["cam_to_world"]) for r in rows["model"]}
  for i in range(len(src)):
    s = src.get(i)
    donor = src.get((i + 2) % 4)  # 4 test cases: two scenes of two, so the donor is the other scene's
    assert control.donor(s.sample_id).sample_id == donor.sample_id and donor.scene_id != s.scene_id
    c2w, info = control(Case(s, load_scene(dirs["data"], s.scene_id)[0], None))  # the model needs no grid
    assert info["instruction_of"] == donor.sample_id
    # This case's frames and image KV, the donor's instruction keys and values.
    kv, d = store.get(s.sample_id), store.get(donor.sample_id)
    swapped = type(kv)(kv.layers, kv.image_k, kv.image_v, kv.image_grid, d.text_k, d.text_v)
    [want] = model.predictor.predict_samples([dataclasses.replace(s, instruction=donor.instruction)],
                                             kvs=[swapped])
    np.testing.assert_allclose(c2w, want["cam_to_world"], rtol=1e-6, atol=1e-7)
    assert np.abs(c2w - own[s.sample_id]).max() > 1e-4  # the test model reads the instruction
  # Through the CLI: a second row in the table.
  out = str(tmp_path / "ctl")
  argv = ["--data", dirs["data"], "--checkpoint", dirs["ckpt"], "--kv", dirs["kv"], "--other-instruction",
          "--out", out, "--quiet", "--plots", "0"]
  assert evaluate.main(argv) == 0
  table = open(os.path.join(out, "table.md")).read()
  assert "I-Perceive (ipjax), another case's instruction" in table and "I-Perceive (ipjax) |" in table


def test_other_instruction_refuses_kv_stored_with_the_instruction_first(dirs, tmp_path):
  """With the instruction before the frames the stored frames' KV holds the case's own words, so the control
  cannot be made by swapping the instruction's KV: it says to give --vlm."""
  import shutil

  from ipjax.precompute import PROMPT_VERSIONS
  kv = str(tmp_path / "kv_instruction_first")
  shutil.copytree(dirs["kv"], kv)
  path = os.path.join(kv, "kv_manifest.json")
  with open(path) as f:
    manifest = json.load(f)
  with open(path, "w") as f:
    json.dump({**manifest, "prompt": PROMPT_VERSIONS["instruction_first"]}, f)
  model = evaluate.ModelMethod(H.shared_predictor(dirs["ckpt"], dirs["vlm"]), kv_dir=kv)
  with pytest.raises(evaluate.EvalError, match="give --vlm instead"):
    evaluate.OtherInstruction(model, dirs["data"], "test")


@pytest.mark.parametrize("argv, message", [
    (["--out", "x"], "nothing to evaluate"),
    (["--baseline", "start", "--other-instruction", "--out", "x"], "--other-instruction needs --checkpoint"),
    (["--baseline", "start", "--out", "x", "--data", "/no/such/data"], "--data /no/such/data"),
    (["--checkpoint", "/no/such/ckpt", "--out", "x"], "no such checkpoint"),
])
def test_cli_errors_are_one_line(dirs, tmp_path, capsys, argv, message):
  if "--data" not in argv:
    argv = ["--data", dirs["data"], *argv]
  argv = [str(tmp_path / a) if a == "x" else a for a in argv]
  assert evaluate.main(argv) == 2
  err = capsys.readouterr().err.strip()
  assert len(err.splitlines()) == 1 and err.startswith("ipjax.evaluate: error:") and message in err


def test_scene_grids_are_built_once_per_scene(dirs, tmp_path, monkeypatch):
  built = []
  real = M.SceneGrid.__init__

  def counting(self, occ):
    built.append(occ.grid.shape)
    real(self, occ)

  monkeypatch.setattr(M.SceneGrid, "__init__", counting)
  evaluate.run({"start": StartPose()}, dirs["data"], "test", str(tmp_path), n_plots=0, progress=False)
  src = records.open_split(dirs["data"], "test")
  assert len(built) == len({src.scene_id(i) for i in range(len(src))}) == 2
  scene, occ = load_scene(dirs["data"], src.scene_id(0))
  assert occ.grid.shape in built


def test_paired_differences_match_the_cases_by_id_and_bound_the_mean():
  from ipjax.evaluate import paired_differences
  rng = np.random.default_rng(0)
  model = [{"sample_id": f"s{i}", "e_r": 10.0 + i, "e_t": 1.0, "f1": 0.5 + 0.01 * rng.normal()} for i in range(40)]
  other = [{"sample_id": f"s{i}", "e_r": 12.0 + i, "e_t": 1.0, "f1": 0.4} for i in reversed(range(40))]
  d = paired_differences(model, other)
  assert d["e_r"]["mean"] == pytest.approx(-2.0) and d["e_r"]["lo"] == pytest.approx(-2.0)  # same cases paired
  assert d["e_t"]["mean"] == 0.0
  assert 0.0 < d["f1"]["lo"] < 0.1 < d["f1"]["hi"]  # a clear difference: the interval excludes 0


def test_refine_adds_the_refined_model_beside_the_model(dirs, tmp_path):
  out = str(tmp_path / "eval")
  assert evaluate.main(["--checkpoint", dirs["ckpt"], "--kv", dirs["kv"], "--data", dirs["data"], "--split", "test",
                        "--refine", "--limit", "2", "--plots", "0", "--out", out, "--quiet"]) == 0
  rows = {}
  for name in ("model", "model_refined"):
    with open(os.path.join(out, name, "cases.jsonl")) as f:
      rows[name] = [json.loads(line) for line in f]
  assert len(rows["model_refined"]) == 2
  for m, r in zip(rows["model"], rows["model_refined"]):
    assert r["refine"]["status"] in ("kept", "moved", "infeasible") and "refine" not in m
    moved = np.linalg.norm(np.subtract(r["cam_to_world"], m["cam_to_world"])[:3, 3])
    assert moved == pytest.approx(r["refine"]["moved_m"], abs=1e-6)  # the same prediction, then moved
    assert r["time_s"] >= r["geometric_s"]
  with open(os.path.join(out, "table.md")) as f:
    assert "I-Perceive (ipjax), refined" in f.read()
  with open(os.path.join(out, "model", "paired.json")) as f:
    assert "model_refined" in json.load(f)
