"""VGGT's weights: its state_dict's name table, strict import into ipjax and export back to VGGT's keys
(command line: `python -m convert.vggt SRC OUT [--config ...]`, convert/vggt.py).

SRC is VGGT's `model.pt` (read with `torch.load(weights_only=True, mmap=True)`) or
`model.safetensors` (read without torch), one tensor at a time with nothing of the source left resident
(ipjax/weights/tensor_files.py), so a conversion's peak memory is its output (float32, 4.4 GiB for
VGGT-1B) plus one source tensor, Orbax's write buffers and the interpreter. OUT becomes an Orbax
parameter checkpoint (see ipjax/checkpoint.py) that training starts from, plus `conversion_report.json`. Strict: every
source key is used or explicitly skipped (the track head), every shape is checked, and a mismatch
lists the missing, unexpected and mis-shaped keys.
"""

from __future__ import annotations

import json
import os

import numpy as np
from flax import nnx

from ipjax.weights.tensor_files import open_tensor_file
from ipjax.weights.mapping import KeyMap, ModelTable, check_keys, flax_to_torch, model_key_maps, torch_to_flax
from ipjax.model.config import GeometryConfig, from_dict
from ipjax.model.vggt import VGGT

# The only names that differ between VGGT's state_dict and ipjax's modules.
VGGT_TABLE = ModelTable(
    renames=(
        ("aggregator.patch_embed.patch_embed", "aggregator.patch_embed.patch_embed.proj"),
        ("camera_head.poseLN_modulation.linear", "camera_head.poseLN_modulation.1"),
    ),
    stacked=("aggregator.patch_embed.blocks", "aggregator.frame_blocks", "aggregator.global_blocks",
             "camera_head.trunk"),
)
# VGGT's tracking head is not part of I-Perceive.
SKIPPED_PREFIXES = ("track_head.",)


def abstract_vggt(cfg: GeometryConfig) -> VGGT:
  return nnx.eval_shape(lambda: VGGT(cfg, rngs=nnx.Rngs(0)))


def vggt_key_maps(cfg: GeometryConfig) -> tuple[list[KeyMap], nnx.State]:
  return model_key_maps(abstract_vggt(cfg), VGGT_TABLE)


class TensorSource:
  """Random access to a checkpoint's tensors as numpy, one fresh array per read: `.safetensors` read at
  its header's offsets, anything else as a torch state_dict whose pages are released once read
  (ipjax/weights/tensor_files.py: mapped pages would otherwise stay resident)."""

  def __init__(self, path: str):
    self.path = path
    self._file = open_tensor_file(path)
    self.shapes: dict[str, tuple[int, ...]] = self._file.shapes

  def __getitem__(self, key: str) -> np.ndarray:
    return self._file.read(key)


def import_vggt(source: TensorSource | dict, cfg: GeometryConfig = GeometryConfig()
                ) -> tuple[dict[tuple[str, ...], np.ndarray], dict]:
  """VGGT state_dict (a TensorSource or a {key: array} dict) -> ({ipjax path: array}, report)."""
  maps, abstract = vggt_key_maps(cfg)
  if isinstance(source, dict):
    shapes = {k: tuple(v.shape) for k, v in source.items()}
    get = lambda k: np.asarray(source[k])
  else:
    shapes, get = source.shapes, source.__getitem__
  report = check_keys(maps, shapes, SKIPPED_PREFIXES)
  params = torch_to_flax(maps, get, abstract)
  report["params"] = int(sum(v.size for v in params.values()))
  return params, report


def export_vggt(params: dict[tuple[str, ...], np.ndarray], cfg: GeometryConfig = GeometryConfig()
                ) -> dict[str, np.ndarray]:
  """{ipjax path: array} -> VGGT state_dict {key: array} (loads into VGGT with strict=True)."""
  maps, _ = vggt_key_maps(cfg)
  return flax_to_torch(maps, params)


def config_by_name(name: str) -> GeometryConfig:
  """"vggt-1b", "tiny", or a JSON file of GeometryConfig fields (as `ipjax.model.config.to_dict` writes
  them, e.g. the geometry stand-in's `geometry_config.json`)."""
  if name == "vggt-1b":
    return GeometryConfig()
  if name == "tiny":
    return GeometryConfig.tiny()
  if name.endswith(".json"):
    if not os.path.isfile(name):
      raise FileNotFoundError(f"geometry config not found: {name}")
    with open(name) as f:
      return from_dict(GeometryConfig, json.load(f))
  raise ValueError(f"unknown config {name!r}: use vggt-1b, tiny or a GeometryConfig .json file")


def convert_file(src: str, out: str, cfg: GeometryConfig = GeometryConfig(), config_name: str = "") -> dict:
  """VGGT's `model.pt` / `model.safetensors` at `src` -> an Orbax parameter checkpoint at `out` (which must
  not exist) with `conversion_report.json`; returns the report. What `python -m convert.vggt` runs."""
  import time

  from ipjax.checkpoint import save_params
  if os.path.exists(out):
    raise FileExistsError(f"output exists, not overwriting: {out}")
  t0 = time.time()
  params, report = import_vggt(TensorSource(src), cfg)
  save_params(out, params)
  report.update(source=os.path.abspath(src), config=config_name, seconds=round(time.time() - t0, 1))
  with open(os.path.join(out, "conversion_report.json"), "w") as f:
    json.dump(report, f, indent=2)
  return report
