"""Export an ipjax I-Perceive parameter checkpoint as a PyTorch state_dict in safetensors.

    python -m convert.to_torch CKPT OUT.safetensors [--bf16] [--config paper|tiny|CONFIG.json]

CKPT is an Orbax parameter checkpoint (ipjax/checkpoint.py `save_params`, e.g. written by
`python -m convert.from_torch`) with its `model_config.json`; `--config` is needed only when that file
is missing. OUT holds VGGT's key names for the parts VGGT has and the model's own names for the rest
(ipjax/weights/iperceive.py), the config in its `__metadata__`, and loads strictly into
`convert.torch_iperceive.IPerceiveReference.from_file(OUT)`. `--bf16` writes bfloat16 (round to
nearest even), as the paper releases its inference checkpoint; the default is float32, bit-exact.
Strict: every parameter of the config's model must be in CKPT with its shape, and nothing else.
Memory: CKPT is read a few leaves at a time (`ipjax.checkpoint.ParamReader`) and OUT written tensor by
tensor, so the export holds about one stacked leaf, not the checkpoint.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

PROG = "python -m convert.to_torch"


def export(ckpt: str, out: str, bf16: bool = False, config: str | None = None) -> dict:
  """CKPT -> OUT.safetensors; returns a report (tensors, params, bytes, dtype)."""
  import ml_dtypes

  from ipjax.weights.iperceive import METADATA_KEY, check_params, config_json, key_maps, read_checkpoint_config, \
    resolve_config, write_safetensors
  from ipjax.checkpoint import ParamReader
  from ipjax.weights.mapping import leaf_order

  if not os.path.isdir(ckpt):
    raise FileNotFoundError(f"no parameter checkpoint directory at {ckpt}")
  if not out.endswith(".safetensors"):
    raise ValueError(f"OUT must be a .safetensors file, got {out}")
  if os.path.exists(out):
    raise FileExistsError(f"output exists, not overwriting: {out}")
  cfg = resolve_config(config) if config else read_checkpoint_config(ckpt)
  maps, abstract = key_maps(cfg)
  if not os.path.isfile(os.path.join(ckpt, "_CHECKPOINT_METADATA")):  # what every Orbax save writes
    raise ValueError(f"{ckpt} is not an Orbax parameter checkpoint (no _CHECKPOINT_METADATA)")
  try:
    # Leaf by leaf in the order the file is written: the export holds about one stacked leaf.
    params = ParamReader(ckpt, order=leaf_order(maps))
  except Exception as e:  # orbax raises many types for unreadable checkpoints; report them on one line
    raise ValueError(f"cannot read the parameter checkpoint {ckpt}: {type(e).__name__}: {e}") from e
  report = check_params(params.abstract, abstract)
  report["ipjax_leaves"], report["tensors"] = report["tensors"], len(maps)
  dtype = ml_dtypes.bfloat16 if bf16 else np.float32
  metadata = {METADATA_KEY: config_json(cfg), "format": "pt"}
  report["bytes"] = write_safetensors(out, maps, params, dtype, metadata)
  report["dtype"] = np.dtype(dtype).name
  return report


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
  parser.add_argument("ckpt", help="ipjax parameter checkpoint directory")
  parser.add_argument("out", help="output .safetensors file")
  parser.add_argument("--bf16", action="store_true", help="write bfloat16 weights (inference checkpoints)")
  parser.add_argument("--config", help="model config if CKPT has no model_config.json: paper, tiny or a "
                      "JSON file")
  args = parser.parse_args(argv)
  from safetensors import SafetensorError

  from ipjax.weights.mapping import ConversionError
  t0 = time.time()
  try:
    report = export(args.ckpt, args.out, args.bf16, args.config)
  except (ConversionError, SafetensorError, OSError, ValueError, KeyError) as e:
    print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)  # one line
    return 1
  print(f"exported {report['tensors']} tensors ({report['params']:,} params, {report['dtype']}, "
        f"{report['bytes'] / 2 ** 20:.1f} MiB) -> {args.out} in {time.time() - t0:.1f} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
