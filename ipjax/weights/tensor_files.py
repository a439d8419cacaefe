"""Tensor files read and written one tensor at a time, so a conversion's resident memory stays near its
output's size.

Reading: a memory-mapped checkpoint (safetensors' `safe_open`, `torch.load(mmap=True)`) keeps every page
it has touched resident in this process until it is unmapped, so converting a 9 GB file through a
mapping ends with the whole source resident on top of the output. `SafetensorsFile` instead reads each
tensor's bytes from the header's offsets into a fresh array (the bytes are copied once, no mapping);
`TorchFile` keeps torch's mapping (a .pt file is a pickle) but drops each tensor's pages with
`madvise(MADV_DONTNEED)` once it is copied out.

Writing: `write_safetensors` writes the header from the tensors' names, shapes and dtype, then each
tensor's bytes as an iterator hands it over, so only one tensor is held beyond the caller's own.

The safetensors format: u64 little-endian header length N, N bytes of JSON {name: {"dtype", "shape",
"data_offsets": [begin, end]}} (offsets relative to the end of the header) plus an optional
`__metadata__` {str: str}, then the tensors' bytes, C order, little-endian.
"""

from __future__ import annotations

import ctypes
import json
import mmap
import os
import struct
import sys
from collections.abc import Iterable, Mapping, Sequence

import ml_dtypes
import numpy as np

# safetensors dtype names <-> numpy dtypes (bf16 through ml_dtypes, as jax uses).
SAFETENSORS_DTYPES: dict[str, np.dtype] = {
    "F64": np.dtype(np.float64), "F32": np.dtype(np.float32), "F16": np.dtype(np.float16),
    "BF16": np.dtype(ml_dtypes.bfloat16), "I64": np.dtype(np.int64), "I32": np.dtype(np.int32),
    "I16": np.dtype(np.int16), "I8": np.dtype(np.int8), "U8": np.dtype(np.uint8), "BOOL": np.dtype(np.bool_),
}
DTYPE_NAMES: dict[np.dtype, str] = {v: k for k, v in SAFETENSORS_DTYPES.items()}
_MAX_HEADER = 100 * 2 ** 20  # the reference implementation's limit
_READ_CHUNK = 1 << 30  # one read() returns at most ~2 GiB on Linux


