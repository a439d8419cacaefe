"""Post-training (configs/posttrain.py): the recipe's settings, the in-loop VLM's KV against the precompute
job's, and the smoke run from a pre-training checkpoint (resume, what moves, exports)."""

import dataclasses
import json
import os

import jax
import ml_dtypes
import numpy as np
import pytest
import torch

from configs import posttrain, pretrain
from ipjax import optim
from ipjax import train as T
from ipjax import builtin_data
from ipjax.data.pipeline import make_loader
from tests.test_train import ROOT, apply_updates, losses_by_step, smoke_config

torch.set_num_threads(1)
SMOKE_DATA = os.path.join(ROOT, "data", "synthetic_smoke")
TINY_VLM = os.path.join(ROOT, "data", "tiny_vlm")


def post_config(pretrain_dir: str, **updates):
  c = posttrain.get_config("smoke")
  c.synthetic.dir = SMOKE_DATA
  c.vlm.path = TINY_VLM
  c.data.sources = [dict(path=SMOKE_DATA, weight=1.0)]
  c.init.pretrain_checkpoint = os.path.join(pretrain_dir, "model")
  c.eval_data.batches = 0
  c.log.mfu = False
  return apply_updates(c, updates)


@pytest.mark.parametrize("variant", ["", "tiny", "smoke"])
def test_config_is_the_papers_post_training_recipe(variant):
  c, pre = posttrain.get_config(variant), pretrain.get_config(variant)
  assert c.loss.mask == 0.0 and c.loss.heatmap == 0.0
  for term in ("camera", "depth", "point", "visibility", "coord"):  # every other term as in pre-training
    assert c.loss[term] == pre.loss[term] > 0
  assert c.vlm.in_loop and not c.data.load_kv and c.init.pretrain_checkpoint
  assert c.vlm.lora.rank > 0 and tuple(c.vlm.lora.targets) == ("q_proj", "k_proj", "v_proj", "o_proj")
  # The checkpoint must fit: the same model, image sizes, fused VLM layers and image policy.
  assert c.model.to_dict() == pre.model.to_dict()
  for key in ("image_width", "max_frames", "max_image_tokens", "max_text_tokens"):
    assert c.data[key] == pre.data[key]
  vlm = lambda cfg: (cfg.vlm.layers, cfg.vlm.max_tokens, cfg.vlm.min_tokens)
  assert vlm(c) == vlm(pre)
  rules = [tuple(r) for r in c.optim.trainable]
  label = lambda path: optim.label_of(path, rules)
  for proj in c.vlm.lora.targets:
    assert label(f"vlm.language_model.layers.self_attn.{proj}.lora_a") != optim.FROZEN
    assert label(f"vlm.language_model.layers.self_attn.{proj}.kernel") == optim.FROZEN
  for frozen in ("vlm.visual.blocks.attn.qkv.kernel", "vlm.language_model.embed_tokens.embedding",
                 "vlm.language_model.layers.mlp.gate_proj.kernel"):
    assert label(frozen) == optim.FROZEN
  for geometric in ("aggregator.frame_blocks.attn.qkv.kernel", "fusion.q_proj.kernel",
                    "camera_head.trunk.mlp.fc1.kernel"):
    assert label(geometric) != optim.FROZEN
  if variant == "":
    assert c.schedule.epochs == 3.0 and c.schedule.steps == 0


