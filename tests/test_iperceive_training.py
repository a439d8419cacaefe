"""One optimisation step moves the fusion parameters, and a few lower the loss on a fixed batch."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ipjax import losses
from ipjax.model.config import IPerceiveConfig
from ipjax.model.init import create
from ipjax.model.iperceive import IPerceive
from ipjax.params import ModuleDef, params_of
from tests.iperceive_utils import random_kv


@pytest.mark.slow
def test_fixed_batch_loss_falls_and_fusion_moves():
  cfg = IPerceiveConfig.tiny()
  model = create(lambda r: IPerceive(cfg, rngs=r), seed=0)
  module, params = ModuleDef(model), params_of(model)
  rng = np.random.default_rng(0)
  b, s, h, w, t = 2, 2, 84, 112, 3
  images = rng.random((b, s, h, w, 3), dtype=np.float32)
  kv = random_kv(cfg, rng, b, s, (3, 4), t_img=12, t_txt=7)
  depth = (1 + rng.random((b, t, h, w))).astype(np.float32)
  batch = {"pose_enc": rng.normal(size=(b, t, 9)).astype(np.float32) * 0.3, "pose_mask": np.ones((b, t), bool),
           "depth": depth, "depth_mask": np.ones((b, t, h, w), bool),
           "world_points": rng.normal(size=(b, t, h, w, 3)).astype(np.float32),
           "target_mask": rng.random((b, t, h, w)) > 0.8, "target_visible": np.ones((b, t), bool),
           "target_point": rng.random((b, t, 2)).astype(np.float32), "has_target_mask": np.ones((b,), bool)}
  tx = optax.adam(1e-3)

  def loss_fn(p):
    out = module.merge(p)(images, np.ones((b, s), bool), kv)
    return losses.total_loss(out, batch, losses.LossConfig(), cfg.geometry.patch_size)[0]

  @jax.jit
  def step(p, opt):
    loss, grads = jax.value_and_grad(loss_fn)(p)
    updates, opt = tx.update(grads, opt, p)
    return optax.apply_updates(p, updates), opt, loss, grads

  opt = tx.init(params)
  p, opt, first_loss, grads = step(params, opt)
  # The gates start at zero, so the first gradient reaches the gates (not yet the projections behind them).
  assert float(jnp.abs(grads["fusion.gamma.gamma"]).max()) > 0
  assert not np.array_equal(np.asarray(p["fusion.gamma.gamma"]), np.asarray(params["fusion.gamma.gamma"]))
  history = [float(first_loss)]
  for _ in range(5):
    p, opt, loss, _ = step(p, opt)
    history.append(float(loss))
  assert not np.array_equal(np.asarray(p["fusion.q_proj.kernel"]), np.asarray(params["fusion.q_proj.kernel"]))
  assert history[-1] < 0.9 * history[0], history
