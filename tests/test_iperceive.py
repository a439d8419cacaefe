"""I-Perceive model invariants: zero gates, padding, ablation switches."""

import dataclasses

import jax
import numpy as np
import pytest

from ipjax.model.config import IPerceiveConfig
from ipjax.model.init import create
from ipjax.model.iperceive import IPerceive
from tests.iperceive_utils import pad_frames, pad_kv, random_kv
from tests.parity_utils import rel_l2

H, W = 84, 112  # 6 x 8 patches
FORWARD = jax.jit(lambda m, x, f, kv: m(x, f, kv))
FORWARD_NO_KV = jax.jit(lambda m, x, f: m(x, f))


def valid_outputs(out: dict, s: int) -> dict:
  """The outputs of the first s observed frames and of the target frame (last)."""
  keep = list(range(s)) + [out["pose_enc"].shape[1] - 1]
  flat = {"pose_enc": out["pose_enc"], "depth": out["depth"], "depth_conf": out["depth_conf"],
          "world_points": out["world_points"], "world_points_conf": out["world_points_conf"],
          "mask_logits": out["mask_logits"], **{f"grounding_{k}": v for k, v in out["grounding"].items()}}
  return {k: np.asarray(v)[:, keep] for k, v in flat.items()}


def set_gates(model: IPerceive, rng: np.random.Generator, scale: float) -> None:
  gamma = model.fusion.gamma.gamma
  gamma.set_value(jax.numpy.asarray(rng.normal(size=gamma.shape).astype(np.float32) * scale))


@pytest.fixture(scope="module")
def model():
  return create(lambda r: IPerceive(IPerceiveConfig.tiny(), rngs=r), seed=0)


@pytest.fixture
def inputs():
  rng = np.random.default_rng(0)
  images = rng.random((2, 2, H, W, 3), dtype=np.float32)
  kv = random_kv(IPerceiveConfig.tiny(), rng, 2, 2, (3, 4), t_img=12, t_txt=7)
  return images, np.ones((2, 2), bool), kv


def test_zero_gates_leave_the_geometric_pathway_unchanged(model, inputs):
  images, mask, kv = inputs
  set_gates(model, np.random.default_rng(1), 0.0)
  fused, plain = valid_outputs(FORWARD(model, images, mask, kv), 2), valid_outputs(FORWARD_NO_KV(model, images, mask), 2)
  for k in plain:
    np.testing.assert_array_equal(fused[k], plain[k], err_msg=k)
  set_gates(model, np.random.default_rng(1), 0.5)
  fused = valid_outputs(FORWARD(model, images, mask, kv), 2)
  assert rel_l2(fused["pose_enc"], plain["pose_enc"]) > 1e-3  # the fusion does reach the outputs


def test_padded_frames_and_kv_tokens_change_no_valid_output(model, inputs):
  images, mask, kv = inputs
  rng = np.random.default_rng(2)
  set_gates(model, rng, 0.5)
  want = valid_outputs(FORWARD(model, images, mask, kv), 2)
  kv_padded = pad_kv(kv, t_img=20, t_txt=11, rng=rng)
  images_p, mask_p, kv_p = pad_frames(images, kv_padded, 4, rng)
  for got in (valid_outputs(FORWARD(model, images, mask, kv_padded), 2),
              valid_outputs(FORWARD(model, images_p, mask_p, kv_p), 2)):
    for k in want:
      assert rel_l2(got[k], want[k]) < 1e-5, k


def test_instruction_kv_steers_the_target(model, inputs):
  images, mask, kv = inputs
  set_gates(model, np.random.default_rng(3), 0.5)
  base = FORWARD(model, images, mask, kv)
  other = dict(kv, kv_text_v=kv["kv_text_v"][::-1].copy())  # swap the two samples' instructions
  moved = FORWARD(model, images, mask, other)
  assert rel_l2(moved["target_pose_enc"], base["target_pose_enc"]) > 1e-3


@pytest.mark.parametrize("overrides", [dict(fusion="linear"), dict(fusion_query_heads=4, semantic_pool=2),
                                       dict(fusion_layers=(3,), vlm_layers=(35,))])