class SafetensorsFile:
  """A safetensors file's header (`shapes`, `dtypes`, `metadata`) and `read(key)` of one tensor into a
  new numpy array, with plain reads at the header's offsets (no mapping: the module docstring says why).

  The header is checked as the reference reader checks it (offsets inside the file, contiguous, sizes
  equal to shape x itemsize), so a truncated or corrupt file is a ValueError naming the file.
  """

  def __init__(self, path: str):
    if not os.path.isfile(path):
      raise FileNotFoundError(f"checkpoint not found: {path}")
    self.path = path
    size = os.path.getsize(path)
    with open(path, "rb") as f:
      head = f.read(8)
      if len(head) < 8:
        raise ValueError(f"{path}: not a safetensors file (shorter than its header length)")
      (n,) = struct.unpack("<Q", head)
      if n > min(_MAX_HEADER, size - 8):
        raise ValueError(f"{path}: not a safetensors file (header length {n} of a {size}-byte file)")
      try:
        header = json.loads(f.read(n))
      except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a safetensors file (header is not JSON: {e})") from None
    self._data_start = 8 + n
    self.metadata: dict[str, str] = dict(header.pop("__metadata__", None) or {})
    self.shapes: dict[str, tuple[int, ...]] = {}
    self.dtypes: dict[str, np.dtype] = {}
    self._offsets: dict[str, tuple[int, int]] = {}
    spans = []
    for key, info in header.items():
      try:
        dtype = SAFETENSORS_DTYPES[info["dtype"]]
        shape = tuple(int(d) for d in info["shape"])
        begin, end = (int(o) for o in info["data_offsets"])
      except (KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: tensor {key}: unsupported or malformed header entry {info}") from None
      if end - begin != int(np.prod(shape, dtype=np.int64)) * dtype.itemsize or begin < 0:
        raise ValueError(f"{path}: tensor {key}: offsets {begin}..{end} do not hold {shape} {info['dtype']}")
      self.shapes[key], self.dtypes[key], self._offsets[key] = shape, dtype, (begin, end)
      spans.append((begin, end))
    spans.sort()
    position = 0
    for begin, end in spans:
      if begin != position:
        raise ValueError(f"{path}: tensor data is not contiguous at byte {begin} (expected {position})")
      position = end
    if self._data_start + position > size:
      raise ValueError(f"{path}: truncated ({size} bytes, the header needs {self._data_start + position})")

  def keys(self) -> list[str]:
    return list(self.shapes)

  def read(self, key: str) -> np.ndarray:
    """The tensor `key` as a new C-contiguous array of its stored dtype and shape."""
    begin, end = self._offsets[key]
    out = np.empty(self.shapes[key], self.dtypes[key])
    view = memoryview(out.reshape(-1).view(np.uint8))
    with open(self.path, "rb", buffering=0) as f:
      f.seek(self._data_start + begin)
      done = 0
      while done < end - begin:
        got = f.readinto(view[done:done + _READ_CHUNK])
        if not got:
          raise ValueError(f"{self.path}: truncated inside tensor {key}")
        done += got
    return out


def _madvise_dontneed():
  """libc's madvise(addr, length, MADV_DONTNEED) on Linux; None elsewhere (pages then stay until exit)."""
  if not sys.platform.startswith("linux"):
    return None
  try:
    fn = ctypes.CDLL(None, use_errno=True).madvise
  except (OSError, AttributeError):
    return None
  fn.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
  fn.restype = ctypes.c_int
  return lambda addr, length: fn(addr, length, 4)  # MADV_DONTNEED = 4 on Linux


def _file_mappings(path: str) -> list[tuple[int, int]]:
  """[start, end) address ranges of this process's mappings of the file `path` (Linux /proc/self/maps)."""
  real = os.path.realpath(path)
  ranges = []
  try:
    with open("/proc/self/maps") as f:
      for line in f:
        fields = line.split(maxsplit=5)
        if len(fields) == 6 and fields[5].rstrip("\n") == real:
          lo, hi = fields[0].split("-")
          ranges.append((int(lo, 16), int(hi, 16)))
  except OSError:
    pass
  return ranges


class TorchFile:
  """A torch `.pt` state_dict opened with `torch.load(weights_only=True, mmap=True)`; `read(key)` copies
  one tensor out (as float32 when it is another float dtype, as before) and drops its pages from this
  process's mapping, so resident memory does not grow with the file.

  Dropping is safe only for pages of the file's own mapping: torch maps the file privately and never
  writes it, so they are clean and a later touch reads them from the file again (a neighbour sharing the
  first or last page included). Memory that is not inside a mapping of this file (another torch
  version reading instead of mapping) is never released, since dropping anonymous pages zeroes them.
  """

  def __init__(self, path: str):
    import torch

    if not os.path.isfile(path):
      raise FileNotFoundError(f"checkpoint not found: {path}")
    self.path = path
    sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
      sd = sd["model"]  # training checkpoints wrap the state_dict
    self._sd = {k.removeprefix("module."): v for k, v in sd.items()}
    self.shapes = {k: tuple(v.shape) for k, v in self._sd.items()}
    self.metadata: dict[str, str] = {}
    self._release = _madvise_dontneed()
    self._mapped = _file_mappings(path) if self._release is not None else []

  def keys(self) -> list[str]:
    return list(self.shapes)

  def read(self, key: str) -> np.ndarray:
    import torch

    t = self._sd[key].detach()
    out = (t.float() if t.dtype != torch.float32 and t.is_floating_point() else t).numpy().copy()
    nbytes = t.untyped_storage().nbytes()
    start = t.untyped_storage().data_ptr()
    page = mmap.PAGESIZE
    lo, hi = start - start % page, start + nbytes + (-(start + nbytes)) % page
    if nbytes and any(a <= lo and hi <= b for a, b in self._mapped):
      self._release(lo, hi - lo)
    return out


def open_tensor_file(path: str) -> SafetensorsFile | TorchFile:
  """A `.safetensors` file, or anything else as a torch state_dict."""
  return SafetensorsFile(path) if path.endswith(".safetensors") else TorchFile(path)


def write_safetensors(path: str, specs: Sequence[tuple[str, tuple[int, ...], np.dtype]],
                      tensors: Iterable[tuple[str, np.ndarray]], metadata: Mapping[str, str] | None = None
                      ) -> int:
  """Writes a safetensors file: the header from `specs` ((name, shape, dtype) in file order), then each
  array `tensors` yields ((name, array) in the same order; cast to its spec's dtype as it is written).
  Only the tensor being written is held. Returns the bytes written. The file is written beside `path`
  and renamed into place, so a failed write leaves no partial file.
  """
  header: dict = {"__metadata__": dict(metadata)} if metadata else {}
  offset = 0
  for name, shape, dtype in specs:
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    header[name] = {"dtype": DTYPE_NAMES[dtype], "shape": [int(d) for d in shape],
                    "data_offsets": [offset, offset + nbytes]}
    offset += nbytes
  blob = json.dumps(header, separators=(",", ":")).encode()
  blob += b" " * (-len(blob) % 8)  # data starts 8-byte aligned
  tmp = path + ".partial"
  try:
    with open(tmp, "wb") as f:
      f.write(struct.pack("<Q", len(blob)))
      f.write(blob)
      items = iter(tensors)
      for name, shape, dtype in specs:
        key, value = next(items)
        if key != name or tuple(value.shape) != tuple(shape):
          raise ValueError(f"tensor {key} {tuple(value.shape)} arrived where {name} {tuple(shape)} was declared")
        # astype copies only when the dtype changes; the byte view writes without another copy.
        f.write(np.ascontiguousarray(value.astype(dtype, copy=False)).reshape(-1).view(np.uint8).data)
        del value  # may be a view of a whole stacked leaf: let it go before the next is made
      if next(items, None) is not None:
        raise ValueError("more tensors than declared")
    os.replace(tmp, path)
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
  return 8 + len(blob) + offset
