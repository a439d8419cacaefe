"""Torch <-> ipjax conversion of the I-Perceive model (ipjax/weights/iperceive.py, convert.to_torch,
convert.from_torch), config (de)serialisation, and initialisation from VGGT (ipjax.model.init)."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import ml_dtypes
import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.numpy import load_file, save_file

from convert import from_torch, to_torch
from ipjax.weights.iperceive import CONFIG_FILE, METADATA_KEY, config_json, key_maps, save_checkpoint
from ipjax.weights.mapping import torch_to_flax
from convert.torch_iperceive import IPerceiveReference, perturbed_state_dict
from convert.torch_vggt import VGGTReference
from convert.torch_vggt import perturbed_state_dict as vggt_state_dict
from ipjax.weights.vggt import import_vggt
from ipjax.checkpoint import load_params, param_dict, save_params
from ipjax.model.config import GeometryConfig, IPerceiveConfig, from_dict, to_dict
from ipjax.model.init import create, from_params, init_from_vggt
from ipjax.model.iperceive import IPerceive

TINY = IPerceiveConfig.tiny()
SWITCHES = IPerceiveConfig.tiny(observed_read_text=True, target_grounding=True, target_aim=True,
                                target_stand="start", target_approach=0.3)  # every switch on
# K = 2 target hypotheses, with the switches they combine with
HYPOTHESES = IPerceiveConfig.tiny(observed_read_text=True, target_grounding=True, target_aim=True,
                                  target_aim_always=True, target_hypotheses=2)


def numpy_sd(sd: dict) -> dict[str, np.ndarray]:
  return {k: v.numpy() for k, v in sd.items()}


@pytest.fixture(scope="module")
def tiny_sd() -> dict[str, torch.Tensor]:
  return perturbed_state_dict(TINY, seed=0)


@pytest.fixture(scope="module")
def flax_model() -> IPerceive:
  """A freshly initialised ipjax model (fusion gates at their zero init)."""
  return create(lambda r: IPerceive(TINY, rngs=r), seed=3)


def model_from_torch(cfg: IPerceiveConfig, seed: int) -> IPerceive:
  """An ipjax model holding the reference's perturbed weights (fast: no random initialisation)."""
  maps, abstract = key_maps(cfg)
  sd = perturbed_state_dict(cfg, seed)
  return from_params(lambda r: IPerceive(cfg, rngs=r), torch_to_flax(maps, lambda k: sd[k].numpy(), abstract))


def write_torch_file(path, sd: dict, cfg: IPerceiveConfig | None = TINY) -> str:
  metadata = None if cfg is None else {METADATA_KEY: config_json(cfg)}
  arrays = numpy_sd(sd) if isinstance(next(iter(sd.values())), torch.Tensor) else sd
  save_file(arrays, str(path), metadata=metadata)
  return str(path)


def run_cli(module, argv: list[str], capsys) -> tuple[int, str, str]:
  rc = module.main([str(a) for a in argv])
  captured = capsys.readouterr()
  return rc, captured.out, captured.err


# ----------------------------------------------------------------------------------------------- configs


@pytest.mark.parametrize("cfg", [
    IPerceiveConfig(), TINY, IPerceiveConfig.tiny(fusion_query_heads=4, semantic_pool=2),
    IPerceiveConfig.tiny(fusion="linear", fusion_layers=(3,), vlm_layers=(35,)),
    IPerceiveConfig.tiny(grounding_head=False, geometry=GeometryConfig.tiny(depth_head=False)), SWITCHES,
    HYPOTHESES])
def test_config_round_trips_through_json(cfg):
  data = json.loads(json.dumps(to_dict(cfg)))
  back = from_dict(IPerceiveConfig, data)
  assert back == cfg and isinstance(back.fusion_layers, tuple) and isinstance(back.geometry, GeometryConfig)
  assert isinstance(back.geometry.dpt_out_channels, tuple)


