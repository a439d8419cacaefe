"""Records and KV storage: write-read round trips, manifest, and bad records naming the sample."""

import json
import os
import pickle

import ml_dtypes
import numpy as np
import pytest

from ipjax.data import blob, kv_store, records
from ipjax.data.kv_store import KVError, KVStore, KVWriter, SampleKV
from ipjax.data.schema import SampleError
from test_data_schema import make_sample


def assert_same_sample(a, b, depth_atol=5.01e-4):
  fields = ("sample_id", "scene_id", "target_object_id", "meta")
  assert [getattr(a, f) for f in fields] == [getattr(b, f) for f in fields]
  np.testing.assert_array_equal(a.images, b.images)
  np.testing.assert_array_equal(a.cam_to_world, b.cam_to_world)  # exact: floats go through JSON repr
  np.testing.assert_array_equal(a.intrinsics, b.intrinsics)
  np.testing.assert_array_equal(a.target_box, b.target_box)
  assert a.instruction == b.instruction
  for name in ("semantic", "instance"):
    np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
  if a.depth is None:
    assert b.depth is None
  else:
    np.testing.assert_allclose(a.depth, b.depth, atol=depth_atol, rtol=0)  # 1 mm quantisation


def test_encode_decode_round_trip():
  s = make_sample(frames=6)
  out = records.decode(records.encode(s))
  assert_same_sample(s, out)
  assert out.depth.dtype == np.float32 and out.images.dtype == np.uint8
  bare = make_sample(frames=2, dense=False, point=False)
  out = records.decode(records.encode(bare))
  assert out.depth is None and out.semantic is None and "point" not in out.instruction
  assert_same_sample(bare, out)


def test_jpeg_is_close_and_depth_range():
  s = make_sample(dense=True)
  ramp = np.linspace(0, 255, 32, dtype=np.uint8)[None, None, :, None]
  s.images = np.broadcast_to(ramp, s.images.shape).copy()
  s.depth[0, 0, 0] = 70.0  # beyond the 16-bit millimetre range: stored as unknown
  out = records.decode(records.encode(s, image_format="jpeg", jpeg_quality=95))
  assert np.abs(out.images.astype(int) - s.images).mean() < 2.0
  assert out.depth[0, 0, 0] == 0.0


def test_shards_manifest_and_random_access(tmp_path):
  d = str(tmp_path / "data")
  samples = {"train": [make_sample(i, sample_id=f"t{i}", scene_id=f"sc{i // 3}") for i in range(7)],
             "val": [make_sample(100, sample_id="v0", scene_id="scv", frames=3)]}
  for split, ss in samples.items():
    for k in range(0, len(ss), 4):
      with records.ShardWriter(d, split, f"shard-{k:03d}") as w:
        for s in ss[k:k + 4]:
          w.write(s)
  m = records.write_manifest(d, generator="test", generator_version="1.2")
  assert m["num_samples"] == 8
  assert m["splits"]["train"]["num_samples"] == 7 and len(m["splits"]["train"]["shards"]) == 2
  assert m["splits"]["train"]["scenes"] == ["sc0", "sc1", "sc2"]
  assert m["splits"]["val"]["num_frames"] == {"3": 1}
  assert m["splits"]["train"]["frame_sizes"] == [[24, 32]]
  assert records.read_manifest(d)["generator_version"] == "1.2"
  src = records.open_split(d, "train")
  assert len(src) == 7
  for i in (6, 0, 3):  # random order
    assert src.sample_id(i) == f"t{i}" and src.scene_id(i) == f"sc{i // 3}"
    assert_same_sample(samples["train"][i], records.decode(src[i]))
  src2 = pickle.loads(pickle.dumps(src))  # what worker processes get
  assert_same_sample(samples["train"][5], src2.get(5))
  with pytest.raises(KeyError, match="no split 'test'"):
    records.open_split(d, "test")
  with pytest.raises(IndexError):
    src[7]


