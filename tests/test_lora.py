"""LoRA on the Flax Qwen3-VL: a zero B changes nothing, training moves only what the labels make trainable
(no gradients or optimizer state for base weights), and the merged export reproduces the LoRA model in
transformers. Also the generic label helpers of ipjax.optim."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import torch
from flax import nnx

from ipjax.vlm import hf_checkpoint as wq
from ipjax import optim
from ipjax.model.init import from_params
from ipjax.vlm import hf_kv, qwen3vl as q, qwen3vl_inputs as qi
from ipjax.vlm.lora import LORA_RULES, LoRAConfig, LoRALinear, merge_lora, with_base_params
from tests.qwen3vl_helpers import (INSTRUCTION, LAYERS, frames, hf_reference, process, rel,
                                    write_perturbed_tiny)

torch.set_num_threads(1)

LORA = LoRAConfig(rank=4, alpha=8.0, dropout=0.0)
RULES = ((r"\.lora_[ab]$", "lora"), (r"^head\.", "head"), (r".*", "frozen"))


class WithHead(nnx.Module):
  """The VLM plus a small trainable head, standing in for the geometric model that reads the KV."""

  def __init__(self, vlm: q.Qwen3VL, rngs: nnx.Rngs):
    self.vlm = vlm
    self.head = nnx.Linear(vlm.cfg.text.head_dim, 1, rngs=rngs)

  def __call__(self, batch, dropout_key=None):
    out = self.vlm(batch, dropout_key=dropout_key)
    feats = jnp.concatenate([out["k"], out["v"]], axis=2)  # [L, B, 2S, kv, hd]
    return jnp.mean((self.head(feats)[..., 0] - 0.5) ** 2)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
  path = write_perturbed_tiny(str(tmp_path_factory.mktemp("lora_tiny")), seed=3)
  vlm = hf_kv.load_vlm(path, dtype="fp32")
  base, _, cfg = wq.import_hf(path)
  inputs = process(vlm, [frames(1, 1, 96, 128)[0], frames(2, 1, 128, 96)[0]], [INSTRUCTION], [2])
  batch = qi.prepare_batch(inputs, cfg)
  fwd = jax.jit(lambda m, b: m(b))
  return dict(path=path, vlm=vlm, base=base, cfg=cfg, inputs=inputs, batch=batch, fwd=fwd)


def lora_model(setup, lora=LORA, seed=0) -> q.Qwen3VL:
  factory = lambda r: q.Qwen3VL(setup["cfg"], kv_layers=LAYERS, lora=lora, rngs=r)
  return with_base_params(factory, setup["base"], seed)


def test_zero_b_leaves_outputs_unchanged(setup):
  base = from_params(lambda r: q.Qwen3VL(setup["cfg"], kv_layers=LAYERS, rngs=r), setup["base"])
  model = lora_model(setup)
  attn = model.language_model.layers.self_attn
  for name in LORA.targets:
    proj = getattr(attn, name)
    assert isinstance(proj, LoRALinear)
    assert proj.lora_a[...].shape[0] == 36 and float(jnp.abs(proj.lora_a[...]).max()) > 0  # A random
    assert not np.asarray(proj.lora_b[...]).any()  # B zero
  a, b = setup["fwd"](base, setup["batch"]), setup["fwd"](model, setup["batch"])
  np.testing.assert_array_equal(np.asarray(a["k"]), np.asarray(b["k"]))
  np.testing.assert_array_equal(np.asarray(a["v"]), np.asarray(b["v"]))


@pytest.mark.slow  # ~15 s of it is XLA compiling the training step
def test_training_moves_only_trainable_params_and_merged_export_matches_transformers(setup, tmp_path):
  model = WithHead(lora_model(setup, seed=1), nnx.Rngs(5))
  before = {tuple(map(str, p)): np.asarray(v[...]) for p, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  graphdef, train, frozen = nnx.split(model, optim.trainable_filter(RULES), ...)
  train_paths = {optim.path_string(p) for p, _ in jax.tree_util.tree_flatten_with_path(train)[0]}
  assert train_paths and all(p.endswith(("lora_a", "lora_b")) or p.startswith("head.") for p in train_paths)
  assert len([p for p in train_paths if "lora" in p]) == 2 * len(LORA.targets)

  tx = optim.make_optimizer(RULES, {"lora": optax.adam(2e-3), "head": optax.adam(2e-3)})
  # The optimizer state on the full parameter tree holds nothing for frozen weights ...
  full_state = tx.init(nnx.state(model, nnx.Param))
  state_size = lambda s: sum(int(np.size(x)) for x in jax.tree.leaves(s) if np.ndim(x) > 0)
  train_size = sum(int(np.size(x)) for x in jax.tree.leaves(train))
  frozen_size = sum(int(np.size(x)) for x in jax.tree.leaves(frozen))
  assert state_size(full_state) == 2 * train_size  # Adam's mu and nu for the trainable leaves only
  assert frozen_size > 20 * train_size
  # ... and neither does the state on the trainable subset, which is what the step differentiates.
  opt_state = tx.init(train)
  assert state_size(opt_state) == 2 * train_size

  @jax.jit
  def step(train, opt_state, frozen, batch):
    def loss_fn(t):
      return nnx.merge(graphdef, t, frozen)(batch)

    loss, grads = jax.value_and_grad(loss_fn)(train)
    updates, opt_state = tx.update(grads, opt_state, train)
    return optax.apply_updates(train, updates), opt_state, loss, grads

  losses = []
  for _ in range(3):
    train, opt_state, loss, grads = step(train, opt_state, frozen, setup["batch"])
    losses.append(float(loss))
  assert jax.tree.structure(grads) == jax.tree.structure(train)  # gradients for the trainable subset only
  assert losses[-1] < losses[0]
  trained = nnx.merge(graphdef, train, frozen)
  after = {tuple(map(str, p)): np.asarray(v[...])
           for p, v in nnx.to_flat_state(nnx.state(trained, nnx.Param))}
  moved = {".".join(p) for p in before if not np.array_equal(before[p], after[p])}
  assert moved == train_paths  # every trainable leaf moved, nothing else did (bit for bit)

  # Merged export -> transformers reproduces the LoRA model's KV.
  vlm_params = {p[1:]: v for p, v in after.items() if p[0] == "vlm"}
  out_dir = str(tmp_path / "merged")
  with open(f"{setup['path']}/config.json") as f:
    wq.export_hf(vlm_params, json.load(f), out_dir, base=setup["path"], lora_alpha=LORA.alpha)
  lora_kv = setup["fwd"](trained.vlm, setup["batch"])
  merged_vlm = hf_kv.load_vlm(out_dir, dtype="fp32")
  hk, hv, _ = hf_reference(merged_vlm, setup["inputs"])
  base_k, _, _ = hf_reference(setup["vlm"], setup["inputs"])
  assert rel(hk, base_k) > 1e-3  # the adapters changed the KV noticeably ...
  assert rel(lora_kv["k"], hk) <= 1e-5 and rel(lora_kv["v"], hv) <= 1e-5  # ... and the export carries that
  # Merging by hand gives the same kernels as the export path.
  merged = merge_lora(vlm_params, LORA)
  assert not any(str(p[-1]).startswith("lora") for p in merged)
  qk = ("language_model", "layers", "self_attn", "q_proj")
  a, b = vlm_params[qk + ("lora_a",)], vlm_params[qk + ("lora_b",)]
  want = vlm_params[qk + ("kernel",)] + LORA.scale * a @ b
  np.testing.assert_allclose(merged[qk + ("kernel",)], want, rtol=1e-6, atol=1e-7)


def test_dropout_needs_a_key_and_is_deterministic_given_one():
  lin = LoRALinear(8, 6, LoRAConfig(rank=2, alpha=4.0, dropout=0.5), use_bias=True, rngs=nnx.Rngs(0))
  lin.lora_b[...] = jnp.ones((2, 6))
  x = jnp.asarray(np.random.default_rng(0).normal(size=(3, 8)), jnp.float32)
  k = jax.random.key(1)
  plain = lin(x)
  want = x @ lin.kernel[...] + lin.bias[...] + 2.0 * (x @ lin.lora_a[...]) @ lin.lora_b[...]
  np.testing.assert_allclose(plain, want, rtol=1e-6)
  assert not np.allclose(lin(x, k), plain)
  np.testing.assert_array_equal(lin(x, k), lin(x, k))


def test_lora_config_and_labels():
  assert LoRAConfig.from_mapping({"rank": 8, "alpha": 16, "targets": ["q_proj", "v_proj"]}) == \
    LoRAConfig(rank=8, alpha=16.0, targets=("q_proj", "v_proj"))
  assert LoRAConfig.from_mapping({"rank": 0}) is None and LoRAConfig.from_mapping(None) is None
  for bad in ({"rank": -1}, {"targets": ["gate_proj"]}, {"dropout": 1.0}, {"ranks": 3}):
    with pytest.raises(ValueError):
      LoRAConfig.from_mapping(bad)
  params = {"vlm": {"layers": {"q_proj": {"kernel": 1, "lora_a": 2, "lora_b": 3}}}, "head": {"kernel": 4}}
  labels = optim.trainable_labels(params, LORA_RULES)
  assert labels == {"vlm": {"layers": {"q_proj": {"kernel": "frozen", "lora_a": "lora", "lora_b": "lora"}}},
                    "head": {"kernel": "frozen"}}
  with pytest.raises(ValueError, match="head.kernel"):
    optim.trainable_labels(params, RULES[:1])
  with pytest.raises(ValueError, match="no transformation"):
    optim.make_optimizer(RULES, {"lora": optax.adam(1e-3)})
  # The full-tree optimizer freezes: with gradients for every leaf, frozen leaves get exactly zero updates
  # and no state (plain `optax.masked` would pass their raw gradients through).
  proj = {"kernel": jnp.ones((4, 3)), "lora_a": jnp.ones((4, 2)), "lora_b": jnp.zeros((2, 3))}
  tree = {"vlm": {"q_proj": proj},
          "head": {"kernel": jnp.ones((3,))}}
  tx = optim.make_optimizer(RULES, {"lora": optax.sgd(0.1), "head": optax.adam(0.1)})
  state = tx.init(tree)
  assert sum(np.size(x) for x in jax.tree.leaves(state) if np.ndim(x) > 0) == 2 * 3  # Adam for the head only
  updates, _ = tx.update(jax.tree.map(jnp.ones_like, tree), state, tree)
  assert not np.asarray(updates["vlm"]["q_proj"]["kernel"]).any()
  assert np.asarray(updates["vlm"]["q_proj"]["lora_a"]).all() and np.asarray(updates["head"]["kernel"]).all()
  flat = {("vlm", "q_proj", "lora_a"): 1, ("vlm", "q_proj", "kernel"): 2, ("head", "kernel"): 3}
  train, frozen = optim.split_by_label(flat, RULES)
  assert set(train) == {("vlm", "q_proj", "lora_a"), ("head", "kernel")}
  assert set(frozen) == {("vlm", "q_proj", "kernel")}


def test_fsdp_specs_split_the_largest_divisible_dim():
  from jax.sharding import PartitionSpec as P

  from ipjax import sharding

  assert sharding.fsdp_spec((36, 2560, 4096), 8, stacked=True) == P(None, None, "fsdp")
  assert sharding.fsdp_spec((36, 2560, 1000), 8, stacked=True) == P(None, "fsdp", None)
  assert sharding.fsdp_spec((151936, 2560), 8) == P("fsdp", None)
  assert sharding.fsdp_spec((36, 2560), 8, stacked=True) == P(None, "fsdp")
  assert sharding.fsdp_spec((64,), 8) == P()  # small: replicated
  assert sharding.fsdp_spec((36, 2560, 4096), 1) == P()
  mesh = sharding.make_mesh(fsdp=-1)
  assert dict(mesh.shape) == {"data": 1, "fsdp": len(jax.devices()), "tensor": 1}
  with pytest.raises(ValueError, match="needs"):
    sharding.make_mesh(data=2, fsdp=3)