def test_config_from_dict_rejects_unknown_fields_and_fills_defaults():
  data = to_dict(TINY)
  with pytest.raises(ValueError, match="unknown field.*fusion_layer\\b"):
    from_dict(IPerceiveConfig, {**data, "fusion_layer": [1]})
  with pytest.raises(ValueError, match="GeometryConfig: unknown field.*depht"):
    from_dict(IPerceiveConfig, {**data, "geometry": {**data["geometry"], "depht": 3}})
  del data["mask_head"]  # a file written before the field existed
  assert from_dict(IPerceiveConfig, data) == TINY
  with pytest.raises(ValueError, match="must have the same length"):  # the config's own checks still run
    from_dict(IPerceiveConfig, {**data, "vlm_layers": [8]})


# ----------------------------------------------------------------------------------------------- key table


@pytest.mark.parametrize("cfg", [TINY, IPerceiveConfig.tiny(fusion_query_heads=4),
                                 IPerceiveConfig.tiny(fusion="linear"),
                                 IPerceiveConfig.tiny(mask_head=False, fusion_layers=(), vlm_layers=()),
                                 SWITCHES, HYPOTHESES, IPerceiveConfig.tiny(target_hypotheses=3)])
def test_key_table_is_the_reference_state_dict(cfg):
  maps, _ = key_maps(cfg)
  with torch.device("meta"):
    ref = IPerceiveReference(cfg)
  want = {k: tuple(v.shape) for k, v in ref.state_dict().items()}
  assert {m.torch_key: m.torch_shape for m in maps} == want
  cue_keys = {k: v for k, v in want.items() if k.startswith("target_grounding_mlp.")}
  if cfg.target_grounding:  # Linear(7, 2C) -> GELU -> Linear(2C, 2C), torch layout [out, in]
    c2 = 2 * cfg.geometry.embed_dim
    assert cue_keys == {"target_grounding_mlp.fc1.weight": (c2, 7), "target_grounding_mlp.fc1.bias": (c2,),
                        "target_grounding_mlp.fc2.weight": (c2, c2), "target_grounding_mlp.fc2.bias": (c2,)}
    flax_paths = {m.torch_key: m.flax_path for m in maps if m.torch_key in cue_keys}
    assert flax_paths["target_grounding_mlp.fc2.weight"] == ("target_grounding_mlp", "fc2", "kernel")
  else:
    assert not cue_keys
  hyp_keys = {k: v for k, v in want.items() if k.startswith("hypothesis_")}
  k, c2 = cfg.target_hypotheses, 2 * cfg.geometry.embed_dim
  assert hyp_keys == ({} if k == 1 else {"hypothesis_token": (k, c2), "hypothesis_score.weight": (k, c2),
                                         "hypothesis_score.bias": (k,)})


def test_full_size_layout_keeps_vggt_keys_and_names_the_new_parts():
  cfg = IPerceiveConfig()
  maps, _ = key_maps(cfg)
  keys = {m.torch_key: m.torch_shape for m in maps}
  with torch.device("meta"):
    vggt = {k: tuple(v.shape) for k, v in VGGTReference(GeometryConfig()).state_dict().items()}
    ref = {k: tuple(v.shape) for k, v in IPerceiveReference(cfg).state_dict().items()}
  assert keys == ref
  assert all(keys[k] == s for k, s in vggt.items())  # every VGGT-1B key, VGGT's name and shape
  new = {k: s for k, s in keys.items() if k not in vggt}
  want = {"semantic_token": (1, 2, 1, 1024), "target_camera_token": (1, 1, 1, 1024),
          "target_register_token": (1, 1, 4, 1024), "target_patch_token": (1, 1, 1024),
          "target_pos_embed": (1, 1 + 37 * 37, 1024),
          "grounding_head.norm.weight": (4096,), "grounding_head.heatmap.weight": (1, 4096),
          "grounding_head.vis_norm.bias": (2048,), "grounding_head.visibility.weight": (1, 2048),
          "mask_head.norm.weight": (4096,), "mask_head.proj.weight": (196, 4096),
          "mask_head.proj.bias": (196,)}
  for j in range(4):
    want.update({f"fusion.{j}.norm.weight": (1024,), f"fusion.{j}.norm.bias": (1024,),
                 f"fusion.{j}.q_proj.weight": (1024, 1024), f"fusion.{j}.q_proj.bias": (1024,),
                 f"fusion.{j}.q_norm.weight": (128,), f"fusion.{j}.proj.weight": (1024, 1024),
                 f"fusion.{j}.proj.bias": (1024,), f"fusion.{j}.gamma": (1024,)})
  assert {k: s for k, s in new.items() if k in want} == want
  assert sorted(set(new) - set(want)) == ["grounding_head.heatmap.bias", "grounding_head.norm.bias",
                                          "grounding_head.vis_norm.weight", "grounding_head.visibility.bias",
                                          "mask_head.norm.bias"]


