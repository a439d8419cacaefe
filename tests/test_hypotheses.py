"""K target-pose hypotheses (IPerceiveConfig.target_hypotheses): config errors; the paper's single pose unchanged
(golden values recorded before the switch existed); the model's hypotheses, scores and top-1; the best-of-K
loss's winner, relaxation and gradients; the two-view toy (one regressed pose lands between two equally good
views, K = 2 finds both); the ranked hypotheses of `ipjax.inference` and the best-of-K row of `ipjax.evaluate`.
(Parity with the torch reference and conversion: tests/test_iperceive_parity.py, test_convert_iperceive.py.)"""

from __future__ import annotations

import functools
import hashlib
import json
import os

import jax
import numpy as np
import pytest
from flax import nnx

from ipjax import geometry
from ipjax import losses as L
from ipjax.model.config import GeometryConfig, IPerceiveConfig, from_dict, to_dict
from ipjax.model.init import create, from_params
from ipjax.model.iperceive import AIM_VISIBILITY, IPerceive, grounded_points
from tests.iperceive_utils import random_kv

FORWARD = jax.jit(lambda m, x, f, kv: m(x, f, kv))


# ----------------------------------------------------------------------------------------------- config


@pytest.mark.parametrize("bad,message", [
    (dict(target_hypotheses=0), "target_hypotheses must be an integer >= 1, got 0"),
    (dict(target_hypotheses=-2), "must be an integer >= 1"),
    (dict(target_hypotheses=2.0), "must be an integer >= 1, got 2.0"),
    (dict(target_hypotheses=True), "must be an integer >= 1, got True"),
    (dict(target_hypotheses=2, geometry=GeometryConfig.tiny(camera_head=False)), "needs the camera head"),
    (dict(target_hypotheses=2, target_aim=True, target_stand="start"), "needs target_stand='camera_head'"),
    (dict(target_hypotheses=3, target_aim=True, target_stand="start", target_aim_always=True), "all K would be one"),
])
def test_config_errors_are_one_clear_line(bad, message):
  with pytest.raises(ValueError, match=message) as e:
    IPerceiveConfig.tiny(**bad)
  assert "\n" not in str(e.value)


