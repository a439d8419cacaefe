"""Import the official VGGT checkpoint into ipjax, and export ipjax weights to VGGT's state_dict.

    python -m convert.vggt SRC OUT [--config tiny | --config geometry_config.json]

SRC is VGGT's `model.pt` (read with `torch.load(weights_only=True, mmap=True)`) or
`model.safetensors` (read lazily without torch). OUT becomes an Orbax parameter checkpoint (see
ipjax/checkpoint.py) that training starts from, plus `conversion_report.json`. Strict: every
source key is used or explicitly skipped (the track head), every shape is checked, and a mismatch
lists the missing, unexpected and mis-shaped keys.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable

import numpy as np
from flax import nnx

from convert.mapping import ConversionError, KeyMap, ModelTable, build_key_maps, check_keys, flax_to_torch, torch_to_flax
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
  model = abstract_vggt(cfg)
  return build_key_maps(model, VGGT_TABLE), nnx.state(model, nnx.Param)


class TensorSource:
  """Random access to a checkpoint's tensors as numpy, without loading the whole file at once."""

  def __init__(self, path: str):
    if not os.path.exists(path):
      raise FileNotFoundError(f"checkpoint not found: {path}")
    self.path = path
    if path.endswith(".safetensors"):
      from safetensors import safe_open
      self._file = safe_open(path, framework="numpy")
      self.shapes = {k: tuple(self._file.get_slice(k).get_shape()) for k in self._file.keys()}
      self._get: Callable[[str], np.ndarray] = self._file.get_tensor
    else:
      import torch  # only the .pt path needs torch
      sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
      if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]  # training checkpoints wrap the state_dict
      sd = {k.removeprefix("module."): v for k, v in sd.items()}
      self.shapes = {k: tuple(v.shape) for k, v in sd.items()}
      self._get = lambda k: sd[k].detach().float().numpy() if sd[k].dtype != torch.float32 else sd[k].numpy()

  def __getitem__(self, key: str) -> np.ndarray:
    return self._get(key)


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


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m convert.vggt", description=__doc__.split("\n\n")[0])
  parser.add_argument("src", help="VGGT model.pt or model.safetensors")
  parser.add_argument("out", help="output directory for the Orbax parameter checkpoint")
  parser.add_argument("--config", default="vggt-1b",
                      help="vggt-1b (default), tiny, or a JSON file of GeometryConfig fields")
  args = parser.parse_args(argv)
  from ipjax.checkpoint import save_params
  try:
    if os.path.exists(args.out):
      raise FileExistsError(f"output exists, not overwriting: {args.out}")
    t0 = time.time()
    params, report = import_vggt(TensorSource(args.src), config_by_name(args.config))
    save_params(args.out, params)
    report.update(source=os.path.abspath(args.src), config=args.config, seconds=round(time.time() - t0, 1))
    with open(os.path.join(args.out, "conversion_report.json"), "w") as f:
      json.dump(report, f, indent=2)
  except (ConversionError, FileNotFoundError, FileExistsError, ValueError) as e:
    print(f"convert.vggt: error: {e}", file=sys.stderr)
    return 1
  print(f"converted {report['used']} tensors ({report['params']:,} params), skipped {report['skipped']} "
        f"({', '.join(SKIPPED_PREFIXES)}) -> {args.out} in {report['seconds']} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
