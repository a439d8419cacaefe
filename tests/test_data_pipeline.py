"""The Grain pipeline: batch keys, shapes and masks, normalisation, resizing, determinism, resume,
host slices, mixtures, KV padding, and bad records."""

import os

import numpy as np
import pytest

from ipjax import geometry, grids
from ipjax.data import pipeline, records, synthetic
from ipjax.data.kv_store import KVError, KVWriter, SampleKV
from ipjax.data.pipeline import DataConfig, Source, make_loader
from ipjax.data.schema import SampleError

S = 6


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("synth"))
  rc = synthetic.main(["--out", d, "--scenes", "5", "--samples-per-scene", "3", "--width", "32",
                       "--height", "24", "--workers", "1", "--val-frac", "0.2", "--test-frac", "0",
                       "--seed", "0"])
  assert rc == 0
  return d


def cfg(data_dir, **kw):
  base = dict(sources=(Source(data_dir),), batch_size=3, image_width=56, num_workers=0)
  base.update(kw)
  return DataConfig(**base)


def take(loader, n):
  return [next(loader) for _ in range(n)]


def test_resize_rule():
  assert grids.resize_rule(968, 1296) == (392, 518)
  assert grids.resize_rule(768, 1024) == (392, 518)
  assert grids.resize_rule(480, 640) == (392, 518)
  assert grids.resize_rule(96, 128) == (392, 518)
  assert grids.resize_rule(1024, 768) == (518, 518)  # portrait: cropped to square
  assert grids.resize_rule(500, 741) == (350, 518)  # the Middlebury motorcycle pair
  assert grids.resize_rule(24, 32, image_width=56) == (42, 56)
  # The same rule as the VLM image policy's geometric view.
  from ipjax.grids import geometric_view
  for h, w in [(968, 1296), (1024, 768), (500, 741), (240, 900), (900, 240)]:
    assert grids.resize_rule(h, w) == tuple(geometric_view(h, w).size)
  assert grids.source_window(24, 32, (42, 56)) == (0, 0, 24, 32)
  y0, x0, y1, x1 = grids.source_window(1024, 768, (518, 518))
  assert (x0, x1) == (0, 768) and y1 - y0 == 768 and y0 == 128


