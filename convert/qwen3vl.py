"""Qwen3-VL: HF folder <-> ipjax Orbax parameters, strict, and export of LoRA-merged weights.

    python -m convert.qwen3vl HF_DIR OUT
    python -m convert.qwen3vl --to-hf PARAMS OUT [--base HF_DIR] [--lora-alpha A] [--dtype bfloat16]
                              [--max-shard-gb 5]

The command line of `ipjax.vlm.hf_checkpoint`, whose docstring says what each direction reads and
writes (formats, strictness, layouts).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from ipjax.weights.mapping import ConversionError, leaf_order
from ipjax.vlm.hf_checkpoint import DTYPES, HFFolder, copy_processor_files, export_hf, import_hf, key_maps

def _import_cli(args) -> int:
  from ipjax.checkpoint import save_params

  if os.path.exists(args.out):
    raise FileExistsError(f"output exists, not overwriting: {args.out}")
  t0 = time.time()
  folder = HFFolder(args.src)
  params, report, _ = import_hf(folder, keep_dtype=True)
  save_params(args.out, params)
  with open(os.path.join(args.out, "hf_config.json"), "w") as f:
    json.dump(folder.config_dict, f, indent=2)
  report.update(source=os.path.abspath(args.src), seconds=round(time.time() - t0, 1))
  with open(os.path.join(args.out, "conversion_report.json"), "w") as f:
    json.dump(report, f, indent=2)
  copy_processor_files(args.src, args.out)
  print(f"converted {report['used']} tensors ({report['params']:,} params), skipped {report['skipped']} "
        f"(lm_head) -> {args.out} in {report['seconds']} s")
  return 0


def _export_cli(args) -> int:
  from tqdm import tqdm

  from ipjax.checkpoint import ParamReader
  from ipjax.vlm.qwen3vl import Qwen3VLConfig

  cfg_file = os.path.join(args.base, "config.json") if args.base else os.path.join(args.src, "hf_config.json")
  if not os.path.isfile(cfg_file):
    raise FileNotFoundError(f"no config: {cfg_file} (pass --base HF_DIR)")
  with open(cfg_file) as f:
    config_dict = json.load(f)
  # Read leaf by leaf in the order the shards are written (LoRA adapters beside their kernels), so the
  # export holds about one stacked leaf, not the checkpoint.
  maps, _ = key_maps(Qwen3VLConfig.from_hf(config_dict))
  params = ParamReader(args.src, order=leaf_order(maps, siblings=("lora_a", "lora_b")))
  bars = []

  def progress(i, n):  # the bar starts with the first shard, so input errors stay one line
    if not bars:
      bars.append(tqdm(total=n, desc="writing shards", unit="shard"))
    bars[0].update(1)

  try:
    report = export_hf(params, config_dict, args.out, base=args.base, dtype=args.dtype,
                       lora_alpha=args.lora_alpha, max_shard_bytes=int(args.max_shard_gb * 2 ** 30),
                       progress=progress)
  finally:
    for bar in bars:
      bar.close()
  print(f"wrote {report['tensors']} tensors ({report['bytes'] / 1e9:.2f} GB {report['dtype']}, "
        f"{report['shards']} shard(s)) -> {args.out}")
  return 0


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m convert.qwen3vl", description=__doc__.split("\n\n")[0])
  parser.add_argument("src", help="HF Qwen3-VL folder (import) or an ipjax parameter checkpoint (--to-hf)")
  parser.add_argument("out", help="output: Orbax checkpoint folder (import) or HF folder (--to-hf)")
  parser.add_argument("--to-hf", action="store_true", help="export ipjax parameters to an HF folder")
  parser.add_argument("--base", help="--to-hf: HF folder to take config.json, tokenizer/processor files and "
                                     "lm_head from (default: the checkpoint's hf_config.json only)")
  parser.add_argument("--lora-alpha", type=float, help="--to-hf: LoRA alpha of the adapters to merge")
  parser.add_argument("--dtype", choices=sorted(DTYPES), help="--to-hf: tensor dtype (default: the config's)")
  parser.add_argument("--max-shard-gb", type=float, default=5.0, help="--to-hf: shard size limit")
  args = parser.parse_args(argv)
  try:
    return _export_cli(args) if args.to_hf else _import_cli(args)
  except (ConversionError, FileNotFoundError, FileExistsError, ValueError, KeyError, OSError) as e:
    msg = " ".join(line.strip() for line in str(e).splitlines()) or type(e).__name__
    print(f"convert.qwen3vl: error: {msg[:600]}{' ...' if len(msg) > 600 else ''}", file=sys.stderr)
    return 1


if __name__ == "__main__":
  sys.exit(main())