# ----------------------------------------------------------------------------------------------- CLIs


def test_torch_to_ipjax_to_torch_is_bit_identical_and_loads_strictly(tmp_path, tiny_sd, capsys):
  src = write_torch_file(tmp_path / "in.safetensors", tiny_sd)
  rc, out, err = run_cli(from_torch, [src, tmp_path / "ckpt"], capsys)
  assert rc == 0, err
  assert f"converted {len(tiny_sd)} tensors" in out
  # The checkpoint holds exactly the table's conversion of the file, and the config.
  maps, abstract = key_maps(TINY)
  want = torch_to_flax(maps, lambda k: tiny_sd[k].numpy(), abstract)
  got = load_params(str(tmp_path / "ckpt"))
  assert got.keys() == want.keys() and all(np.array_equal(got[k], want[k]) for k in want)
  with open(tmp_path / "ckpt" / CONFIG_FILE) as f:
    assert from_dict(IPerceiveConfig, json.load(f)) == TINY
  rc, out, err = run_cli(to_torch, [tmp_path / "ckpt", tmp_path / "out.safetensors"], capsys)
  assert rc == 0, err
  back = load_file(str(tmp_path / "out.safetensors"))
  assert sorted(back) == sorted(tiny_sd)
  for k, v in tiny_sd.items():
    assert back[k].dtype == np.float32 and np.array_equal(back[k], v.numpy()), k
  with safe_open(str(tmp_path / "out.safetensors"), framework="numpy") as f:
    assert from_dict(IPerceiveConfig, json.loads(f.metadata()[METADATA_KEY])) == TINY
  # The exported file loads strictly into the reference (config from its metadata) and runs like the original.
  model = IPerceiveReference.from_file(tmp_path / "out.safetensors")
  ref = IPerceiveReference(TINY).eval()
  ref.load_state_dict(tiny_sd, strict=True)
  images = torch.rand(1, 2, 3, 56, 70, generator=torch.Generator().manual_seed(0))
  with torch.no_grad():
    a, b = model(images), ref(images)
  for key in ("pose_enc", "depth", "world_points", "mask_logits"):
    assert torch.equal(a[key], b[key]), key


def test_bf16_export_rounds_to_nearest_even_and_runs(tmp_path, tiny_sd, capsys):
  src = write_torch_file(tmp_path / "in.safetensors", tiny_sd)
  assert run_cli(from_torch, [src, tmp_path / "ckpt"], capsys)[0] == 0
  rc, out, err = run_cli(to_torch, [tmp_path / "ckpt", tmp_path / "bf16.safetensors", "--bf16"], capsys)
  assert rc == 0 and "bfloat16" in out, err
  half = load_file(str(tmp_path / "bf16.safetensors"))
  for k, v in tiny_sd.items():
    assert half[k].dtype == ml_dtypes.bfloat16
    np.testing.assert_array_equal(half[k].astype(np.float32), v.bfloat16().float().numpy(), err_msg=k)
  assert os.path.getsize(tmp_path / "bf16.safetensors") < 0.6 * os.path.getsize(src)
  model = IPerceiveReference.from_file(tmp_path / "bf16.safetensors")
  ref = IPerceiveReference(TINY).eval()
  ref.load_state_dict(tiny_sd, strict=True)
  images = torch.rand(1, 2, 3, 56, 70, generator=torch.Generator().manual_seed(1))
  with torch.no_grad():
    a, b = model(images)["pose_enc"], ref(images)["pose_enc"]
  rel = ((a - b).norm() / b.norm()).item()
  assert 0 < rel < 0.05  # bf16 weights: close, not equal
  # ... and a bf16 file imports back (as float32 holding the bf16 values).
  assert run_cli(from_torch, [tmp_path / "bf16.safetensors", tmp_path / "ckpt16"], capsys)[0] == 0
  got = load_params(str(tmp_path / "ckpt16"))
  assert all(v.dtype == np.float32 for v in got.values())


