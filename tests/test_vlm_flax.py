"""The Flax Qwen3-VL against transformers on a perturbed tiny random model (36 layers, deepstack, GQA)."""

import json

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
import torch
from flax import nnx
from transformers.vision_utils import get_vision_interpolation_indices_and_weights, get_vision_position_ids

from ipjax.vlm import hf_checkpoint as wq
from ipjax.model.init import from_params
from ipjax.vlm import hf_kv, qwen3vl as q, qwen3vl_inputs as qi
from tests.qwen3vl_helpers import (INSTRUCTION, LAYERS, frames, hf_reference, process, rel,
                                    write_perturbed_tiny)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  path = write_perturbed_tiny(str(tmp_path_factory.mktemp("qwen3vl_tiny")), seed=1)
  vlm = hf_kv.load_vlm(path, dtype="fp32")
  params, _, cfg = wq.import_hf(path)
  model = from_params(lambda r: q.Qwen3VL(cfg, kv_layers=LAYERS, rngs=r), params)
  fwd = jax.jit(lambda m, b: m(b))
  full = jax.jit(lambda m, b: m(b, return_hidden=True))
  return dict(path=path, vlm=vlm, cfg=cfg, params=params, model=model, fwd=fwd, full=full)


def two_sizes(seed=0):
  """Two frames of different sizes -> different token grids (one portrait, one landscape)."""
  return [frames(seed, 1, 96, 128)[0], frames(seed + 1, 1, 160, 96)[0]]


def test_kv_and_hidden_match_transformers_with_images_of_two_sizes(setup):
  vlm, cfg, model = setup["vlm"], setup["cfg"], setup["model"]
  inputs = process(vlm, two_sizes(), [INSTRUCTION], [2])
  grid = inputs["image_grid_thw"].numpy()
  assert grid[0].tolist() != grid[1].tolist()
  hk, hv, hh = hf_reference(vlm, inputs)
  batch = qi.prepare_batch(inputs, cfg)
  out = setup["full"](model, batch)
  for i, l in enumerate(LAYERS):
    assert rel(out["k"][i], hk[i]) <= 1e-5, (l, rel(out["k"][i], hk[i]))
    assert rel(out["v"][i], hv[i]) <= 1e-5, (l, rel(out["v"][i], hv[i]))
  assert rel(out["hidden"], hh) <= 1e-5, rel(out["hidden"], hh)
  # Stopping after the last fused layer's V projection changes nothing that is returned.
  short = setup["fwd"](model, batch)
  assert "hidden" not in short
  np.testing.assert_array_equal(np.asarray(short["k"]), np.asarray(out["k"]))
  np.testing.assert_array_equal(np.asarray(short["v"]), np.asarray(out["v"]))
  # Per-frame slices (each its own grid) also agree, at the precompute's slice positions.
  layouts = [hf_kv.locate_tokens(inputs["input_ids"][0].numpy(), grid, vlm.ids, 2)]
  layouts2 = qi.token_layouts(batch, grid, vlm.ids, cfg.vision.spatial_merge_size)
  np.testing.assert_array_equal(layouts2[0].frame_start, layouts[0].frame_start)
  for s, (h, w) in zip(layouts[0].frame_start, layouts[0].grid):
    sl = slice(int(s), int(s + h * w))
    assert rel(out["k"][:, 0, sl], hk[:, 0, sl]) <= 1e-5


def test_deepstack_matters_here(setup):
  """Guards the parity test: without the deepstack additions layer-8 K would be visibly different."""
  vlm, cfg, model = setup["vlm"], setup["cfg"], setup["model"]
  inputs = process(vlm, two_sizes(3), [INSTRUCTION], [2])
  batch = qi.prepare_batch(inputs, cfg)
  hk, _, _ = hf_reference(vlm, inputs)
  model_nods = from_params(lambda r: q.Qwen3VL(cfg, kv_layers=LAYERS, rngs=r), setup["params"])
  model_nods.visual.deepstack_merger_list[0].linear_fc2.kernel[...] = jnp.zeros_like(
    model_nods.visual.deepstack_merger_list[0].linear_fc2.kernel[...])
  model_nods.visual.deepstack_merger_list[0].linear_fc2.bias[...] = jnp.zeros_like(
    model_nods.visual.deepstack_merger_list[0].linear_fc2.bias[...])
  out = setup["fwd"](model_nods, batch)
  assert rel(out["k"][0], hk[0]) > 1e-3


