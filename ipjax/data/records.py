"""Samples on disk: sharded ArrayRecord files of encoded samples, with a manifest.

Layout of a data directory:

  DATA_DIR/manifest.json                 counts, splits, scenes, frame sizes, generator and version
  DATA_DIR/<split>/<shard>.array_record  one encoded sample per record
  DATA_DIR/<split>/<shard>.json          the shard's index: sample ids, scene ids, frame counts and sizes

Writers (one per process) each write their own shards with `ShardWriter`; `write_manifest` then
gathers the shard indexes into `manifest.json`. Readers: `open_split(data_dir, split)` is a
random-access source of encoded records (what Grain reads), `decode(record)` turns one into a
`Sample`.

A record is a `blob` container (magic b"IPJS"): a JSON header with the poses, intrinsics, instruction
and metadata (floats written exactly), then one blob per frame and field: RGB as PNG (lossless,
default) or JPEG, depth as 16-bit PNG of millimetres (0 = unknown; depth beyond 65.535 m is stored
as unknown), semantic and instance masks as 16-bit PNG.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import Counter
from typing import Iterable

import cv2
import numpy as np
from array_record.python import array_record_module

from ipjax.data import blob
from ipjax.data.schema import Sample, SampleError

FORMAT = "ipjax-samples"
FORMAT_VERSION = 1
MAGIC = b"IPJS"
MANIFEST = "manifest.json"
SHARD_SUFFIX = ".array_record"
_RANDOM_ACCESS = "readahead_buffer_size:0,max_parallelism:0"
# One record per chunk for random access; no compression: images are PNG/JPEG already and KV bits
# barely compress, while zstd would double the read time of a KV record.
WRITER_OPTIONS = "group_size:1,uncompressed"


# ------------------------------------------------------------------------------------------ encode / decode

def _encode_png(arr: np.ndarray) -> bytes:
  ok, buf = cv2.imencode(".png", arr)
  if not ok:
    raise ValueError("PNG encoding failed")
  return buf.tobytes()


def encode(sample: Sample, image_format: str = "png", jpeg_quality: int = 95) -> bytes:
  """Validates and serialises one sample to a record (bytes)."""
  sample.validate()
  if image_format not in ("png", "jpeg"):
    raise ValueError(f"image_format must be 'png' or 'jpeg', got {image_format!r}")
  f, h, w, _ = sample.images.shape
  blobs: dict[str, bytes] = {}
  for i in range(f):
    bgr = np.ascontiguousarray(sample.images[i, :, :, ::-1])
    if image_format == "png":
      blobs[f"rgb{i}"] = _encode_png(bgr)
    else:
      ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
      if not ok:
        raise SampleError(sample.sample_id, f"images[{i}]", "JPEG encoding failed")
      blobs[f"rgb{i}"] = buf.tobytes()
  if sample.depth is not None:
    mm = np.round(np.asarray(sample.depth, np.float64) * 1000.0)
    mm = np.where(mm > 65535, 0, mm).astype(np.uint16)
    for i in range(f):
      blobs[f"depth{i}"] = _encode_png(mm[i])
  for name in ("semantic", "instance"):
    m = getattr(sample, name)
    if m is not None:
      m16 = m.astype(np.uint16)
      for i in range(f):
        blobs[f"{name}{i}"] = _encode_png(m16[i])
  box = None if sample.target_box is None else np.asarray(sample.target_box, np.float64).tolist()
  meta = {
      "format_version": FORMAT_VERSION,
      "sample_id": sample.sample_id,
      "scene_id": sample.scene_id,
      "num_frames": f, "height": h, "width": w,
      "image_format": image_format,
      "cam_to_world": np.asarray(sample.cam_to_world, np.float64).tolist(),
      "intrinsics": np.asarray(sample.intrinsics, np.float64).tolist(),
      "instruction": {k: (np.asarray(v, np.float64).tolist() if k == "point" else v)
                      for k, v in sample.instruction.items() if v is not None},
      "target_object_id": None if sample.target_object_id is None else int(sample.target_object_id),
      "target_box": box,
      "fields": [n for n in ("depth", "semantic", "instance") if getattr(sample, n) is not None],
      "meta": sample.meta,
  }
  return blob.pack(MAGIC, meta, blobs)


def record_sample_id(record: bytes) -> str | None:
  """The sample id in a record's header, or None when the header cannot be read."""
  try:
    meta, _ = blob.unpack(MAGIC, record)
    return meta.get("sample_id")
  except blob.CorruptRecord as e:
    return (e.meta or {}).get("sample_id")