@pytest.mark.slow  # creating the Flax model takes ~25 s on a loaded 2-core CPU
def test_ipjax_to_torch_to_ipjax_is_bit_identical(tmp_path, flax_model, capsys):
  params = {k: np.asarray(v) for k, v in param_dict(flax_model).items()}
  save_checkpoint(str(tmp_path / "ckpt"), params, TINY)
  assert run_cli(to_torch, [tmp_path / "ckpt", tmp_path / "w.safetensors"], capsys)[0] == 0
  assert run_cli(from_torch, [tmp_path / "w.safetensors", tmp_path / "back"], capsys)[0] == 0
  back = load_params(str(tmp_path / "back"))
  assert back.keys() == params.keys()
  for k, v in params.items():
    assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
  assert not np.any(params[("fusion", "gamma", "gamma")])  # the fresh model's gates are zero ...
  assert np.all(load_file(str(tmp_path / "w.safetensors"))["fusion.1.gamma"] == 0)  # ... named so in torch


def tiny_kv(cfg: IPerceiveConfig, b: int, s: int, seed: int) -> dict[str, torch.Tensor]:
  """VLM KV for the reference (padded image and text tokens), so the fusion and its switch run."""
  g = torch.Generator().manual_seed(seed)
  n, kvh, hd, t_img, t_txt = len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim, 8, 5
  grid = torch.tensor([[2, 3]] * s).expand(b, s, 2)
  return {"kv_image_k": torch.randn(b, n, s, t_img, kvh, hd, generator=g),
          "kv_image_v": torch.randn(b, n, s, t_img, kvh, hd, generator=g),
          "kv_image_mask": torch.arange(t_img) < 6 + torch.zeros(b, s, 1, dtype=torch.long), "kv_image_grid": grid,
          "kv_text_k": torch.randn(b, n, t_txt, kvh, hd, generator=g),
          "kv_text_v": torch.randn(b, n, t_txt, kvh, hd, generator=g),
          "kv_text_mask": torch.arange(t_txt) < 4 + torch.zeros(b, 1, dtype=torch.long)}


def test_ipjax_to_torch_to_ipjax_with_the_switches_is_bit_identical(tmp_path, capsys):
  """A model with the three switches (the pretrain recipes' :tiny and :smoke) exports,
  loads strictly into the reference with its switches from the file's metadata, and imports back bit for
  bit. (The ipjax model holds perturbed weights, so target_grounding_mlp.fc2 is non-zero.)"""
  model = model_from_torch(SWITCHES, seed=2)
  params = {k: np.asarray(v) for k, v in param_dict(model).items()}
  assert np.any(params[("target_grounding_mlp", "fc2", "kernel")])
  save_checkpoint(str(tmp_path / "ckpt"), params, SWITCHES)
  assert run_cli(to_torch, [tmp_path / "ckpt", tmp_path / "w.safetensors"], capsys)[0] == 0
  with safe_open(str(tmp_path / "w.safetensors"), framework="numpy") as f:
    assert from_dict(IPerceiveConfig, json.loads(f.metadata()[METADATA_KEY])) == SWITCHES
  exported = load_file(str(tmp_path / "w.safetensors"))
  np.testing.assert_array_equal(exported["target_grounding_mlp.fc2.weight"],
                                params[("target_grounding_mlp", "fc2", "kernel")].T)
  assert run_cli(from_torch, [tmp_path / "w.safetensors", tmp_path / "back"], capsys)[0] == 0
  back = load_params(str(tmp_path / "back"))
  assert back.keys() == params.keys()
  for k, v in params.items():
    assert back[k].dtype == v.dtype and np.array_equal(back[k], v), k
  with open(tmp_path / "back" / CONFIG_FILE) as f:
    assert from_dict(IPerceiveConfig, json.load(f)) == SWITCHES
  # The file runs in the reference like the weights it came from (both switches on, fusion KV given).
  loaded = IPerceiveReference.from_file(tmp_path / "w.safetensors")
  assert loaded.model_cfg == SWITCHES and loaded.target_grounding_mlp is not None
  ref = IPerceiveReference(SWITCHES).eval()
  ref.load_state_dict(perturbed_state_dict(SWITCHES, seed=2), strict=True)
  images = torch.rand(1, 2, 3, 56, 70, generator=torch.Generator().manual_seed(0))
  kv = tiny_kv(SWITCHES, 1, 2, seed=1)
  with torch.no_grad():
    a, b = loaded(images, None, kv), ref(images, None, kv)
  for key in ("depth", "world_points", "mask_logits"):
    assert torch.equal(a[key], b[key]), key
  # The visibility logit (a 1-output linear layer) can differ in the last bit between the two loads (torch
  # picks its kernel by the weights' memory layout), and the cue and the aim carry it into the pose.
  torch.testing.assert_close(a["pose_enc"], b["pose_enc"], rtol=1e-5, atol=1e-5)


