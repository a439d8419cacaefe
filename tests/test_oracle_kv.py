"""Oracle KV directories (ipjax/oracle_kv.py): the marker lands on the target's tokens, the text oracle
states the target pose, the layout is the source's, and the trainer reads them by a config switch."""

import json
import os

import numpy as np
import pytest

from ipjax import geometry, oracle_kv
from ipjax.data import records
from ipjax.data.kv_store import KVStore


def test_token_marker_covers_exactly_the_tokens_holding_target_pixels():
  inst = np.zeros((2, 6, 8), np.int32)
  inst[0, 0, 0] = 5          # top-left pixel -> token (0, 0)
  inst[0, 5, 7] = 5          # bottom-right pixel -> token (2, 3)
  inst[1, 2:4, 4:6] = 5      # rows 2-3, cols 4-5 -> token (1, 2)
  inst[1, 0, 0] = 3          # another object: not marked
  hit = oracle_kv.token_target_marker(inst, 5, (3, 4))
  want = np.zeros((2, 12), bool)
  want[0, [0, 11]] = True
  want[1, 6] = True
  np.testing.assert_array_equal(hit, want)


def test_target_pose_encoding_is_the_relative_target_pose():
  from ipjax.data.schema import Sample
  rng = np.random.default_rng(0)
  c2w = np.tile(np.eye(4), (3, 1, 1))
  c2w[:, :3, 3] = rng.normal(size=(3, 3))
  c2w[2, :3, :3] = geometry.axis_angle_to_mat(np.array([0.0, 0.7, 0.0]))
  k = np.tile(geometry.intrinsics_matrix(50.0, 50.0, 16.0, 12.0), (3, 1, 1))
  sample = Sample(sample_id="s", scene_id="a", images=np.zeros((3, 24, 32, 3), np.uint8), cam_to_world=c2w,
                  intrinsics=k, depth=np.full((3, 24, 32), 2.0, np.float32), instruction={"text": "look"})
  enc = oracle_kv.target_pose_encoding(sample)
  rel = np.linalg.inv(c2w[2]) @ c2w[0]  # world-to-target with the start camera as world
  pts = geometry.unproject_depth(np.full((2, 24, 32), 2.0), geometry.relative_extrinsics(
      geometry.cam_to_world_to_extrinsics(c2w), 0)[:2], k[:2])
  scale = np.sqrt((pts ** 2).sum(-1)).mean()
  np.testing.assert_allclose(enc[:3], rel[:3, 3] / scale, rtol=1e-6, atol=1e-9)
  ext, _ = geometry.pose_encoding_to_extri_intri(enc[None], (24, 32))
  assert geometry.rotation_angle_deg(ext[0, :3, :3], rel[:3, :3]) < 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["image", "text"])
def test_oracle_directory_matches_the_source_layout(smoke_data, tmp_path, kind):
  data_dir, kv_dir = smoke_data
  out = str(tmp_path / kind)
  n = oracle_kv.write_oracle(data_dir, kv_dir, kind, out, progress=False)
  source, oracle = KVStore(kv_dir), KVStore(out)
  assert n == len(source) == len(oracle)
  with open(os.path.join(out, "kv_manifest.json")) as f:
    manifest = json.load(f)
  assert manifest["oracle"] == kind and manifest["layers"] == source.manifest["layers"]
  reader = records.open_split(data_dir, "train")
  sample = records.decode(reader[0])
  a, b = source.get(sample.sample_id), oracle.get(sample.sample_id)
  assert a.image_k.shape == b.image_k.shape and a.text_k.shape == b.text_k.shape
  np.testing.assert_array_equal(a.image_grid, b.image_grid)
  if kind == "image":
    np.testing.assert_array_equal(a.text_k, b.text_k)  # the words are the source's
    hit = oracle_kv.token_target_marker(sample.instance[:-1], sample.target_object_id, tuple(a.image_grid[0]))
    keys = np.asarray(b.image_k, np.float32)[0]  # [F, T, heads, dim]: two distinct codes, on = marked
    on = keys[hit]
    off = keys[~hit]
    assert hit.any() and (~hit).any()
    assert np.allclose(on, on[:1], atol=1e-2) and np.allclose(off, off[:1], atol=1e-2)
    assert not np.allclose(on[0], off[0], atol=1e-1)
  else:
    np.testing.assert_array_equal(a.image_k, b.image_k)  # the images are the source's
    keys = np.asarray(b.text_k, np.float32)
    assert np.allclose(keys, keys[:, :1], atol=1e-2)  # every token states the same pose


@pytest.fixture(scope="module")
def smoke_data():
  """The smoke recipe's built-in data and KV (generated once per machine by the trainer's helper)."""
  from configs.pretrain import get_config
  from ipjax import builtin_data
  config = get_config("smoke")
  builtin_data.ensure_builtin_data(config)
  return config.data.sources[0]["path"], config.data.sources[0]["kv"]
