"""Records and KV storage: write-read round trips, manifest, and bad records naming the sample."""

import json
import os
import pickle

import ml_dtypes
import numpy as np
import pytest

from ipjax.data import blob, records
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