def test_ablation_switches_run_on_the_same_code(overrides):
  cfg = IPerceiveConfig.tiny(**overrides)
  m = create(lambda r: IPerceive(cfg, rngs=r), seed=1)
  rng = np.random.default_rng(4)
  images = rng.random((1, 2, H, W, 3), dtype=np.float32)
  kv = random_kv(cfg, rng, 1, 2, (3, 4), t_img=12, t_txt=7, text_len=5)
  plain = FORWARD(m, images, np.ones((1, 2), bool), kv)  # gates at their init, zero
  set_gates(m, rng, 0.5)
  out = FORWARD(m, images, np.ones((1, 2), bool), kv)
  assert out["mask_logits"].shape == (1, 3, H, W) and out["grounding"]["heatmap"].shape == (1, 3, 6, 8)
  assert np.isfinite(np.asarray(out["pose_enc"])).all()
  assert rel_l2(out["pose_enc"], plain["pose_enc"]) > 1e-4


@pytest.mark.parametrize("kind", ["cross", "linear"])
def test_fusion_leaves_rows_without_valid_keys_unchanged(kind):
  from flax import nnx

  from ipjax.model.fusion import CrossFusion, LinearFusion
  layer = {"cross": CrossFusion, "linear": LinearFusion}[kind](32, 2, 16, query_heads=2, rngs=nnx.Rngs(0))
  layer.gamma.gamma.set_value(jax.numpy.full((32,), 0.5))
  rng = np.random.default_rng(5)
  layer.proj.bias.set_value(jax.numpy.asarray(rng.normal(size=32).astype(np.float32)))  # init is 0
  s = rng.normal(size=(2, 6, 32)).astype(np.float32)
  k, v = (rng.normal(size=(2, 5, 2, 16)).astype(np.float32) for _ in range(2))
  valid = np.array([[True, True, False, True, False], [False] * 5])
  out = np.asarray(layer(s, k, v, valid, None, np.arange(5, dtype=np.float32)[None].repeat(2, 0)))
  np.testing.assert_array_equal(out[1], s[1])  # no valid key: no update, not a bias
  assert np.abs(out[0] - s[0]).max() > 1e-3


SWITCHES = dict(observed_read_text=True, target_grounding=True)


def test_observed_frames_read_the_instruction_only_with_the_switch():
  """With `observed_read_text` the observed frames' outputs depend on the instruction KV; without it
  they do not (the words reach them only through global attention to the target frame, cut here by
  comparing the observed depth maps of a model whose target frame cannot differ: one frame, same KV)."""
  rng = np.random.default_rng(6)
  images = rng.random((1, 1, H, W, 3), dtype=np.float32)
  for on in (False, True):
    cfg = IPerceiveConfig.tiny(observed_read_text=on)
    m = create(lambda r: IPerceive(cfg, rngs=r), seed=2)
    set_gates(m, rng, 0.5)
    kv = random_kv(cfg, rng, 1, 1, (3, 4), t_img=12, t_txt=7)
    other = dict(kv, kv_text_k=kv["kv_text_k"] + 1.0, kv_text_v=kv["kv_text_v"] * -1.0)
    a, b = FORWARD(m, images, np.ones((1, 1), bool), kv), FORWARD(m, images, np.ones((1, 1), bool), other)
    # The observed frame's semantic tokens right after the first fusion (layer 0's frame half, before any
    # global attention could bring the target frame's reading of the words).
    sem = slice(cfg.geometry.patch_start_idx, cfg.geometry.patch_start_idx + 48)
    c = cfg.geometry.embed_dim
    frame_half = lambda out: np.asarray(out["layers"][0])[:, 0, sem, :c]
    diff = rel_l2(frame_half(b), frame_half(a))
    assert (diff > 1e-3) if on else (diff < 1e-7), (on, diff)


