"""The geometry stand-in (ipjax/geometry_standin.py): pre-training, VGGT's checkpoint format, the cache, and
loading into I-Perceive through `init.vggt_checkpoint`."""

import json
import os

import jax
import numpy as np
import pytest
import torch
from safetensors.numpy import load_file

from configs.geometry_standin import get_config
from configs.pretrain import get_config as pretrain_config
from convert.torch_vggt import VGGTReference, load_strict
from ipjax import geometry_standin as G
from ipjax import losses, train
from ipjax.checkpoint import load_params
from ipjax.data import synthetic
from ipjax.data.pipeline import device_batch, make_loader
from ipjax.model.init import VGGT_PARTS, create, from_params
from ipjax.model.vggt import VGGT
from ipjax.optim import make_train_optimizer
from ipjax.params import ModuleDef, params_of
from tests.parity_utils import rel_l2


# End-to-end runs: each compiles VGGT's train or eval step (about a minute of CPU on this machine).
pytestmark = pytest.mark.slow


def smoke_section(out: str, data_dir: str):
  c = get_config("smoke")
  c.out, c.data_dir = out, data_dir
  c.data.image_width = 56  # 32x24 test frames -> 56x42, 4x3 patches
  return c


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
  d = str(tmp_path_factory.mktemp("standin_data"))
  assert synthetic.main(["--out", d, "--scenes", "4", "--samples-per-scene", "3", "--width", "32",
                         "--height", "24", "--workers", "1", "--val-frac", "0.25", "--test-frac", "0",
                         "--seed", "0"]) == 0
  return d


@pytest.fixture(scope="module")
def built(tmp_path_factory, data_dir):
  out = str(tmp_path_factory.mktemp("standin") / "out")
  section = smoke_section(out, data_dir)
  report, params = G.build(section, data_dir, out)
  return section, report, params


def test_smoke_build_writes_everything_and_the_cache_reuses_it(built, data_dir, monkeypatch):
  section, report, _ = built
  for name in (G.SAFETENSORS, G.CONFIG_JSON, G.REPORT, G.STANDIN_CONFIG, "metrics.jsonl"):
    assert os.path.isfile(os.path.join(section.out, name)), name
  assert os.path.isfile(os.path.join(section.out, G.ORBAX, "conversion_report.json"))
  val = report["val"]
  for model in ("pretrained", "untrained"):
    for key in ("camera", "depth", "point", "observed_r_err_deg", "target_r_err_deg"):
      assert np.isfinite(val[model][key]), (model, key)
  from ipjax.data.records import read_manifest
  # Every val sample once, the padding of the last batch left out.
  assert val["pretrained"]["samples"] == read_manifest(data_dir)["splits"]["val"]["num_samples"]
  rows = [json.loads(line) for line in open(os.path.join(section.out, "metrics.jsonl"))]
  assert [r["step"] for r in rows] == [1, 2, 3, 4] and all(r["finite"] == 1.0 for r in rows)

  # A second call with the outputs present does nothing (no build) and returns the Orbax dir.
  monkeypatch.setattr(G, "build", lambda *a: pytest.fail("rebuilt a cached stand-in"))
  assert G.ensure_geometry_standin(section, data_dir) == os.path.join(section.out, G.ORBAX)
  logged = smoke_section(section.out, data_dir)
  logged.log.progress = True  # how it logs is not part of the cache key
  assert G.ensure_geometry_standin(logged, data_dir) == os.path.join(section.out, G.ORBAX)
  other = smoke_section(section.out, data_dir)
  other.steps = 5
  with pytest.raises(G.StandinError, match="another config.*steps"):
    G.ensure_geometry_standin(other, data_dir)


def test_loss_falls_on_a_fixed_batch(data_dir, tmp_path):
  """Ten steps on one batch: the total loss must fall clearly (a broken gradient or update fails this)."""
  section = smoke_section(str(tmp_path), data_dir)
  cfg = G.geometry_config(section)
  model = create(lambda r: VGGT(cfg, rngs=r), seed=0)
  module, params = ModuleDef(model), params_of(model)
  section.optim.warmup_steps = 0
  tx, _ = make_train_optimizer(section.optim, 10)
  loss_cfg = losses.LossConfig(**dict(section.loss), heatmap=0.0, visibility=0.0, coord=0.0, mask=0.0)
  train_step, _ = G.make_steps(module, loss_cfg, tx, cfg.patch_size)
  with make_loader(G.loader_config(section, data_dir, train=False), "train") as loader:
    batch = device_batch(next(loader))
  opt = tx.init(params)
  totals = []
  for _ in range(10):
    params, opt, m = train_step(params, opt, batch)
    totals.append(float(m["total"]))
  assert totals[-1] < 0.6 * totals[0], totals


def test_safetensors_is_vggts_state_dict_and_matches_the_torch_reference(built, data_dir):
  """The file loads strictly into the PyTorch VGGT (VGGT's key names and shapes) and that model's
  outputs equal the Flax stand-in's on a loader batch with padded frames."""
  section, _, params = built
  cfg = G.geometry_config(section)
  sd = load_file(os.path.join(section.out, G.SAFETENSORS))
  ref = VGGTReference(cfg).eval()
  assert set(sd) == set(ref.state_dict())
  load_strict(ref, {k: torch.from_numpy(v) for k, v in sd.items()})
  with make_loader(G.loader_config(section, data_dir, train=False), "train") as loader:
    # A batch with padded frames, so that the frame mask matters.
    batch = next(device_batch(b) for b in loader if not b["pose_mask"].all())
  images, mask = G.vggt_inputs(batch)
  model = from_params(lambda r: VGGT(cfg, rngs=r), {tuple(k.split(".")): v for k, v in params.items()})
  out = jax.jit(lambda m, x, fm: m(x, fm))(model, images, mask)
  with torch.no_grad():
    want = ref(torch.from_numpy(np.array(images)).permute(0, 1, 4, 2, 3), torch.from_numpy(np.array(mask)))
  valid = np.asarray(mask)
  for key in ("pose_enc", "depth", "world_points"):
    assert rel_l2(np.asarray(out[key])[valid], want[key].numpy()[valid]) < 1e-5, key
  # The Orbax conversion is exactly the stand-in's parameters.
  converted = load_params(os.path.join(section.out, G.ORBAX))
  assert sorted(".".join(k) for k in converted) == sorted(params)
  for k, v in converted.items():
    np.testing.assert_array_equal(v, np.asarray(params[".".join(k)]))


def test_init_vggt_checkpoint_loads_the_standin_into_iperceive(built, tmp_path):
  """`ipjax.train.build` on the smoke recipe with `init.vggt_checkpoint` = the stand-in: every parameter
  of VGGT's parts equals the stand-in's, bit for bit."""
  section, _, params = built
  c = pretrain_config("smoke")
  c.model.geometry = dict(section.geometry)
  c.init.vggt_checkpoint = os.path.join(section.out, G.ORBAX)
  c.data.load_kv = False  # the KV shapes do not matter here
  run = train.build(c, str(tmp_path))
  full = {**run.state["params"], **run.frozen}
  vggt_keys = sorted(k for k in full if k.split(".")[0] in VGGT_PARTS)
  assert vggt_keys == sorted(params)
  for k in vggt_keys:
    np.testing.assert_array_equal(np.asarray(full[k]), np.asarray(params[k]), err_msg=k)