def test_batch_keys_shapes_and_masks(data_dir):
  with make_loader(cfg(data_dir), "train", seed=0) as loader:
    batch = next(loader)
  B, T, H, W = 3, S + 1, 42, 56
  expect = {
      "images": ((B, S, H, W, 3), np.uint8), "frame_mask": ((B, S), bool), "num_observed": ((B,), np.int32),
      "target_image": ((B, H, W, 3), np.uint8), "extrinsics": ((B, T, 3, 4), np.float32),
      "intrinsics": ((B, T, 3, 3), np.float32), "pose_enc": ((B, T, 9), np.float32),
      "pose_mask": ((B, T), bool),
      "depth": ((B, T, H, W), np.float32), "depth_mask": ((B, T, H, W), bool),
      "target_mask": ((B, T, H, W), bool), "target_visible": ((B, T), bool),
      "target_point": ((B, T, 2), np.float32),
      "has_target_mask": ((B,), bool), "instruction_point": ((B, 2), np.float32),
      "has_instruction_point": ((B,), bool), "scale": ((B,), np.float32), "crop_box": ((B, S, 4), np.float32),
      "example_mask": ((B,), bool), "skipped": ((B,), np.int32), "source": ((B,), np.int32),
      "index": ((B,), np.int32), "sample_id": ((B,), None), "instruction": ((B,), None)}
  assert set(batch) == set(expect)
  for key, (shape, dtype) in expect.items():
    assert batch[key].shape == shape, key
    if dtype is not None:
      assert batch[key].dtype == dtype, key
  n = batch["num_observed"]
  np.testing.assert_array_equal(batch["frame_mask"], np.arange(S)[None] < n[:, None])
  np.testing.assert_array_equal(batch["pose_mask"][:, :S], batch["frame_mask"])
  assert batch["pose_mask"][:, S].all() and batch["example_mask"].all() and not batch["skipped"].any()
  for b in range(B):
    assert not batch["images"][b, n[b]:].any() and batch["images"][b, :n[b]].any()
    assert not batch["depth"][b, n[b]:S].any() and batch["depth_mask"][b, :n[b]].all()
    np.testing.assert_array_equal(batch["extrinsics"][b, n[b]:S],
                                  np.broadcast_to(np.eye(4)[:3], (S - n[b], 3, 4)))
  # The start camera is the world: identity pose, encoding [0, 0, 0, 0, 0, 0, 1, fov_h, fov_w].
  np.testing.assert_allclose(batch["extrinsics"][:, 0], np.broadcast_to(np.eye(4)[:3], (B, 3, 4)), atol=1e-6)
  np.testing.assert_allclose(batch["pose_enc"][:, 0, :7], np.broadcast_to([0, 0, 0, 0, 0, 0, 1], (B, 7)),
                             atol=1e-6)
  k = batch["intrinsics"][:, S]
  np.testing.assert_allclose(batch["pose_enc"][:, S, 7], 2 * np.arctan(H / 2 / k[:, 1, 1]), rtol=1e-6)
  np.testing.assert_allclose(batch["pose_enc"][:, S, 8], 2 * np.arctan(W / 2 / k[:, 0, 0]), rtol=1e-6)
  # Synthetic targets are always visible in the target view, never in padded slots.
  assert batch["target_visible"][:, S].all() and batch["has_target_mask"].all()
  for b in range(B):
    assert not batch["target_visible"][b, n[b]:S].any()
  assert set(pipeline.device_batch(batch)) == set(batch) - {"sample_id", "instruction"}


def test_normalisation_and_intrinsics_are_consistent(data_dir):
  src = records.open_split(data_dir, "train")
  with make_loader(cfg(data_dir, shuffle=False, repeat=False, augment=False), "train") as loader:
    batch = next(loader)
  for b in range(3):
    sample = src.get(int(batch["index"][b]))
    assert sample.sample_id == batch["sample_id"][b]
    n, s = int(batch["num_observed"][b]), float(batch["scale"][b])
    # Metric relative camera centres = normalised ones times the scale.
    rel = geometry.relative_extrinsics(geometry.cam_to_world_to_extrinsics(sample.cam_to_world))
    slots = list(range(n)) + [S]
    np.testing.assert_allclose(geometry.camera_centers(batch["extrinsics"][b, slots].astype(np.float64)) * s,
                               geometry.camera_centers(rel[list(range(n)) + [-1]]), atol=2e-5 * max(1.0, s))
    # The scale is the mean distance from the start camera of the observed frames' depth points.
    metric = geometry.unproject_depth(sample.depth[:n].astype(np.float64), rel[:n], sample.intrinsics[:n])
    assert s == pytest.approx(np.linalg.norm(metric[sample.depth[:n] > 0], axis=-1).mean(), rel=1e-5)
    # ... so the resized, normalised points have mean distance 1 (up to nearest-neighbour resampling).
    pts = geometry.unproject_depth(batch["depth"][b, :n].astype(np.float64), batch["extrinsics"][b, :n],
                                   batch["intrinsics"][b, :n])
    assert np.linalg.norm(pts[batch["depth_mask"][b, :n]], axis=-1).mean() == pytest.approx(1.0, abs=2e-2)
    # A world point projects to corresponding pixels in the stored and the resized frames (u' = u * W'/W).
    box_c = sample.target_box[:3]
    w2c = geometry.cam_to_world_to_extrinsics(sample.cam_to_world[-1])
    p = geometry.transform_points(w2c, box_c[None])[0]
    u = sample.intrinsics[-1] @ (p / p[2])
    start_w2c = geometry.cam_to_world_to_extrinsics(sample.cam_to_world[0])
    box_n = geometry.transform_points(start_w2c, box_c[None])[0] / s  # normalised world = start camera frame
    q = geometry.transform_points(batch["extrinsics"][b, S].astype(np.float64), box_n[None])[0]
    u2 = batch["intrinsics"][b, S].astype(np.float64) @ (q / q[2])
    np.testing.assert_allclose(u2[:2], u[:2] * np.array([56 / 32, 42 / 24]), atol=1e-3)


