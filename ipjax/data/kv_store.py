"""Precomputed VLM keys and values, stored beside the samples and keyed by sample id.

Layout of a KV directory:

  KV_DIR/kv_manifest.json               layers, kv_heads, head_dim, image policy, storage dtype (checked
                                        on every write)
  KV_DIR/<shard>.array_record           one `blob` record (magic b"IPKV") per sample
  KV_DIR/<shard>.index.json             {sample_id: position}; written last, so a shard without it is
                                        incomplete and ignored

Arrays are bfloat16 in memory (`ml_dtypes.bfloat16` numpy arrays); float32 input is rounded to bfloat16
(nearest even). On disk, by the directory's storage dtype (`kv_dtype` in the manifest; a manifest
without one is bf16):

  bf16  the uint16 bit patterns (record format 1): a write-read round trip is bit-exact.
  fp8   float8 e4m3 codes plus one float32 scale per [layer, token, head] vector over head_dim (record
        format 2, `quantise_fp8`): about half the bytes (head_dim + 4 against 2 * head_dim per vector);
        reading dequantises back to bfloat16 (error bound at `quantise_fp8`).

Shapes of a `SampleKV` (L = len(layers) fused VLM decoder layers, F_obs observed frames):
  image_k, image_v: [L, F_obs, T_img, kv_heads, head_dim], T_img = h * w tokens per frame, row-major
  image_grid:       int32 [F_obs, 2], the VLM token grid (h, w) of each frame (all equal within a sample)
  text_k, text_v:   [L, T_text, kv_heads, head_dim], the instruction tokens
"""

from __future__ import annotations

import dataclasses
import json
import os

import ml_dtypes
import numpy as np
from array_record.python import array_record_module

from ipjax.data import blob
from ipjax.data.records import WRITER_OPTIONS, ShardReaders, write_json_atomic

MAGIC = b"IPKV"
FORMAT_VERSION = 1  # the directory layout (manifest, index) and bf16 records: fp8 left both as they were
FP8_FORMAT_VERSION = 2  # e4m3 codes + scales (a reader from before fails on their sizes, never misreads)
MANIFEST = "kv_manifest.json"
INDEX_SUFFIX = ".index.json"
SHARD_SUFFIX = ".array_record"
BF16 = np.dtype(ml_dtypes.bfloat16)
FP8 = np.dtype(ml_dtypes.float8_e4m3fn)
FP8_MAX = 448.0  # e4m3fn's largest finite value; beyond 464 a cast gives NaN (no infinities)
KV_DTYPES = ("bf16", "fp8")
ARRAYS = ("image_k", "image_v", "text_k", "text_v")
# In a batch (ipjax/data/pipeline.py) and at the fusion (ipjax/model/iperceive.py) a stored array is named
# "kv_" + its field name, beside the padding masks kv_image_mask / kv_text_mask and kv_image_grid.


class KVError(KeyError):
  """A KV entry is missing or malformed; names the sample."""

  def __init__(self, sample_id: str, message: str):
    super().__init__(f"sample {sample_id!r}: field 'kv': {message}")
    self.sample_id = sample_id
    self.message = message

  def __reduce__(self):  # so the error survives the trip from a worker process
    return type(self), (self.sample_id, self.message)

  def __str__(self):  # KeyError would quote the message
    return self.args[0]


def to_bf16(x) -> np.ndarray:
  """A numpy bfloat16 array from float32/float16/bfloat16 (or a uint16 array of bf16 bit patterns)."""
  x = np.asarray(x)
  if x.dtype == BF16:
    return x
  if x.dtype == np.uint16:
    return x.view(BF16)
  if np.issubdtype(x.dtype, np.floating):
    return x.astype(BF16)
  raise TypeError(f"cannot store dtype {x.dtype} as bfloat16")