def test_in_loop_kv_equals_the_precomputed_kv():
  """The same samples through the loader twice: with stored KV (ipjax.precompute, bf16) and with the VLM's
  inputs run through the jitted Flax VLM. Masks and grids are equal, values agree with the stored bf16
  bits to one bf16 step, and with the precompute job's own float32 extraction to 1e-5."""
  from ipjax.vlm import hf_checkpoint as wq
  from ipjax.model.init import from_params
  from ipjax.vlm import hf_kv, inloop, qwen3vl as q
  from ipjax.data import records

  builtin_data.ensure_builtin_data(smoke_config())  # the smoke data, the tiny VLM and its stored KV
  c = pretrain.get_config("smoke")
  common = dict(sources=[dict(path=SMOKE_DATA, weight=1.0, kv=SMOKE_DATA + "_kv")], batch_size=3,
                max_frames=6, image_width=c.data.image_width, num_workers=0,
                max_image_tokens=c.data.max_image_tokens, max_text_tokens=c.data.max_text_tokens,
                augment=False, shuffle=False, repeat=False)
  with make_loader({**common, "load_kv": True}, "val") as loader:
    stored = next(loader)
  vlm_inputs = inloop.LoaderInputs(TINY_VLM, max_tokens=c.vlm.max_tokens, min_tokens=c.vlm.min_tokens)
  vlm_data = {**common, "sample_inputs": vlm_inputs}
  with make_loader(vlm_data, "val") as loader:
    batch = next(loader)
  np.testing.assert_array_equal(batch["images"], stored["images"])
  assert len(set(batch["num_observed"].tolist())) > 1  # padded frames inside the batch

  base, _, cfg = wq.import_hf(TINY_VLM)
  vlm = from_params(lambda r: q.Qwen3VL(cfg, kv_layers=tuple(c.vlm.layers), rngs=r), base)
  run_vlm = jax.jit(inloop.vlm_kv)
  kv = run_vlm(vlm, {k: v for k, v in batch.items() if k.startswith("vlm_")})
  kv = {k: np.asarray(v) for k, v in kv.items()}
  for key in ("kv_image_mask", "kv_image_grid", "kv_text_mask"):
    np.testing.assert_array_equal(kv[key], stored[key])
  for key in ("kv_image_k", "kv_image_v", "kv_text_k", "kv_text_v"):
    got, want = kv[key], stored[key].astype(np.float32)
    assert got.shape == want.shape and got.dtype == np.float32
    # One bf16 rounding apart at most: |got - want| <= one bf16 step of |want| (2^-7 relative, 8 bits),
    # plus float32 noise (1e-5 of the largest value) where the values are near zero.
    bound = np.abs(want) * 2.0 ** -7 + 1e-5 * np.abs(want).max()
    np.testing.assert_array_less(np.abs(got - want), bound)
    assert np.mean(got.astype(ml_dtypes.bfloat16) == stored[key]) > 0.99  # mostly the very same bits

  ref_vlm = hf_kv.load_vlm(TINY_VLM, dtype="fp32", max_tokens=c.vlm.max_tokens, min_tokens=c.vlm.min_tokens)
  split = records.open_split(SMOKE_DATA, "val")
  rel = lambda a, b: float(np.linalg.norm(a - b) / np.linalg.norm(b))
  for r in range(len(batch["index"])):
    sample = split.get(int(batch["index"][r]))
    ref = hf_kv.extract_kv(ref_vlm, [(sample.observed_images(), sample.instruction_json())],
                           tuple(c.vlm.layers), storage_bf16=False)[0]
    n, ti, tt = sample.num_observed, ref.image_k.shape[2], ref.text_k.shape[1]
    for name in ("image_k", "image_v"):
      assert rel(kv["kv_" + name][r, :, :n, :ti], getattr(ref, name)) <= 1e-5
    for name in ("text_k", "text_v"):
      assert rel(kv["kv_" + name][r, :, :tt], getattr(ref, name)) <= 1e-5

  # The instruction-first prompt (vlm.prompt_order): in the loop as in the precompute job, and the frames'
  # KV now depends on the words while the instruction's no longer depends on the frames.
  first = dataclasses.replace(vlm_inputs, prompt_order="instruction_first")
  with make_loader({**vlm_data, "sample_inputs": first}, "val") as loader:
    first = next(loader)
  kv_first = {k: np.asarray(v) for k, v in run_vlm(vlm, {k: v for k, v in first.items()
                                                           if k.startswith("vlm_")}).items()}
  for r in range(len(first["index"])):
    sample = split.get(int(first["index"][r]))
    ref = hf_kv.extract_kv(ref_vlm, [(sample.observed_images(), sample.instruction_json())],
                           tuple(c.vlm.layers), storage_bf16=False, order="instruction_first")[0]
    n, ti, tt = sample.num_observed, ref.image_k.shape[2], ref.text_k.shape[1]
    for name in ("image_k", "image_v"):
      assert rel(kv_first["kv_" + name][r, :, :n, :ti], getattr(ref, name)) <= 1e-5
      assert rel(kv_first["kv_" + name][r, 1:, :n, :ti], kv["kv_" + name][r, 1:, :n, :ti]) > 1e-2
    for name in ("text_k", "text_v"):
      assert rel(kv_first["kv_" + name][r, :, :tt], getattr(ref, name)) <= 1e-5


@pytest.fixture(scope="module")
def pretrained(smoke_pretrain_run):
  """A pre-training smoke run's work dir (its exported model/ is the post-training start; tests/conftest.py:
  the same run is tests/test_train.py's uninterrupted reference)."""
  return smoke_pretrain_run