def test_instruction_point_lands_on_the_target(data_dir):
  c = cfg(data_dir, shuffle=False, repeat=False, augment=False, batch_size=4)
  with make_loader(c, "train") as loader:
    batches = list(loader)
  n_points = 0
  for batch in batches:
    for b in np.nonzero(batch["has_instruction_point"] & batch["example_mask"])[0]:
      n_points += 1
      x, y = batch["instruction_point"][b] * np.array([56, 42])
      assert batch["target_mask"][b, 0, int(y), int(x)]
  assert n_points >= 3  # this seed's data has ambiguous instructions with points
  # Visible targets get a point target in every frame they appear in, on their mask.
  batch = batches[0]
  for b, t in zip(*np.nonzero(batch["target_visible"])):
    x, y = batch["target_point"][b, t] * np.array([56, 42])
    assert batch["target_mask"][b, t, int(y), int(x)]


def test_deterministic_and_seeded(data_dir):
  def ids(seed, n=4):
    with make_loader(cfg(data_dir), "train", seed=seed) as loader:
      bs = take(loader, n)
    return bs, [i for b in bs for i in b["sample_id"]]

  a, ia = ids(3)
  b, ib = ids(3)
  assert ia == ib
  for x, y in zip(a, b):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
  _, ic = ids(4)
  assert ic != ia
  # One epoch covers every train sample once before any repeats (12 samples, 4 batches of 3).
  assert sorted(ia) == sorted(records.open_split(data_dir, "train")._ids)


# Worker start-up takes ~10 s, so the multi-worker case is slow.
@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_resume_exactly(data_dir, workers):
  c = cfg(data_dir, num_workers=workers)
  with make_loader(c, "train", seed=1) as loader:
    take(loader, 2)
    state = loader.get_state()
    after = take(loader, 3)
  with make_loader(c, "train", seed=1) as again:
    again.set_state(state)
    resumed = take(again, 3)
  for x, y in zip(after, resumed):
    for key in x:
      np.testing.assert_array_equal(x[key], y[key])
  if workers:  # the number of workers does not change the data
    with make_loader(cfg(data_dir, num_workers=0), "train", seed=1) as single:
      take(single, 2)
      for x, y in zip(after, take(single, 3)):
        np.testing.assert_array_equal(x["images"], y["images"])


def test_host_slices_cover_the_split_once(data_dir):
  seen = []
  for host in range(2):
    c = cfg(data_dir, repeat=False, augment=False, batch_size=4)
    with make_loader(c, "train", host, 2, seed=0) as ld:
      batches = list(ld)
      assert len(batches) == ld.num_batches == 2  # 6 samples per host -> 2 batches of 4, the last padded
    valid = [i for b in batches for i, m in zip(b["sample_id"], b["example_mask"]) if m]
    assert sum((~b["example_mask"]).sum() for b in batches) == 2
    seen.append(set(valid))
  assert not (seen[0] & seen[1])
  assert seen[0] | seen[1] == set(records.open_split(data_dir, "train")._ids)


def test_training_host_slices_are_disjoint(data_dir):
  # Two hosts of one run read alternate elements of the same shuffled stream: the first epoch's 12
  # samples split 6 / 6 between them.
  ids = []
  for host in range(2):
    with make_loader(cfg(data_dir), "train", host, 2, seed=9) as loader:
      ids.append([i for b in take(loader, 2) for i in b["sample_id"]])
  assert not set(ids[0]) & set(ids[1]) and len(set(ids[0]) | set(ids[1])) == 12