def decode(record: bytes, sample_id_hint: str | None = None, validate: bool = True) -> Sample:
  """Record bytes -> Sample. Raises SampleError naming the sample (from the header, else `sample_id_hint`)."""
  try:
    meta, blobs = blob.unpack(MAGIC, record)
  except blob.CorruptRecord as e:
    sid = (e.meta or {}).get("sample_id") or sample_id_hint or "<unknown>"
    raise SampleError(sid, "record", str(e)) from None
  sid = meta.get("sample_id") or sample_id_hint or "<unknown>"
  if meta.get("format_version") != FORMAT_VERSION:
    raise SampleError(sid, "record",
                      f"format version {meta.get('format_version')} (this code reads {FORMAT_VERSION})")
  try:
    f, h, w = meta["num_frames"], meta["height"], meta["width"]

    def img(name, flags, dtype, shape):
      out = []
      for i in range(f):
        key = f"{name}{i}"
        if key not in blobs:
          raise SampleError(sid, f"{name}[{i}]", "missing from the record")
        a = cv2.imdecode(np.frombuffer(blobs[key], np.uint8), flags)
        if a is None:
          raise SampleError(sid, f"{name}[{i}]", "corrupt image (cannot be decoded)")
        if a.shape != shape or a.dtype != dtype:
          raise SampleError(sid, f"{name}[{i}]",
                            f"decoded to {a.shape} {a.dtype}, header says {shape} {dtype}")
        out.append(a)
      return np.stack(out)

    images = img("rgb", cv2.IMREAD_COLOR, np.uint8, (h, w, 3))[..., ::-1]
    images = np.ascontiguousarray(images)
    fields = meta["fields"]
    depth = semantic = instance = None
    if "depth" in fields:
      depth = img("depth", cv2.IMREAD_UNCHANGED, np.uint16, (h, w)).astype(np.float32) / np.float32(1000.0)
    if "semantic" in fields:
      semantic = img("semantic", cv2.IMREAD_UNCHANGED, np.uint16, (h, w)).astype(np.int32)
    if "instance" in fields:
      instance = img("instance", cv2.IMREAD_UNCHANGED, np.uint16, (h, w)).astype(np.int32)
    ins = dict(meta["instruction"])
    sample = Sample(
        sample_id=sid, scene_id=meta["scene_id"], images=images,
        cam_to_world=np.asarray(meta["cam_to_world"], np.float64),
        intrinsics=np.asarray(meta["intrinsics"], np.float64),
        instruction=ins, depth=depth, semantic=semantic, instance=instance,
        target_object_id=meta["target_object_id"],
        target_box=None if meta["target_box"] is None else np.asarray(meta["target_box"], np.float64),
        meta=meta.get("meta", {}),
    )
  except KeyError as e:
    raise SampleError(sid, str(e.args[0]), "missing from the record header") from None
  return sample.validate() if validate else sample


# ------------------------------------------------------------------------------------------------ writing