def test_grounding_cue_is_the_heatmap_weighted_point_of_the_visible_frames():
  import jax.numpy as jnp

  from ipjax.model.iperceive import grounding_cue
  b, s, h, w, p = 1, 2, 2, 3, 2
  heat = np.full((b, s + 1, h, w), -30.0, np.float32)
  heat[0, 0, 1, 2] = 30.0  # frame 0: the target at patch (1, 2)
  heat[0, 1, 0, 0] = 30.0  # frame 1: at patch (0, 0)
  vis = np.array([[30.0, -30.0, 0.0]], np.float32)  # frame 0 sees it, frame 1 does not
  pts = np.zeros((b, s + 1, h * p, w * p, 3), np.float32)
  pts[0, 0, 2:4, 4:6] = [1.0, 2.0, 3.0]
  pts[0, 1, 0:2, 0:2] = [9.0, 9.0, 9.0]
  g = {"heatmap": jnp.asarray(heat), "visibility": jnp.asarray(vis),
       "point": jnp.asarray(np.array([[[5.0, 3.0], [1.0, 1.0], [0.0, 0.0]]], np.float32))}
  cue = np.asarray(grounding_cue(g, jnp.asarray(pts), jnp.ones((b, s), bool), (h * p, w * p)))
  np.testing.assert_allclose(cue[0, :3], [1.0, 2.0, 3.0], atol=1e-4)  # frame 1 has no weight
  np.testing.assert_allclose(cue[0, 3], 1.0, atol=1e-4)
  np.testing.assert_allclose(cue[0, 4:6], [5.0 / 6 - 0.5, 3.0 / 4 - 0.5], atol=1e-4)
  np.testing.assert_allclose(cue[0, 6], 1.0, atol=1e-4)
  grad = jax.grad(lambda x: grounding_cue({**g, "heatmap": x}, jnp.asarray(pts), jnp.ones((b, s), bool),
                                          (h * p, w * p)).sum())(jnp.asarray(heat))
  assert float(jnp.abs(grad).max()) == 0.0  # the pose reads the heads' outputs; it does not train them


def test_target_grounding_starts_as_a_no_op_and_then_steers_the_target_pose(inputs):
  images, mask, kv = inputs
  plain = create(lambda r: IPerceive(IPerceiveConfig.tiny(), rngs=r), seed=3)
  cued = create(lambda r: IPerceive(IPerceiveConfig.tiny(**SWITCHES), rngs=r), seed=3)
  a, b = FORWARD(plain, images, mask, kv), FORWARD(cued, images, mask, kv)
  np.testing.assert_array_equal(np.asarray(a["pose_enc"]), np.asarray(b["pose_enc"]))  # zero-initialised
  fc2 = cued.target_grounding_mlp.fc2.kernel
  fc2.set_value(jax.numpy.asarray(np.random.default_rng(7).normal(size=fc2.shape).astype(np.float32)))
  c = FORWARD(cued, images, mask, kv)
  assert rel_l2(c["target_pose_enc"], b["target_pose_enc"]) > 1e-3
  # The cue enters the camera head only (whose trunk then spreads it across frames); the dense heads
  # read the aggregator, untouched.
  np.testing.assert_array_equal(np.asarray(c["depth"]), np.asarray(b["depth"]))


