"""Inference: checkpoint loading, settings, the batch API, metric / world outputs, the CLI and its errors."""

import dataclasses
import json
import os
import re

import cv2
import numpy as np
import pytest

from ipjax import inference as I
from ipjax import predict
from ipjax.data import records
from ipjax.data.kv_store import KVStore
from tests import eval_helpers as H


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  return H.session_dirs(tmp_path_factory)


@pytest.fixture(scope="module")
def predictor(dirs):
  return H.shared_predictor(dirs["ckpt"], dirs["vlm"])


@pytest.fixture(scope="module")
def samples(dirs):
  src = records.open_split(dirs["data"], "test")
  return [src.get(i) for i in range(len(src))]


def two_frame(samples):
  return next(s for s in samples if s.num_observed == 2)


def request_of(sample, **kw):
  pt = sample.instruction.get("point")
  return I.Request(images=list(sample.observed_images()), instruction=sample.instruction["text"],
                   point=tuple(pt) if pt else None, **kw)


def test_load_model_is_exact_and_strict(dirs, tmp_path):
  from ipjax.weights.iperceive import save_checkpoint
  from ipjax.checkpoint import param_dict
  model, cfg = I.load_model(dirs["ckpt"])
  assert cfg == H.tiny_model_config()
  want = H.random_params(cfg, seed=0)
  got = {k: np.asarray(v) for k, v in param_dict(model).items()}
  assert sorted(got) == sorted(want) and all(np.array_equal(got[k], want[k]) for k in want)
  # A checkpoint that does not fit its config is refused with the reason, not half-loaded.
  bad = dict(want)
  bad.pop(sorted(bad)[0])
  save_checkpoint(str(tmp_path / "bad"), bad, cfg)
  with pytest.raises(I.CheckpointError, match="missing"):
    I.load_model(str(tmp_path / "bad"))
  with pytest.raises(I.CheckpointError, match="no such checkpoint"):
    I.load_model(str(tmp_path / "nowhere"))


def test_settings_come_from_the_checkpoint_then_the_trainer_config(tmp_path):
  ckpt = tmp_path / "run" / "model"
  ckpt.mkdir(parents=True)
  assert I.read_settings(str(ckpt)) == I.InferenceSettings()
  with open(tmp_path / "run" / "config.json", "w") as f:  # what ipjax.train writes into WORKDIR
    json.dump({"data": {"image_width": 112, "max_height": None, "max_frames": 3},
               "vlm": {"max_tokens": 16, "min_tokens": 4}}, f)
  s = I.read_settings(str(ckpt))
  got = (s.image_width, s.max_height, s.vlm_max_tokens, s.vlm_min_tokens, s.max_frames)
  assert got == (112, None, 16, 4, 3)
  I.write_settings(str(ckpt), I.InferenceSettings(image_width=224, vlm_max_tokens=32, vlm_min_tokens=8))
  s = I.read_settings(str(ckpt))
  assert (s.image_width, s.vlm_max_tokens, s.vlm_min_tokens) == (224, 32, 8)
  assert s.source.endswith("inference.json")


