"""The Flax VGGT against the PyTorch reference, on perturbed weights, fp32 at highest precision."""

import jax
import numpy as np
import pytest
import torch

from convert.torch_vggt import VGGTReference, perturbed_state_dict
from ipjax.weights.vggt import export_vggt, import_vggt
from ipjax.checkpoint import param_dict
from ipjax.model.init import from_params
from ipjax.model.config import GeometryConfig
from ipjax.model.vggt import VGGT
from tests.parity_utils import random_images, rel_l2

TOL = 1e-5


@pytest.fixture(scope="module")
def tiny_pair():
  cfg = GeometryConfig.tiny()
  sd = perturbed_state_dict(cfg, seed=0)
  ref = VGGTReference(cfg).eval()
  ref.load_state_dict(sd, strict=True)
  params, report = import_vggt({k: v.numpy() for k, v in sd.items()}, cfg)
  model = from_params(lambda r: VGGT(cfg, rngs=r), params)
  return cfg, sd, ref, model, report


@pytest.mark.parametrize("frames,h,w", [(1, 518, 518), (3, 392, 518), (3, 518, 518), (1, 392, 518)])
def test_outputs_match_reference(tiny_pair, frames, h, w):
  cfg, _, ref, model, _ = tiny_pair
  images = random_images(frames * 7 + h, 1, frames, h, w)
  with torch.no_grad():
    want = ref(torch.from_numpy(images).permute(0, 1, 4, 2, 3))
  got = jax.jit(lambda m, x: m(x))(model, images)
  errors = {f"layer{i}": rel_l2(got["layers"][i], want["intermediates"][i]) for i in (1, cfg.depth - 1)}
  for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
    errors[key] = rel_l2(got[key], want[key])
  for i, (g, w_) in enumerate(zip(got["pose_enc_list"], want["pose_enc_list"])):
    errors[f"pose_iter{i}"] = rel_l2(g, w_)
  assert max(errors.values()) <= TOL, errors
  # The perturbation must make the check meaningful: outputs depend on the tokens, not only biases.
  assert np.std(np.asarray(got["pose_enc"])) > 1e-3


def test_import_export_round_trip_is_bit_identical(tiny_pair):
  cfg, sd, _, model, report = tiny_pair
  assert report["used"] == len(sd) and report["skipped"] == 0
  exported = export_vggt({k: np.asarray(v) for k, v in param_dict(model).items()}, cfg)
  assert sorted(exported) == sorted(sd)
  for k, v in sd.items():
    assert exported[k].dtype == np.float32 and np.array_equal(exported[k], v.numpy()), k
  # ... and the exported dict loads into the reference strictly.
  VGGTReference(cfg).load_state_dict({k: torch.from_numpy(v) for k, v in exported.items()}, strict=True)