@pytest.mark.slow
def test_smoke_posttrain_from_pretrain_checkpoint_resumes_bit_identically_and_exports(pretrained, tmp_path,
                                                                                     capsys):
  straight = str(tmp_path / "straight")
  T.train(post_config(pretrained), straight)
  assert "initialised from pre-training checkpoint" in capsys.readouterr().out
  resumed = str(tmp_path / "resumed")
  T.train(post_config(pretrained, **{"debug.sigterm_at_step": 1}), resumed)  # preempted: saves step 2
  with pytest.raises(RuntimeError, match="debug crash"):
    T.train(post_config(pretrained, **{"debug.crash_at_step": 4}), resumed)  # killed: step 3 remains
  capsys.readouterr()
  T.train(post_config(pretrained), resumed)
  assert "resumed from step 3" in capsys.readouterr().out
  want, got = losses_by_step(straight), losses_by_step(resumed)
  assert sorted(got) == sorted(want) == list(range(1, 7))
  assert got == want  # bit-identical, LoRA dropout included

  # Exports: the geometric model loads for inference; the VLM's adapters are saved, and the merged HF
  # folder gives (in transformers) the KV the post-trained in-loop VLM computes.
  from ipjax.checkpoint import load_params
  from ipjax.inference import load_model
  from ipjax.model.init import from_params
  from ipjax.vlm import hf_kv, inloop, qwen3vl as q
  from ipjax.vlm.lora import LoRAConfig
  load_model(os.path.join(straight, "model"))
  lora = json.load(open(os.path.join(straight, "vlm", "lora.json")))
  params = load_params(os.path.join(straight, "vlm"))
  assert any(p[-1] == "lora_b" and np.abs(v).max() > 0 for p, v in params.items())  # adapters trained
  c = post_config(pretrained)
  cfg = q.Qwen3VLConfig.from_pretrained(os.path.join(straight, "vlm", "hf_config.json"))
  lora_cfg = LoRAConfig(rank=lora["rank"], alpha=lora["alpha"], dropout=0.0, targets=tuple(lora["targets"]))
  model = from_params(lambda r: q.Qwen3VL(cfg, kv_layers=tuple(c.vlm.layers), lora=lora_cfg, rngs=r), params)
  data = {**T.data_config(c), "augment": False, "shuffle": False, "repeat": False, "batch_size": 1,
          "max_frames": 6}  # every observed frame, as the precompute job gives them to the VLM
  with make_loader(data, "val") as loader:
    batch = next(loader)
  kv = jax.jit(inloop.vlm_kv)(model, {k: v for k, v in batch.items() if k.startswith("vlm_")})
  from ipjax.data import records
  sample = records.open_split(SMOKE_DATA, "val").get(int(batch["index"][0]))
  merged = hf_kv.load_vlm(os.path.join(straight, "vlm_hf"), dtype="fp32", max_tokens=c.vlm.max_tokens,
                          min_tokens=c.vlm.min_tokens)
  ref = hf_kv.extract_kv(merged, [(sample.observed_images(), sample.instruction_json())], tuple(c.vlm.layers),
                         storage_bf16=False)[0]
  n, ti = sample.num_observed, ref.image_k.shape[2]
  got = np.asarray(kv["kv_image_k"][0, :, :n, :ti])
  assert np.linalg.norm(got - ref.image_k) / np.linalg.norm(ref.image_k) <= 1e-5


