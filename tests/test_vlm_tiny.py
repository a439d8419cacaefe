"""The tiny random Qwen3-VL folder, the offline processor, and the VLM image policy / grid mapping."""

import json
import os

import numpy as np
import pytest
import torch

from ipjax import grids
from ipjax.vlm import hf_kv, tiny
from ipjax.grids import GeoView, VLMImagePolicy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
  return tiny.write_tiny(str(tmp_path_factory.mktemp("tiny_vlm")))


def test_cli_writes_a_loadable_folder(tmp_path):
  out = str(tmp_path / "m")
  assert tiny.main([out, "--seed", "3"]) == 0
  for name in ("config.json", "model.safetensors", "tokenizer.json", "tokenizer_config.json",
               "preprocessor_config.json"):
    assert os.path.isfile(os.path.join(out, name)), name
  vlm = hf_kv.load_vlm(out, dtype="fp32")
  cfg = vlm.text_config
  assert (vlm.num_layers, vlm.kv_heads, vlm.head_dim, cfg.num_attention_heads) == (36, 2, 32, 4)
  assert not hasattr(vlm.model, "lm_head")
  # Weights round-trip through save_pretrained: same seed -> same tensors.
  again = tiny.random_model(tiny.tiny_config(), seed=3).model.state_dict()
  for k, v in vlm.model.state_dict().items():
    torch.testing.assert_close(v, again[k], rtol=0, atol=0, msg=k)


def test_norm_weights_are_not_ones():
  model = tiny.random_model(tiny.tiny_config(), seed=0)
  w = model.model.language_model.layers[8].self_attn.k_norm.weight
  assert float((w.detach() - 1).abs().max()) > 0.05


def test_config_overrides_change_the_architecture_and_keep_the_vision_output_width():
  """A stand-in's shallower, wider text model (configs/vlm_standin.py `text_arch`): the vision merger's output
  follows the text width unless the override names it."""
  c = tiny.tiny_config(text_overrides=dict(num_hidden_layers=4, hidden_size=128, intermediate_size=256))
  assert (c.text_config.num_hidden_layers, c.text_config.hidden_size, c.vision_config.out_hidden_size) == (4, 128, 128)
  assert tiny.tiny_config().vision_config.out_hidden_size == tiny.tiny_config().text_config.hidden_size == 64
  v = tiny.tiny_config(vision_overrides=dict(hidden_size=48, out_hidden_size=64)).vision_config
  assert (v.hidden_size, v.out_hidden_size) == (48, 64)
  model = tiny.random_model(c, seed=0)
  assert len(model.model.language_model.layers) == 4


def test_byte_level_tokenizer_has_one_token_per_byte_and_qwen_special_tokens():
  tok = tiny.byte_level_tokenizer()
  text = 'look at the red chair {"point":[412,230]} é 中 🙂'
  ids = tok(text).input_ids
  assert ids == list(text.encode("utf-8"))  # one token per byte, id = byte value
  assert tok.decode(ids) == text
  want = {t: 256 + i for i, t in enumerate(tiny.SPECIAL_TOKENS)}
  assert {t: tok.convert_tokens_to_ids(t) for t in tiny.SPECIAL_TOKENS} == want
  # Special tokens are atomic, and text after one tokenises afresh.
  ids = tok("<|vision_start|><|image_pad|><|vision_end|>ab<|im_end|>").input_ids
  assert ids == [want["<|vision_start|>"], want["<|image_pad|>"], want["<|vision_end|>"], 97, 98,
                 want["<|im_end|>"]]
  assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"


