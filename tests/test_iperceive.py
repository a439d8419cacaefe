"""I-Perceive model invariants: zero gates, padding, ablation switches."""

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
  other = dict(kv, text_v=kv["text_v"][::-1].copy())  # swap the two samples' instructions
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