class ShardWriter:
  """Writes validated samples to DATA_DIR/<split>/<shard_name>.array_record and its index on close.

  The index (<shard_name>.json) is written last, atomically, so a shard without one is incomplete and
  ignored by `write_manifest`.
  """

  def __init__(self, data_dir: str, split: str, shard_name: str, image_format: str = "png",
               jpeg_quality: int = 95):
    self.dir = os.path.join(data_dir, split)
    os.makedirs(self.dir, exist_ok=True)
    self.shard_name, self.split = shard_name, split
    self.image_format, self.jpeg_quality = image_format, jpeg_quality
    self.path = os.path.join(self.dir, shard_name + SHARD_SUFFIX)
    self._writer = array_record_module.ArrayRecordWriter(self.path, WRITER_OPTIONS)
    self._ids: list[str] = []
    self._scenes: list[str] = []
    self._frames: list[int] = []
    self._sizes: list[tuple[int, int]] = []
    self._closed = False

  def write(self, sample: Sample) -> None:
    record = encode(sample, self.image_format, self.jpeg_quality)
    self._writer.write(record)
    self._ids.append(sample.sample_id)
    self._scenes.append(sample.scene_id)
    self._frames.append(sample.num_frames)
    self._sizes.append(sample.frame_size)

  def close(self) -> None:
    if self._closed:
      return
    self._writer.close()
    index = {"format": FORMAT, "format_version": FORMAT_VERSION, "split": self.split,
             "file": self.shard_name + SHARD_SUFFIX, "num_samples": len(self._ids),
             "sample_ids": self._ids, "scene_ids": self._scenes, "num_frames": self._frames,
             "frame_sizes": [list(s) for s in self._sizes]}
    write_json_atomic(os.path.join(self.dir, self.shard_name + ".json"), index)
    self._closed = True

  def __enter__(self) -> "ShardWriter":
    return self

  def __exit__(self, exc_type, *_):
    if exc_type is None:
      self.close()
    else:  # leave no index, so the partial shard is not mistaken for a complete one
      self._writer.close()
      self._closed = True


def write_json_atomic(path: str, obj) -> None:
  tmp = f"{path}.tmp{os.getpid()}.{threading.get_ident()}"
  with open(tmp, "w") as f:
    json.dump(obj, f, separators=(",", ":"))
  os.replace(tmp, path)


def _shard_indexes(split_dir: str) -> list[dict]:
  out = []
  for name in sorted(os.listdir(split_dir)):
    if name.endswith(".json") and os.path.exists(os.path.join(split_dir, name[:-5] + SHARD_SUFFIX)):
      with open(os.path.join(split_dir, name)) as f:
        out.append(json.load(f))
  return out


def write_manifest(data_dir: str, generator: str, generator_version: str, extra: dict | None = None) -> dict:
  """Gathers every complete shard under DATA_DIR/<split>/ into DATA_DIR/manifest.json; returns it."""
  splits = {}
  for split in sorted(os.listdir(data_dir)):
    split_dir = os.path.join(data_dir, split)
    if not os.path.isdir(split_dir):
      continue
    shards = _shard_indexes(split_dir)
    if not shards:
      continue
    ids = [i for s in shards for i in s["sample_ids"]]
    dup = [k for k, n in Counter(ids).items() if n > 1]
    if dup:
      raise ValueError(f"split {split!r}: sample ids written twice, e.g. {dup[:3]}")
    splits[split] = {
        "num_samples": len(ids),
        "shards": [{"file": s["file"], "num_samples": s["num_samples"]} for s in shards],
        "scenes": sorted({sc for s in shards for sc in s["scene_ids"]}),
        "frame_sizes": [list(fs) for fs in sorted({tuple(fs) for s in shards for fs in s["frame_sizes"]})],
        "num_frames": {str(k): v for k, v in
                       sorted(Counter(n for s in shards for n in s["num_frames"]).items())},
    }
  manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "generator": generator,
              "generator_version": generator_version,
              "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "num_samples": sum(s["num_samples"] for s in splits.values()), "splits": splits,
              **(extra or {})}
  write_json_atomic(os.path.join(data_dir, MANIFEST), manifest)
  return manifest