def test_mixture_weights(data_dir, tmp_path):
  c = cfg(data_dir, sources=(Source(data_dir, 3.0), Source(data_dir, 1.0)), batch_size=4)
  with make_loader(c, "train", seed=0) as loader:
    src = np.concatenate([b["source"] for b in take(loader, 10)])
  assert abs((src == 0).mean() - 0.75) <= 0.05


def test_augmentation_changes_pixels_not_geometry(data_dir):
  base = cfg(data_dir, shuffle=False, augment=False)
  aug = cfg(data_dir, shuffle=False, augment=True, crop_scale=(0.7, 0.8), p_jitter=1.0)
  with make_loader(base, "train") as a, make_loader(aug, "train") as b:
    x, y = next(a), next(b)
  np.testing.assert_array_equal(x["sample_id"], y["sample_id"])
  assert not np.array_equal(x["images"], y["images"])
  assert np.all(y["crop_box"][..., 2:] - y["crop_box"][..., :2] < 0.85)
  np.testing.assert_array_equal(x["crop_box"], np.broadcast_to([0, 0, 1, 1], x["crop_box"].shape))
  # Zooming in narrows the field of view; extrinsics are untouched.
  assert np.all(y["pose_enc"][:, S, 7:] < x["pose_enc"][:, S, 7:])
  np.testing.assert_allclose(y["extrinsics"][..., :3], x["extrinsics"][..., :3], atol=1e-6)
  # The target image is never jittered: it is the plain render, only cropped.
  assert not np.array_equal(x["target_image"], y["target_image"])