def _check_kv_dtype(kv_dtype: str) -> str:
  if kv_dtype not in KV_DTYPES:
    raise ValueError(f"kv_dtype {kv_dtype!r}: use one of {', '.join(KV_DTYPES)}")
  return kv_dtype


def quantise_fp8(x) -> tuple[np.ndarray, np.ndarray]:
  """x [..., head_dim] (rounded to bf16 first, as bf16 storage would) -> (e4m3 codes [..., head_dim],
  float32 scales [...]), scale = max|x| / 448 per vector.

  Keys and values have a few large channels and tokens; one scale per [layer, token, head] vector keeps an
  outlier from flattening its neighbours, and mapping each vector's largest element to 448 uses e4m3's whole
  range. Elements keep 3 mantissa bits down to 2^-6 * scale (e4m3 subnormals below that, 2^-9 * scale
  apart), so |x - q * scale| <= 2^-4 |x| + 2^-10 * scale. An all-zero vector gets scale 1 (codes 0, exact).
  Values must be finite (e4m3fn has no infinity); raises ValueError otherwise.
  """
  x = to_bf16(x).astype(np.float32)
  if not np.isfinite(x).all():
    raise ValueError("fp8 KV storage needs finite values (e4m3fn has no infinity)")
  peak = np.abs(x).max(axis=-1)
  scale = np.where(peak > 0, peak / np.float32(FP8_MAX), np.float32(1)).astype(np.float32)
  # Clipped: the quotient can pass 448 a little when the scale rounded down, and a cast of 464+ gives NaN.
  q = np.clip(x / scale[..., None], -FP8_MAX, FP8_MAX).astype(FP8)
  return q, scale


