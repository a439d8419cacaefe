"""Import a PyTorch I-Perceive state_dict (safetensors) as an ipjax parameter checkpoint.

    python -m convert.from_torch IN.safetensors CKPT [--config paper|tiny|CONFIG.json]

IN is a state_dict in the key layout of `convert/torch_iperceive.py` (as `python -m convert.to_torch`
writes it), float32 or bfloat16 (read as float32). The model config comes from IN's `__metadata__`
(`ipjax_config`), or from `--config` (which wins if both are there). A `.pt`/`.pth` file is read with
`torch.load(weights_only=True, mmap=True)` and needs `--config`. CKPT becomes an Orbax parameter checkpoint
(ipjax/checkpoint.py) with `model_config.json` and `conversion_report.json` beside the arrays. Strict:
missing, unexpected and mis-shaped keys are all listed and nothing is written. Memory: IN is read one
tensor at a time without mapping it (`ipjax.weights.tensor_files`) and each parameter is built once, so
the peak is about the output (float32) plus one tensor and the interpreter.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

PROG = "python -m convert.from_torch"


def convert(src: str, ckpt: str, config: str | None = None) -> dict:
  """IN -> CKPT; returns the conversion report."""
  from ipjax.weights.iperceive import CONFIG_FILE, config_json, key_maps, read_safetensors_config, resolve_config, \
    save_checkpoint
  from ipjax.weights.mapping import check_keys, torch_to_flax
  from ipjax.weights.vggt import TensorSource

  if not os.path.isfile(src):
    raise FileNotFoundError(f"no checkpoint file at {src}")
  if os.path.exists(ckpt):
    raise FileExistsError(f"output exists, not overwriting: {ckpt}")
  if config:
    cfg = resolve_config(config)
  elif src.endswith(".safetensors"):
    cfg = read_safetensors_config(src)
  else:
    raise ValueError(f"{src} carries no model config; pass --config (a preset or a JSON file)")
  source = TensorSource(src)
  maps, abstract = key_maps(cfg)
  report = check_keys(maps, source.shapes)
  params = torch_to_flax(maps, source.__getitem__, abstract)
  report["params"] = int(sum(v.size for v in params.values()))
  save_checkpoint(ckpt, params, cfg)
  report.update(source=os.path.abspath(src), config_file=CONFIG_FILE, config=json.loads(config_json(cfg)))
  with open(os.path.join(ckpt, "conversion_report.json"), "w") as f:
    json.dump(report, f, indent=2)
  return report


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
  parser.add_argument("src", help="state_dict: .safetensors (or .pt with --config)")
  parser.add_argument("ckpt", help="output directory for the ipjax parameter checkpoint")
  parser.add_argument("--config", help="model config: paper, tiny or a JSON file (default: IN's metadata)")
  args = parser.parse_args(argv)
  from safetensors import SafetensorError

  from ipjax.weights.mapping import ConversionError
  t0 = time.time()
  try:
    report = convert(args.src, args.ckpt, args.config)
  except (ConversionError, SafetensorError, OSError, ValueError, KeyError) as e:
    print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)  # one line
    return 1
  print(f"converted {report['used']} tensors ({report['params']:,} params) -> {args.ckpt} "
        f"in {time.time() - t0:.1f} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
