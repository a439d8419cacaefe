"""The registry of on-disk formats the ingest CLI reads: name -> how to list and open its scans.

    from ipjax.data.ingest.formats import FORMATS, get_format
    fmt = get_format("scannet")
    for scan_id in fmt.list_scans("/data/scannet/scans"):
      scan = fmt.open_scan("/data/scannet/scans", scan_id, align=True)   # -> ipjax.data.ingest.scan.Scan

`list_scans(src)` raises ValueError with one line when SRC holds no scans of the format;
`open_scan(src, scan_id, **options)` raises ScanError (a ValueError) when the scan cannot be opened and
ValueError for an unknown or bad option. `Format.options` maps each option to (default, help);
`Format.parse_options(["align=false", ...])` turns command-line strings into typed values.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from ipjax.data.ingest import ca1m, habitat, nerfstudio, scannet
from ipjax.data.ingest.scan import Scan

_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


@dataclasses.dataclass(frozen=True)
class Format:
  name: str
  description: str
  list_scans: Callable[[str], list[str]]
  open_scan: Callable[..., Scan]
  options: dict[str, tuple[Any, str]]  # name -> (default, help)

  def parse_options(self, items: list[str]) -> dict[str, Any]:
    """["key=value", ...] -> {key: value typed like the option's default}; a one-line ValueError if bad."""
    out: dict[str, Any] = {}
    for item in items:
      key, sep, text = item.partition("=")
      key = key.strip().replace("-", "_")
      if not sep or key not in self.options:
        known = ", ".join(sorted(self.options))
        raise ValueError(f"{self.name}: bad option {item!r} (expected key=value with key one of {known})")
      out[key] = _typed(self.name, key, text.strip(), self.options[key][0])
    return out


def _typed(fmt: str, key: str, text: str, default: Any) -> Any:
  """`text` as the type of `default`; options whose default is None (taken from a file) are numbers."""
  kind = "number" if default is None else type(default).__name__
  try:
    if isinstance(default, bool):
      if text.lower() not in _TRUE + _FALSE:
        raise ValueError
      return text.lower() in _TRUE
    if isinstance(default, int):
      return int(text)
    if isinstance(default, float):
      return float(text)
    if default is None:
      return int(text) if text.lstrip("+-").isdigit() else float(text)
  except ValueError:
    raise ValueError(f"{fmt}: option {key}={text!r} is not a {kind}") from None
  return text


FORMATS: dict[str, Format] = {
    scannet.DATASET: Format(scannet.DATASET, scannet.DESCRIPTION, scannet.list_scans, scannet.open_scan,
                            scannet.OPTIONS),
    ca1m.DATASET: Format(ca1m.DATASET, ca1m.DESCRIPTION, ca1m.list_scans, ca1m.open_scan, ca1m.OPTIONS),
    habitat.DATASET: Format(habitat.DATASET, habitat.DESCRIPTION, habitat.list_scans, habitat.open_scan,
                            habitat.OPTIONS),
    habitat.REPLICA_DATASET: Format(habitat.REPLICA_DATASET, habitat.REPLICA_DESCRIPTION,
                                    habitat.list_replica_scans, habitat.open_replica_scan,
                                    habitat.REPLICA_OPTIONS),
    nerfstudio.DATASET: Format(nerfstudio.DATASET, nerfstudio.DESCRIPTION, nerfstudio.list_scans,
                               nerfstudio.open_scan, nerfstudio.OPTIONS),
}


def get_format(name: str) -> Format:
  """The format called `name`; a one-line ValueError listing the known ones otherwise."""
  if name not in FORMATS:
    raise ValueError(f"unknown format {name!r} (known: {', '.join(sorted(FORMATS))})")
  return FORMATS[name]