def test_hypotheses_model_converts_both_ways_bit_identically(tmp_path, capsys):
  """A K = 2 model: torch -> ipjax -> torch and ipjax -> torch -> ipjax are bit-identical, the config (with its
  target_hypotheses) travels in the metadata, and the exported file runs in the reference like the weights it
  came from (both hypotheses and their scores). A file of a K = 1 model does not load as K = 2: strict."""
  sd = perturbed_state_dict(HYPOTHESES, seed=4)
  src = write_torch_file(tmp_path / "in.safetensors", sd, HYPOTHESES)
  rc, _, err = run_cli(from_torch, [src, tmp_path / "ckpt"], capsys)
  assert rc == 0, err
  params = load_params(str(tmp_path / "ckpt"))
  np.testing.assert_array_equal(params[("hypothesis_token",)], sd["hypothesis_token"].numpy())
  np.testing.assert_array_equal(params[("hypothesis_score", "kernel")], sd["hypothesis_score.weight"].numpy().T)
  assert run_cli(to_torch, [tmp_path / "ckpt", tmp_path / "out.safetensors"], capsys)[0] == 0
  back = load_file(str(tmp_path / "out.safetensors"))
  assert sorted(back) == sorted(sd) and all(np.array_equal(back[k], v.numpy()) for k, v in sd.items())
  assert run_cli(from_torch, [tmp_path / "out.safetensors", tmp_path / "again"], capsys)[0] == 0
  again = load_params(str(tmp_path / "again"))
  assert again.keys() == params.keys() and all(np.array_equal(again[k], params[k]) for k in params)
  with open(tmp_path / "again" / CONFIG_FILE) as f:
    assert from_dict(IPerceiveConfig, json.load(f)) == HYPOTHESES
  loaded = IPerceiveReference.from_file(tmp_path / "out.safetensors")
  assert loaded.model_cfg == HYPOTHESES
  ref = IPerceiveReference(HYPOTHESES).eval()
  ref.load_state_dict(sd, strict=True)
  images = torch.rand(2, 2, 3, 56, 70, generator=torch.Generator().manual_seed(0))
  kv = tiny_kv(HYPOTHESES, 2, 2, seed=1)
  with torch.no_grad():
    a, b = loaded(images, None, kv), ref(images, None, kv)
  assert a["target_hypotheses"].shape == (2, 2, 9) and a["target_scores"].shape == (2, 2)
  for key in ("target_hypotheses", "target_scores", "pose_enc"):  # (the aim carries visibility rounding)
    torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-5)
  rc, _, err = run_cli(from_torch, [write_torch_file(tmp_path / "k1.safetensors", without_hypotheses(sd),
                                                     HYPOTHESES), tmp_path / "k1"], capsys)
  assert rc == 1 and "missing" in err and "hypothesis_token" in err and len(err.strip().splitlines()) == 1


def without_hypotheses(sd: dict) -> dict:
  """`sd` without the hypothesis parameters (what a K = 1 model's file holds)."""
  return {k: v for k, v in sd.items() if not k.startswith("hypothesis_")}


def test_reference_target_grounding_starts_as_the_camera_head_alone():
  """A freshly built reference zeroes target_grounding_mlp's output layer (as the Flax model's zero fc2
  kernel and zero bias), so at init the cue leaves the pose as the same weights without the switch give."""
  torch.manual_seed(0)
  ref = IPerceiveReference(SWITCHES).eval()
  fc2 = ref.target_grounding_mlp.fc2
  assert not fc2.weight.any() and not fc2.bias.any() and ref.target_grounding_mlp.fc1.weight.any()
  plain = IPerceiveReference(dataclasses.replace(SWITCHES, target_grounding=False)).eval()
  plain.load_state_dict({k: v for k, v in ref.state_dict().items() if k in plain.state_dict()}, strict=True)
  images = torch.rand(2, 2, 3, 56, 56, generator=torch.Generator().manual_seed(3))
  with torch.no_grad():
    assert torch.equal(ref(images)["pose_enc"], plain(images)["pose_enc"])