def test_fusion_kv_layout_equals_the_precompute_job(setup):
  """Same-grid frames (the image policy's case): `sample_kv` == hf_kv.extract_kv, and the jitted
  `gather_kv` gives the same arrays with a batch axis. A right-padded batch of two samples of different
  lengths, so padding (attention mask, M-RoPE positions, image-token order over the batch) is covered."""
  vlm, cfg, model = setup["vlm"], setup["cfg"], setup["model"]
  items = [(frames(5, 2, 128, 128), INSTRUCTION), (frames(6, 3, 128, 128), "go to the door")]
  ref = hf_kv.extract_kv(vlm, items, LAYERS, storage_bf16=False)
  inputs = hf_kv.prepare_inputs(vlm, items)
  batch = qi.prepare_batch(inputs, cfg)
  out = setup["fwd"](model, batch)
  layouts = qi.token_layouts(batch, inputs["image_grid_thw"], vlm.ids, cfg.vision.spatial_merge_size)
  ours = qi.sample_kv(out, layouts, LAYERS, storage_bf16=False)
  index = qi.kv_index(layouts)
  gathered = jax.jit(qi.gather_kv)(out, index)
  for b, (r, o) in enumerate(zip(ref, ours)):
    assert o.layers == r.layers
    np.testing.assert_array_equal(o.image_grid, r.image_grid)
    for name in ("image_k", "image_v", "text_k", "text_v"):
      a, want = getattr(o, name), getattr(r, name)
      assert a.shape == want.shape, name
      assert rel(a, want) <= 1e-5, (b, name, rel(a, want))
    f, t = r.image_k.shape[1], r.text_k.shape[1]
    np.testing.assert_array_equal(np.asarray(gathered["image_k"][b, :, :f]), o.image_k)
    np.testing.assert_array_equal(np.asarray(gathered["text_v"][b, :, :t]), o.text_v)
    assert not np.asarray(gathered["image_k"][b, :, f:]).any()
    assert not np.asarray(gathered["text_k"][b, :, t:]).any()
    assert gathered["frame_valid"][b].sum() == f and gathered["text_valid"][b].sum() == t
  # bf16 storage: the same rounding as the precompute's writer (nearest even), up to 1-ulp ties.
  bf = qi.sample_kv(out, layouts, LAYERS)[0]
  assert bf.image_k.dtype == ml_dtypes.bfloat16
  assert rel(bf.image_k.astype(np.float32), ref[0].image_k) < 1e-2


def test_mrope_positions_match_get_rope_index(setup):
  vlm, cfg = setup["vlm"], setup["cfg"]
  imgs = two_sizes(7) + [frames(9, 1, 64, 200)[0]]
  inputs = process(vlm, imgs, ["short", INSTRUCTION], [1, 2])
  want, _ = vlm.model.get_rope_index(inputs["input_ids"], inputs["mm_token_type_ids"],
                                     inputs["image_grid_thw"], attention_mask=inputs["attention_mask"])
  got = qi.mrope_position_ids(inputs["input_ids"], inputs["attention_mask"], inputs["image_grid_thw"],
                             cfg.image_token_id, 2)
  np.testing.assert_array_equal(got, want.numpy())
  assert inputs["attention_mask"].numpy().min() == 0  # the short sample is right-padded


def test_vision_positions_and_position_grid_taps_match_transformers(setup):
  cfg = setup["cfg"].vision
  grid = torch.tensor([[1, 6, 8], [1, 10, 6], [1, 4, 4]])
  lay = qi.vision_layout(grid.numpy(), cfg)
  side = int(cfg.num_position_embeddings ** 0.5)
  idx, wgt = get_vision_interpolation_indices_and_weights(grid, side, mode="bilinear", align_corners=True,
                                                          spatial_merge_size=2)
  pos = get_vision_position_ids(grid, 2)
  mask = lay["patch_mask"]
  np.testing.assert_array_equal(lay["interp_index"][mask], idx.numpy())
  np.testing.assert_array_equal(lay["interp_weight"][mask], wgt.numpy())
  np.testing.assert_array_equal(lay["rope_pos"][mask], pos.numpy())
  np.testing.assert_array_equal(lay["patch_index"][mask], np.arange(int(grid.prod(-1).sum())))
  assert lay["token_index"].tolist() == list(range(12)) + list(range(15, 30)) + list(range(30, 34))


