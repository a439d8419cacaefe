"""The VGGT importer: strictness, file formats, the CLI, and the full-size key set."""

import json

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from convert import vggt as cv
from convert.mapping import ConversionError
from convert.torch_vggt import perturbed_state_dict
from ipjax.checkpoint import load_params
from ipjax.model.config import GeometryConfig


@pytest.fixture(scope="module")
def tiny_sd():
  return {k: v.numpy() for k, v in perturbed_state_dict(GeometryConfig.tiny(), seed=3).items()}


def test_cli_pt_and_safetensors_give_the_same_checkpoint(tmp_path, tiny_sd):
  pt, st = tmp_path / "model.pt", tmp_path / "model.safetensors"
  # Add the tracking head's keys as the official checkpoint has them: they must be skipped.
  with_track = dict(tiny_sd, **{"track_head.tracker.dummy": np.ones(3, np.float32)})
  torch.save({k: torch.from_numpy(v) for k, v in with_track.items()}, pt)
  save_file(with_track, str(st))
  for src, out in ((pt, tmp_path / "ck_pt"), (st, tmp_path / "ck_st")):
    assert cv.main([str(src), str(out), "--config", "tiny"]) == 0
    report = json.loads((out / "conversion_report.json").read_text())
    assert report["used"] == len(tiny_sd) and report["skipped"] == 1
  a, b = load_params(str(tmp_path / "ck_pt")), load_params(str(tmp_path / "ck_st"))
  assert sorted(a) == sorted(b)
  for k in a:
    assert np.array_equal(a[k], b[k]), k
  # The stored checkpoint is exactly the import, and exports back to the source bit for bit.
  exported = cv.export_vggt(a, GeometryConfig.tiny())
  for k, v in tiny_sd.items():
    assert np.array_equal(exported[k], v), k


def test_mismatch_lists_missing_unexpected_and_misshaped(tiny_sd):
  bad = dict(tiny_sd)
  del bad["aggregator.frame_blocks.1.attn.qkv.weight"]
  bad["aggregator.extra.weight"] = np.zeros(2, np.float32)
  bad["camera_head.embed_pose.weight"] = np.zeros((5, 9), np.float32)
  with pytest.raises(ConversionError) as err:
    cv.import_vggt(bad, GeometryConfig.tiny())
  msg = str(err.value)
  assert "1 missing key(s)" in msg and "aggregator.frame_blocks.1.attn.qkv.weight" in msg
  assert "1 unexpected key(s)" in msg and "aggregator.extra.weight" in msg
  assert "1 mis-shaped key(s)" in msg and "camera_head.embed_pose.weight: checkpoint (5, 9)" in msg


def test_cli_bad_input_is_one_clear_line(tmp_path, tiny_sd, capsys):
  assert cv.main([str(tmp_path / "nope.pt"), str(tmp_path / "out")]) == 1
  assert "checkpoint not found" in capsys.readouterr().err
  bad = dict(tiny_sd)
  bad.pop("point_head.norm.weight")
  save_file(bad, str(tmp_path / "bad.safetensors"))
  assert cv.main([str(tmp_path / "bad.safetensors"), str(tmp_path / "out"), "--config", "tiny"]) == 1
  err = capsys.readouterr().err
  assert err.startswith("convert.vggt: error: checkpoint does not match") and "point_head.norm.weight" in err
  assert not (tmp_path / "out").exists()


def test_full_size_key_table_matches_vggt_1b():
  """VGGT-1B without the track head: 1403 tensors, 1,190,596,120 parameters, spec shapes."""
  maps, _ = cv.vggt_key_maps(GeometryConfig())
  shapes = {m.torch_key: m.torch_shape for m in maps}
  assert len(shapes) == len(maps) == 1403
  assert sum(int(np.prod(s)) for s in shapes.values()) == 1_190_596_120
  assert shapes["aggregator.patch_embed.pos_embed"] == (1, 1370, 1024)
  assert shapes["aggregator.frame_blocks.23.attn.qkv.weight"] == (3072, 1024)
  assert shapes["camera_head.poseLN_modulation.1.weight"] == (6144, 2048)
  assert shapes["depth_head.resize_layers.0.weight"] == (256, 256, 4, 4)
  assert shapes["point_head.scratch.output_conv2.2.weight"] == (4, 32, 1, 1)
  assert "depth_head.resize_layers.2.weight" not in shapes


@pytest.mark.slow
def test_full_size_random_state_dict_imports_and_round_trips():
  """A full-size VGGT-1B state_dict of random weights (4.4 GB) through import and export."""
  from convert.mapping import iter_flax_to_torch
  cfg = GeometryConfig()
  maps, _ = cv.vggt_key_maps(cfg)
  rng = np.random.default_rng(0)
  sd = {m.torch_key: rng.random(m.torch_shape, dtype=np.float32) for m in maps}
  params, report = cv.import_vggt(sd, cfg)
  assert report["used"] == 1403 and report["params"] == 1_190_596_120
  for key, value in iter_flax_to_torch(maps, params):
    assert np.array_equal(value, sd[key]), key