def test_accepted_configs_round_trip_and_the_recipe_says_what_to_change():
  """K > 1 combines with the aim about each hypothesis's own centre (target_aim_always included) and travels
  through JSON; the `:tiny` recipe lists the switch, and setting it alone (the recipe stands at the start
  camera) is the trainer's one-line error naming the fix."""
  from configs.pretrain import get_config
  from ipjax.train import TrainingError, model_config
  for cfg in (IPerceiveConfig.tiny(target_hypotheses=2),
              IPerceiveConfig.tiny(target_hypotheses=4, target_aim=True, target_aim_always=True)):
    assert from_dict(IPerceiveConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
  assert IPerceiveConfig.tiny(target_hypotheses=1) == IPerceiveConfig.tiny()  # 1 is the default: the paper's
  c = get_config("tiny")
  assert c.model.iperceive.target_hypotheses == 1
  c.model.iperceive.target_hypotheses = 2
  with pytest.raises(TrainingError, match="bad model config: target_hypotheses > 1 needs target_stand") as e:
    model_config(c, None)
  assert "\n" not in str(e.value)
  c.model.iperceive.target_stand = "camera_head"
  assert model_config(c, None).target_hypotheses == 2


# ----------------------------------------------------------------------------------------------- K = 1 golden

# Recorded with the code before `target_hypotheses` existed: IPerceiveConfig.tiny() built by `create(seed=0)`,
# run on `golden_inputs()` and scored by `golden_batch()` (the parameter tree's sha256 over "path:shape" lines,
# the sum of |parameters|, the target's pose encodings, the sum of |depth|, loss terms).
GOLDEN = {
    "tree_sha256": "bbba1db81d82c4161acb19c79d27e9ace669af07f2557d8e2fa04a449d4dc678", "n_params": 236,
    "param_l1": 40824.80767790365, "depth_l1": 13223.578420445323,
    "target_pose_enc": [[0.8475748300552368, -2.4933958053588867, 0.3628303110599518, -1.2181589603424072,
                         -1.2029167413711548, -1.4573125839233398, 0.7168654799461365, 0.0, 0.6307042837142944],
                        [0.4117929935455322, -2.3765480518341064, -0.5093810558319092, -1.1900588274002075,
                         -1.0956251621246338, -1.4687349796295166, 0.7960403561592102, 0.0, 0.5958325862884521]],
    "loss": {"camera_T": 0.30900073051452637, "camera_R": 0.28579920530319214, "camera": 0.6757215261459351,
             "depth": 1.3302578926086426, "heatmap": 3.249093532562256, "total": 17.959054946899414},
    "outputs": ["depth", "depth_conf", "frame_mask", "grounding", "layers", "mask_logits", "pose_enc",
                "pose_enc_list", "target_pose_enc", "world_points", "world_points_conf"],
}


def golden_inputs(cfg: IPerceiveConfig, rng: np.random.Generator):
  images = rng.random((2, 2, 56, 70, 3), dtype=np.float32)
  kv = random_kv(cfg, rng, 2, 2, (2, 3), t_img=8, t_txt=5, text_len=4)
  return images, np.array([[True, True], [True, False]]), kv


def golden_batch(out: dict, rng: np.random.Generator) -> dict:
  b, t = 2, 3
  return {"pose_enc": np.asarray(out["pose_enc"]) + 0.3 * rng.normal(size=(b, t, 9)).astype(np.float32),
          "pose_mask": np.asarray(out["frame_mask"]), "depth": np.ones((b, t, 56, 70), np.float32),
          "depth_mask": rng.random((b, t, 56, 70)) < 0.5,
          "world_points": rng.normal(size=(b, t, 56, 70, 3)).astype(np.float32),
          "target_mask": rng.random((b, t, 56, 70)) < 0.3, "target_visible": rng.random((b, t)) < 0.7,
          "target_point": rng.random((b, t, 2)).astype(np.float32), "has_target_mask": np.array([True, True])}


@pytest.mark.slow  # one initialisation and one forward of the tiny model (~30 s on a loaded 2-core CPU)
def test_single_pose_model_is_unchanged():
  """K = 1 (the default): the same parameters (names, shapes, initial values: the hypotheses draw no random
  numbers), the same outputs and no hypothesis outputs, the same losses as before the switch existed."""
  cfg = IPerceiveConfig.tiny()
  model = create(lambda r: IPerceive(cfg, rngs=r), seed=0)
  flat = sorted((".".join(map(str, p)), np.asarray(v[...])) for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param)))
  tree = hashlib.sha256("\n".join(f"{k}:{list(v.shape)}" for k, v in flat).encode()).hexdigest()
  assert (tree, len(flat)) == (GOLDEN["tree_sha256"], GOLDEN["n_params"])
  assert not any("hypothesis" in k for k, _ in flat)
  np.testing.assert_allclose(sum(np.abs(v).astype(np.float64).sum() for _, v in flat), GOLDEN["param_l1"],
                             rtol=1e-7)
  rng = np.random.default_rng(0)
  out = FORWARD(model, *golden_inputs(cfg, rng))
  assert sorted(out) == GOLDEN["outputs"]
  np.testing.assert_allclose(np.asarray(out["target_pose_enc"]), GOLDEN["target_pose_enc"], rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(np.abs(np.asarray(out["depth"])).astype(np.float64).sum(), GOLDEN["depth_l1"],
                             rtol=1e-5)
  _, metrics = L.total_loss(out, golden_batch(out, rng), L.LossConfig(target_centre=True,
                                                                      rotation_sign_invariant=True), 14)
  assert "hypothesis_score" not in metrics
  for k, v in GOLDEN["loss"].items():
    np.testing.assert_allclose(float(metrics[k]), v, rtol=1e-5, err_msg=k)


# ----------------------------------------------------------------------------------------------- the model


def model_from_reference(cfg: IPerceiveConfig, seed: int) -> IPerceive:
  """The model on the torch reference's perturbed weights (fast: no initialisation to compile; the hypothesis
  tokens N(0, 1), so the hypotheses differ clearly)."""
  from ipjax.weights.iperceive import key_maps
  from ipjax.weights.mapping import torch_to_flax
  from convert.torch_iperceive import perturbed_state_dict
  maps, abstract = key_maps(cfg)
  sd = perturbed_state_dict(cfg, seed)
  return from_params(lambda r: IPerceive(cfg, rngs=r), torch_to_flax(maps, lambda k: sd[k].numpy(), abstract))


def test_hypotheses_scores_and_the_top_one():
  """K = 3 with the aim about each hypothesis's own centre, always: every refinement's hypotheses look at the
  grounded point from different centres, and the model's pose (every stage's target slot) is the
  highest-scoring hypothesis; the observed frames' poses are the camera head's."""
  cfg = IPerceiveConfig.tiny(target_hypotheses=3, target_aim=True, target_aim_always=True)
  model = model_from_reference(cfg, seed=1)
  rng = np.random.default_rng(2)
  images, mask, kv = golden_inputs(cfg, rng)
  out = FORWARD(model, images, mask, kv)
  scores = np.asarray(out["target_scores"])
  assert scores.shape == (2, 3) and np.asarray(out["target_hypotheses"]).shape == (2, 3, 9)
  assert len(out["target_hypotheses_list"]) == len(out["pose_enc_list"]) == cfg.geometry.camera_iters
  best = scores.argmax(1)
  point, _ = (np.asarray(x) for x in grounded_points(out["grounding"], out["world_points"], mask))
  for hyps, poses in zip(out["target_hypotheses_list"], out["pose_enc_list"]):
    hyps, poses = np.asarray(hyps), np.asarray(poses)
    np.testing.assert_array_equal(poses[:, -1], hyps[np.arange(2), best])
    w2c, _ = geometry.pose_encoding_to_extri_intri(hyps.astype(np.float64), (56, 70))  # [B, K, 3, 4]
    centres = np.asarray(geometry.camera_centers(w2c))
    assert np.linalg.norm(centres[:, 0] - centres[:, 1], axis=-1).min() > 1e-2  # different places to stand
    # where the start frame's visibility passes AIM_VISIBILITY the point is the start frame's, else the best's
    _, vis = (np.asarray(x) for x in grounded_points(out["grounding"], out["world_points"], mask))
    src = np.where(vis[:, 0] > AIM_VISIBILITY, 0, vis.argmax(1))
    p = point[np.arange(2), src]
    cam = np.asarray(geometry.transform_points(w2c, np.broadcast_to(p[:, None, None], (2, 3, 1, 3))))[..., 0, :]
    assert np.allclose(cam[..., :2], 0, atol=1e-4) and np.all(cam[..., 2] > 0)
  np.testing.assert_array_equal(np.asarray(out["target_pose_enc"]), np.asarray(out["target_hypotheses"])[np.arange(2), best])


# ----------------------------------------------------------------------------------------------- the loss


def random_hypotheses(seed: int, b: int = 4, t: int = 3, k: int = 3, n: int = 2):
  rng = np.random.default_rng(seed)
  gt = rng.normal(size=(b, t, 9)).astype(np.float32)
  poses = [(gt + rng.normal(scale=0.5, size=gt.shape)).astype(np.float32) for _ in range(n)]
  hyps = [(gt[:, -1:] + rng.normal(scale=0.5, size=(b, k, 9))).astype(np.float32) for _ in range(n)]
  scores = rng.normal(size=(b, k)).astype(np.float32)
  mask = np.ones((b, t), bool)
  mask[1, 1] = False
  mask[2, -1] = False  # a sample without a target pose: no score term from it
  return poses, hyps, scores, gt, mask


def test_best_of_k_trains_the_winner_and_scores_it():
  """Without relaxation only each sample's winner (least stage-weighted target error) gets a gradient, and the
  camera terms are `camera_loss` with the winner as the target; the score term is the cross-entropy against
  the winner over samples with a target pose; the relaxation adds relax / K of each hypothesis's loss; with
  K equal hypotheses it is `camera_loss` of that pose whatever the relaxation."""
  poses, hyps, scores, gt, mask = random_hypotheses(0)
  cfg = L.LossConfig(hypothesis_relax=0.0)
  err = sum(cfg.camera_stage_gamma ** (len(hyps) - 1 - i) * np.asarray(L.target_pose_error(h, gt[:, -1], cfg))
            for i, h in enumerate(hyps))
  winner = err.argmin(1)
  assert len(set(winner.tolist())) > 1  # the case exercises the choice
  loss = jax.jit(functools.partial(L.hypotheses_camera_loss, cfg=cfg))
  got = loss(poses, hyps, scores, gt, mask)
  rows = np.arange(len(winner))
  as_target = [p.copy() for p in poses]
  for p, h in zip(as_target, hyps):
    p[:, -1] = h[rows, winner]
  want = L.camera_loss(as_target, gt, mask, cfg)
  for key in ("camera", "camera_T", "camera_R", "camera_FL"):
    np.testing.assert_allclose(float(got[key]), float(want[key]), rtol=1e-6, err_msg=key)
  log_p = scores - np.log(np.exp(scores).sum(1, keepdims=True))
  has_target = mask[:, -1]
  np.testing.assert_allclose(float(got["hypothesis_score"]), -log_p[rows, winner][has_target].mean(), rtol=1e-5)
  grads = jax.grad(lambda hs: loss(poses, hs, scores, gt, mask)["camera"])(hyps)
  for g in grads:
    g = np.asarray(g)
    losers = np.ones(g.shape[:2], bool)
    losers[rows, winner] = False
    assert not np.any(g[losers]) and np.all(np.abs(g[rows, winner][has_target]).sum(-1) > 0)
  relaxed = L.LossConfig(hypothesis_relax=0.2)
  each = []
  for j in range(hyps[0].shape[1]):
    as_j = [p.copy() for p in poses]
    for p, h in zip(as_j, hyps):
      p[:, -1] = h[:, j]
    each.append(float(L.camera_loss(as_j, gt, mask, relaxed)["camera"]))
  got_relaxed = L.hypotheses_camera_loss(poses, hyps, scores, gt, mask, relaxed)
  np.testing.assert_allclose(float(got_relaxed["camera"]), 0.8 * float(want["camera"]) + 0.2 * np.mean(each),
                             rtol=1e-6)
  same = [np.repeat(h[:, :1], 3, axis=1) for h in hyps]
  for p, h in zip(as_target, same):
    p[:, -1] = h[:, 0]
  np.testing.assert_allclose(float(L.hypotheses_camera_loss(poses, same, scores, gt, mask, relaxed)["camera"]),
                             float(L.camera_loss(as_target, gt, mask, relaxed)["camera"]), rtol=1e-6)


@pytest.mark.parametrize("target_centre,sign_invariant", [(False, False), (True, True)])
def test_best_of_k_matches_the_torch_reference(target_centre, sign_invariant):
  """JAX against torch on random hypotheses (cheap), with the loss switches off and on."""
  import torch

  from convert import torch_losses as TL
  poses, hyps, scores, gt, mask = random_hypotheses(1)
  cfg = L.LossConfig(target_centre=target_centre, rotation_sign_invariant=sign_invariant)
  got = jax.jit(functools.partial(L.hypotheses_camera_loss, cfg=cfg))(poses, hyps, scores, gt, mask)
  t = lambda xs: [torch.from_numpy(x) for x in xs]
  want = TL.hypotheses_camera_loss(t(poses), t(hyps), torch.from_numpy(scores), torch.from_numpy(gt),
                                   torch.from_numpy(mask), cfg)
  assert set(got) == set(want) == {"camera", "camera_T", "camera_R", "camera_FL", "hypothesis_score"}
  for k in want:
    np.testing.assert_allclose(float(got[k]), float(want[k]), rtol=1e-5, err_msg=k)


# ----------------------------------------------------------------------------------------------- the toy

TOY_HW = (28, 42)  # 2 x 3 patches
TOY_STEPS = 200


def toy_views() -> tuple[np.ndarray, np.ndarray]:
  """The two equally good target views `[2, 3, 4]` (world-to-camera; the start camera is the world) and the
  intrinsics: a camera 1 m left or right of the start, both looking at a point 2 m in front of the start."""
  k = geometry.intrinsics_matrix(30.0, 30.0, TOY_HW[1] / 2, TOY_HW[0] / 2)
  views = [geometry.invert_rigid(geometry.look_at_cam_to_world(np.array([x, 0.0, 0.5]), np.array([0.0, 0.0, 2.0]),
                                                               up=(0.0, -1.0, 0.0)))[:3] for x in (-1.0, 1.0)]
  return np.stack(views), k


def toy_batch(rng: np.random.Generator, n: int, views: np.ndarray, k: np.ndarray) -> tuple[dict, dict]:
  """n samples, half of each view (shuffled), on noise images that say nothing about which."""
  ext = np.tile(np.eye(4)[:3], (n, 2, 1, 1))
  ext[:, 1] = views[rng.permutation(np.arange(n) % 2)]
  enc = np.asarray(geometry.extri_intri_to_pose_encoding(ext, np.tile(k, (n, 2, 1, 1)), TOY_HW), np.float32)
  inputs = {"images": rng.random((n, 1) + TOY_HW + (3,), dtype=np.float32), "frame_mask": np.ones((n, 1), bool)}
  return inputs, {"pose_enc": enc, "pose_mask": np.ones((n, 2), bool), "has_target_mask": np.ones(n, bool)}


def train_toy(k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray | None]:
  """The test-size geometric model (camera head only) trained on the toy with the recipe's camera loss
  switches; returns the held-out hypotheses' camera centres `[N, K, 3]` and rotations `[N, K, 3, 3]`
  (world-to-camera), and the mean softmax scores `[K]` (None at K = 1)."""
  import optax

  from ipjax.params import ModuleDef, params_of
  cfg = IPerceiveConfig.tiny(geometry=GeometryConfig.tiny(depth_head=False, point_head=False), fusion_layers=(),
                             vlm_layers=(), grounding_head=False, mask_head=False, target_hypotheses=k)
  model = create(lambda r: IPerceive(cfg, rngs=r), seed=seed)
  module, params = ModuleDef(model), params_of(model)
  loss_cfg = L.LossConfig(depth=0, point=0, heatmap=0, visibility=0, coord=0, mask=0, target_centre=True,
                          rotation_sign_invariant=True)
  tx = optax.adam(1e-3)
  opt = tx.init(params)

  @jax.jit
  def step(p, o, x, y):
    grads = jax.grad(lambda p: L.total_loss(module.merge(p)(x["images"], x["frame_mask"]), y, loss_cfg, 14)[0])(p)
    updates, o = tx.update(grads, o, p)
    return optax.apply_updates(p, updates), o

  views, intr = toy_views()
  rng = np.random.default_rng(seed + 1)
  for _ in range(TOY_STEPS):
    params, opt = step(params, opt, *toy_batch(rng, 8, views, intr))
  x, _ = toy_batch(np.random.default_rng(seed + 100), 16, views, intr)
  out = jax.jit(lambda p, x: module.merge(p)(x["images"], x["frame_mask"]))(params, x)
  hyps = np.asarray(out["target_hypotheses"] if k > 1 else out["target_pose_enc"][:, None], np.float64)
  w2c, _ = geometry.pose_encoding_to_extri_intri(hyps, TOY_HW)
  scores = np.asarray(jax.nn.softmax(out["target_scores"])).mean(0) if k > 1 else None
  return np.asarray(geometry.camera_centers(w2c)), np.asarray(w2c)[..., :3, :3], scores


@pytest.mark.slow  # two 200-step trainings of the camera head (~2 minutes on a loaded 2-core CPU)
def test_two_equally_good_views_one_pose_averages_them_two_hypotheses_find_both():
  """Half the samples want the left view, half the right, and the images do not say which. One regressed pose
  ends between them (about 1 m from both centres, far from both rotations); with K = 2 each view has a
  hypothesis at it (within 0.5 m and 20 degrees, on average over held-out samples), a different hypothesis
  for each, and the scores split about evenly."""
  views, _ = toy_views()
  view_centres = np.asarray(geometry.camera_centers(np.concatenate([views, np.tile([[[0, 0, 0, 1.0]]], (2, 1, 1))], 1)))

  def errors(centres, rots):  # [K, 2] mean centre distance and rotation error of hypothesis k to view v
    d = np.linalg.norm(centres[:, :, None] - view_centres[None, None], axis=-1).mean(0)
    r = np.stack([geometry.rotation_angle_deg(rots, np.broadcast_to(v[:3, :3], rots.shape)).mean(0)
                  for v in views], -1)
    return d, r

  d1, r1 = errors(*train_toy(1)[:2])
  assert d1.min() > 0.7 and r1.min() > 15.0, (d1, r1)  # the views are 2 m apart and 67 degrees
  centres, rots, scores = train_toy(2)
  d2, r2 = errors(centres, rots)
  near = (d2 < 0.5) & (r2 < 20.0)  # [hypothesis, view]
  assert near.any(0).all(), (d2, r2)  # every view has a hypothesis at it ...
  assert near[0].sum() == near[1].sum() == 1 and not (near[0] & near[1]).any(), (d2, r2)  # ... its own
  assert np.all(np.abs(scores - 0.5) < 0.15), scores


# ----------------------------------------------------------------------------------------------- predict, evaluate


@pytest.fixture(scope="module")
def hypotheses_predictor(tmp_path_factory):
  """The tests' tiny checkpoint with K = 2 (random parameters), on the session's dataset, KV and tiny VLM."""
  from tests import eval_helpers as H
  dirs = H.session_dirs(tmp_path_factory)
  ckpt = H.write_checkpoint(str(tmp_path_factory.mktemp("k2") / "ckpt"),
                            IPerceiveConfig.tiny(vlm_head_dim=32, target_hypotheses=2))
  return dirs, ckpt, H.shared_predictor(ckpt, dirs["vlm"])


@pytest.mark.slow  # the tiny VLM, dataset and KV of the session, and one compile of the K = 2 model
def test_predict_ranks_the_hypotheses_and_evaluate_adds_the_best_of_k(hypotheses_predictor, tmp_path, capsys):
  """`Predictor.predict`: the target is the rank-1 hypothesis, the JSON lists both by falling score (summing to
  1), in the world frame too. `ipjax.evaluate` on a K = 2 checkpoint: the model row is the top-1, the
  best-of-K row takes per case the hypothesis of highest F1 (ties by e_r), so it is never below the model."""
  from ipjax import evaluate, inference
  from ipjax.data import records
  dirs, ckpt, predictor = hypotheses_predictor
  s = records.open_split(dirs["data"], "test").get(0)
  pose = np.eye(4)
  pose[:3, 3] = (1.0, 2.0, 3.0)
  [pred] = predictor.predict([inference.Request(images=list(s.observed_images()), instruction=s.instruction["text"],
                                                start_pose=pose)])
  assert [h["rank"] for h in pred.hypotheses] == [1, 2]
  np.testing.assert_array_equal(pred.hypotheses[0]["cam_to_world"], pred.cam_to_world)
  j = pred.to_json()
  got = j["hypotheses"]
  assert got[0]["score"] >= got[1]["score"] and abs(got[0]["score"] + got[1]["score"] - 1) < 1e-6
  assert got[0]["cam_to_world"] == j["target"]["cam_to_world"] and got[0]["world"] == j["world"]
  assert got[1]["cam_to_world"] != got[0]["cam_to_world"]
  out = str(tmp_path / "eval")
  rc = evaluate.main(["--checkpoint", ckpt, "--kv", dirs["kv"], "--data", dirs["data"], "--split", "test",
                      "--out", out, "--quiet", "--plots", "1"])
  assert rc == 0
  assert "best of 2 (oracle)" in capsys.readouterr().out
  rows = {}
  for m in ("model", "model_best_of_k"):
    with open(os.path.join(out, m, "cases.jsonl")) as f:
      rows[m] = [json.loads(x) for x in f]
  assert len(rows["model"]) == len(rows["model_best_of_k"]) >= 2
  for m, b in zip(rows["model"], rows["model_best_of_k"]):
    assert m["sample_id"] == b["sample_id"] and [h["rank"] for h in m["hypotheses"]] == [1, 2]
    np.testing.assert_allclose(m["hypotheses"][0]["cam_to_world"], m["cam_to_world"])
    chosen = m["hypotheses"][b["chosen_rank"] - 1]["cam_to_world"]
    np.testing.assert_allclose(b["cam_to_world"], chosen)
    assert b["f1"] == max(b["f1_by_rank"]) >= m["f1"] - 1e-12 and b["time_s"] == m["time_s"]
    assert abs(b["f1_by_rank"][0] - m["f1"]) < 1e-9