def read_manifest(data_dir: str) -> dict:
  path = os.path.join(data_dir, MANIFEST)
  if not os.path.exists(path):
    raise FileNotFoundError(f"{data_dir}: no {MANIFEST} (not a data directory, or writing it did not finish)")
  with open(path) as f:
    manifest = json.load(f)
  if manifest.get("format") != FORMAT or manifest.get("format_version") != FORMAT_VERSION:
    raise ValueError(f"{path}: format {manifest.get('format')} v{manifest.get('format_version')}, "
                     f"expected {FORMAT} v{FORMAT_VERSION}")
  return manifest


# ------------------------------------------------------------------------------------------------ reading

class ShardReaders:
  """Lazily opened random-access ArrayRecord readers over a list of files; picklable (reopens in workers)."""

  def __init__(self, paths: Iterable[str]):
    self.paths = list(paths)
    self._readers: list = [None] * len(self.paths)
    self._lock = threading.Lock()

  def reader(self, i: int):
    if self._readers[i] is None:
      with self._lock:
        if self._readers[i] is None:
          if not os.path.exists(self.paths[i]):
            raise FileNotFoundError(f"shard {self.paths[i]} is missing")
          self._readers[i] = array_record_module.ArrayRecordReader(self.paths[i], _RANDOM_ACCESS)
    return self._readers[i]

  def read(self, i: int, position: int) -> bytes:
    return self.reader(i).read([position])[0]

  def __getstate__(self):
    return {"paths": self.paths}

  def __setstate__(self, state):
    self.__init__(state["paths"])


class SampleSource:
  """Random access to the encoded samples of one split (Grain's RandomAccessDataSource protocol).

  `source[i]` is the record bytes of sample i (manifest shard order); `sample_id(i)` / `scene_id(i)`
  come from the shard indexes without reading the record; `get(i)` decodes.
  """

  def __init__(self, data_dir: str, split: str):
    manifest = read_manifest(data_dir)
    if split not in manifest["splits"]:
      raise KeyError(f"{data_dir}: no split {split!r} (has {sorted(manifest['splits'])})")
    self.data_dir, self.split = data_dir, split
    self.manifest = manifest
    split_dir = os.path.join(data_dir, split)
    self._ids: list[str] = []
    self._scenes: list[str] = []
    self._loc: list[tuple[int, int]] = []
    paths = []
    for k, shard in enumerate(manifest["splits"][split]["shards"]):
      index_path = os.path.join(split_dir, shard["file"][:-len(SHARD_SUFFIX)] + ".json")
      with open(index_path) as f:
        index = json.load(f)
      if index["num_samples"] != shard["num_samples"]:
        raise ValueError(f"{index_path}: {index['num_samples']} samples, manifest says "
                         f"{shard['num_samples']}")
      paths.append(os.path.join(split_dir, shard["file"]))
      self._ids += index["sample_ids"]
      self._scenes += index["scene_ids"]
      self._loc += [(k, j) for j in range(index["num_samples"])]
    self._readers = ShardReaders(paths)

  def __len__(self) -> int:
    return len(self._ids)

  def __getitem__(self, i: int) -> bytes:
    i = int(i)
    if not 0 <= i < len(self._ids):
      raise IndexError(f"index {i} out of range for split {self.split!r} of {len(self._ids)} samples")
    shard, pos = self._loc[i]
    try:
      return self._readers.read(shard, pos)
    except (OSError, RuntimeError, ValueError) as e:  # array_record raises on a damaged file
      raise SampleError(self._ids[i], "record",
                        f"cannot read from {self._readers.paths[shard]}: {e}") from None

  def sample_id(self, i: int) -> str:
    return self._ids[i]

  def scene_id(self, i: int) -> str:
    return self._scenes[i]

  def get(self, i: int) -> Sample:
    return decode(self[i], sample_id_hint=self._ids[i])

  def __repr__(self) -> str:
    return f"SampleSource({self.data_dir!r}, {self.split!r}, {len(self)} samples)"


def open_split(data_dir: str, split: str) -> SampleSource:
  """The random-access source of encoded records of DATA_DIR's `split` (decode each with `decode`)."""
  return SampleSource(data_dir, split)
