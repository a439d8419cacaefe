"""The VGGT importer: strictness, file formats, the CLI, and the full-size key set."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.numpy import save_file

from convert import vggt as cv
from ipjax.weights import vggt as wv
from ipjax.weights.mapping import ConversionError
from convert.torch_vggt import perturbed_state_dict
from ipjax.checkpoint import load_params
from ipjax.model.config import GeometryConfig, to_dict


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
  exported = wv.export_vggt(a, GeometryConfig.tiny())
  for k, v in tiny_sd.items():
    assert np.array_equal(exported[k], v), k


def test_mismatch_lists_missing_unexpected_and_misshaped(tiny_sd):
  bad = dict(tiny_sd)
  del bad["aggregator.frame_blocks.1.attn.qkv.weight"]
  bad["aggregator.extra.weight"] = np.zeros(2, np.float32)
  bad["camera_head.embed_pose.weight"] = np.zeros((5, 9), np.float32)
  with pytest.raises(ConversionError) as err:
    wv.import_vggt(bad, GeometryConfig.tiny())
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
  maps, _ = wv.vggt_key_maps(GeometryConfig())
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
  from ipjax.weights.mapping import iter_flax_to_torch
  cfg = GeometryConfig()
  maps, _ = wv.vggt_key_maps(cfg)
  rng = np.random.default_rng(0)
  sd = {m.torch_key: rng.random(m.torch_shape, dtype=np.float32) for m in maps}
  params, report = wv.import_vggt(sd, cfg)
  assert report["used"] == 1403 and report["params"] == 1_190_596_120
  for key, value in iter_flax_to_torch(maps, params):
    assert np.array_equal(value, sd[key]), key


# A VGGT-1B-shaped model at quarter width: 375 tensors, 282 MiB of float32 (largest 36 MiB).
MID = GeometryConfig(embed_dim=256, dino_heads=4, num_heads=4, camera_heads=4, dino_depth=4, depth=4,
                     dpt_layers=(0, 1, 2, 3), camera_trunk_depth=2)

# Run in a fresh process, so the peak (VmHWM: the high-water mark of this process's own memory; ru_maxrss
# would start at the forking parent's size) is the conversion's: a tiny conversion first (imports,
# Orbax's and tensorstore's threads and buffers), then the peak grown by converting the mid-size file.
_PEAK_CHILD = """
import json, sys
from ipjax.model.config import GeometryConfig
from ipjax.weights.vggt import config_by_name, convert_file
def hwm():
  with open("/proc/self/status") as f:
    return int(f.read().split("VmHWM:")[1].split()[0]) * 1024
tiny, src, cfg, out = sys.argv[1:5]
convert_file(tiny, out + "_tiny", GeometryConfig.tiny())
before = hwm()
convert_file(src, out, config_by_name(cfg))
print(json.dumps({"grown_bytes": hwm() - before}))
"""


def _write_random(path, cfg: GeometryConfig) -> int:
  """A random float32 VGGT state_dict of `cfg`, written tensor by tensor; returns its tensor bytes."""
  from ipjax.weights.tensor_files import write_safetensors
  maps, _ = wv.vggt_key_maps(cfg)
  rng = np.random.default_rng(0)
  specs = [(m.torch_key, m.torch_shape, np.float32) for m in maps]
  write_safetensors(str(path), specs, ((k, rng.random(s, dtype=np.float32)) for k, s, _ in specs))
  return sum(int(np.prod(s)) * 4 for _, s, _ in specs)


@pytest.mark.slow
def test_conversion_holds_its_output_and_little_more(tmp_path):
  """The streaming import's peak grows by the output plus about two of its largest tensors (1.23x the
  checkpoint measured, bound 1.48x): the source is read without a mapping and Orbax writes the arrays
  one at a time without copying them (mapped reads, Orbax's copy and concurrent writes made it 2.6x).
  Slow: a fresh process converts 282 MiB (~20 s on a loaded 2-core CPU)."""
  tiny = tmp_path / "tiny.safetensors"
  _write_random(tiny, GeometryConfig.tiny())
  size = _write_random(tmp_path / "mid.safetensors", MID)
  (tmp_path / "mid.json").write_text(json.dumps(to_dict(MID)))
  proc = subprocess.run([sys.executable, "-c", _PEAK_CHILD, str(tiny), str(tmp_path / "mid.safetensors"),
                         str(tmp_path / "mid.json"), str(tmp_path / "out")], capture_output=True, text=True)
  assert proc.returncode == 0, proc.stderr[-2000:]
  grown = json.loads(proc.stdout.strip().splitlines()[-1])["grown_bytes"]
  largest = max(int(np.prod(m.torch_shape)) * 4 for m in wv.vggt_key_maps(MID)[0])  # 36 MiB, a DPT conv
  # The output, one source tensor and one array's write buffers, and slack for the allocator.
  bound = size + 2 * largest + 64 * 2 ** 20
  assert grown <= bound, f"peak grew by {grown / size:.2f}x the checkpoint's {size / 2 ** 20:.0f} MiB " \
                         f"(bound {bound / size:.2f}x)"
  assert json.loads((tmp_path / "out" / "conversion_report.json").read_text())["used"] == 375


_PT_CHILD = """
import json, sys
import numpy as np
from ipjax.weights.tensor_files import TorchFile
def rss():
  with open("/proc/self/status") as f:
    return int(f.read().split("VmRSS:")[1].split()[0]) * 1024
source = TorchFile(sys.argv[1])
before = rss()
held = [source.read(k) for k in source.keys()]  # the copies stay: what a conversion holds
print(json.dumps({"grown_bytes": rss() - before, "bytes": sum(a.nbytes for a in held)}))
"""


def test_pt_reads_leave_no_mapped_pages_resident(tmp_path):
  """Reading every tensor of a 128 MiB .pt grows resident memory by the copies only: each tensor's pages
  of torch's mapping are dropped once copied (without it, by 2x)."""
  sd = {f"w{i}": torch.randn(1024, 1024) for i in range(32)}
  torch.save(sd, tmp_path / "m.pt")
  proc = subprocess.run([sys.executable, "-c", _PT_CHILD, str(tmp_path / "m.pt")], capture_output=True, text=True)
  assert proc.returncode == 0, proc.stderr[-2000:]
  got = json.loads(proc.stdout.strip().splitlines()[-1])
  assert got["bytes"] == 32 * 2 ** 22
  assert got["grown_bytes"] <= 1.2 * got["bytes"], got
  source = wv.TensorSource(str(tmp_path / "m.pt"))
  for k in ("w0", "w31", "w0"):  # read again after the pages were dropped: the file's values
    assert np.array_equal(source[k], sd[k].numpy()), k