@pytest.mark.slow
def test_only_adapters_and_geometric_params_move_base_vlm_has_no_optimizer_state(pretrained, tmp_path):
  from ipjax.vlm import hf_checkpoint as wq
  config = post_config(pretrained)
  run = T.build(config, str(tmp_path))
  vlm_train = [k for k in run.state["params"] if k.startswith("vlm.")]
  assert vlm_train and all(k.endswith((".lora_a", ".lora_b")) for k in vlm_train)
  assert len(vlm_train) == 2 * len(config.vlm.lora.targets)
  assert run.frozen and all(k.startswith("vlm.") and "lora_" not in k for k in run.frozen)
  # The base VLM is exactly the HF folder's weights, and the optimizer holds nothing for it.
  hf = {"vlm." + ".".join(k): v for k, v in wq.import_hf(TINY_VLM)[0].items()}
  assert set(hf) == set(run.frozen)
  for k, v in hf.items():
    np.testing.assert_array_equal(np.asarray(run.frozen[k]), v)
  opt_paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(run.state["opt"])]
  assert not any("vlm." in p and "lora_" not in p for p in opt_paths)
  opt_size = sum(x.size for x in jax.tree.leaves(run.state["opt"]))
  train_size = sum(x.size for x in run.state["params"].values())
  assert train_size * 2 <= opt_size <= train_size * 2 + 64  # Adam moments of the trainable set (+ counts)
  # The same base weights from an Orbax directory of `python -m convert.qwen3vl` (vlm.checkpoint).
  from ipjax.checkpoint import save_params
  save_params(str(tmp_path / "vlm_flax"), wq.import_hf(TINY_VLM)[0])
  other = T.build(post_config(pretrained, **{"vlm.checkpoint": str(tmp_path / "vlm_flax")}), str(tmp_path))
  assert set(other.frozen) == set(run.frozen)
  for k, v in hf.items():
    np.testing.assert_array_equal(np.asarray(other.frozen[k]), v)
  del other
  # Step 0 of the geometric model is the pre-training checkpoint's.
  from ipjax.checkpoint import load_params
  saved = load_params(os.path.join(pretrained, "model"))
  for k in ("fusion.q_proj.kernel", "camera_head.pose_branch.fc2.bias"):
    np.testing.assert_array_equal(np.asarray(run.state["params"][k]), saved[tuple(k.split("."))])

  start = {k: np.asarray(v) for k, v in run.state["params"].items()}
  state = run.state
  with make_loader(T.data_config(config), "train", seed=0) as loader:
    for _ in range(2):
      state, metrics = run.train_step(state, run.frozen, T.device_batch(run, next(loader)))
  assert float(metrics["finite"]) == 1.0
  # Weight 0: the mask loss is not even computed, the heatmap term is logged but left out of the total.
  assert "mask" not in metrics and "heatmap" in metrics
  terms = [t for t in ("camera", "depth", "point", "visibility", "coord") if t in metrics]
  assert len(terms) == 5
  np.testing.assert_allclose(float(metrics["total"]), sum(config.loss[t] * float(metrics[t]) for t in terms),
                             rtol=1e-5)
  for k, v in hf.items():
    np.testing.assert_array_equal(np.asarray(run.frozen[k]), v)
  moved = {k for k, v in state["params"].items() if not np.array_equal(np.asarray(v), start[k])}
  for proj in config.vlm.lora.targets:
    assert f"vlm.language_model.layers.self_attn.{proj}.lora_b" in moved
  assert {"fusion.q_proj.kernel", "aggregator.frame_blocks.attn.qkv.kernel"} <= moved


def test_sharding_rules_cover_the_vlm_and_its_adapters():
  """Under fsdp x tensor = 2 x 2 the VLM's matrices split their width over fsdp and their heads / hidden units
  over tensor like the geometric model's; adapters split along their projection's dims, never the rank."""
  import types

  from ipjax import sharding
  from ipjax.model.init import abstract
  from ipjax.params import ModuleDef
  from ipjax.vlm import qwen3vl as q
  from ipjax.vlm.lora import LoRAConfig
  cfg = q.Qwen3VLConfig.from_pretrained(TINY_VLM)
  factory = lambda r: q.Qwen3VL(cfg, kv_layers=(8, 35), lora=LoRAConfig(rank=4), rngs=r)
  shapes = ModuleDef(abstract(factory)).shapes()
  mesh = types.SimpleNamespace(shape={"data": 1, "fsdp": 2, "tensor": 2})
  spec = {k: tuple(sharding.param_spec("vlm." + k, v.shape, mesh)) for k, v in shapes.items()}
  attn = "language_model.layers.self_attn."
  assert spec[attn + "q_proj.kernel"] == (None, "fsdp", "tensor")
  assert spec[attn + "q_proj.lora_a"] == (None, "fsdp", None)
  assert spec[attn + "k_proj.lora_b"] == (None, None, "tensor")
  assert spec[attn + "o_proj.lora_a"] == (None, "tensor", None)
  assert spec[attn + "o_proj.lora_b"] == (None, None, "fsdp")
  assert spec["language_model.layers.mlp.down_proj.kernel"] == (None, "tensor", "fsdp")
  assert spec["visual.blocks.attn.qkv.kernel"] == (None, "fsdp", "tensor")
  assert spec["visual.blocks.mlp.linear_fc1.kernel"] == (None, "fsdp", "tensor")
  assert spec["visual.blocks.mlp.linear_fc2.kernel"] == (None, "tensor", "fsdp")
  assert spec["language_model.embed_tokens.embedding"] == ("tensor", "fsdp")