def test_folder_tokenizer_makes_each_dataset_word_one_token(tiny_dir):
  from ipjax.data.instructions import phrasing_corpus
  tok = hf_kv.load_processor(tiny_dir).tokenizer
  split = tok.backend_tokenizer.pre_tokenizer.pre_tokenize_str  # Qwen's regex: words, "-up", digits
  for line in phrasing_corpus()[::97]:  # every template, every category and colour among them
    assert len(tok(line).input_ids) == len(split(line)), line
  assert tok.convert_ids_to_tokens(tok(" red chair").input_ids) == ["Ġred", "Ġchair"]
  # The bytes keep ids 0-255, so any text still tokenises and round-trips.
  text = '{"text":"look at the zebra","point":[412.5,230]} é 中 🙂'
  ids = tok(text).input_ids
  assert tok.decode(ids) == text and tok("q").input_ids == [ord("q")]
  n = len(tok) - len(tiny.SPECIAL_TOKENS)
  want = {t: n + i for i, t in enumerate(tiny.SPECIAL_TOKENS)}
  assert {t: tok.convert_tokens_to_ids(t) for t in tiny.SPECIAL_TOKENS} == want
  ids = tok("<|vision_start|><|image_pad|><|vision_end|> chair<|im_end|>").input_ids
  assert ids == [want["<|vision_start|>"], want["<|image_pad|>"], want["<|vision_end|>"],
                 tok.convert_tokens_to_ids("Ġchair"), want["<|im_end|>"]]
  assert tok.eos_token == "<|im_end|>" and tok.pad_token == "<|endoftext|>"


def test_config_token_ids_follow_the_tokenizer(tiny_dir):
  vlm = hf_kv.load_vlm(tiny_dir, dtype="fp32")
  cfg = vlm.model.config
  tok = hf_kv.load_processor(tiny_dir).tokenizer
  ids = {t: tok.convert_tokens_to_ids(t) for t in ("<|image_pad|>", "<|vision_start|>", "<|vision_end|>",
                                                   "<|im_end|>")}
  assert ids["<|image_pad|>"] > 255  # not the bytes' ids, nor the real tokenizer's
  assert (cfg.image_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) == (
      ids["<|image_pad|>"], ids["<|vision_start|>"], ids["<|vision_end|>"])
  # header_len: "<|im_start|>user\n" is <|im_start|>, "u", "se", "r", "\n" in the tiny byte-level vocabulary.
  assert vlm.ids == hf_kv.SpecialIds(image_pad=ids["<|image_pad|>"], vision_start=ids["<|vision_start|>"],
                                     vision_end=ids["<|vision_end|>"], im_end=ids["<|im_end|>"], header_len=5)
  assert cfg.text_config.vocab_size >= len(tok)
  assert cfg.text_config.rope_parameters["mrope_section"] == [6, 5, 5]


def test_released_preprocessor_config_loads_without_torchvision(tiny_dir, tmp_path):
  # A real Qwen3-VL folder names the torchvision-backed fast processor; we load it with the PIL one.
  real = dict(tiny.QWEN3VL_IMAGE_PROCESSOR, image_processor_type="Qwen2VLImageProcessorFast",
              processor_class="Qwen3VLProcessor", do_convert_rgb=True)
  d = tmp_path / "realish"
  d.mkdir()
  for name in ("config.json", "tokenizer.json", "tokenizer_config.json"):
    (d / name).write_bytes(open(os.path.join(tiny_dir, name), "rb").read())
  (d / "preprocessor_config.json").write_text(json.dumps(real))
  proc = hf_kv.load_processor(str(d))
  assert proc.video_processor is None
  assert hf_kv.policy_for(proc) == VLMImagePolicy(256, 64, 32)
  frames = np.zeros((1, 392, 518, 3), np.uint8)
  out = proc(text=[hf_kv.build_prompt(proc, 1, "x")], images=list(frames), return_tensors="pt",
             size=hf_kv.policy_for(proc).processor_size())
  assert out["image_grid_thw"].tolist() == [[1, 24, 32]]


def test_missing_folder_and_files_are_clear_errors(tmp_path):
  with pytest.raises(hf_kv.VLMError, match="not a folder"):
    hf_kv.load_vlm(str(tmp_path / "nope"))
  with pytest.raises(hf_kv.VLMError, match="config.json is missing"):
    hf_kv.load_vlm(str(tmp_path))
  with pytest.raises(hf_kv.VLMError, match="--dtype"):
    hf_kv.load_vlm(str(tmp_path), dtype="fp16")