def test_from_torch_is_strict_with_one_line_errors(tmp_path, tiny_sd, capsys):
  sd = numpy_sd(tiny_sd)
  cases = {
      "missing": {k: v for k, v in sd.items() if k != "fusion.1.q_norm.weight"},
      "unexpected": {**sd, "track_head.x": np.zeros(3, np.float32)},
      "mis-shaped": {**sd, "target_patch_token": np.zeros((1, 1, 8), np.float32)},
  }
  for what, bad in cases.items():
    src = write_torch_file(tmp_path / f"{what}.safetensors", bad)
    rc, _, err = run_cli(from_torch, [src, tmp_path / f"out_{what}"], capsys)
    assert rc == 1 and err.count("\n") == 1 and f"1 {what} key" in err, err
    assert not os.path.exists(tmp_path / f"out_{what}")
  err = run_cli(from_torch, [tmp_path / "missing.safetensors", tmp_path / "o"], capsys)[2]
  assert "fusion.1.q_norm.weight" in err
  # Without config metadata (and no --config), or a --config of another shape.
  src = write_torch_file(tmp_path / "nometa.safetensors", sd, cfg=None)
  rc, _, err = run_cli(from_torch, [src, tmp_path / "o2"], capsys)
  assert rc == 1 and "--config" in err and err.count("\n") == 1
  assert run_cli(from_torch, [src, tmp_path / "o3", "--config", "tiny"], capsys)[0] == 0
  rc, _, err = run_cli(from_torch, [src, tmp_path / "o4", "--config", "paper"], capsys)
  assert rc == 1 and "mis-shaped" in err and err.count("\n") == 1
  rc, _, err = run_cli(from_torch, [tmp_path / "nope.safetensors", tmp_path / "o5"], capsys)
  assert rc == 1 and "no checkpoint file" in err
  (tmp_path / "junk.safetensors").write_bytes(b"not a safetensors file")
  rc, _, err = run_cli(from_torch, [tmp_path / "junk.safetensors", tmp_path / "o6", "--config", "tiny"],
                       capsys)
  assert rc == 1 and err.count("\n") == 1
  rc, _, err = run_cli(from_torch, [src, tmp_path / "o3", "--config", "tiny"], capsys)  # exists already
  assert rc == 1 and "not overwriting" in err


def test_to_torch_is_strict_with_one_line_errors(tmp_path, tiny_sd, capsys):
  maps, abstract = key_maps(TINY)
  params = torch_to_flax(maps, lambda k: tiny_sd[k].numpy(), abstract)
  no_config = tmp_path / "noconfig"
  save_params(str(no_config), params)
  rc, _, err = run_cli(to_torch, [no_config, tmp_path / "a.safetensors"], capsys)
  assert rc == 1 and CONFIG_FILE in err and "--config" in err and err.count("\n") == 1
  rc, _, err = run_cli(to_torch, [no_config, tmp_path / "a.safetensors", "--config", "tiny"], capsys)
  assert rc == 0, err
  gqa = write_json(tmp_path / "gqa.json", IPerceiveConfig.tiny(fusion_query_heads=4))
  rc, _, err = run_cli(to_torch, [no_config, tmp_path / "b.safetensors", "--config", gqa], capsys)
  assert rc == 1 and "mis-shaped" in err and "fusion.q_proj.kernel" in err and err.count("\n") == 1
  assert not os.path.exists(tmp_path / "b.safetensors")
  assert not os.path.exists(tmp_path / "b.safetensors.partial")
  partial = {k: v for k, v in params.items() if k != ("mask_head", "proj", "bias")}
  save_checkpoint(str(tmp_path / "partial"), partial, TINY)
  rc, _, err = run_cli(to_torch, [tmp_path / "partial", tmp_path / "c.safetensors"], capsys)
  assert rc == 1 and "1 missing parameter" in err and "mask_head.proj.bias" in err
  rc, _, err = run_cli(to_torch, [tmp_path / "nowhere", tmp_path / "d.safetensors"], capsys)
  assert rc == 1 and "no parameter checkpoint" in err
  (tmp_path / "empty").mkdir()
  rc, _, err = run_cli(to_torch, [tmp_path / "empty", tmp_path / "d.safetensors", "--config", "tiny"], capsys)
  assert rc == 1 and "not an Orbax parameter checkpoint" in err and err.count("\n") == 1
  rc, _, err = run_cli(to_torch, [no_config, tmp_path / "a.safetensors", "--config", "tiny"], capsys)
  assert rc == 1 and "not overwriting" in err