def test_target_aim_turns_only_the_target_camera_toward_the_start_frames_grounded_point(inputs):
  """`target_aim`: same weights, same everything but the target's rotation (and so its t); where the start
  frame's visibility passes AIM_VISIBILITY the target camera's optical axis runs through that frame's
  grounded point (every refinement step), where it does not the pose is the camera head's."""
  from ipjax import geometry
  from ipjax.model.iperceive import AIM_VISIBILITY, grounded_points
  images, mask, kv = inputs
  plain = create(lambda r: IPerceive(IPerceiveConfig.tiny(), rngs=r), seed=3)
  aimed = create(lambda r: IPerceive(IPerceiveConfig.tiny(target_aim=True), rngs=r), seed=3)
  for m in (plain, aimed):  # sample 0's frames look visible, sample 1's not (a visibility logit of +-6)
    vis_w = m.grounding_head.visibility.kernel
    vis_w.set_value(jax.numpy.zeros_like(vis_w[...]))
    m.grounding_head.visibility.bias.set_value(jax.numpy.asarray([6.0]))
  a, b = FORWARD(plain, images, mask, kv), FORWARD(aimed, images, mask, kv)
  for m in (plain, aimed):
    m.grounding_head.visibility.bias.set_value(jax.numpy.asarray([-6.0]))
  np.testing.assert_array_equal(np.asarray(FORWARD(plain, images, mask, kv)["pose_enc"]),
                                np.asarray(FORWARD(aimed, images, mask, kv)["pose_enc"]))  # nothing seen: no aim
  for k in ("depth", "world_points"):
    np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]))
  np.testing.assert_array_equal(np.asarray(a["pose_enc"])[:, :-1], np.asarray(b["pose_enc"])[:, :-1])
  point, vis = (np.asarray(x) for x in grounded_points(b["grounding"], b["world_points"], mask))
  on = vis[:, 0] > AIM_VISIBILITY
  assert on.all()
  for it, (pa, pb) in enumerate(zip(a["pose_enc_list"], b["pose_enc_list"])):
    ta, tb = np.asarray(pa)[:, -1].astype(np.float64), np.asarray(pb)[:, -1].astype(np.float64)
    wa, _ = geometry.pose_encoding_to_extri_intri(ta, (H, W))
    wb, _ = geometry.pose_encoding_to_extri_intri(tb, (H, W))
    np.testing.assert_allclose(geometry.camera_centers(wb), geometry.camera_centers(wa), atol=1e-4)
    cam = geometry.transform_points(wb, point[:, 0, None].astype(np.float64))[:, 0]
    assert np.allclose(cam[on, :2], 0, atol=1e-4) and np.all(cam[on, 2] > 0), it
  with pytest.raises(ValueError, match="target_aim needs"):
    IPerceiveConfig.tiny(target_aim=True, grounding_head=False)
  for bad in (dict(target_approach=0.3), dict(target_aim=True, target_approach=0.3),
              dict(target_aim=True, target_stand="start", target_approach=1.0)):
    with pytest.raises(ValueError, match="target_approach"):
      IPerceiveConfig.tiny(**bad)
  for bad in (dict(target_stand="start"), dict(target_aim_always=True)):
    with pytest.raises(ValueError, match="need target_aim"):
      IPerceiveConfig.tiny(**bad)
  with pytest.raises(ValueError, match="target_stand must be"):
    IPerceiveConfig.tiny(target_aim=True, target_stand="behind")
  # target_aim_always: with nothing seen (visibility logit -6) the camera still turns to the start frame's
  # point (the start frame's, as every frame's visibility is the same), about its own centre.
  aimed.cfg = dataclasses.replace(aimed.cfg, target_aim_always=True)
  aimed.grounding_head.visibility.bias.set_value(jax.numpy.asarray([-6.0]))
  d = FORWARD(aimed, images, mask, kv)
  unseen, _ = (np.asarray(x) for x in grounded_points(d["grounding"], d["world_points"], mask))
  w2c, _ = geometry.pose_encoding_to_extri_intri(np.asarray(d["pose_enc"])[:, -1].astype(np.float64), (H, W))
  plain_w2c, _ = geometry.pose_encoding_to_extri_intri(np.asarray(a["pose_enc"])[:, -1].astype(np.float64), (H, W))
  np.testing.assert_allclose(geometry.camera_centers(w2c), geometry.camera_centers(plain_w2c), atol=1e-4)
  cam = geometry.transform_points(w2c, unseen[:, 0, None].astype(np.float64))[:, 0]
  assert np.allclose(cam[:, :2], 0, atol=1e-4) and np.all(cam[:, 2] > 0)
  # target_stand "start" with target_approach: the same model's target camera stands 0.3 of the way from the
  # start camera (the origin) to the start frame's grounded point, and still looks at it.
  aimed.cfg = dataclasses.replace(aimed.cfg, target_stand="start", target_approach=0.3, target_aim_always=False)
  aimed.grounding_head.visibility.bias.set_value(jax.numpy.asarray([6.0]))
  c = FORWARD(aimed, images, mask, kv)
  np.testing.assert_array_equal(np.asarray(c["world_points"]), np.asarray(b["world_points"]))
  w2c, _ = geometry.pose_encoding_to_extri_intri(np.asarray(c["pose_enc"])[:, -1].astype(np.float64), (H, W))
  np.testing.assert_allclose(geometry.camera_centers(w2c), 0.3 * point[:, 0], atol=1e-4)
  cam = geometry.transform_points(w2c, point[:, 0, None].astype(np.float64))[:, 0]
  assert np.allclose(cam[:, :2], 0, atol=1e-4) and np.all(cam[:, 2] > 0)