# ----------------------------------------------------------------------------------------- image policy

SIZES = [(392, 518), (518, 518), (968, 1296), (350, 518), (480, 640), (720, 1280), (64, 64), (224, 224),
         (1080, 1920), (100, 3000), (37, 3), (1, 150), (5000, 5000), (518, 392)]


@pytest.mark.parametrize("policy", [VLMImagePolicy(), VLMImagePolicy(16, 4), VLMImagePolicy(1024, 256),
                                    VLMImagePolicy(64, 64, factor=28)])
def test_policy_grid_is_qwen_smart_resize(policy):
  from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize
  for h, w in SIZES:
    hh, ww = smart_resize(h, w, factor=policy.factor, min_pixels=policy.min_pixels,
                          max_pixels=policy.max_pixels)
    assert policy.grid(h, w) == (hh // policy.factor, ww // policy.factor), (h, w)
    assert policy.resized_size(h, w) == (hh, ww)


def test_policy_budget_and_documented_examples():
  p = VLMImagePolicy()
  assert p.grid(392, 518) == (12, 16) and p.grid(518, 518) == (16, 16)
  assert p.grid(968, 1296) == (13, 18) and p.grid(350, 518) == (11, 16)
  rng = np.random.default_rng(0)
  for h, w in rng.integers(20, 4000, size=(200, 2)):
    if max(h, w) / min(h, w) > 50:
      continue
    assert p.min_tokens <= p.tokens(int(h), int(w)) <= p.max_tokens, (h, w)
  with pytest.raises(ValueError, match="aspect"):
    p.grid(10, 2500)
  with pytest.raises(ValueError, match="empty"):
    p.grid(0, 10)
  with pytest.raises(ValueError):
    VLMImagePolicy(max_tokens=4, min_tokens=8)


def test_processor_applies_the_policy(tiny_dir):
  proc = hf_kv.load_processor(tiny_dir)
  for policy in (VLMImagePolicy(), VLMImagePolicy(16, 4)):
    sizes = [(392, 518), (968, 1296), (64, 64), (518, 392)]
    frames = [np.zeros((h, w, 3), np.uint8) for h, w in sizes]
    out = proc(text=[hf_kv.build_prompt(proc, len(frames), "x")], images=frames, return_tensors="pt",
               size=policy.processor_size(), input_data_format="channels_last")
    got = (out["image_grid_thw"][:, 1:] // 2).tolist()
    assert got == [list(policy.grid(h, w)) for h, w in sizes]


def test_geometric_view_is_vggt_crop_mode():
  assert grids.geometric_view(968, 1296) == GeoView((392, 518), (28, 37), (0.0, 0.0, 1.0, 1.0))
  assert grids.geometric_view(480, 640).grid == (28, 37)
  assert grids.geometric_view(500, 741).size == (350, 518)  # the Middlebury motorcycle pair
  portrait = grids.geometric_view(1024, 768)  # resized to 686 x 518 (H x W), centre-cropped to 518
  assert portrait.size == (518, 518) and portrait.grid == (37, 37)
  np.testing.assert_allclose(portrait.crop, (84 / 686, 0.0, (84 + 518) / 686, 1.0))


def _pixel_space_positions(frame_hw, vlm_grid, geo: GeoView, crop_px=None):
  """Independent route: VLM token centre in stored-frame pixels -> geometric image pixels -> patch units."""
  H, W = frame_hw
  h, w = vlm_grid
  gh, gw = geo.size
  out = []
  for r in range(h):
    for c in range(w):
      y, x = (r + 0.5) * H / h, (c + 0.5) * W / w  # stored-frame pixels (the VLM image is a plain resize)
      if crop_px is None:  # VGGT: resize the whole frame to the uncropped geometric height, then crop
        full_h = round(H * (grids.GEO_WIDTH / W) / 14) * 14
        top = (full_h - gh) // 2
        gy, gx = y * full_h / H - top, x * gw / W
      else:
        y0, x0, y1, x1 = crop_px
        gy, gx = (y - y0) * gh / (y1 - y0), (x - x0) * gw / (x1 - x0)
      out.append((gy / 14 - 0.5, gx / 14 - 0.5))
  return np.array(out, np.float32)


@pytest.mark.parametrize("frame_hw", [(392, 518), (968, 1296), (1024, 768), (500, 741)])
def test_vlm_token_positions_match_pixel_geometry(frame_hw):
  policy = VLMImagePolicy()
  grid = policy.grid(*frame_hw)
  geo = grids.geometric_view(*frame_hw)
  t_max = grid[0] * grid[1] + 5
  pos, valid = grids.vlm_token_positions(np.array(grid), geo.grid, t_max, geo.crop)
  n = grid[0] * grid[1]
  assert pos.shape == (t_max, 2) and valid.tolist() == [True] * n + [False] * 5
  np.testing.assert_allclose(np.asarray(pos[:n]), _pixel_space_positions(frame_hw, grid, geo), atol=2e-5)
  np.testing.assert_array_equal(np.asarray(pos[n:]), 0)


def test_positions_with_a_train_time_crop_and_batched_traced_grids():
  import jax
  import jax.numpy as jnp
  frame_hw, geo_grid = (392, 518), (28, 37)
  crop_px = (40.0, 60.0, 352.0, 472.0)  # a crop-zoom of the geometric image, in stored-frame pixels
  crop = (crop_px[0] / 392, crop_px[1] / 518, crop_px[2] / 392, crop_px[3] / 518)
  geo = GeoView((392, 518), geo_grid, crop)
  token_grids = np.array([[12, 16], [12, 16], [0, 0]], np.int32)  # two frames and one padded frame
  fn = jax.jit(lambda g: grids.vlm_token_positions(g, geo_grid, 200, crop))
  pos, valid = fn(jnp.asarray(token_grids))
  assert pos.shape == (3, 200, 2) and valid.sum(-1).tolist() == [192, 192, 0]
  want = _pixel_space_positions(frame_hw, (12, 16), geo, crop_px)
  np.testing.assert_allclose(np.asarray(pos[1, :192]), want, atol=2e-5)
  assert not np.any(np.asarray(pos[2]))


def test_patch_and_text_positions():
  from ipjax.model import rope
  pp = np.asarray(grids.geo_patch_positions((3, 4)))
  assert pp.shape == (12, 2) and pp[5].tolist() == [1.0, 1.0] and pp[11].tolist() == [2.0, 3.0]
  # offset=1 is the geometric model's own patch convention (special tokens at 0).
  np.testing.assert_array_equal(grids.geo_patch_positions((3, 4), offset=1.0),
                                rope.patch_positions(3, 4, 0))
  a, _ = grids.vlm_token_positions(np.array([2, 3]), (3, 4), 6)
  b, _ = grids.vlm_token_positions(np.array([2, 3]), (3, 4), 6, offset=1.0)
  np.testing.assert_allclose(np.asarray(b) - np.asarray(a), 1.0)
  # A VLM token whose footprint is exactly a 2 x 2 block of patches sits at the block's centre.
  pos, _ = grids.vlm_token_positions(np.array([2, 2]), (4, 4), 4)
  np.testing.assert_allclose(np.asarray(pos), [[0.5, 0.5], [0.5, 2.5], [2.5, 0.5], [2.5, 2.5]])
  tp, tv = grids.text_positions(np.array([3, 0]), 5)
  assert np.asarray(tp).tolist() == [[0, 1, 2, 0, 0], [0, 0, 0, 0, 0]]
  assert np.asarray(tv).tolist() == [[True] * 3 + [False] * 2, [False] * 5]
