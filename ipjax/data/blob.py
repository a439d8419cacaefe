"""A self-describing, checksummed byte container: one JSON header plus named binary blobs.

Used for every record we store in ArrayRecord (samples and VLM KV), so that a truncated or corrupted
record is detected before anything is decoded, and no pickle is ever needed to read a file.

Layout (little endian):
  magic (4 bytes) | header length n (uint32) | header JSON (n bytes, UTF-8) | blob 0 | blob 1 | ...
The header holds the caller's metadata under "meta" and, under "blobs", for each blob its name,
length and CRC-32, in storage order.
"""

from __future__ import annotations

import json
import re
import struct
import zlib
from typing import Any

_LEN = struct.Struct("<I")
_ID = re.compile(rb'"sample_id":"((?:[^"\\]|\\.)*)"')


class CorruptRecord(ValueError):
  """A record's bytes do not form a valid container (wrong magic, truncated, or failed checksum).

  `meta` holds the header's metadata when the header itself could still be read (so a caller can name
  the sample), else None.
  """

  def __init__(self, message: str, meta: dict | None = None):
    super().__init__(message)
    self.meta = meta

  def __reduce__(self):
    return type(self), (self.args[0], self.meta)


def pack(magic: bytes, meta: dict[str, Any], blobs: dict[str, bytes]) -> bytes:
  """Serialises `meta` (JSON-able) and `blobs` into one record starting with the 4-byte `magic`."""
  if len(magic) != 4:
    raise ValueError("magic must be 4 bytes")
  table = [{"name": k, "len": len(v), "crc": zlib.crc32(v)} for k, v in blobs.items()]
  header = json.dumps({"meta": meta, "blobs": table}, separators=(",", ":")).encode("utf-8")
  return b"".join([magic, _LEN.pack(len(header)), header, *blobs.values()])


def unpack(magic: bytes, record: bytes) -> tuple[dict[str, Any], dict[str, memoryview]]:
  """Inverse of `pack`: (meta, {name: bytes view}); raises CorruptRecord on any inconsistency."""
  view = memoryview(record)
  if len(view) < 8 or bytes(view[:4]) != magic:
    raise CorruptRecord(f"not a {magic!r} record (got {bytes(view[:4])!r}, {len(view)} bytes)")
  (n,) = _LEN.unpack(view[4:8])
  if 8 + n > len(view):
    raise CorruptRecord(f"truncated header: needs {n} bytes, record has {len(view) - 8}", _salvage(view[8:]))
  try:
    header = json.loads(bytes(view[8:8 + n]).decode("utf-8"))
    meta, table = header["meta"], header["blobs"]
  except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
    raise CorruptRecord(f"unreadable header ({e})", _salvage(view[8:8 + n])) from None
  blobs, pos = {}, 8 + n
  for entry in table:
    end = pos + entry["len"]
    if end > len(view):
      raise CorruptRecord(
          f"truncated record: blob {entry['name']!r} ends at byte {end}, record has {len(view)}", meta)
    data = view[pos:end]
    if zlib.crc32(data) != entry["crc"]:
      raise CorruptRecord(f"checksum mismatch in blob {entry['name']!r}", meta)
    blobs[entry["name"]] = data
    pos = end
  if pos != len(view):
    raise CorruptRecord(f"{len(view) - pos} trailing bytes after the last blob", meta)
  return meta, blobs


def _salvage(partial: memoryview) -> dict | None:
  """{"sample_id": ...} read off a damaged header (meta puts it near the start), so errors can name it."""
  m = _ID.search(bytes(partial[:4096]))
  if not m:
    return None
  try:
    return {"sample_id": json.loads(b'"' + m.group(1) + b'"')}
  except json.JSONDecodeError:
    return None