def write_json(path, cfg: IPerceiveConfig) -> str:
  path.write_text(json.dumps(to_dict(cfg)))
  return str(path)


# ------------------------------------------------------------------------------------------ init from VGGT


@pytest.fixture(scope="module")
def vggt_checkpoint(tmp_path_factory) -> tuple[str, dict]:
  params, _ = import_vggt(numpy_sd(vggt_state_dict(TINY.geometry, seed=5)), TINY.geometry)
  directory = str(tmp_path_factory.mktemp("vggt") / "ckpt")
  save_params(directory, params)
  return directory, params


def test_init_from_vggt_copies_vggt_and_reports_the_rest(vggt_checkpoint):
  directory, vggt = vggt_checkpoint
  model = model_from_torch(TINY, seed=4)
  before = {k: np.asarray(v) for k, v in param_dict(model).items()}
  report = init_from_vggt(model, directory)
  after = {k: np.asarray(v) for k, v in param_dict(model).items()}
  dot = ".".join
  assert set(report["copied"]) == {dot(k) for k in vggt} and report["unused"] == []
  for k, v in vggt.items():
    assert np.array_equal(after[k], v), k
  assert report["derived"] == {"target_camera_token": "aggregator.camera_token[:, 1]",
                               "target_register_token": "aggregator.register_token[:, 1]"}
  np.testing.assert_array_equal(after[("target_camera_token",)], vggt[("aggregator", "camera_token")][:, 1:2])
  np.testing.assert_array_equal(after[("target_register_token",)],
                                vggt[("aggregator", "register_token")][:, 1:2])
  assert report["zeroed"] == ["fusion.gamma.gamma"] and not after[("fusion", "gamma", "gamma")].any()
  new = {k for k in after if dot(k) in report["initialised"]}
  assert {k[0] for k in new} == {"semantic_token", "target_patch_token", "target_pos_embed", "fusion",
                                 "grounding_head", "mask_head"}
  for k in new:
    assert np.array_equal(after[k], before[k]), k  # kept the model's own values
  counts = report["counts"]
  assert sum(c["tensors"] for name, c in counts.items() if name != "unused") == len(after)
  total = sum(v.size for v in after.values())
  assert sum(c["params"] for name, c in counts.items() if name != "unused") == total
  assert counts["copied"]["params"] == sum(v.size for v in vggt.values())


def test_init_from_vggt_rejects_weights_that_do_not_fit(vggt_checkpoint):
  _, vggt = vggt_checkpoint
  model = model_from_torch(IPerceiveConfig.tiny(mask_head=False, grounding_head=False), seed=4)
  truncated = {k: v for k, v in vggt.items() if k[0] != "depth_head"}
  with pytest.raises(ValueError, match=r"missing depth_head\."):
    init_from_vggt(model, truncated)
  wrong = dict(vggt)
  wrong[("aggregator", "camera_token")] = np.zeros((1, 2, 1, 16), np.float32)
  with pytest.raises(ValueError, match=r"mis-shaped aggregator\.camera_token.*\(1, 2, 1, 16\)"):
    init_from_vggt(model, wrong)
  # A VGGT head the config switches off is reported as unused, not an error.
  small = model_from_torch(IPerceiveConfig.tiny(geometry=GeometryConfig.tiny(point_head=False)), seed=6)
  report = init_from_vggt(small, vggt)
  assert report["unused"] and all(name.startswith("point_head.") for name in report["unused"])
  assert report["counts"]["unused"]["tensors"] == sum(1 for k in vggt if k[0] == "point_head")
  assert not np.asarray(small.fusion.gamma.gamma[...]).any()