def test_scene_scale_subsampling_is_unbiased():
  # A fronto-parallel plane at depth 2 seen by an identity camera: the subsampled grid (step 3) must
  # unproject to the same points as the full grid at those pixels.
  k = np.array([[[50.0, 0, 64], [0, 50.0, 48], [0, 0, 1]]])
  depth = np.full((1, 96, 128), 2.0)
  ext = np.eye(4)[None, :3]
  full = geometry.unproject_depth(depth, ext, k)[0]
  sub = np.linalg.norm(full[1::3, 1::3], axis=-1)
  want = sub.sum() / (sub.size + 1e-3)  # VGGT's denominator
  assert pipeline._scene_scale(depth, ext, k, max_points=96 * 128 // 9 + 10) == pytest.approx(want, rel=1e-12)
  assert pipeline._scene_scale(np.zeros((1, 4, 4)), ext, k) == 1.0


def test_world_points_option(data_dir):
  with make_loader(cfg(data_dir, world_points=True, shuffle=False), "train") as loader:
    batch = next(loader)
  ref = geometry.unproject_depth(batch["depth"].astype(np.float64), batch["extrinsics"], batch["intrinsics"])
  np.testing.assert_allclose(batch["world_points"], ref * batch["depth_mask"][..., None], rtol=1e-5,
                             atol=1e-5)


def write_kv(data_dir, kv_dir, text_tokens=lambda i: 3 + i % 4, skip=()):
  src = records.open_split(data_dir, "train")
  rng = np.random.default_rng(0)
  kvs = {}
  with KVWriter(kv_dir, "kv-0", image_policy="test") as w:
    for i in range(len(src)):
      s = src.get(i)
      if s.sample_id in skip:
        continue
      f, t = s.num_observed, text_tokens(i)
      kv = SampleKV(layers=(1, 3), image_k=rng.normal(size=(2, f, 6, 2, 4)),
                    image_v=rng.normal(size=(2, f, 6, 2, 4)),
                    image_grid=np.tile([2, 3], (f, 1)), text_k=rng.normal(size=(2, t, 2, 4)),
                    text_v=rng.normal(size=(2, t, 2, 4)))
      w.write(s.sample_id, kv)
      kvs[s.sample_id] = kv
  return kvs


def test_kv_padding(data_dir, tmp_path):
  kv_dir = str(tmp_path / "kv")
  kvs = write_kv(data_dir, kv_dir)
  c = cfg(data_dir, sources=(Source(data_dir, kv=kv_dir),), load_kv=True, kv_layers=(1, 3),
          max_image_tokens=8, max_text_tokens=10)
  with make_loader(c, "train", seed=0) as loader:
    batch = next(loader)
  assert batch["kv_image_k"].shape == (3, 2, S, 8, 2, 4) and batch["kv_text_v"].shape == (3, 2, 10, 2, 4)
  assert batch["kv_image_k"].dtype == np.dtype("bfloat16")
  for b, sid in enumerate(batch["sample_id"]):
    kv, n = kvs[sid], int(batch["num_observed"][b])
    t = kv.num_text_tokens
    np.testing.assert_array_equal(batch["kv_image_k"][b, :, :n, :6].view(np.uint16),
                                  kv.image_k.view(np.uint16))
    np.testing.assert_array_equal(batch["kv_text_v"][b, :, :t].view(np.uint16), kv.text_v.view(np.uint16))
    assert not batch["kv_image_k"][b, :, n:].view(np.uint16).any() and not batch["kv_text_v"][b, :, t:].any()
    np.testing.assert_array_equal(batch["kv_image_mask"][b], (np.arange(S)[:, None] < n) & (np.arange(8) < 6))
    np.testing.assert_array_equal(batch["kv_text_mask"][b], np.arange(10) < t)
    np.testing.assert_array_equal(batch["kv_image_grid"][b], [[2, 3]] * n + [[0, 0]] * (S - n))
  with pytest.raises(KVError, match="max_text_tokens 4"):
    with make_loader(c.__class__(**{**c.__dict__, "max_text_tokens": 4}), "train", seed=0) as loader:
      take(loader, 4)
  with pytest.raises(KVError, match="config kv_layers"):
    with make_loader(c.__class__(**{**c.__dict__, "kv_layers": (8, 15)}), "train", seed=0) as loader:
      next(loader)


def test_missing_kv_entry_names_the_sample(data_dir, tmp_path):
  kv_dir = str(tmp_path / "kv")
  victim = records.open_split(data_dir, "train").sample_id(5)
  write_kv(data_dir, kv_dir, skip={victim})
  c = cfg(data_dir, sources=(Source(data_dir, kv=kv_dir),), load_kv=True, max_image_tokens=8,
          max_text_tokens=10, shuffle=False)
  with pytest.raises(KVError, match=f"sample '{victim}'.*no KV entry"):
    with make_loader(c, "train") as loader:
      take(loader, 2)
  with make_loader(c.__class__(**{**c.__dict__, "on_error": "skip"}), "train") as loader:
    first, second = take(loader, 2)
  assert second["skipped"].sum() == 1 and victim not in second["sample_id"]


def corrupt_copy(data_dir, dst, bad_index=4, how="truncate"):
  """A copy of the train split where one record is damaged (still listed in the index)."""
  from array_record.python import array_record_module
  src = records.open_split(data_dir, "train")
  os.makedirs(os.path.join(dst, "train"))
  w = array_record_module.ArrayRecordWriter(os.path.join(dst, "train", "x.array_record"), "group_size:1")
  for i in range(len(src)):
    rec = src[i]
    if i == bad_index:
      rec = rec[:len(rec) // 2] if how == "truncate" else rec[:-40] + bytes(40)
    w.write(rec)
  w.close()
  records.write_json_atomic(os.path.join(dst, "train", "x.json"), {
      "format": records.FORMAT, "format_version": records.FORMAT_VERSION, "split": "train",
      "file": "x.array_record",
      "num_samples": len(src), "sample_ids": src._ids, "scene_ids": src._scenes, "num_frames": [3] * len(src),
      "frame_sizes": [[24, 32]] * len(src)})
  records.write_manifest(dst, "test", "0")
  return src.sample_id(bad_index)


@pytest.mark.parametrize("how", ["truncate", "corrupt"])
def test_bad_record_raises_or_is_skipped(data_dir, tmp_path, how):
  dst = str(tmp_path / "bad")
  victim = corrupt_copy(data_dir, dst, how=how)
  c = cfg(dst, shuffle=False)
  with pytest.raises(SampleError, match=f"sample '{victim}'"):
    with make_loader(c, "train") as loader:
      take(loader, 2)
  with make_loader(cfg(dst, shuffle=False, on_error="skip"), "train") as loader:
    batches = take(loader, 4)
  ids = [i for b in batches for i in b["sample_id"]]
  assert victim not in ids and sum(int(b["skipped"].sum()) for b in batches) == 1


def test_extra_frames_subsample(data_dir, tmp_path):
  kv_dir = str(tmp_path / "kv")
  kvs = write_kv(data_dir, kv_dir)
  common = dict(sources=(Source(data_dir, kv=kv_dir),), load_kv=True, max_image_tokens=8, max_text_tokens=10,
                shuffle=False, repeat=False, augment=False, batch_size=4)
  with make_loader(cfg(data_dir, **common), "train") as full, \
       make_loader(cfg(data_dir, **common, max_frames=3, extra_frames="subsample"), "train") as small:
    for big, little in zip(full, small):
      assert little["images"].shape[1] == 3 and little["pose_enc"].shape[1] == 4
      for b in range(4):
        n = int(big["num_observed"][b])
        keep = [0] + (list(np.unique(np.round(np.linspace(1, n - 1, 2)).astype(int))) if n > 3 else
                      list(range(1, n)))
        assert int(little["num_observed"][b]) == len(keep)
        np.testing.assert_array_equal(little["images"][b, :len(keep)], big["images"][b, keep])
        np.testing.assert_array_equal(little["target_image"][b], big["target_image"][b])
        kv = kvs[big["sample_id"][b]]
        np.testing.assert_array_equal(little["kv_image_k"][b, :, :len(keep), :6].view(np.uint16),
                                      kv.image_k[:, keep].view(np.uint16))
  # Training picks random context frames, still in order, still with the start first.
  with make_loader(cfg(data_dir, max_frames=2, extra_frames="subsample"), "train", seed=0) as loader:
    batch = next(loader)
  assert batch["num_observed"].max() <= 2 and batch["frame_mask"][:, 0].all()


def test_bad_configs(data_dir, tmp_path):
  with pytest.raises(SampleError, match="max_frames = 1"):
    with make_loader(cfg(data_dir, max_frames=1, shuffle=False), "train") as loader:
      take(loader, 4)
  with pytest.raises(ValueError, match="not a multiple of patch_size"):
    cfg(data_dir, image_width=50)
  with pytest.raises(ValueError, match="unknown data config fields"):
    DataConfig.from_any({"sources": [data_dir], "batch_sise": 2})
  parsed = DataConfig.from_any({"sources": [{"path": data_dir, "weight": 2.0}], "batch_size": 2})
  assert parsed.sources[0].weight == 2
  with pytest.raises(KeyError, match="no split 'test'"):
    make_loader(cfg(data_dir), "test")
  # Sources whose frames resize to different heights cannot be batched together.
  other = str(tmp_path / "tall")
  assert synthetic.main(["--out", other, "--scenes", "1", "--samples-per-scene", "1", "--width", "32",
                         "--height", "32", "--workers", "1", "--val-frac", "0", "--test-frac", "0"]) == 0
  with pytest.raises(ValueError, match="different shapes"):
    make_loader(cfg(data_dir, sources=(Source(data_dir), Source(other))), "train")
