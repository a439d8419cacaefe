"""The Qwen3-VL converter: bit-exact round trips (f32 single file; bf16 sharded, untied), strictness, the
CLI, and the real 4B key table at full size (shapes only)."""

import json
import os

import numpy as np
import pytest
import torch
from safetensors import safe_open
from transformers import Qwen3VLForConditionalGeneration

from convert import qwen3vl as cq
from ipjax.vlm import hf_checkpoint as wq
from ipjax.weights.mapping import ConversionError, iter_flax_to_torch
from ipjax.checkpoint import load_params
from ipjax.vlm import tiny
from ipjax.vlm.qwen3vl import Qwen3VLConfig
from tests.qwen3vl_helpers import write_perturbed_tiny

torch.set_num_threads(1)


def tensors(folder: str) -> dict[str, np.ndarray]:
  """Every tensor of an HF folder as raw numpy (bf16 stays bf16)."""
  f = wq.HFFolder(folder)
  return {k: f[k] for k in f.shapes}


def assert_same_tensors(a: dict, b: dict):
  assert sorted(a) == sorted(b)
  for k in a:
    assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
    assert a[k].tobytes() == b[k].tobytes(), k


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
  return write_perturbed_tiny(str(tmp_path_factory.mktemp("tiny_f32")), seed=2)


def test_cli_round_trip_is_bit_identical_and_loads_in_transformers(tiny_dir, tmp_path, capsys):
  ck, back = tmp_path / "ck", tmp_path / "hf"
  assert cq.main([tiny_dir, str(ck)]) == 0
  report = json.loads((ck / "conversion_report.json").read_text())
  assert report["used"] == 473 and report["skipped"] == 0 and report["source_dtypes"] == ["float32"]
  params = load_params(str(ck))
  assert all(v.dtype == np.float32 for v in params.values())
  assert params[("language_model", "layers", "self_attn", "q_proj", "kernel")].shape == (36, 64, 128)
  assert params[("visual", "patch_embed", "proj", "kernel")].shape == (2, 16, 16, 3, 32)
  assert cq.main([str(ck), str(back), "--to-hf", "--base", tiny_dir]) == 0
  assert_same_tensors(tensors(tiny_dir), tensors(str(back)))
  for name in ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json"):
    assert (back / name).read_bytes() == open(os.path.join(tiny_dir, name), "rb").read(), name
  # transformers loads the export strictly (no missing/unexpected keys) and gets the same weights.
  model, info = Qwen3VLForConditionalGeneration.from_pretrained(str(back), output_loading_info=True)
  assert not info["missing_keys"] and not info["unexpected_keys"] and not info["mismatched_keys"]
  ref = tensors(tiny_dir)
  for k, v in model.state_dict().items():
    if k in ref:
      assert np.array_equal(v.numpy(), ref[k]), k
  # Without --base the checkpoint's own hf_config.json is enough for the weights and config.
  assert cq.main([str(ck), str(tmp_path / "hf2"), "--to-hf"]) == 0
  assert_same_tensors(tensors(tiny_dir), tensors(str(tmp_path / "hf2")))


def test_bf16_sharded_untied_round_trip(tmp_path):
  src = write_perturbed_tiny(str(tmp_path / "src"), seed=4, dtype=torch.bfloat16, untied=True,
                             max_shard_size="2MB")
  assert os.path.isfile(os.path.join(src, wq.INDEX))
  params, report, cfg = wq.import_hf(src)
  assert report["skipped"] == 1 and report["source_dtypes"] == ["bfloat16"]  # lm_head.weight
  assert not cfg.tie_word_embeddings
  with open(os.path.join(src, "config.json")) as f:
    config_dict = json.load(f)
  out = str(tmp_path / "out")
  info = wq.export_hf(params, config_dict, out, base=src, max_shard_bytes=2 * 2 ** 20)
  assert info["dtype"] == "bfloat16" and info["shards"] > 1
  index = json.load(open(os.path.join(out, wq.INDEX)))
  assert "lm_head.weight" in index["weight_map"]
  assert_same_tensors(tensors(src), tensors(out))
  for name in set(index["weight_map"].values()):
    with safe_open(os.path.join(out, name), "np") as f:
      assert f.metadata() == {"format": "pt"}


def test_mismatch_lists_missing_unexpected_and_misshaped(tiny_dir, tmp_path):
  folder = wq.HFFolder(tiny_dir)
  del folder.shapes["model.language_model.layers.7.self_attn.k_norm.weight"]
  folder.shapes["model.visual.blocks.9.norm1.weight"] = (32,)
  folder.shapes["model.visual.merger.linear_fc2.weight"] = (64, 64)
  with pytest.raises(ConversionError) as err:
    wq.import_hf(folder)
  msg = str(err.value)
  assert "1 missing key(s)" in msg and "model.language_model.layers.7.self_attn.k_norm.weight" in msg
  assert "1 unexpected key(s)" in msg and "model.visual.blocks.9.norm1.weight" in msg
  assert "model.visual.merger.linear_fc2.weight: checkpoint (64, 64) vs model (64, 128)" in msg