def test_incomplete_shard_and_duplicates(tmp_path):
  d = str(tmp_path)
  with records.ShardWriter(d, "train", "a") as w:
    w.write(make_sample(0, sample_id="x"))
  with pytest.raises(RuntimeError):
    with records.ShardWriter(d, "train", "b") as w:
      w.write(make_sample(1, sample_id="y"))
      raise RuntimeError("worker died")
  assert records.write_manifest(d, "t", "0")["splits"]["train"]["num_samples"] == 1  # "b" has no index
  with records.ShardWriter(d, "train", "c") as w:
    w.write(make_sample(0, sample_id="x"))
  with pytest.raises(ValueError, match="written twice"):
    records.write_manifest(d, "t", "0")


def test_writer_refuses_invalid_sample(tmp_path):
  s = make_sample(sample_id="nan-pose")
  s.cam_to_world[1, 2, 3] = np.nan
  with records.ShardWriter(str(tmp_path), "train", "a") as w:
    with pytest.raises(SampleError, match="'nan-pose'.*cam_to_world"):
      w.write(s)


def test_truncated_and_corrupt_records_name_the_sample():
  s = make_sample(sample_id="broken-7")
  rec = records.encode(s)
  for cut in (len(rec) - 1, len(rec) // 2, 200):
    with pytest.raises(SampleError) as info:
      records.decode(rec[:cut])
    assert info.value.sample_id == "broken-7" and info.value.field == "record"
  flipped = bytearray(rec)
  flipped[-10] ^= 0xFF
  with pytest.raises(SampleError, match="'broken-7'.*checksum"):
    records.decode(bytes(flipped))
  # Header cut too: the id comes from the caller's hint (the shard index).
  with pytest.raises(SampleError) as info:
    records.decode(rec[:20], sample_id_hint="from-index")
  assert info.value.sample_id == "from-index"
  with pytest.raises(SampleError, match="not a b'IPJS' record"):
    records.decode(b"garbage bytes", sample_id_hint="g")


def test_corrupt_image_with_valid_checksum():
  s = make_sample(sample_id="bad-png")
  meta, blobs = blob.unpack(records.MAGIC, records.encode(s))
  blobs = {k: bytes(v) for k, v in blobs.items()}
  blobs["rgb2"] = b"\x89PNG not really"
  with pytest.raises(SampleError) as info:
    records.decode(blob.pack(records.MAGIC, meta, blobs))
  assert (info.value.sample_id, info.value.field) == ("bad-png", "rgb[2]")
  del blobs["rgb2"]
  with pytest.raises(SampleError, match="'rgb\\[2\\]'.*missing"):
    records.decode(blob.pack(records.MAGIC, meta, blobs))
  bad_meta = dict(meta)
  del bad_meta["intrinsics"]
  with pytest.raises(SampleError, match="'bad-png'.*'intrinsics'.*missing"):
    records.decode(blob.pack(records.MAGIC, bad_meta, {k: bytes(v) for k, v in blob.unpack(
        records.MAGIC, records.encode(s))[1].items()}))
  # A NaN pose written by some other tool is caught at decode (validation).
  nan_meta = dict(meta)
  nan_meta["cam_to_world"] = np.where(np.eye(4, dtype=bool), np.nan, 0.0)[None].repeat(4, 0).tolist()
  blobs2 = {k: bytes(v) for k, v in blob.unpack(records.MAGIC, records.encode(s))[1].items()}
  with pytest.raises(SampleError, match="'bad-png'.*'cam_to_world'.*non-finite"):
    records.decode(blob.pack(records.MAGIC, nan_meta, blobs2))


def make_kv(seed, frames=3, grid=(2, 3), text=5, layers=(8, 15, 23, 35), heads=2, dim=4):
  rng = np.random.default_rng(seed)
  t = grid[0] * grid[1]
  n = len(layers)
  return SampleKV(layers=layers,
                  image_k=rng.normal(size=(n, frames, t, heads, dim)).astype(np.float32),
                  image_v=rng.normal(size=(n, frames, t, heads, dim)).astype(ml_dtypes.bfloat16),
                  image_grid=np.tile(grid, (frames, 1)),
                  text_k=rng.normal(size=(n, text, heads, dim)).astype(np.float32),
                  text_v=rng.normal(size=(n, text, heads, dim)).astype(np.float32))


def test_kv_round_trip_bit_exact(tmp_path):
  d = str(tmp_path / "kv")
  kvs = {f"s{i}": make_kv(i, frames=1 + i % 3, text=3 + i) for i in range(6)}
  # Include bf16 specials: their bit patterns must survive.
  kvs["s0"].text_k.view(np.uint16)[0, 0, 0, :4] = [0x7F80, 0xFF80, 0x7FC1, 0x8000]  # +inf, -inf, a NaN, -0
  with KVWriter(d, "part-0", image_policy="fixed-28") as w:
    for sid in ("s0", "s1", "s2"):
      w.write(sid, kvs[sid])
  with KVWriter(d, "part-1", image_policy="fixed-28") as w:
    for sid in ("s3", "s4", "s5"):
      w.write(sid, kvs[sid])
  store = KVStore(d)
  assert len(store) == 6 and store.has("s4") and not store.has("zzz") and "s1" in store
  assert store.manifest["layers"] == [8, 15, 23, 35] and store.manifest["kv_heads"] == 2
  assert store.manifest["head_dim"] == 4 and store.manifest["image_policy"] == "fixed-28"
  store = pickle.loads(pickle.dumps(store))
  for sid in ("s5", "s0", "s3"):
    got, want = store.get(sid), kvs[sid]
    assert got.layers == want.layers
    for name in ("image_k", "image_v", "text_k", "text_v"):
      a, b = getattr(got, name), getattr(want, name)
      assert a.dtype == ml_dtypes.bfloat16 and a.shape == b.shape
      np.testing.assert_array_equal(a.view(np.uint16), b.view(np.uint16))
    np.testing.assert_array_equal(got.image_grid, want.image_grid)
    assert got.image_grid.dtype == np.int32
  # float32 input is stored rounded to the nearest bf16 (relative error <= 2^-8).
  raw = np.random.default_rng(0).normal(size=(4, 1, 6, 2, 4)).astype(np.float32)
  np.testing.assert_allclose(store.get("s0").image_k.astype(np.float32), raw, rtol=2 ** -8, atol=0)


def test_kv_errors(tmp_path):
  d = str(tmp_path)
  with KVWriter(d, "a", image_policy="p") as w:
    w.write("x", make_kv(0))
    with pytest.raises(KVError, match="'x'.*twice"):
      w.write("x", make_kv(0))
  with pytest.raises(KVError, match="'nope'.*no KV entry"):
    KVStore(d).get("nope")
  with pytest.raises(ValueError, match="head_dim is 4 there, 8 here"):
    with KVWriter(d, "b", image_policy="p") as w:
      w.write("y", make_kv(1, dim=8))
  assert not KVStore(d).has("y")  # the failed shard has no index
  with pytest.raises(ValueError, match="image_policy"):
    with KVWriter(d, "c", image_policy="other") as w:
      w.write("z", make_kv(2))
  bad = make_kv(3)
  bad.image_grid = np.array([[2, 3], [2, 3], [3, 2]])
  with KVWriter(d, "d", image_policy="p") as w:
    with pytest.raises(KVError, match="'w'.*different token grids"):
      w.write("w", bad)
    bad2 = make_kv(3)
    bad2.text_v = bad2.text_v[:, :2]
    with pytest.raises(KVError, match="text_k .* and text_v"):
      w.write("w", bad2)
  with KVWriter(d, "e", image_policy="p") as w:
    w.write("x", make_kv(0))
  with pytest.raises(ValueError, match="'x' is in two shards"):
    KVStore(d)


def test_kv_corrupt_record(tmp_path):
  d = str(tmp_path)
  with KVWriter(d, "a", image_policy="p") as w:
    w.write("x", make_kv(0))
    w.write("y", make_kv(1))
  # Point x's index entry at y's record: caught, naming the sample.
  idx_path = os.path.join(d, "a.index.json")
  with open(idx_path) as f:
    idx = json.load(f)
  idx["positions"]["x"] = 1
  with open(idx_path, "w") as f:
    json.dump(idx, f)
  with pytest.raises(KVError, match="'x'.*record of 'y'"):
    KVStore(d).get("x")


# ------------------------------------------------------------------------------------------- fp8 KV storage

def fp8_error_bound(x: np.ndarray) -> np.ndarray:
  """The largest |read - x| for bf16 values x [..., head_dim] stored as fp8 and read back as bf16.

  With s = max|x| / 448 per vector: e4m3 rounds x / s to 3 mantissa bits, error <= 2^-4 |x| (half a spacing
  of 2^(e-3) in the binade [2^e, 2^(e+1))), and, under e4m3's smallest normal 2^-6, to subnormals 2^-9
  apart, error <= 2^-10 s. Reading multiplies by s and rounds to bf16 (8 significant bits, error <= 2^-8
  of a value <= (1 + 2^-4) |x| + 2^-10 s). So
    |read - x| <= (2^-4 + 2^-8 + 2^-12) |x| + 2^-10 (1 + 2^-8) s + 2^-21 max|x|,
  the last term for float32 rounding of the scale, the division and the product. Relative to the vector's
  max: <= 0.0667 max|x|.
  """
  x = np.asarray(x, np.float32)
  peak = np.abs(x).max(-1, keepdims=True)
  return (2 ** -4 + 2 ** -8 + 2 ** -12) * np.abs(x) + 2 ** -10 * (1 + 2 ** -8) * peak / 448 + 2 ** -21 * peak


def spread_kv(seed: int, **kw) -> SampleKV:
  """make_kv with each [layer, token, head] vector scaled by 10^U(-3, 3): only per-vector scales keep the
  small vectors' precision (one scale per tensor, token or head would flush them to e4m3 zero)."""
  kv = make_kv(seed, **kw)
  rng = np.random.default_rng(seed + 100)
  for name in kv_store.ARRAYS:
    a = getattr(kv, name).astype(np.float32)
    setattr(kv, name, (a * 10.0 ** rng.uniform(-3, 3, a.shape[:-1] + (1,))).astype(ml_dtypes.bfloat16))
  return kv


def test_kv_fp8_round_trip_error_bound(tmp_path):
  d = str(tmp_path / "kv")
  kvs = {f"s{i}": spread_kv(i, frames=1 + i % 3, text=3 + i, dim=32) for i in range(3)}
  with KVWriter(d, "part-0", image_policy="p", kv_dtype="fp8") as w:
    for sid, kv in kvs.items():
      w.write(sid, kv)
  store = pickle.loads(pickle.dumps(KVStore(d)))
  assert store.kv_dtype == store.manifest["kv_dtype"] == "fp8"
  worst = 0.0
  for sid, want in kvs.items():
    got = store.get(sid)
    assert got.layers == want.layers
    np.testing.assert_array_equal(got.image_grid, want.image_grid)
    for name in kv_store.ARRAYS:
      a, x = getattr(got, name), getattr(want, name).astype(np.float32)
      assert a.dtype == ml_dtypes.bfloat16 and a.shape == x.shape  # what bf16 storage returns
      err = np.abs(a.astype(np.float32) - x)
      assert (err <= fp8_error_bound(x)).all(), (name, float((err / fp8_error_bound(x)).max()))
      normal = np.abs(x) >= 2 ** -6 * np.abs(x).max(-1, keepdims=True) / 448  # x / s in e4m3's normals
      worst = max(worst, float((err[normal] / np.abs(x[normal])).max()))
      # Each vector's largest element maps to e4m3's largest value, 448: no range is wasted.
      q, scale = kv_store.quantise_fp8(x)
      np.testing.assert_array_equal(np.abs(q.astype(np.float32)).max(-1), 448)
      np.testing.assert_array_equal(kv_store.dequantise_fp8(q, scale).view(np.uint16), a.view(np.uint16))
  assert 2 ** -5 < worst <= 2 ** -4 + 2 ** -8 + 2 ** -12  # 3 mantissa bits, not bf16's 7


def test_kv_fp8_zeros_outlier_and_non_finite(tmp_path):
  kv = make_kv(0, dim=32)
  kv.text_k[1, 2, 0] = 0  # an all-zero [layer, token, head] vector
  kv.text_k[1, 2, 1, 0] = 0  # and a zero element in another
  x = kv.image_k.astype(np.float32)
  x[2, 1, 3, 1, 5] = 3e4  # one huge outlier in one vector
  kv.image_k = x.astype(ml_dtypes.bfloat16)
  without = kv.image_k.copy()
  without[2, 1, 3, 1, 5] = 0
  got = kv_store.decode_kv(kv_store.encode_kv("z", kv, "fp8"), "z")
  q, scale = kv_store.quantise_fp8(kv.text_k)
  assert scale[1, 2, 0] == 1 and (q[1, 2, 0] == 0).all()
  np.testing.assert_array_equal(got.text_k[1, 2, 0].astype(np.float32), 0)  # zeros come back exactly
  assert got.text_k[1, 2, 1, 0] == 0
  a, xs = got.image_k.astype(np.float32), kv.image_k.astype(np.float32)
  assert abs(a[2, 1, 3, 1, 5] - xs[2, 1, 3, 1, 5]) <= 2 ** -8 * xs[2, 1, 3, 1, 5]  # 448 * s, bf16-rounded
  assert (np.abs(a - xs) <= fp8_error_bound(xs)).all()
  # The outlier's scale is its vector's alone: every other [layer, token, head] vector reads back as if
  # the outlier were not there (same bits). Its own small elements fall to e4m3 subnormals (the bound's
  # 2^-10 s term, s = 3e4 / 448), so they come back coarser than their neighbours.
  alone = kv_store.dequantise_fp8(*kv_store.quantise_fp8(without))
  other = np.ones(a.shape[:-1], bool)
  other[2, 1, 3, 1] = False
  np.testing.assert_array_equal(got.image_k[other].view(np.uint16), alone[other].view(np.uint16))
  small = np.arange(32) != 5
  err = np.abs(a[2, 1, 3, 1, small] - xs[2, 1, 3, 1, small])
  assert (err / np.abs(xs[2, 1, 3, 1, small])).max() > 2 ** -4 + 2 ** -8 + 2 ** -12  # past 3 mantissa bits
  # e4m3fn has no infinity: non-finite KV is refused by name instead of stored as NaN.
  bad = make_kv(1)
  bad.text_v.view(np.uint16)[0, 0, 0, 0] = 0x7F80
  with pytest.raises(KVError, match="'b'.*text_v: fp8 KV storage needs finite values"):
    kv_store.encode_kv("b", bad, "fp8")


def test_kv_dtype_in_manifest_and_mixed_directories_refused(tmp_path):
  d = str(tmp_path)
  with KVWriter(d, "a", image_policy="p") as w:
    w.write("x", make_kv(0))
  assert KVStore(d).manifest["kv_dtype"] == "bf16"
  with pytest.raises(ValueError, match="kv_dtype is 'bf16' there, 'fp8' here"):
    with KVWriter(d, "b", image_policy="p", kv_dtype="fp8") as w:
      w.write("y", make_kv(1))
  assert not KVStore(d).has("y")
  # A directory from before fp8 storage (no kv_dtype in its manifest) is bf16: bf16 writers may resume it.
  path = os.path.join(d, kv_store.MANIFEST)
  with open(path) as f:
    manifest = json.load(f)
  del manifest["kv_dtype"]
  with open(path, "w") as f:
    json.dump(manifest, f)
  with pytest.raises(ValueError, match="kv_dtype is 'bf16' there, 'fp8' here"):
    with KVWriter(d, "c", image_policy="p", kv_dtype="fp8") as w:
      w.write("y", make_kv(1))
  with KVWriter(d, "d", image_policy="p") as w:
    w.write("y", make_kv(1))
  assert KVStore(d).kv_dtype == "bf16" and len(KVStore(d)) == 2
  with pytest.raises(ValueError, match="kv_dtype 'int8': use one of bf16, fp8"):
    KVWriter(d, "e", image_policy="p", kv_dtype="int8")
  # An fp8 directory refuses bf16 writers the same way.
  with KVWriter(str(tmp_path / "f8"), "a", image_policy="p", kv_dtype="fp8") as w:
    w.write("x", make_kv(0))
  with pytest.raises(ValueError, match="kv_dtype is 'fp8' there, 'bf16' here"):
    with KVWriter(str(tmp_path / "f8"), "b", image_policy="p") as w:
      w.write("y", make_kv(1))


def test_bf16_records_are_unchanged_and_unknown_formats_refused():
  kv = make_kv(0)
  # The record layout of bf16 storage before fp8 existed, spelled out: new bf16 records equal it byte for
  # byte (so old directories and old readers see nothing new), and it decodes bit-exactly.
  meta = {"format_version": 1, "sample_id": "x", "layers": [8, 15, 23, 35], "image_shape": [4, 3, 6, 2, 4],
          "text_shape": [4, 5, 2, 4], "image_grid": [[2, 3]] * 3}
  old = blob.pack(b"IPKV", meta, {n: getattr(kv, n).view(np.uint16).astype("<u2").tobytes()
                                  for n in ("image_k", "image_v", "text_k", "text_v")})
  assert kv_store.encode_kv("x", kv) == old
  got = kv_store.decode_kv(old, "x")
  for name in kv_store.ARRAYS:
    np.testing.assert_array_equal(getattr(got, name).view(np.uint16), getattr(kv, name).view(np.uint16))
  meta_f8, blobs = blob.unpack(b"IPKV", kv_store.encode_kv("x", kv, "fp8"))
  assert (meta_f8["format_version"], meta_f8["kv_dtype"]) == (2, "fp8")
  blobs = {k: bytes(v) for k, v in blobs.items()}
  with pytest.raises(KVError, match="'x'.*unknown KV record format 3 \\(fp8\\)"):
    kv_store.decode_kv(blob.pack(b"IPKV", dict(meta_f8, format_version=3), blobs), "x")
  del blobs["text_v_scale"]
  with pytest.raises(KVError, match="'x'.*text_v_scale: no bytes"):
    kv_store.decode_kv(blob.pack(b"IPKV", meta_f8, blobs), "x")


def test_kv_fp8_storage_per_sample(tmp_path):
  """Qwen3-VL-4B's shape (4 fused layers, 8 KV heads of 128), one 16 x 16 frame + 64 instruction tokens:
  fp8 shards take (128 + 4) / 256 = 0.516 of bf16's bytes, scales included."""
  kv = make_kv(0, frames=1, grid=(16, 16), text=64, heads=8, dim=128)
  n, per_sample = 3, {}
  for dtype in kv_store.KV_DTYPES:
    d = str(tmp_path / dtype)
    with KVWriter(d, "a", image_policy="p", kv_dtype=dtype) as w:
      for i in range(n):
        w.write(f"x{i}", kv)
    per_sample[dtype] = os.path.getsize(os.path.join(d, "a.array_record")) / n
    arrays = sum(kv_store.stored_nbytes(getattr(kv, name).shape, dtype) for name in kv_store.ARRAYS)
    # The arrays, plus the record header and array_record's framing (64 KiB blocks): a few percent.
    assert arrays <= per_sample[dtype] <= 1.03 * arrays
  assert kv_store.stored_nbytes((4, 256 + 64, 8, 128)) * 2 == 4 * 2 * (256 + 64) * 8 * 128 * 2
  assert 0.5 < per_sample["fp8"] / per_sample["bf16"] <= 0.55


def test_truncated_shard_file_names_the_sample(tmp_path):
  d = str(tmp_path)
  with records.ShardWriter(d, "train", "a") as w:
    for i in range(3):
      w.write(make_sample(i, sample_id=f"q{i}"))
  records.write_manifest(d, "t", "0")
  path = os.path.join(d, "train", "a.array_record")
  with open(path, "r+b") as f:
    f.truncate(os.path.getsize(path) // 2)
  with pytest.raises(SampleError) as info:
    records.open_split(d, "train")[1]
  assert info.value.sample_id == "q1" and "a.array_record" in info.value.message