def dequantise_fp8(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
  """codes [..., head_dim] (e4m3), scales [...] (float32) -> bfloat16 [..., head_dim]."""
  return (q.astype(np.float32) * scale.astype(np.float32)[..., None]).astype(BF16)


def stored_nbytes(shape: tuple[int, ...], kv_dtype: str = "bf16") -> int:
  """Bytes on disk of one KV array of `shape` [..., head_dim] (without the record's small header)."""
  vectors, head_dim = int(np.prod(shape[:-1])), int(shape[-1])
  if _check_kv_dtype(kv_dtype) == "bf16":
    return vectors * 2 * head_dim
  return vectors * (head_dim + 4)  # 1-byte codes + a float32 scale


@dataclasses.dataclass
class SampleKV:
  """The VLM's keys and values for one sample (shapes in the module docstring): the one KV type from the
  VLM (`ipjax.vlm.hf_kv.extract_kv`, `ipjax.vlm.qwen3vl_inputs.sample_kv`) through storage to the loader.

  Arrays are bfloat16 (float input is rounded to it), unless `exact`: then float32 arrays are kept as given
  (a VLM extraction for checks, `storage_bf16=False`). Writing always stores bfloat16 (or fp8).
  """

  layers: tuple[int, ...]
  image_k: np.ndarray
  image_v: np.ndarray
  image_grid: np.ndarray
  text_k: np.ndarray
  text_v: np.ndarray
  exact: bool = dataclasses.field(default=False, kw_only=True, compare=False)

  def __post_init__(self):
    self.layers = tuple(int(l) for l in self.layers)
    for name in ("image_k", "image_v", "text_k", "text_v"):
      x = np.asarray(getattr(self, name))
      setattr(self, name, x if self.exact and x.dtype == np.float32 else to_bf16(x))
    self.image_grid = np.asarray(self.image_grid, np.int32)

  @property
  def num_frames(self) -> int:
    return int(self.image_k.shape[1])

  @property
  def num_image_tokens(self) -> int:
    return int(self.image_k.shape[2])

  @property
  def num_text_tokens(self) -> int:
    return int(self.text_k.shape[1])

  @property
  def kv_heads(self) -> int:
    return int(self.text_k.shape[-2])

  @property
  def head_dim(self) -> int:
    return int(self.text_k.shape[-1])

  def validate(self, sample_id: str) -> "SampleKV":
    """Checks the shapes agree with each other; raises KVError naming the sample."""
    n = len(self.layers)
    if self.image_k.ndim != 5 or self.image_k.shape != self.image_v.shape:
      raise KVError(sample_id, f"image_k {self.image_k.shape} and image_v {self.image_v.shape} must both be "
                               "[L, F_obs, T_img, kv_heads, head_dim]")
    if self.text_k.ndim != 4 or self.text_k.shape != self.text_v.shape:
      raise KVError(sample_id, f"text_k {self.text_k.shape} and text_v {self.text_v.shape} must both be "
                               "[L, T_text, kv_heads, head_dim]")
    if self.image_k.shape[0] != n or self.text_k.shape[0] != n:
      raise KVError(sample_id, f"{n} layers {self.layers}, but arrays have {self.image_k.shape[0]} (image) "
                               f"and {self.text_k.shape[0]} (text)")
    if self.image_k.shape[3:] != self.text_k.shape[2:]:
      raise KVError(sample_id, f"image heads/dim {self.image_k.shape[3:]} differ from text "
                               f"{self.text_k.shape[2:]}")
    f, t = self.image_k.shape[1:3]
    if self.image_grid.shape != (f, 2):
      raise KVError(sample_id, f"image_grid shape {self.image_grid.shape}, expected ({f}, 2)")
    if np.any(self.image_grid != self.image_grid[:1]):
      raise KVError(sample_id, f"frames have different token grids {self.image_grid.tolist()}")
    if f and int(np.prod(self.image_grid[0])) != t:
      raise KVError(sample_id, f"grid {self.image_grid[0].tolist()} has {int(np.prod(self.image_grid[0]))} "
                               f"tokens, arrays have {t}")
    return self


def _bits(a: np.ndarray) -> bytes:
  return np.ascontiguousarray(a).view(np.uint16).astype("<u2", copy=False).tobytes()


def stored_kv(kv: SampleKV, kv_dtype: str = "bf16") -> SampleKV:
  """What a KVStore returns for `kv` once written with `kv_dtype` (`kv` itself for bf16)."""
  if _check_kv_dtype(kv_dtype) == "bf16":
    return dataclasses.replace(kv, **{n: to_bf16(getattr(kv, n)) for n in ARRAYS})
  return dataclasses.replace(kv, **{n: dequantise_fp8(*quantise_fp8(getattr(kv, n))) for n in ARRAYS})


def encode_kv(sample_id: str, kv: SampleKV, kv_dtype: str = "bf16") -> bytes:
  kv.validate(sample_id)
  meta = {"format_version": FORMAT_VERSION, "sample_id": sample_id, "layers": list(kv.layers),
          "image_shape": list(kv.image_k.shape), "text_shape": list(kv.text_k.shape),
          "image_grid": kv.image_grid.tolist()}
  if _check_kv_dtype(kv_dtype) == "bf16":  # byte for byte the records written before fp8 existed
    return blob.pack(MAGIC, meta, {n: _bits(to_bf16(getattr(kv, n))) for n in ARRAYS})
  meta.update(format_version=FP8_FORMAT_VERSION, kv_dtype=kv_dtype)
  blobs = {}
  for n in ARRAYS:
    try:
      q, scale = quantise_fp8(getattr(kv, n))
    except ValueError as e:
      raise KVError(sample_id, f"{n}: {e}") from None
    blobs[n], blobs[n + "_scale"] = q.view(np.uint8).tobytes(), scale.astype("<f4").tobytes()
  return blob.pack(MAGIC, meta, blobs)


def decode_kv(record: bytes, sample_id: str) -> SampleKV:
  try:
    meta, blobs = blob.unpack(MAGIC, record)
  except blob.CorruptRecord as e:
    raise KVError(sample_id, f"corrupt KV record: {e}") from None
  if meta.get("sample_id") != sample_id:
    raise KVError(sample_id, f"the index points at the record of {meta.get('sample_id')!r}")
  form = (meta.get("format_version"), meta.get("kv_dtype", "bf16"))
  if form not in ((FORMAT_VERSION, "bf16"), (FP8_FORMAT_VERSION, "fp8")):
    raise KVError(sample_id, f"unknown KV record format {form[0]} ({form[1]}); written by a newer ipjax?")

  def raw(name, shape, dtype):
    data, dtype = blobs.get(name), np.dtype(dtype)
    if data is None or len(data) != dtype.itemsize * int(np.prod(shape)):
      raise KVError(sample_id, f"{name}: {'no' if data is None else len(data)} bytes for shape {shape}")
    return np.frombuffer(data, dtype).reshape(shape)

  def arr(name, shape):
    if form[1] == "bf16":
      return raw(name, shape, "<u2").view(BF16)
    return dequantise_fp8(raw(name, shape, np.uint8).view(FP8), raw(name + "_scale", shape[:-1], "<f4"))

  ishape, tshape = tuple(meta["image_shape"]), tuple(meta["text_shape"])
  return SampleKV(layers=tuple(meta["layers"]), image_k=arr("image_k", ishape),
                  image_v=arr("image_v", ishape),
                  image_grid=np.asarray(meta["image_grid"], np.int32).reshape(ishape[1], 2),
                  text_k=arr("text_k", tshape), text_v=arr("text_v", tshape))


def read_manifest(kv_dir: str) -> dict | None:
  """KV_DIR's manifest, None before the first write; one from before fp8 storage existed reads as bf16."""
  path = os.path.join(kv_dir, MANIFEST)
  if not os.path.exists(path):
    return None
  with open(path) as f:
    manifest = json.load(f)
  manifest.setdefault("kv_dtype", "bf16")
  return manifest


def _check_manifest(kv_dir: str, want: dict) -> None:
  """Writes the KV manifest, or checks an existing one agrees (writers of one directory must agree)."""
  path = os.path.join(kv_dir, MANIFEST)
  have = read_manifest(kv_dir)
  if have is not None:
    diff = {k: (have.get(k), v) for k, v in want.items() if have.get(k) != v}
    if diff:
      raise ValueError(f"{path}: this KV does not match the directory's manifest: "
                       + ", ".join(f"{k} is {a!r} there, {b!r} here" for k, (a, b) in diff.items()))
  else:
    write_json_atomic(path, want)


class KVWriter:
  """Writes SampleKV records to KV_DIR/<shard_name>.array_record; the index is written on close.

  `image_policy` names how the images were sized for the VLM (e.g. "qwen3vl-fixed-448"); it, the storage
  dtype `kv_dtype` ("bf16" or "fp8", module docstring) and the layers / kv_heads / head_dim of the first
  write go into the directory's manifest, and every later write (from any writer) must agree.
  """

  def __init__(self, kv_dir: str, shard_name: str, image_policy: str = "unspecified",
               extra: dict | None = None, kv_dtype: str = "bf16"):
    self.kv_dtype = _check_kv_dtype(kv_dtype)
    os.makedirs(kv_dir, exist_ok=True)
    self.kv_dir, self.shard_name = kv_dir, shard_name
    self.image_policy, self.extra = image_policy, dict(extra or {})
    self.path = os.path.join(kv_dir, shard_name + SHARD_SUFFIX)
    if os.path.exists(os.path.join(kv_dir, shard_name + INDEX_SUFFIX)):
      raise FileExistsError(f"KV shard {self.path} already exists and is complete")
    self._writer = array_record_module.ArrayRecordWriter(self.path, WRITER_OPTIONS)
    self._index: dict[str, int] = {}
    self._checked = False
    self._closed = False

  def write(self, sample_id: str, kv: SampleKV) -> None:
    if sample_id in self._index:
      raise KVError(sample_id, f"written twice to {self.path}")
    record = encode_kv(sample_id, kv, self.kv_dtype)
    if not self._checked:
      # kv_dtype after `extra`: a manifest copied from another directory (oracle KV) must not mislabel ours.
      _check_manifest(self.kv_dir, {"format_version": FORMAT_VERSION, "layers": list(kv.layers),
                                    "kv_heads": kv.kv_heads, "head_dim": kv.head_dim,
                                    "image_policy": self.image_policy, **self.extra,
                                    "kv_dtype": self.kv_dtype})
      self._first = (kv.layers, kv.kv_heads, kv.head_dim)
      self._checked = True
    elif (kv.layers, kv.kv_heads, kv.head_dim) != self._first:
      raise KVError(sample_id, f"layers/kv_heads/head_dim {(kv.layers, kv.kv_heads, kv.head_dim)} differ "
                               f"from this shard's {self._first}")
    self._writer.write(record)
    self._index[sample_id] = len(self._index)

  def close(self) -> None:
    if self._closed:
      return
    self._writer.close()
    write_json_atomic(os.path.join(self.kv_dir, self.shard_name + INDEX_SUFFIX),
                       {"format_version": FORMAT_VERSION, "file": self.shard_name + SHARD_SUFFIX,
                        "positions": self._index})
    self._closed = True

  def __enter__(self) -> "KVWriter":
    return self

  def __exit__(self, exc_type, *_):
    if exc_type is None:
      self.close()
    else:  # no index: the partial shard stays invisible to readers and can be rewritten
      self._writer.close()
      self._closed = True


class KVStore:
  """Random access to the KV of every complete shard in KV_DIR: `get(sample_id)`, `has(sample_id)`.

  Picklable (readers reopen lazily in worker processes).
  """

  def __init__(self, kv_dir: str):
    if not os.path.isdir(kv_dir):
      raise FileNotFoundError(f"KV directory {kv_dir} does not exist")
    self.kv_dir = kv_dir
    self.manifest = read_manifest(kv_dir) or {}
    self._where: dict[str, tuple[int, int]] = {}
    paths, owner = [], {}
    for name in sorted(os.listdir(kv_dir)):
      if not name.endswith(INDEX_SUFFIX):
        continue
      with open(os.path.join(kv_dir, name)) as f:
        index = json.load(f)
      k = len(paths)
      paths.append(os.path.join(kv_dir, index["file"]))
      for sid, pos in index["positions"].items():
        if sid in self._where:
          raise ValueError(f"KV of sample {sid!r} is in two shards: {owner[sid]} and {index['file']}")
        self._where[sid] = (k, int(pos))
        owner[sid] = index["file"]
    self._readers = ShardReaders(paths)

  @property
  def layers(self) -> tuple[int, ...]:
    return tuple(self.manifest.get("layers", ()))

  @property
  def kv_dtype(self) -> str:
    """The storage dtype ("bf16", "fp8"); `get` returns bfloat16 arrays either way."""
    return self.manifest.get("kv_dtype", "bf16")

  def has(self, sample_id: str) -> bool:
    return sample_id in self._where

  __contains__ = has

  def __len__(self) -> int:
    return len(self._where)

  def sample_ids(self) -> list[str]:
    return sorted(self._where)

  def get(self, sample_id: str) -> SampleKV:
    """The KV of one sample (bfloat16, dequantised if stored as fp8); KVError naming the sample when it is
    absent or damaged."""
    if sample_id not in self._where:
      raise KVError(sample_id, f"no KV entry in {self.kv_dir} (run the KV precompute for this split)")
    shard, pos = self._where[sample_id]
    try:
      record = self._readers.read(shard, pos)
    except (OSError, RuntimeError, ValueError) as e:
      raise KVError(sample_id, f"cannot read {self._readers.paths[shard]}: {e}") from None
    return decode_kv(record, sample_id).validate(sample_id)
