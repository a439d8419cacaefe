"""Loss terms on hand-computed cases, masking of missing supervision, and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipjax import losses as L

CFG = L.LossConfig()
# total_loss jitted, as the train steps run it: one program per config and shapes instead of hundreds of
# op-by-op ones (the tests on _fake_outputs_and_batch share it).
TOTAL_LOSS = jax.jit(L.total_loss, static_argnums=(2, 3))


def test_camera_loss_known_offset_and_masking():
  rng = np.random.default_rng(0)
  gt = rng.normal(size=(2, 3, 9)).astype(np.float32)
  mask = np.array([[1, 1, 0], [1, 1, 1]], bool)
  preds = [gt + 0.1 for _ in range(4)]
  preds[-1] = preds[-1].copy()
  preds[-1][0, 2] = 1e6  # a padded frame: must not count
  out = L.camera_loss([jnp.asarray(p) for p in preds], jnp.asarray(gt), jnp.asarray(mask), CFG)
  stage_sum = sum(0.6 ** (3 - i) for i in range(4)) / 4
  np.testing.assert_allclose(out["camera_T"], 0.1 * stage_sum, rtol=1e-5)
  np.testing.assert_allclose(out["camera_FL"], 0.1 * stage_sum, rtol=1e-5)
  np.testing.assert_allclose(out["camera"], 2.5 * 0.1 * stage_sum, rtol=1e-5)
  zero = L.camera_loss([jnp.asarray(gt)] * 4, jnp.asarray(gt), jnp.asarray(mask), CFG)
  assert float(zero["camera"]) == 0.0


def test_target_centre_compares_camera_centres_of_the_target_frame_only():
  from ipjax import geometry
  rng = np.random.default_rng(2)
  rot = geometry.axis_angle_to_mat(rng.normal(size=(2, 3, 3)))
  centre = rng.normal(size=(2, 3, 3))
  t = -np.einsum("bfij,bfj->bfi", rot, centre)
  quat = np.asarray(geometry.mat_to_quat(rot))
  gt = np.concatenate([t, quat, np.full((2, 3, 2), 1.0)], -1).astype(np.float32)
  mask = np.ones((2, 3), bool)
  cfg = L.LossConfig(target_centre=True)
  # Rotating the target camera about its own centre changes t but not the centre: no T loss on the target.
  turn = geometry.axis_angle_to_mat(np.array([0.0, 0.4, 0.0]))
  pred = gt.copy()
  rot_t = np.einsum("ij,bjk->bik", turn, rot[:, -1])
  pred[:, -1, :3] = -np.einsum("bij,bj->bi", rot_t, centre[:, -1])
  pred[:, -1, 3:7] = np.asarray(geometry.mat_to_quat(rot_t))
  out = L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(mask), cfg)
  np.testing.assert_allclose(out["camera_T"], 0.0, atol=1e-5)
  assert float(L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(mask), CFG)["camera_T"]) > 1e-3
  # A shift of the target centre by d costs |d| per axis on the target frame (1 of 3 frames).
  pred = gt.copy()
  shifted = centre[:, -1] + np.array([0.3, 0.0, 0.0])
  pred[:, -1, :3] = -np.einsum("bij,bj->bi", rot[:, -1], shifted)
  out = L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(mask), cfg)
  np.testing.assert_allclose(out["camera_T"], 0.3 / 9, rtol=1e-4)


def test_rotation_sign_invariant_treats_q_and_minus_q_as_one_rotation():
  rng = np.random.default_rng(3)
  gt = rng.normal(size=(2, 3, 9)).astype(np.float32)
  pred = gt.copy()
  pred[:, -1, 3:7] *= -1  # the same rotation
  pred[0, 0, 3:7] += 0.2  # a real error elsewhere still counts, fully
  mask = np.ones((2, 3), bool)
  sign_free = L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(mask),
                            L.LossConfig(rotation_sign_invariant=True))
  np.testing.assert_allclose(sign_free["camera_R"], 0.2 * 4 / (6 * 4), rtol=1e-5)
  plain = L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(mask), CFG)
  assert float(plain["camera_R"]) > float(sign_free["camera_R"]) + 0.1


def test_quantile_filter_drops_outliers_like_numpy():
  rng = np.random.default_rng(1)
  v = rng.random(3000).astype(np.float32)
  v[:20] = 50.0  # outliers above the 98th percentile
  m = np.ones(3000, bool)
  m[-500:] = False
  got = float(L.quantile_filtered_mean(jnp.asarray(v), jnp.asarray(m), 0.98))
  valid = np.sort(v[m])
  thr = valid[int(np.ceil(0.98 * valid.size)) - 1]
  want = valid[valid < thr].mean()
  np.testing.assert_allclose(got, want, rtol=1e-5)
  small = float(L.quantile_filtered_mean(jnp.asarray(v[:500]), jnp.ones(500, bool), 0.98))  # too few: no filter
  np.testing.assert_allclose(small, v[:500].mean(), rtol=1e-5)


def test_regression_loss_perfect_prediction_and_missing_depth():
  rng = np.random.default_rng(2)
  gt = rng.random((1, 2, 8, 10, 3)).astype(np.float32) + 0.5
  conf = np.full((1, 2, 8, 10), 2.0, np.float32)
  mask = np.ones((1, 2, 8, 10), bool)
  out = L.regression_loss(jnp.asarray(gt), jnp.asarray(conf), jnp.asarray(gt), jnp.asarray(mask), CFG, "point")
  assert float(out["point_reg"]) < 1e-5 and float(out["point_grad"]) == 0.0
  np.testing.assert_allclose(out["point_conf"], -0.2 * np.log(2.0), rtol=1e-4)
  # A constant shift has no gradient term; a ramp error has a known one.
  shifted = L.regression_loss(jnp.asarray(gt + 1.0), jnp.asarray(conf), jnp.asarray(gt), jnp.asarray(mask), CFG, "p")
  assert float(shifted["p_grad"]) < 1e-6
  np.testing.assert_allclose(shifted["p_reg"], np.sqrt(3.0), rtol=1e-5)
  none = L.regression_loss(jnp.asarray(gt * 3), jnp.asarray(conf), jnp.asarray(gt), jnp.zeros_like(mask), CFG, "d")
  assert all(float(v) == 0.0 for v in none.values())


def test_grounding_and_mask_losses():
  h, w, patch = 4, 6, 14
  logits = np.full((1, 2, h, w), -30.0, np.float32)
  logits[0, :, 1, 4] = 30.0  # all mass on patch (row 1, col 4)
  point_px = np.array([(4.5 * patch), (1.5 * patch)], np.float32)
  from ipjax.model.semantic_heads import soft_argmax
  np.testing.assert_allclose(soft_argmax(jnp.asarray(logits), patch)[0, 0], point_px, rtol=1e-5)
  target_point = np.tile(point_px / np.array([w * patch, h * patch]), (1, 2, 1)).astype(np.float32)
  grounding = {"heatmap": jnp.asarray(logits), "visibility": jnp.asarray([[20.0, -20.0]]),
               "point": soft_argmax(jnp.asarray(logits), patch)}
  out = L.grounding_loss(grounding, jnp.asarray(target_point), jnp.asarray([[True, False]]),
                         jnp.ones((1, 2), bool), jnp.asarray([True]), (h * patch, w * patch), patch, CFG)
  assert float(out["visibility"]) < 1e-6 and float(out["coord"]) < 1e-6
  # The cross-entropy against the Gaussian target is its entropy when the prediction equals it.
  want = L.gaussian_heatmap(jnp.asarray(target_point), h, w, patch, 1.0)
  exact = dict(grounding, heatmap=jnp.log(want))
  ce = L.grounding_loss(exact, jnp.asarray(target_point), jnp.asarray([[True, True]]), jnp.ones((1, 2), bool),
                        jnp.asarray([True]), (h * patch, w * patch), patch, CFG)["heatmap"]
  entropy = -float((want * jnp.log(want)).sum((-2, -1)).mean())
  np.testing.assert_allclose(ce, entropy, rtol=1e-5)
  target = np.zeros((1, 2, 8, 8), bool)
  target[..., 2:5, 3:7] = True
  m = L.mask_loss(jnp.where(jnp.asarray(target), 30.0, -30.0), jnp.asarray(target), jnp.ones((1, 2), bool),
                  jnp.asarray([True]), CFG)
  assert float(m["mask_bce"]) < 1e-6 and float(m["mask_dice"]) < 1e-3
  off = L.mask_loss(jnp.zeros((1, 2, 8, 8)), jnp.asarray(target), jnp.ones((1, 2), bool), jnp.asarray([False]), CFG)
  assert float(off["mask"]) == 0.0


def _fake_outputs_and_batch(rng, b=2, t=3, h=28, w=42):
  outputs = {
      "pose_enc_list": [jnp.asarray(rng.normal(size=(b, t, 9)), jnp.float32) for _ in range(4)],
      "depth": jnp.asarray(rng.random((b, t, h, w, 1)) + 0.5, jnp.float32),
      "depth_conf": jnp.asarray(1 + rng.random((b, t, h, w)), jnp.float32),
      "world_points": jnp.asarray(rng.normal(size=(b, t, h, w, 3)), jnp.float32),
      "world_points_conf": jnp.asarray(1 + rng.random((b, t, h, w)), jnp.float32),
      "grounding": {"heatmap": jnp.asarray(rng.normal(size=(b, t, h // 14, w // 14)), jnp.float32),
                    "visibility": jnp.asarray(rng.normal(size=(b, t)), jnp.float32),
                    "point": jnp.asarray(rng.random((b, t, 2)) * 28, jnp.float32)},
      "mask_logits": jnp.asarray(rng.normal(size=(b, t, h, w)), jnp.float32),
  }
  batch = {
      "pose_enc": rng.normal(size=(b, t, 9)).astype(np.float32), "pose_mask": np.array([[1, 0, 1], [1, 1, 1]], bool),
      "depth": (rng.random((b, t, h, w)) + 0.5).astype(np.float32), "depth_mask": rng.random((b, t, h, w)) > 0.3,
      "world_points": rng.normal(size=(b, t, h, w, 3)).astype(np.float32),
      "target_mask": rng.random((b, t, h, w)) > 0.7, "target_visible": np.array([[1, 0, 1], [0, 1, 1]], bool),
      "target_point": rng.random((b, t, 2)).astype(np.float32), "has_target_mask": np.array([True, False]),
  }
  return outputs, batch


def test_total_has_every_term_and_finite_gradients():
  outputs, batch = _fake_outputs_and_batch(np.random.default_rng(3))
  total, metrics = TOTAL_LOSS(outputs, batch, CFG, 14)
  for name in L.WEIGHTED_TERMS:
    assert name in metrics and np.isfinite(float(metrics[name])), name
  np.testing.assert_allclose(total, sum(getattr(CFG, n) * metrics[n] for n in L.WEIGHTED_TERMS), rtol=1e-6)
  grads = jax.jit(jax.grad(lambda o: L.total_loss(o, batch, CFG, 14)[0]))(outputs)
  assert all(bool(jnp.isfinite(g).all()) for g in jax.tree.leaves(grads))
  # Weights switch terms off.
  _, only_cam = TOTAL_LOSS(outputs, batch, L.LossConfig(depth=0, point=0, heatmap=0, visibility=0, coord=0, mask=0), 14)
  np.testing.assert_allclose(only_cam["total"], only_cam["camera"], rtol=1e-6)
  assert "mask" not in only_cam


def test_samples_without_target_supervision_do_not_count():
  rng = np.random.default_rng(4)
  outputs, batch = _fake_outputs_and_batch(rng)
  _, base = TOTAL_LOSS(outputs, batch, CFG, 14)
  garbage = jax.tree.map(lambda a: a, outputs)
  garbage["mask_logits"] = outputs["mask_logits"].at[1].set(1e4)  # sample 1 has no target mask
  garbage["grounding"] = dict(outputs["grounding"], visibility=outputs["grounding"]["visibility"].at[1].set(1e4))
  _, moved = TOTAL_LOSS(garbage, batch, CFG, 14)
  for k in ("mask", "visibility", "heatmap", "coord"):
    np.testing.assert_allclose(moved[k], base[k], rtol=1e-6, err_msg=k)