@pytest.mark.parametrize("impl", ["xla", "head_major"])
def test_causal_gqa_attention_implementations_agree(impl):
  rng = np.random.default_rng(0)
  shapes = ((2, 7, 4, 8), (2, 7, 2, 8), (2, 7, 2, 8))
  q_, k, v = (jnp.asarray(rng.normal(size=s), jnp.float32) for s in shapes)
  mask = jnp.asarray(np.arange(7)[None] < np.array([[7], [5]]))
  out = q.causal_attention(q_, k, v, mask, impl)
  # Reference: repeat kv heads (HF repeat_kv: query head h reads kv head h // 2), explicit loops.
  kr, vr = np.repeat(np.asarray(k), 2, axis=2), np.repeat(np.asarray(v), 2, axis=2)
  ref = np.zeros((2, 7, 4, 8))
  for bb in range(2):
    for t in range(7):
      keys = [s for s in range(t + 1) if mask[bb, s]]
      sc = np.einsum("hd,shd->hs", np.asarray(q_[bb, t]), kr[bb, keys]) / np.sqrt(8)
      p = np.exp(sc - sc.max(-1, keepdims=True))
      p /= p.sum(-1, keepdims=True)
      ref[bb, t] = np.einsum("hs,shd->hd", p, vr[bb, keys])
  valid = np.asarray(mask)
  np.testing.assert_allclose(np.asarray(out)[valid], ref[valid], rtol=1e-5, atol=1e-6)


RELEASED_4B = {  # Qwen3-VL-4B-Instruct config.json as released (transformers 4.57 spelling)
  "architectures": ["Qwen3VLForConditionalGeneration"], "image_token_id": 151655, "model_type": "qwen3_vl",
  "text_config": {
    "attention_bias": False, "attention_dropout": 0.0, "bos_token_id": 151643, "dtype": "bfloat16",
    "eos_token_id": 151645, "head_dim": 128, "hidden_act": "silu", "hidden_size": 2560,
    "initializer_range": 0.02,
    "intermediate_size": 9728, "max_position_embeddings": 262144, "model_type": "qwen3_vl_text",
    "num_attention_heads": 32, "num_hidden_layers": 36, "num_key_value_heads": 8, "rms_norm_eps": 1e-06,
    "rope_scaling": {"mrope_interleaved": True, "mrope_section": [24, 20, 20], "rope_type": "default"},
    "rope_theta": 5000000, "tie_word_embeddings": True, "use_cache": True, "vocab_size": 151936},
  "tie_word_embeddings": True, "transformers_version": "4.57.0.dev0", "video_token_id": 151656,
  "vision_config": {
    "deepstack_visual_indexes": [5, 11, 17], "depth": 24, "hidden_act": "gelu_pytorch_tanh",
    "hidden_size": 1024,
    "in_channels": 3, "initializer_range": 0.02, "intermediate_size": 4096, "model_type": "qwen3_vl",
    "num_heads": 16, "num_position_embeddings": 2304, "out_hidden_size": 2560, "patch_size": 16,
    "spatial_merge_size": 2, "temporal_patch_size": 2},
  "vision_end_token_id": 151653, "vision_start_token_id": 151652,
}


def test_config_reads_the_released_4b_and_the_tiny_folder(setup, tmp_path):
  cfg = q.Qwen3VLConfig.from_hf(RELEASED_4B)
  t, v = cfg.text, cfg.vision
  assert (t.hidden_size, t.num_hidden_layers, t.num_attention_heads, t.num_key_value_heads, t.head_dim) == \
    (2560, 36, 32, 8, 128)
  assert (t.rope_theta, t.mrope_section, t.intermediate_size, t.vocab_size) == \
    (5e6, (24, 20, 20), 9728, 151936)
  assert (v.depth, v.hidden_size, v.num_heads, v.head_dim, v.deepstack_visual_indexes, v.rope_theta) == \
    (24, 1024, 16, 64, (5, 11, 17), 10000.0)
  assert cfg.tie_word_embeddings and cfg.image_token_id == 151655
  # The rope_parameters spelling (transformers 5) gives the same config.
  from ipjax.vlm import tiny
  assert q.Qwen3VLConfig.from_hf(tiny.qwen3vl_4b_config().to_dict()) == cfg
  assert q.Qwen3VLConfig.from_pretrained(setup["path"]) == setup["cfg"]
  bad = json.loads(json.dumps(RELEASED_4B))
  bad["text_config"]["head_dim"] = 96
  with pytest.raises(ValueError, match="mrope_section"):
    q.Qwen3VLConfig.from_hf(bad)
  with pytest.raises(ValueError, match="kv_layers"):
    q.Qwen3VL(setup["cfg"], kv_layers=(36,), rngs=nnx.Rngs(0))


def test_bad_inputs_are_named(setup):
  vlm, cfg = setup["vlm"], setup["cfg"]
  inputs = process(vlm, two_sizes(), [INSTRUCTION], [2])
  short = dict(inputs, pixel_values=inputs["pixel_values"][:-4])
  with pytest.raises(ValueError, match="pixel_values"):
    qi.prepare_batch(short, cfg)
  with pytest.raises(ValueError, match="image_grid_thw"):
    qi.prepare_batch(dict(inputs, image_grid_thw=inputs["image_grid_thw"][:1],
                         pixel_values=inputs["pixel_values"][:48]), cfg)
