"""Every loss term of ipjax/losses.py on inputs of 2-4 elements whose value is worked out by hand here.

The definitions are those of the paper's appendix C (camera pose, depth and point maps with their
confidence, grounding heatmap / visibility / soft-argmax coordinate, semantic mask) as VGGT's training
code states them (camera: stage-weighted L1 on the pose encoding, T + R + 0.5 FL; depth / points:
gamma e c - alpha log c plus e plus a 4-scale gradient term). The expected numbers are written out as
arithmetic on the chosen inputs (closed forms, `math` only), not as a second implementation: a wrong sign,
normalisation, weight, mask or a missing term changes them.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from ipjax import losses as L

CFG = L.LossConfig()  # gamma_stage 0.6, FoV weight 0.5, conf gamma 1, alpha 0.2, quantile 0.98, 4 scales
S = math.sqrt(0.5)  # sin 45 = cos 45


def close(got, want: float, rtol: float = 1e-5, atol: float = 1e-6) -> None:
  np.testing.assert_allclose(float(got), want, rtol=rtol, atol=atol)


def sigmoid(x: float) -> float:
  return 1.0 / (1.0 + math.exp(-x))


# ============================================================================ camera

# gt pose encodings (t xyz, quaternion xyzw, fov h w) of 1 sample x 3 frames; frame 2 is padding.
GT = np.array([[[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.2],
                [1.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0, 0.9, 1.1],
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]]], np.float32)
MASK = np.array([[True, True, False]])


def test_camera_loss_stage_weights_terms_and_padding():
  """Two refinement stages. Last stage: frame 0 T off by (0.3, 0, 0) and FoV by (0.2, 0.4), frame 1 R off
  by (0.1, 0, 0, 0); first stage: T of frame 0 off by 1 on each axis. Frame 2 (padding) off by 1e6.
  Per stage, T / R / FL are means over valid frames x components (2 x 3, 2 x 4, 2 x 2); stage weights
  0.6^(n-1-i) = 0.6, 1; summed and divided by n = 2:
    T  = (0.6 * (3 * 1.0 / 6) + 1 * (0.3 / 6)) / 2 = (0.3 + 0.05) / 2 = 0.175
    R  = (0.6 * 0      + 1 * (0.1 / 8)) / 2 = 0.00625
    FL = (0.6 * 0      + 1 * (0.6 / 4)) / 2 = 0.075
    camera = T + R + 0.5 FL = 0.175 + 0.00625 + 0.0375 = 0.21875."""
  last = GT.copy()
  last[0, 0, 0] += 0.3
  last[0, 0, 7:9] += (0.2, 0.4)
  last[0, 1, 3] += 0.1
  first = GT.copy()
  first[0, 0, 0:3] += 1.0
  for p in (first, last):
    p[0, 2] += 1e6
  out = L.camera_loss([jnp.asarray(first), jnp.asarray(last)], jnp.asarray(GT), jnp.asarray(MASK), CFG)
  close(out["camera_T"], 0.175)
  close(out["camera_R"], 0.00625)
  close(out["camera_FL"], 0.075)
  close(out["camera"], 0.21875)


def test_camera_translation_is_clamped_at_100():
  """One stage, frame 0 t_x off by 250 (counts 100), frame 1 t_y off by 3: T = (100 + 3) / 6."""
  pred = GT.copy()
  pred[0, 0, 0] += 250.0
  pred[0, 1, 1] += 3.0
  out = L.camera_loss([jnp.asarray(pred)], jnp.asarray(GT), jnp.asarray(MASK), CFG)
  close(out["camera_T"], 103.0 / 6)
  close(out["camera"], 103.0 / 6)


def _turned_target(switches: dict) -> dict:
  """Frame 1 (the target) of gt: identity rotation, t = (0, -1, 0), so its centre -R^T t is (0, 1, 0).
  Predicted: turned 90 degrees about z (q = (0, 0, s, s), R = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]) with
  t = (1, 0, 0): R^T t = (0, -1, 0), the same centre (0, 1, 0). Frame 0 is exact; one stage."""
  gt = GT[:, :2].copy()
  gt[0, 1, :7] = (0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 1.0)
  pred = gt.copy()
  pred[0, 1, :7] = (1.0, 0.0, 0.0, 0.0, 0.0, S, S)
  cfg = L.LossConfig(**switches)
  return L.camera_loss([jnp.asarray(pred)], jnp.asarray(gt), jnp.asarray(np.ones((1, 2), bool)), cfg)


def test_target_centre_compares_camera_centres():
  """Plain: |t - t_gt| = (1, 1, 0) on the target, T = 2 / 6. target_centre: the centres agree, T = 0
  (with R instead of R^T the centre would be (0, -1, 0), 2 away). R in both: |q - q_gt| =
  (0, 0, s, 1 - s), R = (s + 1 - s) / 8 = 1 / 8."""
  plain = _turned_target({})
  close(plain["camera_T"], 2.0 / 6)
  centre = _turned_target({"target_centre": True})
  close(centre["camera_T"], 0.0)
  close(centre["camera_R"], 1.0 / 8)
  close(plain["camera_R"], 1.0 / 8)


def test_rotation_sign_invariant_takes_the_nearer_of_q_and_minus_q():
  """Target predicted with -q_gt (the same rotation; q_gt = (0, 0, 0, 1)): plain R = |(0,0,0,-1) -
  (0,0,0,1)| = 2 over 2 x 4 entries = 0.25; sign-invariant: 0. Frame 0's q off by (0.2, 0, 0, 0)
  still counts: 0.2 / 8 in both."""
  pred = GT[:, :2].copy()
  pred[0, 1, 3:7] *= -1
  pred[0, 0, 3] += 0.2
  mask = jnp.asarray(np.ones((1, 2), bool))
  plain = L.camera_loss([jnp.asarray(pred)], jnp.asarray(GT[:, :2]), mask, CFG)
  free = L.camera_loss([jnp.asarray(pred)], jnp.asarray(GT[:, :2]), mask,
                       L.LossConfig(rotation_sign_invariant=True))
  close(plain["camera_R"], 0.25 + 0.2 / 8)
  close(free["camera_R"], 0.2 / 8)


def test_best_of_k_hypotheses():
  """K = 2 target hypotheses, one stage, frame 0 exact. Hypothesis 0: t_x off by 0.3 (target error
  0.3 / 3 = 0.1); hypothesis 1: fov_h off by 0.1 (error 0.5 * 0.1 / 2 = 0.025) wins. camera_loss with
  the winner as target: FL = 0.1 / 4, camera = 0.5 * 0.025 = 0.0125; with hypothesis 0: T = 0.3 / 6,
  camera = 0.05. relax 0.05: camera = 0.95 * 0.0125 + 0.05 * (0.0125 + 0.05) / 2 = 0.0134375.
  Scores (0, ln 3): cross-entropy against the winner = ln(1 + 3) - ln 3 = ln(4 / 3)."""
  gt = GT[:, :2]
  hyps = np.repeat(gt[:, 1:2], 2, axis=1).copy()  # [1, K=2, 9]
  hyps[0, 0, 0] += 0.3
  hyps[0, 1, 7] += 0.1
  out = L.hypotheses_camera_loss([jnp.asarray(gt)], [jnp.asarray(hyps)], jnp.asarray([[0.0, math.log(3.0)]]),
                                 jnp.asarray(gt), jnp.asarray(np.ones((1, 2), bool)), CFG)
  close(out["camera"], 0.95 * 0.0125 + 0.05 * (0.0125 + 0.05) / 2)
  close(out["camera_T"], 0.05 * (0.3 / 6) / 2)
  close(out["hypothesis_score"], math.log(4.0 / 3.0))


# ============================================================================ depth and points

def test_depth_regression_confidence_and_gradient_terms():
  """One 2 x 2 depth map, pixel (1, 1) invalid (its error, 9, must not count):
    pred [[1, 2], [3, 13]], gt [[1.5, 2], [2, 4]] -> e = |gt - pred| = 0.5, 0, 1 at the valid pixels;
    conf c = 1, e^1, 2 -> conf term e c - 0.2 ln c = 0.5, -0.2, 2 - 0.2 ln 2; mean (2.3 - 0.2 ln 2) / 3;
    reg = (0.5 + 0 + 1) / 3 = 0.5 (3 values: the 98 % filter needs more than 1000);
    gradient: residual pred - gt, 0 where invalid, r = [[-0.5, 0], [1, 0]]; stride 1 has one valid
    x pair (row 0: |0 - -0.5| = 0.5) and one y pair (column 0: |1 - -0.5| = 1.5): (0.5 + 1.5) / 2 = 1;
    strides 2, 4, 8 leave one pixel, no pairs, 0; averaged over the 4 scales: 0.25.
    depth = conf + reg + grad."""
  pred = np.array([1.0, 2.0, 3.0, 13.0], np.float32).reshape(1, 1, 2, 2, 1)
  gt = np.array([1.5, 2.0, 2.0, 4.0], np.float32).reshape(1, 1, 2, 2, 1)
  conf = np.array([1.0, math.e, 2.0, 1.0], np.float32).reshape(1, 1, 2, 2)
  mask = np.array([True, True, True, False]).reshape(1, 1, 2, 2)
  out = L.regression_loss(jnp.asarray(pred), jnp.asarray(conf), jnp.asarray(gt), jnp.asarray(mask), CFG,
                          "depth")
  want_conf = (0.5 - 0.2 + 2.0 - 0.2 * math.log(2.0)) / 3
  close(out["depth_conf"], want_conf)
  close(out["depth_reg"], 0.5)
  close(out["depth_grad"], 0.25)
  close(out["depth"], want_conf + 0.5 + 0.25)


def test_point_regression_uses_the_euclidean_error_over_channels():
  """Two neighbouring points (1 x 2 map), residuals (3, 4, 0) and (0, 0, 0): e = 5 and 0 (not the L1 7,
  not squared 25); conf 1: conf term = e; conf = reg = 2.5; gradient: one x pair, |r1 - r0| summed over
  channels = 7, over 1 pair, at stride 1 only: 7 / 4 = 1.75."""
  gt = np.zeros((1, 1, 1, 2, 3), np.float32)
  pred = gt.copy()
  pred[0, 0, 0, 0] = (3.0, 4.0, 0.0)
  ones = np.ones((1, 1, 1, 2), np.float32)
  out = L.regression_loss(jnp.asarray(pred), jnp.asarray(ones), jnp.asarray(gt), jnp.asarray(ones > 0), CFG,
                          "point")
  close(out["point_conf"], 2.5)
  close(out["point_reg"], 2.5)
  close(out["point_grad"], 1.75)
  close(out["point"], 6.75)


def test_quantile_filter_by_hand():
  """1100 values of 0.5 and 100 of 7 (1200 > 1000 valid): the nearest-rank 98th percentile is the
  ceil(0.98 * 1200) = 1176th smallest value, 7; the 1100 values below it (> 1000) are kept: mean 0.5
  (unfiltered it would be (550 + 700) / 1200). With 1100 values of 1 and 100 of 7 masked out, no filter
  and mean 1. Few values: no filter, 250 clamps to 100: mean of (250, 0) = 50."""
  v = np.concatenate([np.full(1100, 0.5), np.full(100, 7.0)]).astype(np.float32)
  close(L.quantile_filtered_mean(jnp.asarray(v), jnp.ones(1200, bool), 0.98), 0.5)
  masked = np.where(v == 0.5, 1.0, 7.0).astype(np.float32)
  close(L.quantile_filtered_mean(jnp.asarray(masked), jnp.asarray(masked == 1.0), 0.98), 1.0)
  close(L.quantile_filtered_mean(jnp.asarray([250.0, 0.0]), jnp.ones(2, bool), 0.98), 50.0)


# ============================================================================ grounding and mask

# 1 sample, 2 frames; a 1 x 2 patch grid of 14-pixel patches (image 14 x 28); the target point (x, y) =
# (0.25, 0.5) is the centre of patch 0 in both frames, visible in frame 0 only.
PATCH, HW = 14, (14, 28)
TARGET = np.array([[[0.25, 0.5], [0.25, 0.5]]], np.float32)
VISIBLE = np.array([[True, False]])


def _grounding(heatmap, visibility, point, frame_mask=(True, True), has_target=(True,)) -> dict:
  g = {"heatmap": jnp.asarray(heatmap, jnp.float32).reshape(1, 2, 1, 2),
       "visibility": jnp.asarray([visibility], jnp.float32), "point": jnp.asarray(point, jnp.float32)[None]}
  return L.grounding_loss(g, jnp.asarray(TARGET), jnp.asarray(VISIBLE), jnp.asarray([frame_mask]),
                          jnp.asarray(has_target), HW, PATCH, CFG)


def test_grounding_heatmap_visibility_and_coordinate():
  """Heatmap target: a Gaussian of sigma 1 patch at patch 0's centre; patch 1's centre is 1 patch away:
  weights (1, e^-1/2), normalised p = (1, e^-1/2) / (1 + e^-1/2). Frame 0's logits (ln 3, 0) give
  softmax (3/4, 1/4): cross-entropy -(p0 ln 3/4 + p1 ln 1/4). Frame 1 (target not visible, logits far
  off) does not count for the heatmap and the coordinate.
  Visibility BCE with logits (2, 1) and labels (1, 0): ln(1 + e^-2) and ln(1 + e^1), mean over both
  frames. Coordinate: frame 0 points at pixel (14, 7) = (0.5, 0.5) normalised by (W, H) = (28, 14),
  L1 to (0.25, 0.5) = 0.25."""
  p1 = math.exp(-0.5) / (1 + math.exp(-0.5))
  p0 = 1 - p1
  out = _grounding([[math.log(3.0), 0.0], [-50.0, 50.0]], [2.0, 1.0], [[14.0, 7.0], [0.0, 0.0]])
  close(out["heatmap"], -(p0 * math.log(0.75) + p1 * math.log(0.25)))
  close(out["visibility"], (math.log(1 + math.exp(-2.0)) + math.log(1 + math.e)) / 2)
  close(out["coord"], 0.25)


def test_grounding_masks_padded_frames_and_samples_without_target():
  """Frame 1 padded: visibility counts frame 0 only, ln(1 + e^-2). No target in the sample: all 0."""
  out = _grounding([[0.0, 0.0], [0.0, 0.0]], [2.0, 1.0], [[7.0, 7.0], [0.0, 0.0]], frame_mask=(True, False))
  close(out["visibility"], math.log(1 + math.exp(-2.0)))
  close(out["heatmap"], math.log(2.0))  # uniform logits: cross-entropy = ln 2 whatever the target
  none = _grounding([[0.0, 0.0], [0.0, 0.0]], [2.0, 1.0], [[7.0, 7.0], [0.0, 0.0]], has_target=(False,))
  assert all(float(v) == 0.0 for v in none.values())


def test_mask_bce_and_soft_dice():
  """A 1 x 2 mask y = (1, 0), logits (0, ln 3): p = (1/2, 3/4).
  BCE per pixel ln(1 + e^x) - x y: ln 2 and ln 4; mean over pixels 1.5 ln 2.
  Soft dice 1 - (2 sum p y + 1) / (sum p + sum y + 1) = 1 - (2 * 0.5 + 1) / (1.25 + 1 + 1) = 1 - 2 / 3.25.
  Frame 1 is padding (its logits 40, target 0: BCE 40) and does not count."""
  logits = np.array([[0.0, math.log(3.0)], [40.0, 40.0]], np.float32).reshape(1, 2, 1, 2)
  target = np.array([[1, 0], [0, 0]], bool).reshape(1, 2, 1, 2)
  frame_mask, has_target = jnp.asarray([[True, False]]), jnp.asarray([True])
  out = L.mask_loss(jnp.asarray(logits), jnp.asarray(target), frame_mask, has_target, CFG)
  close(out["mask_bce"], 1.5 * math.log(2.0))
  close(out["mask_dice"], 1 - 2 / 3.25)
  close(out["mask"], 1.5 * math.log(2.0) + 1 - 2 / 3.25)


# ============================================================================ total

def _total_case(mask_logits, mask_target, heatmap) -> tuple:
  """Outputs and batch of 1 sample x 2 frames (both valid) for `total_loss`: the camera case with frame 0's
  t_x off by 0.3 (one stage), the grounding case's visibility and points, the given mask and heatmap
  logits `[2, 2]` (frame x pixel / patch) and target mask `[2, 2]`; no depth or point outputs."""
  last = GT[:, :2].copy()
  last[0, 0, 0] += 0.3
  outputs = {"pose_enc_list": [jnp.asarray(last)],
             "mask_logits": jnp.asarray(mask_logits, jnp.float32).reshape(1, 2, 1, 2),
             "grounding": {"heatmap": jnp.asarray(heatmap, jnp.float32).reshape(1, 2, 1, 2),
                           "visibility": jnp.asarray([[2.0, 1.0]]),
                           "point": jnp.asarray([[[14.0, 7.0], [7.0, 7.0]]])}}
  batch = {"pose_enc": GT[:, :2], "pose_mask": np.ones((1, 2), bool),
           "depth": np.zeros((1, 2) + HW, np.float32), "target_point": TARGET, "target_visible": VISIBLE,
           "has_target_mask": np.array([True]),
           "target_mask": np.asarray(mask_target, bool).reshape(1, 2, 1, 2)}
  return outputs, batch


def test_total_is_the_weighted_sum_of_the_hand_cases():
  """The camera, grounding and mask cases above in one batch: total = 1 camera + 1 heatmap +
  0.5 visibility + 1 coord + 1 mask (LossConfig's weights; depth and points are absent from the
  outputs, so they are skipped)."""
  outputs, batch = _total_case([[0.0, math.log(3.0)], [0.0, 0.0]], [[1, 0], [1, 0]],
                               [[math.log(3.0), 0.0], [0.0, 0.0]])
  total, metrics = L.total_loss(outputs, batch, CFG, PATCH)
  p1 = math.exp(-0.5) / (1 + math.exp(-0.5))
  camera = 0.3 / 6
  heatmap = -((1 - p1) * math.log(0.75) + p1 * math.log(0.25))
  visibility = (math.log(1 + math.exp(-2.0)) + math.log(1 + math.e)) / 2
  coord = 0.25
  # frame 1's mask: logits (0, 0), y = (1, 0): BCE ln 2; dice 1 - (2 * 0.5 + 1) / (1 + 1 + 1) = 1 / 3.
  mask = (1.5 * math.log(2.0) + math.log(2.0)) / 2 + ((1 - 2 / 3.25) + 1 / 3) / 2
  for name, want in (("camera", camera), ("heatmap", heatmap), ("visibility", visibility), ("coord", coord),
                     ("mask", mask)):
    close(metrics[name], want)
  close(total, camera + heatmap + 0.5 * visibility + coord + mask)
  assert "depth" not in metrics and "point" not in metrics


@pytest.mark.parametrize("term", ["camera", "heatmap", "visibility", "coord", "mask"])
def test_a_zero_weight_removes_its_term(term):
  """LossConfig weight 0 takes the term out of the total; the others keep their default weights
  (visibility 0.5, the rest 1)."""
  outputs, batch = _total_case(np.zeros((2, 2)), np.ones((2, 2)), np.zeros((2, 2)))
  full_total, full = L.total_loss(outputs, batch, CFG, PATCH)
  weights = {"camera": 1.0, "heatmap": 1.0, "visibility": 0.5, "coord": 1.0, "mask": 1.0}
  cut_total, _ = L.total_loss(outputs, batch, L.LossConfig(**{term: 0.0}), PATCH)
  close(cut_total, float(full_total) - weights[term] * float(full[term]))
