"""The I-Perceive model's torch <-> ipjax key table, and the pieces both CLIs share.

    python -m convert.to_torch CKPT OUT.safetensors [--bf16]     (ipjax -> torch, convert/to_torch.py)
    python -m convert.from_torch IN.safetensors CKPT             (torch -> ipjax, convert/from_torch.py)

Names: every part VGGT has keeps VGGT's state_dict key (the VGGT table's renames and stacked groups);
the new parts keep the Flax model's names, with the stacked fusion layers as `fusion.{j}.*` and each
fusion gate as the tensor `fusion.{j}.gamma` (in ipjax a LayerScale module `fusion.gamma` holding
`gamma`). The PyTorch model these keys load into is `convert/torch_iperceive.py`.

The model config travels with the weights, so either side can rebuild the model: an ipjax parameter
checkpoint (ipjax/checkpoint.py) holds it as `model_config.json` inside its directory, a safetensors
file in its header's `__metadata__` under `ipjax_config`; both are `ipjax.model.config.to_dict` as JSON.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import numpy as np
from flax import nnx

from ipjax.weights.mapping import ConversionError, KeyMap, LeafRule, ModelTable, iter_flax_to_torch, model_key_maps
from ipjax.weights.tensor_files import SafetensorsFile
from ipjax.weights.tensor_files import write_safetensors as write_tensor_file
from ipjax.weights.vggt import VGGT_TABLE
from ipjax.model.config import IPerceiveConfig, from_dict, to_dict
from ipjax.model.iperceive import IPerceive

IPERCEIVE_TABLE = ModelTable(
    renames=VGGT_TABLE.renames + (("fusion.gamma", "fusion"),),  # LayerScale module -> the gate tensor itself
    stacked=VGGT_TABLE.stacked + ("fusion",),
    leaf_rules={"RMSNorm": {"scale": LeafRule("weight")}},
)
CONFIG_FILE = "model_config.json"
METADATA_KEY = "ipjax_config"  # also convert.torch_iperceive.CONFIG_METADATA_KEY
PRESETS = {"paper": IPerceiveConfig, "tiny": IPerceiveConfig.tiny}

Params = dict[tuple[str, ...], np.ndarray]


def abstract_iperceive(cfg: IPerceiveConfig) -> IPerceive:
  return nnx.eval_shape(lambda: IPerceive(cfg, rngs=nnx.Rngs(0)))


def key_maps(cfg: IPerceiveConfig) -> tuple[list[KeyMap], nnx.State]:
  """Every (torch key, ipjax leaf) pair of the model `cfg` describes, and its abstract parameter state."""
  return model_key_maps(abstract_iperceive(cfg), IPERCEIVE_TABLE)


# ------------------------------------------------------------------------------------------------ configs

def resolve_config(name_or_path: str) -> IPerceiveConfig:
  """A preset name (paper, tiny) or a JSON file of `to_dict(IPerceiveConfig)`."""
  if name_or_path in PRESETS:
    return PRESETS[name_or_path]()
  if not os.path.isfile(name_or_path):
    raise ValueError(f"--config {name_or_path!r} is neither a preset ({', '.join(PRESETS)}) nor a JSON file")
  with open(name_or_path) as f:
    return from_dict(IPerceiveConfig, json.load(f))


def config_json(cfg: IPerceiveConfig) -> str:
  return json.dumps(to_dict(cfg), sort_keys=True)


def read_checkpoint_config(directory: str) -> IPerceiveConfig:
  path = os.path.join(directory, CONFIG_FILE)
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{directory} has no {CONFIG_FILE}; pass --config (a preset or a JSON file)")
  with open(path) as f:
    return from_dict(IPerceiveConfig, json.load(f))


def read_safetensors_config(path: str) -> IPerceiveConfig:
  meta = SafetensorsFile(path).metadata
  if METADATA_KEY not in meta:
    raise ValueError(f"{path} has no '{METADATA_KEY}' metadata entry; "
                     "pass --config (a preset or a JSON file)")
  return from_dict(IPerceiveConfig, json.loads(meta[METADATA_KEY]))


# ------------------------------------------------------------------------------------------------ checks

def check_params(params: Mapping[tuple[str, ...], object], abstract_state: nnx.State) -> dict:
  """Strict report of ipjax parameters against the model: raises ConversionError listing missing,
  unexpected and mis-shaped parameter paths."""
  expected = {tuple(str(p) for p in path): tuple(v.shape) for path, v in nnx.to_flat_state(abstract_state)}
  dot = ".".join
  missing = sorted(dot(p) for p in set(expected) - set(params))
  unexpected = sorted(dot(p) for p in set(params) - set(expected))
  misshaped = sorted(f"{dot(p)}: checkpoint {tuple(params[p].shape)} vs model {expected[p]}"
                     for p in set(params) & set(expected) if tuple(params[p].shape) != expected[p])
  if missing or unexpected or misshaped:
    groups = (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped))
    lines = [f"{len(items)} {name} parameter(s):\n  " + "\n  ".join(items[:50])
             + ("\n  ..." if len(items) > 50 else "") for name, items in groups if items]
    raise ConversionError("checkpoint does not match the model config:\n" + "\n".join(lines))
  return {"tensors": len(expected), "params": int(sum(np.prod(s, dtype=np.int64) for s in expected.values()))}


# ------------------------------------------------------------------------------------------------ files

def write_safetensors(path: str, maps: list[KeyMap], params: Mapping[tuple[str, ...], np.ndarray],
                      dtype=np.float32, metadata: Mapping[str, str] | None = None) -> int:
  """Stream `params` (a dict or an `ipjax.checkpoint.ParamReader`) in torch names and layout into a
  safetensors file, one tensor at a time (`ipjax.weights.tensor_files.write_safetensors`: peak memory
  is what `params` holds plus one tensor). Returns the bytes written; a failed export leaves no file."""
  dtype = np.dtype(dtype)
  specs = [(m.torch_key, m.torch_shape, dtype) for m in maps]
  return write_tensor_file(path, specs, iter_flax_to_torch(maps, params), metadata)


def save_checkpoint(directory: str, params: Mapping[tuple[str, ...], np.ndarray],
                    cfg: IPerceiveConfig) -> None:
  """An ipjax parameter checkpoint (ipjax/checkpoint.py) with the model config beside the arrays."""
  from ipjax.checkpoint import save_params
  save_params(directory, params)
  with open(os.path.join(directory, CONFIG_FILE), "w") as f:
    json.dump(to_dict(cfg), f, indent=2)