def test_cli_errors_are_one_line(tiny_dir, tmp_path, capsys):
  assert cq.main([str(tmp_path / "nope"), str(tmp_path / "o")]) == 1
  err = capsys.readouterr().err.strip()
  assert err.startswith("convert.qwen3vl: error: not a folder") and "\n" not in err
  ck = tmp_path / "ck"
  assert cq.main([tiny_dir, str(ck)]) == 0
  capsys.readouterr()
  assert cq.main([tiny_dir, str(ck)]) == 1  # never overwrites
  assert "output exists" in capsys.readouterr().err
  # A LoRA checkpoint without --lora-alpha cannot be merged.
  params = load_params(str(ck))
  key = ("language_model", "layers", "self_attn", "q_proj")
  params[key + ("lora_a",)] = np.zeros((36, 64, 4), np.float32)
  params[key + ("lora_b",)] = np.zeros((36, 4, 128), np.float32)
  from ipjax.checkpoint import save_params
  save_params(str(tmp_path / "lora_ck"), params)
  (tmp_path / "lora_ck" / "hf_config.json").write_text((ck / "hf_config.json").read_text())
  assert cq.main([str(tmp_path / "lora_ck"), str(tmp_path / "x"), "--to-hf"]) == 1
  err = capsys.readouterr().err.strip()
  assert "--lora-alpha" in err and "\n" not in err


def test_full_size_4b_key_table_equals_transformers(tmp_path):
  """The real Qwen3-VL-4B architecture: our key table (from `nnx.eval_shape`, no memory) versus the
  state_dict of transformers' model built on the meta device."""
  hf_cfg = tiny.qwen3vl_4b_config()
  cfg = Qwen3VLConfig.from_hf(hf_cfg.to_dict())
  maps, _ = wq.key_maps(cfg)
  ours = {m.torch_key: m.torch_shape for m in maps}
  assert len(maps) == len(ours)  # each key once
  with torch.device("meta"):
    model = Qwen3VLForConditionalGeneration(hf_cfg)
  theirs = {k: tuple(v.shape) for k, v in model.state_dict().items() if not k.startswith("lm_head.")}
  assert ours == theirs
  assert len(ours) == 713
  assert sum(int(np.prod(s)) for s in ours.values()) == 4_437_815_808
  assert ours["model.language_model.layers.35.self_attn.k_proj.weight"] == (1024, 2560)
  assert ours["model.visual.patch_embed.proj.weight"] == (1024, 3, 2, 16, 16)
  assert ours["model.visual.deepstack_merger_list.2.linear_fc2.weight"] == (2560, 4096)


def test_bf16_source_stays_bf16_and_round_trips_through_the_cli(tmp_path):
  """The CLI keeps a bf16 checkpoint bf16 (each leaf built once in its final dtype), equal to the float32
  import; it restores into float32 targets exactly; the streamed export gives back the source's tensors."""
  import jax

  from ipjax.checkpoint import ParamReader
  src = write_perturbed_tiny(str(tmp_path / "src"), seed=5, dtype=torch.bfloat16, max_shard_size="2MB")
  ck = tmp_path / "ck"
  assert cq.main([src, str(ck)]) == 0
  stored = load_params(str(ck))
  as_f32, _, _ = wq.import_hf(src)
  assert sorted(stored) == sorted(as_f32)
  for k, v in stored.items():
    assert v.dtype == wq.DTYPES["bfloat16"] and np.array_equal(v.astype(np.float32), as_f32[k]), k
  abstract = {k: jax.ShapeDtypeStruct(v.shape, np.float32) for k, v in as_f32.items()}
  restored = load_params(str(ck), abstract)  # how post-training restores `vlm.checkpoint`
  for k, v in restored.items():
    assert v.dtype == np.float32 and np.array_equal(np.asarray(v), as_f32[k]), k
  reader = ParamReader(str(ck), batch_bytes=2 ** 20)
  assert reader.shapes == {k: v.shape for k, v in stored.items()}
  assert all(np.array_equal(reader[k], stored[k]) for k in reversed(reader.order))  # any order reads right
  assert cq.main([str(ck), str(tmp_path / "hf"), "--to-hf", "--max-shard-gb", "0.002"]) == 0
  assert_same_tensors(tensors(src), tensors(str(tmp_path / "hf")))


def test_cli_exports_a_lora_checkpoint_merged_leaf_by_leaf(tiny_dir, tmp_path):
  """--to-hf merges adapters as it streams the checkpoint: equal to merging the whole dict at once."""
  from ipjax.checkpoint import save_params
  from ipjax.vlm.lora import merge_lora
  params, _, _ = wq.import_hf(tiny_dir)
  rng = np.random.default_rng(0)
  for name in ("q_proj", "v_proj"):
    key = ("language_model", "layers", "self_attn", name)
    n_in, n_out = params[key + ("kernel",)].shape[1:]
    params[key + ("lora_a",)] = rng.normal(size=(36, n_in, 4)).astype(np.float32)
    params[key + ("lora_b",)] = rng.normal(size=(36, 4, n_out)).astype(np.float32)
  save_params(str(tmp_path / "lora"), params)
  (tmp_path / "lora" / "hf_config.json").write_text(open(os.path.join(tiny_dir, "config.json")).read())
  assert cq.main([str(tmp_path / "lora"), str(tmp_path / "hf"), "--to-hf", "--lora-alpha", "8"]) == 0
  expected = dict(iter_flax_to_torch(wq.key_maps(Qwen3VLConfig.from_hf(
      json.load(open(os.path.join(tiny_dir, "config.json")))))[0], merge_lora(params, 8 / 4)))
  got = tensors(str(tmp_path / "hf"))
  assert sorted(got) == sorted(expected)
  for k, v in got.items():
    assert v.tobytes() == expected[k].astype(v.dtype).tobytes(), k
  assert not np.array_equal(got["model.language_model.layers.3.self_attn.q_proj.weight"],
                            tensors(tiny_dir)["model.language_model.layers.3.self_attn.q_proj.weight"])