def test_batch_equals_single_requests(predictor, samples):
  a, b = two_frame(samples), [s for s in samples if s.num_observed == 2][-1]
  reqs = [request_of(a), request_of(b, start_pose=np.eye(4))]
  batch = predictor.predict(reqs)
  for req, p in zip(reqs, batch):
    [alone] = predictor.predict([req])
    np.testing.assert_allclose(p.cam_to_world, alone.cam_to_world, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(p.fov_deg, alone.fov_deg, rtol=1e-4, atol=1e-5)
    assert p.units == "normalised" and p.scale is None
    assert p.model_hw == (84, 112) and p.input_hw == a.frame_size  # 64x48 -> 112 wide, round(84/14)*14 high
  np.testing.assert_allclose(batch[1].world_cam_to_world, batch[1].cam_to_world)
  assert np.isfinite(batch[0].cam_to_world).all()
  # Different instructions give different predictions (the KV reaches the target frame).
  ceiling = I.Request(images=reqs[0].images, instruction="look at the ceiling")
  other = predictor.predict([request_of(a), ceiling])
  assert np.abs(other[0].cam_to_world - other[1].cam_to_world).max() > 1e-4


def test_request_path_matches_the_dataset_path_and_precomputed_kv(predictor, samples, dirs):
  """A request built from a sample's images, text and point is the sample as the loader and the KV
  precompute see it: same instruction JSON (point in 0-1000 units), same VLM KV, same prediction."""
  s = two_frame(samples)
  [req] = predictor.predict([request_of(s)])
  [via_vlm] = predictor.predict_samples([s], kvs="vlm")
  [via_store] = predictor.predict_samples([s], kvs=[KVStore(dirs["kv"]).get(s.sample_id)])
  rel = via_vlm["relative"].copy()
  rel[:3, 3] /= via_vlm["scale"]  # predict_samples is metric through the loader's scale
  np.testing.assert_allclose(req.cam_to_world, rel, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(via_store["cam_to_world"], via_vlm["cam_to_world"], rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(via_vlm["cam_to_world"], s.cam_to_world[0] @ via_vlm["relative"], atol=1e-12)
  assert via_vlm["timings"]["vlm"] > 0 and via_store["timings"]["vlm"] == 0.0


def test_depth_makes_it_metric_and_the_start_pose_gives_the_world_frame(predictor, samples):
  s = two_frame(samples)
  req = request_of(s)
  [norm] = predictor.predict([req])
  sample = I.request_sample(req)
  kvs, _ = predictor.vlm_kv([sample])
  out, _ = predictor.forward(predictor.batch([sample], kvs))
  pred_depth = out["start_depth"][0]  # [84, 112], the input's aspect
  pose = s.cam_to_world[0]
  [metric] = predictor.predict([request_of(s, start_depth=2.5 * pred_depth, start_pose=pose)])
  assert metric.units == "metres" and metric.scale == pytest.approx(2.5, rel=1e-6)
  np.testing.assert_allclose(metric.cam_to_world[:3, :3], norm.cam_to_world[:3, :3], atol=1e-5)
  np.testing.assert_allclose(metric.cam_to_world[:3, 3], 2.5 * norm.cam_to_world[:3, 3], rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(metric.world_cam_to_world, pose @ metric.cam_to_world, atol=1e-9)
  j = metric.to_json()
  assert j["units"] == "metres" and np.allclose(j["world"]["cam_to_world"], metric.world_cam_to_world)
  q = np.asarray(j["target"]["quaternion_xyzw"])
  from ipjax import geometry
  np.testing.assert_allclose(geometry.quat_to_mat(q), metric.cam_to_world[:3, :3], atol=1e-9)
  json.dumps(j, allow_nan=False)  # strict JSON, even for an untrained camera head's zero FoV


def test_request_errors_name_the_field():
  im = np.zeros((48, 64, 3), np.uint8)
  cases = [(I.Request([], "x"), "images"), (I.Request([im] * 7, "x"), "images"),
           (I.Request([im, np.zeros((40, 64, 3), np.uint8)], "x"), "images[1]"),
           (I.Request([im], "  "), "instruction"), (I.Request([im], "x", point=(70.0, 3.0)), "point"),
           (I.Request([im], "x", start_depth=np.ones((10, 10), np.float32)), "start_depth"),
           (I.Request([im], "x", start_pose=np.diag([1.0, 1.0, -1.0, 1.0])), "start_pose"),
           (I.Request([np.zeros((20, 20, 3), np.uint8)], "x"), "images")]
  for req, field in cases:
    with pytest.raises(I.InputError) as e:
      I.check_request(req)
    assert e.value.field == field
  with pytest.raises(I.InputError, match=r"20x20 is too small: at least 32 px"):
    I.check_request(I.Request([np.zeros((20, 20, 3), np.uint8)], "x"))
  # Plain numbers in the message, not numpy reprs (np.float64(900.0)).
  with pytest.raises(I.InputError, match=r"^point: \(900, 100\) is not an \(x, y\) inside the 64x48") as e:
    I.check_request(I.Request([im], "x", point=(np.float64(900.0), np.float64(100.0))))
  assert "np." not in str(e.value)


def test_given_intrinsics_are_the_targets_and_doubtful_outputs_say_so(predictor, samples, monkeypatch):
  s = two_frame(samples)
  h, w = s.frame_size
  k = np.array([[70.0, 0, 31.19], [0, 71.0, 20.5], [0, 0, 1]])  # principal point off the image centre
  [given, guessed] = predictor.predict([request_of(s, intrinsics=k), request_of(s)])
  np.testing.assert_array_equal(given.intrinsics, k)
  assert given.intrinsics_source == "given" and given.to_json()["target"]["intrinsics"] == k.tolist()
  assert guessed.intrinsics_source == "predicted"
  np.testing.assert_allclose(guessed.intrinsics[:2, 2], [w / 2, h / 2])
  np.testing.assert_allclose(given.cam_to_world, guessed.cam_to_world, atol=1e-6)  # K only informs outputs
  # 64x48 inputs to a 112 px model: upscaled 1.75x, said in the warnings (and the JSON).
  assert any("upscaled 1.8x to the model's 112 px width" in m for m in given.warnings)
  assert given.to_json()["warnings"] == given.warnings and given.frames_used == 2
  # More frames than training used (settings.max_frames) and a degenerate FoV are named.
  monkeypatch.setattr(predictor, "settings", dataclasses.replace(predictor.settings, max_frames=1))
  [p] = predictor.predict([request_of(s)])
  assert any("2 images given; the model was trained with at most 1 observed frames" in m for m in p.warnings)
  out = predictor._warnings(2, (480, 640), (60.0, 0.0), given_k=False)
  assert len(out) == 2 and "vertical field of view is 0.0 deg, degenerate" in out[1] and "null" in out[1]
  assert predictor._warnings(1, (480, 640), (60.0, 45.0), given_k=False) == []


def test_instructions_longer_than_training_are_refused(predictor, samples, monkeypatch):
  s = two_frame(samples)
  sample = I.request_sample(request_of(s))
  [kv], _ = predictor.vlm_kv([sample])
  tok = predictor.vlm.processor.tokenizer
  # The check counts what the KV holds: the instruction JSON tokenised alone.
  assert len(tok(sample.instruction_json(), add_special_tokens=False)["input_ids"]) == kv.num_text_tokens
  long = ("look at the red chair from its left side " * 125)[:5000]
  with pytest.raises(I.InputError, match=r"^instruction: \d+ tokens \(5000 characters\); the model was "
                                         r"trained on at most 64 \(max_text_tokens\)"):
    predictor.predict([I.Request(images=list(s.observed_images()), instruction=long)])
  monkeypatch.setattr(predictor, "settings",
                      dataclasses.replace(predictor.settings, max_text_tokens=kv.num_text_tokens))
  predictor.predict([request_of(s)])  # exactly at the limit is fine


NEARBY = ((72, 96), (80, 112))  # (h, w): 112x84 geometric images, 2x3 and 2x4 VLM token grids


def nearby_requests() -> dict:
  rng = np.random.default_rng(0)
  return {hw: I.Request(images=[rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for _ in range(2)],
                        instruction="look at the red chair") for hw in NEARBY}


def test_nearby_sizes_share_one_program_and_the_compile_is_reported(dirs, predictor):
  """96x72 and 112x80 frames both become 112x84 geometric images but 2x3 and 2x4 VLM token grids (the tiny
  policy's 4-16 tokens); padded to one bucket of image tokens (8) they run one compiled program."""
  model, cfg = I.load_model(dirs["ckpt"])
  lines = []
  fresh = I.Predictor(model, cfg, predictor.settings, predictor.vlm, log=lines.append)
  reqs = nearby_requests()
  assert [predictor.vlm.policy.tokens(*hw) for hw in reqs] == [6, 8]
  preds = {hw: fresh.predict([r])[0] for hw, r in reqs.items()}
  assert len(fresh._compiled) == 1 and preds[NEARBY[1]].timings["compile"] == 0.0
  assert {p.model_hw for p in preds.values()} == {(84, 112)}
  [key] = [dict((n, shape) for n, shape, _ in k[1:]) for k in fresh._compiled]
  assert key["kv_image_k"][3] == 8 and key["kv_image_mask"] == (1, 2, 8)
  # The progress lines: what is compiled, where it is cached, then compiled or loaded from that cache.
  folder = os.environ["JAX_COMPILATION_CACHE_DIR"]
  assert any(l.startswith(f"compiling the geometric model for 2 frames of 112x84 px (cached in {folder} for "
                          "next time") for l in lines), lines
  assert sum(l.startswith(("compiled in ", "loaded the compiled program")) for l in lines) == 1
  # The buckets: a quarter of the budget, capped at it; counts on a bucket (4 for 64x48) keep their padding.
  assert [I.image_token_bucket(n, 16) for n in (4, 6, 8, 12, 13, 16)] == [4, 8, 8, 12, 16, 16]
  assert I.image_token_bucket(234, 256) == I.image_token_bucket(252, 256) == 256
  assert I.image_token_bucket(165, 256) == I.image_token_bucket(192, 256) == 192


@pytest.mark.slow  # a second program: the exact padding
def test_a_bucketed_size_agrees_with_its_exact_padding(predictor):
  """96x72 frames (6 VLM tokens) padded to the bucket's 8 predict what the exact 6-token padding predicts, up
  to float32 rounding: only masked padding differs."""
  req = nearby_requests()[NEARBY[0]]
  [bucketed] = predictor.predict([req])
  sample = I.request_sample(req)
  kvs, _ = predictor.vlm_kv([sample])
  exact = predictor.batch([sample], kvs)
  assert exact["kv_image_k"].shape[3] == 8
  for k in ("kv_image_k", "kv_image_v"):  # [B, L, S, Ti, heads, dim] -> the exact 6 tokens
    exact[k] = exact[k][:, :, :, :6]
  exact["kv_image_mask"] = exact["kv_image_mask"][..., :6]
  out, _ = predictor.forward(exact)
  alone = predictor._decode(out["pose_enc"][:, -1], (84, 112))[0][0]
  np.testing.assert_allclose(bucketed.cam_to_world, alone, rtol=1e-4, atol=1e-5)


def test_read_pose_accepts_the_common_shapes(tmp_path):
  rng = np.random.default_rng(0)
  q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
  c2w = np.eye(4)
  c2w[:3, :3], c2w[:3, 3] = q * np.sign(np.linalg.det(q)), [0.5, -1.0, 2.0]
  gl = c2w @ np.diag([1.0, -1.0, -1.0, 1.0])  # the same camera in OpenGL axes (y up, z back)

  def write(name, obj):
    path = tmp_path / name
    path.write_text(json.dumps(obj) if name.endswith(".json") else obj)
    return str(path)

  shapes = [write("list.json", c2w.tolist()), write("obj.json", {"cam_to_world": c2w.tolist()}),
            write("rows34.json", c2w[:3].tolist()), write("flat.json", c2w.ravel().tolist()),
            write("frame.json", {"file_path": "images/start.png", "transform_matrix": gl.tolist()}),
            write("transforms.json", {"camera_angle_x": 1.0, "frames": [
                {"file_path": "images/other.png", "transform_matrix": np.eye(4).tolist()},
                {"file_path": "./images/start", "transform_matrix": gl.tolist()}]}),
            write("pose.txt", "\n".join(" ".join(map(str, r)) for r in c2w))]
  for path in shapes:
    np.testing.assert_allclose(predict.read_pose(path, "photos/start.jpg"), c2w, atol=1e-12, err_msg=path)
  np.testing.assert_allclose(predict.read_pose(",".join(map(str, c2w.ravel()))), c2w)
  for obj, message in [({"pose": c2w.tolist()}, "a JSON object with keys ['pose']"),
                       ({"cam_to_world": [[1, 2], [3, 4]]}, "shape [2, 2]"),
                       ({"cam_to_world": [["a"] * 4] * 4}, "not a matrix of numbers"),
                       ({"frames": [{"file_path": "x.png", "transform_matrix": c2w.tolist()}]},
                        "0 of them with the start image's name 'start'")]:
    with pytest.raises(predict.UsageError, match=re.escape(message)) as e:
      predict.read_pose(write("bad.json", obj), "start.png")
    assert "cam_to_world" in str(e.value) or "frames" in str(e.value)
  with pytest.raises(predict.UsageError, match="no such file"):
    predict.read_pose(str(tmp_path / "missing.json"))


# ------------------------------------------------------------------------------------------------ CLI

@pytest.fixture(scope="module")
def files(dirs, samples, tmp_path_factory):
  d = tmp_path_factory.mktemp("predict_files")
  s = two_frame(samples)
  paths = []
  for j, im in enumerate(s.observed_images()):
    paths.append(str(d / f"im{j}.png"))
    cv2.imwrite(paths[-1], im[:, :, ::-1])
  cv2.imwrite(str(d / "depth.png"), np.round(s.depth[0] * 1000).astype(np.uint16))
  cv2.imwrite(str(d / "small.png"), np.zeros((30, 40, 3), np.uint8))
  cv2.imwrite(str(d / "tiny.png"), np.zeros((20, 20, 3), np.uint8))
  (d / "pose_object.json").write_text(json.dumps({"pose": np.eye(4).tolist()}))
  (d / "broken.png").write_bytes(b"not an image")
  return {"dir": d, "images": paths, "sample": s}


@pytest.mark.parametrize("change, message", [
    ({"images": ["broken.png"]}, "cannot read it as an image"),
    ({"images": ["missing.png"]}, "no such file"),
    ({"images": ["im0.png", "small.png"]}, "all images must have one size"),
    ({"images": ["im0.png"] * 7}, "at most 6"),
    ({"instruction": "   "}, "--instruction is empty"),
    ({"checkpoint": "no_checkpoint_here"}, "--checkpoint no_checkpoint_here: no such directory"),
    ({"point": "500,3"}, "point"),
    ({"intrinsics": "1,2,3"}, "--intrinsics"),
    ({"start-pose": "1,2,3"}, "--start-pose"),
    # A JSON object of an unknown shape: one line saying what is expected, not a TypeError traceback.
    ({"start-pose": "pose_object.json"}, '{"cam_to_world": matrix}'),
    ({"images": ["tiny.png"]}, "20x20 is too small"),
    ({"instruction": "look at the red chair " * 230}, "(max_text_tokens): shorten it"),
    ({"point": "900,100"}, "point: (900, 100) is not an (x, y) inside the 64x48 start image"),
])
def test_cli_bad_input_is_one_line_and_exit_2(files, dirs, capsys, monkeypatch, change, message):
  monkeypatch.chdir(files["dir"])
  args = {"checkpoint": dirs["ckpt"], "vlm": dirs["vlm"], "images": ["im0.png", "im1.png"],
          "instruction": "look"}
  args.update(change)
  argv = []
  for k, v in args.items():
    argv += [f"--{k}", *v] if isinstance(v, list) else [f"--{k}", v]
  capsys.readouterr()
  assert predict.main(argv) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  # One error line, the last; before it only progress lines (an input file error comes before any).
  errors = [l for l in lines if l.startswith("ipjax.predict: error:")]
  assert len(errors) == 1 and lines[-1] == errors[0] and message in errors[0], lines
  assert all(l.startswith("ipjax.predict: ") for l in lines)
  if "images" in change or "start-pose" in change:
    assert len(lines) == 1


@pytest.mark.slow
def test_cli_writes_json_and_plot_matching_the_api(files, dirs, predictor, capsys):
  s = files["sample"]
  out, plot = str(files["dir"] / "res.json"), str(files["dir"] / "plot.png")
  argv = ["--checkpoint", dirs["ckpt"], "--vlm", dirs["vlm"], "--images", *files["images"],
          "--instruction", s.instruction["text"], "--start-depth", str(files["dir"] / "depth.png"),
          "--start-pose=" + ",".join(str(v) for v in s.cam_to_world[0].ravel()), "--out", out, "--plot", plot,
          "--intrinsics", "46.2,46.2,31.19,24"]
  if s.instruction.get("point"):
    argv += ["--point", ",".join(str(v) for v in s.instruction["point"])]
  assert predict.main(argv) == 0
  captured = capsys.readouterr()
  printed = json.loads(captured.out)  # stdout is the JSON alone; progress and warnings go to stderr
  with open(out) as f:
    written = json.load(f)
  assert printed == written
  depth_m = np.round(s.depth[0] * 1000).astype(np.uint16).astype(np.float32) / 1000
  [api] = predictor.predict([request_of(s, start_depth=depth_m, start_pose=s.cam_to_world[0])])
  np.testing.assert_allclose(written["target"]["cam_to_world"], api.cam_to_world, rtol=1e-4, atol=1e-5)
  np.testing.assert_allclose(written["world"]["cam_to_world"], api.world_cam_to_world, rtol=1e-4, atol=1e-5)
  assert written["units"] == "metres" and written["scale_m_per_unit"] == pytest.approx(api.scale, rel=1e-5)
  assert set(written["timings_s"]) >= {"vlm", "geometric"}
  # The target's intrinsics are the given ones (cx = 31.19, not the image centre 32).
  assert written["target"]["intrinsics"] == [[46.2, 0, 31.19], [0, 46.2, 24], [0, 0, 1]]
  assert written["target"]["intrinsics_source"] == "given" and written["frames_used"] == 2
  for phase in ("loading the model", "loading the VLM", "compiling the geometric model", "geometric forward",
                "done in"):
    assert phase in captured.err, phase
  # The test run's compile cache may already hold this program (an earlier run, the API's own compile).
  assert "compiled in" in captured.err or "loaded the compiled program from the compile cache" in captured.err
  assert all(f"warning: {w}" in captured.err for w in written["warnings"]) and written["warnings"]
  assert os.path.getsize(plot) > 10_000 and cv2.imread(plot) is not None


def test_refine_moves_the_prediction_against_the_models_own_geometry(predictor, samples):
  from ipjax import refine
  s = two_frame(samples)
  sample = I.request_sample(request_of(s))
  kvs, _ = predictor.vlm_kv([sample])
  batch = predictor.batch([sample], kvs)
  plain, _ = predictor.forward(batch)
  out, _ = predictor.forward(batch, with_geometry=True)
  # The second program returns the observed frames' points and the grounded target, the same poses.
  np.testing.assert_array_equal(out["pose_enc"], plain["pose_enc"])
  assert out["points"].shape[:2] == (1, 2) and out["grounded_point"].shape == (1, 2, 3)
  depth = 2.0 * out["start_depth"][0]
  [unrefined] = predictor.predict([request_of(s, start_depth=depth)])
  [pred] = predictor.predict([request_of(s, start_depth=depth)], refine=refine.RefineConfig())
  r = pred.refinement
  np.testing.assert_allclose(r["unrefined_cam_to_world"], unrefined.cam_to_world, atol=1e-9)
  assert r["status"] in ("kept", "moved", "infeasible") and set(r["before"]) >= {"clearance", "free_space"}
  moved = np.linalg.norm(pred.cam_to_world[:3, 3] - unrefined.cam_to_world[:3, 3])
  assert moved == pytest.approx(r["moved_m"], abs=1e-9)
  if r["status"] == "moved":  # the refined centre passes the constraints the unrefined one failed
    n = int(batch["frame_mask"][0].sum())
    cams, fov = predictor._decode(out["pose_enc"][0, :n], out["points"].shape[2:4])
    scale = pred.scale
    cams[:, :3, 3] *= scale
    hw = out["points"].shape[2:4]
    ks = np.stack([I.geometry.intrinsics_matrix(I.geometry.focal_from_fov(fw, hw[1]),
                                                I.geometry.focal_from_fov(fh, hw[0]), hw[1] / 2, hw[0] / 2)
                   for fw, fh in fov])
    scene = refine.Scene(refine.Geometry(out["points"][0, :n] * scale, out["points_conf"][0, :n], cams, ks),
                         refine.RefineConfig())
    c = pred.cam_to_world[:3, 3][None]
    assert scene.clearance(c)[0] >= 0.15 and scene.in_free_space(c)[0]
  assert pred.to_json()["refinement"]["status"] == r["status"]
  # Without a start depth nothing is metric, so nothing is refined, and the prediction says so.
  [norm] = predictor.predict([request_of(s)], refine=refine.RefineConfig())
  assert norm.refinement is None and any("--refine needs metric output" in w for w in norm.warnings)


def test_cli_refine_needs_a_start_depth(files, dirs, capsys, monkeypatch):
  monkeypatch.chdir(files["dir"])
  assert predict.main(["--checkpoint", dirs["ckpt"], "--vlm", dirs["vlm"], "--images", "im0.png",
                       "--instruction", "look", "--refine"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert err == ["ipjax.predict: error: --refine needs --start-depth (the refinement keeps distances in metres)"]
