"""Import the official VGGT checkpoint into ipjax, and export ipjax weights to VGGT's state_dict.

    python -m convert.vggt SRC OUT [--config tiny | --config geometry_config.json]

The command line of `ipjax.weights.vggt.convert_file`, whose module docstring says what it reads and
writes (formats, strictness).
"""

from __future__ import annotations

import argparse
import sys

from ipjax.weights.mapping import ConversionError
from ipjax.weights.vggt import SKIPPED_PREFIXES, config_by_name, convert_file

def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m convert.vggt", description=__doc__.split("\n\n")[0])
  parser.add_argument("src", help="VGGT model.pt or model.safetensors")
  parser.add_argument("out", help="output directory for the Orbax parameter checkpoint")
  parser.add_argument("--config", default="vggt-1b",
                      help="vggt-1b (default), tiny, or a JSON file of GeometryConfig fields")
  args = parser.parse_args(argv)
  try:
    report = convert_file(args.src, args.out, config_by_name(args.config), args.config)
  except (ConversionError, FileNotFoundError, FileExistsError, ValueError) as e:
    print(f"convert.vggt: error: {e}", file=sys.stderr)
    return 1
  print(f"converted {report['used']} tensors ({report['params']:,} params), skipped {report['skipped']} "
        f"({', '.join(SKIPPED_PREFIXES)}) -> {args.out} in {report['seconds']} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
