"""Training mechanics that every run relies on, checked against a reference computed another way.

- gradient accumulation (`optim.accum_steps`) on 8 fake CPU devices against one big batch on 1 device,
  and where each micro-batch lives on the 8 devices;
- every rematerialisation mode (`model.remat`: the policies of `ipjax.model.layers.remat_policy`)
  against no remat; bfloat16 compute (`model.dtype`, the default on accelerators) against float32;
- the warm-up + cosine learning-rate schedule and the weight-decay mask of `make_train_optimizer`;
- a training checkpoint saved on one mesh and restored onto others; initialisation on several meshes.

The 8-device checks run in one fresh process (the device count is fixed when jax starts), started at
module setup so that it compiles on the second core while the 1-device tests compile on the first.

Sizes: the smoke config (tests/test_train.py) shrunk to a 2-layer, 16-channel model at 56 x 42 pixels
with the camera, grounding and mask heads (the DPT depth and point heads are off: they add compile
time and no mechanism these tests look at). Compile time dominates (10-20 s per program on one core),
so every program is compiled once, and those this module compiles itself (train steps, gradients) at
XLA backend optimisation level 0: codegen only, though float32 rounding may differ from the default
level, so every comparison is between programs compiled alike (the builds' initialisation always at
the default level). Accumulation is checked on the 1 x 8 mesh only (a 1-device accumulation step would
cost one more compile); the plain step on data x fsdp x tensor = 2 x 2 x 2.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from ipjax import losses
from ipjax import train as T
from ipjax.builtin_data import ensure_builtin_data
from ipjax.model.config import GeometryConfig, IPerceiveConfig
from ipjax.model.init import abstract, create
from ipjax.model.iperceive import IPerceive
from ipjax.optim import decays, make_train_optimizer
from ipjax.params import ModuleDef, params_of
from tests.iperceive_utils import random_kv
from tests.test_train import ROOT, apply_updates, smoke_config

# Compile options of every program compiled here (module docstring).
FAST_COMPILE = {"xla_backend_optimization_level": 0}

SMALL_GEOMETRY = {"img_size": 56, "embed_dim": 16, "num_heads": 2, "dino_depth": 1, "dino_heads": 2,
                  "depth": 2, "dpt_layers": (0, 0, 1, 1), "camera_trunk_depth": 1, "camera_heads": 2,
                  "camera_iters": 1, "depth_head": False, "point_head": False}
BATCH = 16  # 8 devices x 2 micro-batches x 1 sample
ACCUM = 2
REMAT_MODES = ("none", "dots", "full")  # ipjax.model.layers.remat_policy


def mechanics_config(**updates) -> ml_collections.ConfigDict:
  """The smoke config at the size above, on 1 device, with no warm-up (the first update then uses the
  peak learning rate, so one step moves every parameter visibly)."""
  c = smoke_config()
  c.model.geometry = dict(SMALL_GEOMETRY)
  c.model.iperceive = {"fusion_layers": (0, 1), "vlm_layers": tuple(c.model.iperceive["vlm_layers"]),
                       "observed_read_text": True}
  c.data.image_width = 56
  c.data.batch_size = BATCH
  c.optim.warmup_steps = 0
  c.mesh.update(data=1, fsdp=1, tensor=1)
  return apply_updates(c, updates)


def full_frame_batch(config) -> dict:
  """BATCH training samples whose observed frames are all real, with the target marked visible in every
  frame: every masked mean of the loss then has the same count in each micro-batch, so the mean of
  the micro-batch losses is the big batch's loss exactly (with padded frames it weights micro-batches,
  not frames, equally). Deterministic: the loader's first batches at seed 0."""
  from ipjax.data.pipeline import make_loader
  picked: dict = {}
  with make_loader(T.data_config(config), "train", seed=0) as loader:
    while not picked or len(picked["frame_mask"]) < BATCH:
      batch = next(loader)
      full = batch["frame_mask"].all(1)
      for k, v in batch.items():
        picked[k] = np.concatenate([picked[k], v[full]]) if k in picked else v[full]
  batch = {k: v[:BATCH] for k, v in picked.items()}
  batch["target_visible"] = np.ones_like(batch["target_visible"])
  batch["has_target_mask"] = np.ones_like(batch["has_target_mask"])
  assert batch["pose_mask"].all()
  return batch


def one_step(run: T.Run, batch: dict) -> tuple[dict, dict, str]:
  """One train step of `run` on `batch`: (new state, metrics, the compiled program's HLO text)."""
  device_batch = T.device_batch(run, batch)
  compiled = run.train_step.lower(run.state, run.frozen, device_batch).compile(FAST_COMPILE)
  state, metrics = compiled(run.state, run.frozen, device_batch)  # donates run.state
  return state, {k: float(v) for k, v in metrics.items()}, compiled.as_text()


def flat(tree) -> dict[str, np.ndarray]:
  """{key path: host array} of a pytree (the train state: params, optimizer moments, step, RNG)."""
  return {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_leaves_with_path(tree)}


def batch_collectives(hlo: str, batch: dict) -> list[str]:
  """The collectives in `hlo` that move images: an all-gather, all-to-all or collective-permute of a
  uint8 array (only the images are uint8) or of an array ending in the images' (H, W, 3)."""
  h, w = batch["images"].shape[2:4]
  moving = re.findall(r"= (\S+) (all-gather|all-to-all|collective-permute)(?:-start)?\(", hlo)
  return [f"{kind} {shape}" for shape, kind in moving if shape.startswith("u8[") or f",{h},{w},3]" in shape]


def assert_states_close(got: dict, want: dict, init: dict, rtol: float, what: str,
                        update_rtol: float | None = None) -> None:
  """Two flat train states after one step from the same `init` parameters agree: the optimizer leaves
  within `rtol`, the parameters' updates within `update_rtol` (default `rtol`), of the largest magnitude
  among leaves of their kind (all parameter updates, all first moments, ...): a leaf's own scale would be
  meaningless where its exact gradient is 0 (the heatmap bias: a softmax does not see a constant shift)."""
  assert got.keys() == want.keys()
  is_param = lambda k: k.startswith("['params']")
  delta = lambda state: {k: v - init[k[len("['params']"):]] if is_param(k) else v for k, v in state.items()}
  got, want = delta(got), delta(want)
  kind = lambda k: re.sub(r"\['[^']*'\]$", "", k)  # the path without its parameter name
  scale: dict = {}
  for k, v in want.items():
    scale[kind(k)] = max(scale.get(kind(k), 0.0), float(np.abs(v).max()) if v.size else 0.0)
  for k, w in want.items():
    tol = (update_rtol or rtol) if is_param(k) else rtol
    np.testing.assert_allclose(got[k], w, rtol=0, atol=tol * scale[kind(k)], err_msg=f"{what}: {k}")


# ============================================================================ the 8-device process

def run_on_8_devices(out: str) -> None:
  """The 8-device half, in a process started with 8 fake CPU devices; writes its results under `out`.

  Builds the run on 1 device, on a 1 x 8 mesh (fsdp 8: parameters and batch split 8 ways) with
  accum_steps 2, on a 2 x 4 mesh (data 2, tensor 4) and on a 2 x 2 x 2 mesh (data, fsdp and tensor 2
  each). Writes each build's initial parameters; the state after one step on `full_frame_batch` of the
  1 x 8 run and of the 2 x 2 x 2 run, their metrics, and the collectives that move images in the 1 x 8
  run's compiled step; and the 1 x 8 state restored from a checkpoint onto the 2 x 4 mesh and onto
  1 device, with the leaves not in the target's sharding.
  """
  from ipjax.checkpoint import TrainCheckpoints
  devices = jax.devices()
  assert len(devices) == 8, devices
  meshes = {"1": ({"data": 1, "fsdp": 1, "tensor": 1}, devices[:1], 1),
            "1x8": ({"data": 1, "fsdp": 8, "tensor": 1}, devices, ACCUM),
            "2x4": ({"data": 2, "fsdp": 1, "tensor": 4}, devices, 1),
            "2x2x2": ({"data": 2, "fsdp": 2, "tensor": 2}, devices, 1)}
  runs, report = {}, {"specs": {}, "restored": {}, "metrics": {}}
  for name, (mesh, devs, accum) in meshes.items():
    config = mechanics_config(**{"optim.accum_steps": accum})
    config.mesh.update(mesh)
    runs[name] = T.build(config, out, devices=devs)
    np.savez(os.path.join(out, f"init_{name}.npz"), **flat(runs[name].state["params"]))
    report["specs"][name] = {k: str(s.spec) for k, s in runs[name].state_shardings["params"].items()}
  batch = full_frame_batch(runs["1x8"].config)
  state_3d, report["metrics"]["2x2x2"], _ = one_step(runs["2x2x2"], batch)
  np.savez(os.path.join(out, "step_2x2x2.npz"), **flat(state_3d))
  state, report["metrics"]["1x8"], hlo = one_step(runs["1x8"], batch)
  report["collectives"] = batch_collectives(hlo, batch)
  np.savez(os.path.join(out, "step_1x8.npz"), **flat(state))
  ckpt_dir = os.path.join(out, "checkpoints")
  ckpts = TrainCheckpoints(ckpt_dir, every=1, keep=1, async_save=False)
  ckpts.save(1, state, {"position": 1}, force=True)
  ckpts.wait()
  ckpts.close()
  for name in ("2x4", "1"):
    ckpts = TrainCheckpoints(ckpt_dir, every=1, keep=1, async_save=False)
    restored, data_state = ckpts.restore_latest(runs[name].state, runs[name].state_shardings)
    ckpts.close()
    got = jax.tree_util.tree_leaves_with_path(jax.tree.map(lambda x: x.sharding, restored))
    want = jax.tree.leaves(runs[name].state_shardings)
    wrong = [jax.tree_util.keystr(p) for (p, sh), w in zip(got, want) if sh != w]
    report["restored"][name] = {"data_state": data_state, "wrong_shardings": wrong}
    np.savez(os.path.join(out, f"restored_{name}.npz"), **flat(restored))
  with open(os.path.join(out, "report.json"), "w") as f:
    json.dump(report, f)


EIGHT_DEVICE_MAIN = """
import os, sys
os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=8 --xla_cpu_collective_timeout_seconds=1200"
os.environ["JAX_PLATFORMS"] = "cpu"
import jax
jax.config.update("jax_default_matmul_precision", "highest")
sys.path.insert(0, {root!r})
from tests.test_train_mechanics import run_on_8_devices
run_on_8_devices(sys.argv[1])
"""


@pytest.fixture(scope="module", autouse=True)
def _eight_device_process(request, tmp_path_factory):
  """Starts the 8-device process when a selected test of this module needs its results (module docstring)."""
  wanted = any("eight" in item.fixturenames for item in request.session.items
               if item.module is request.module)
  if not wanted:
    yield None
    return
  builtin_data()  # before the child reads it
  out = str(tmp_path_factory.mktemp("eight_devices"))
  with open(os.path.join(out, "log.txt"), "w") as log:  # a file, not a pipe: nobody reads it until the end
    proc = subprocess.Popen([sys.executable, "-c", EIGHT_DEVICE_MAIN.format(root=ROOT), out], cwd=ROOT,
                            stdout=log, stderr=subprocess.STDOUT)
  yield proc, out
  if proc.poll() is None:
    proc.kill()
    proc.wait()


@pytest.fixture(scope="module")
def eight(_eight_device_process) -> dict:
  """The 8-device process's results: {"report": ..., name: {key path: array}} (run_on_8_devices)."""
  proc, out = _eight_device_process
  rc = proc.wait(timeout=900)
  with open(os.path.join(out, "log.txt")) as f:
    log = f.read()
  assert rc == 0, log[-3000:]
  with open(os.path.join(out, "report.json")) as f:
    results = {"report": json.load(f)}
  for name in os.listdir(out):
    if name.endswith(".npz"):
      with np.load(os.path.join(out, name)) as z:
        results[name[:-4]] = dict(z)
  return results


# ============================================================================ 1 device

@functools.cache
def builtin_data() -> None:
  """The smoke dataset, its KV and the tiny VLM (made when missing; checking takes seconds, so once)."""
  ensure_builtin_data(smoke_config())


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
  """One step of the big batch without accumulation on 1 device: initial parameters, new state, metrics."""
  builtin_data()
  config = mechanics_config()
  run = T.build(config, str(tmp_path_factory.mktemp("reference")))
  init = flat(run.state["params"])
  batch = full_frame_batch(config)
  state, metrics, _ = one_step(run, batch)
  return {"init": init, "state": flat(state), "metrics": metrics, "batch": batch, "config": config}


@pytest.mark.slow
def test_first_update_uses_the_scheduled_learning_rate(reference):
  """The step's logged lr is the schedule after one update: no warm-up, cosine from lr to end_lr over
  schedule.steps, so lr(1) = end + (peak - end) (1 + cos(pi / steps)) / 2."""
  c = reference["config"]
  peak, end, steps = c.optim.lr, c.optim.end_lr, c.schedule.steps
  want = end + (peak - end) * (1 + math.cos(math.pi / steps)) / 2
  np.testing.assert_allclose(reference["metrics"]["lr"], want, rtol=1e-6)


def _small_model_loss(remat: str, dtype) -> tuple[jax.stages.Traced, dict]:
  """value_and_grad of the camera loss of the small model (camera head only: remat and the compute dtype
  act on the DINOv2, aggregator, fusion and camera-head blocks; the other heads compute in float32 without
  remat), traced with `remat` and `dtype`; the parameters are those of seed 0 whatever the mode."""
  cfg = IPerceiveConfig.tiny(geometry=GeometryConfig.tiny(**SMALL_GEOMETRY), fusion_layers=(0, 1),
                             grounding_head=False, mask_head=False, observed_read_text=True)
  params = _small_model_params(cfg)
  module = ModuleDef(abstract(lambda r: IPerceive(cfg, dtype=dtype, remat=remat, rngs=r)))
  rng = np.random.default_rng(0)
  b, s, h, w = 2, 2, 28, 42
  images = rng.random((b, s, h, w, 3), dtype=np.float32)
  kv = random_kv(cfg, rng, b, s, (2, 3), t_img=8, t_txt=5)
  batch = {"pose_enc": (0.3 * rng.normal(size=(b, s + 1, 9))).astype(np.float32),
           "pose_mask": np.ones((b, s + 1), bool), "has_target_mask": np.ones((b,), bool)}

  def loss(p):
    out = module.merge(p)(images, np.ones((b, s), bool), kv)
    return losses.total_loss(out, batch, losses.LossConfig(), cfg.geometry.patch_size)[0]

  return jax.jit(jax.value_and_grad(loss)).trace(params), params


@functools.cache  # one initialisation for every mode (the parameters do not depend on remat or dtype)
def _small_model_params(cfg: IPerceiveConfig) -> dict:
  return params_of(create(lambda r: IPerceive(cfg, rngs=r), seed=0))


def _run(traced: jax.stages.Traced, params: dict):
  return traced.lower().compile(FAST_COMPILE)(params)


@pytest.fixture(scope="module")
def float32_no_remat():
  traced, params = _small_model_loss("none", jnp.float32)
  assert "remat2[" not in str(traced.jaxpr)
  return _run(traced, params)


@pytest.mark.slow
@pytest.mark.parametrize("mode", [m for m in REMAT_MODES if m != "none"])
def test_remat_mode_gives_the_same_loss_and_gradients(mode, float32_no_remat):
  """Rematerialisation recomputes the same float32 ops in the backward pass: the loss, and every gradient
  leaf to 1e-5 of the leaf's largest entry (measured: 1.4e-6; leaves with no gradient are 0 in both).
  The traced program really checkpoints with the mode's policy (a mode that were silently ignored would
  pass the comparison)."""
  traced, params = _small_model_loss(mode, jnp.float32)
  policy = {"dots": repr(jax.checkpoint_policies.dots_with_no_batch_dims_saveable),
            "full": "<function nothing_saveable"}[mode]
  text = str(traced.jaxpr)
  assert "remat2[" in text and f"policy={policy}" in text
  loss, grads = _run(traced, params)
  want_loss, want_grads = float32_no_remat
  np.testing.assert_allclose(float(loss), float(want_loss), rtol=1e-6)
  got, want = flat(grads), flat(want_grads)
  assert got.keys() == want.keys()
  for k, w in want.items():
    np.testing.assert_allclose(got[k], w, rtol=0, atol=1e-5 * float(np.abs(w).max()), err_msg=f"{mode}: {k}")


@pytest.mark.slow
def test_bfloat16_compute_matches_float32(float32_no_remat):
  """bf16 matmuls (8-bit mantissa, relative rounding 2^-9 = 0.2 %) with float32 norms, residuals and
  heads: the loss within 1 % of float32's (measured 0.06 %) and the whole gradient within 8 % (relative
  L2 error over all leaves; measured 3.3 %); and bf16 really runs (the loss differs from float32's beyond
  float32 noise)."""
  loss, grads = _run(*_small_model_loss("none", jnp.bfloat16))
  want_loss, want_grads = float32_no_remat
  rel = abs(float(loss) - float(want_loss)) / abs(float(want_loss))
  assert 1e-6 < rel < 1e-2, rel
  g, w = flat(grads), flat(want_grads)
  err = math.sqrt(sum(float(((g[k] - w[k]) ** 2).sum()) for k in w))
  norm = math.sqrt(sum(float((w[k] ** 2).sum()) for k in w))
  assert err / norm < 0.08, err / norm


# ============================================================================ optimizer

def _optim_config(**overrides) -> ml_collections.ConfigDict:
  c = mechanics_config().optim
  c.update(overrides)
  return c


def test_warmup_cosine_schedule_by_hand():
  """lr 1e-3, end_lr 1e-5, 10 warm-up steps, 110 steps: linear from end_lr to lr over the warm-up, then
  half a cosine from lr down to end_lr over the remaining 100 steps."""
  _, schedule = make_train_optimizer(_optim_config(lr=1e-3, end_lr=1e-5, warmup_steps=10), 110)
  want = {0: 1e-5,                              # warm-up starts at end_lr
          5: 1e-5 + 0.5 * (1e-3 - 1e-5),        # halfway up: 5.05e-4
          10: 1e-3,                             # end of warm-up: the peak
          60: 1e-5 + (1e-3 - 1e-5) * 0.5,       # halfway down: cos(pi / 2) = 0 -> the mean of the two
          35: 1e-5 + (1e-3 - 1e-5) * (1 + math.cos(math.pi / 4)) / 2,  # a quarter down: 8.55e-4
          110: 1e-5,                            # the end: end_lr
          200: 1e-5}                            # and after it
  for step, lr in want.items():
    np.testing.assert_allclose(float(schedule(step)), lr, rtol=1e-5, err_msg=f"step {step}")
  # A warm-up longer than the run is cut to steps - 1, so the peak is still reached.
  _, short = make_train_optimizer(_optim_config(lr=1e-3, end_lr=1e-5, warmup_steps=50), 5)
  np.testing.assert_allclose(float(short(4)), 1e-3, rtol=1e-6)


def test_weight_decay_only_on_kernels():
  """One AdamW step with zero gradients is pure decoupled decay: p <- p (1 - lr wd) for `*.kernel` leaves
  (linear and conv matrices) and no change for everything else (biases, norm scales, LayerScale gates,
  tokens, position embeddings), over every parameter of the small model."""
  lr, wd = 0.1, 0.5
  tx, _ = make_train_optimizer(_optim_config(lr=lr, end_lr=lr, warmup_steps=0, weight_decay=wd), 10)
  cfg = IPerceiveConfig.tiny(geometry=GeometryConfig.tiny(**SMALL_GEOMETRY), fusion_layers=(0, 1))
  shapes = ModuleDef(abstract(lambda r: IPerceive(cfg, rngs=r))).shapes()
  rng = np.random.default_rng(0)
  params = {k: jnp.asarray(rng.normal(size=v.shape) + 2.0, jnp.float32) for k, v in shapes.items()}
  zeros = jax.tree.map(jnp.zeros_like, params)

  @jax.jit  # one program, not one dispatch per leaf and op
  def step(params):
    updates, _ = tx.update(zeros, tx.init(params), params)
    return optax.apply_updates(params, updates)

  new = step(params)
  decayed = {k for k in params if not np.array_equal(np.asarray(new[k]), np.asarray(params[k]))}
  assert decayed == {k for k in params if k.endswith(".kernel")} == {k for k in params if decays(k)}
  for k in decayed:
    np.testing.assert_allclose(new[k], params[k] * (1 - lr * wd), rtol=1e-6, err_msg=k)
  for k in ("aggregator.patch_embed.patch_embed.kernel", "fusion.q_proj.kernel",
            "camera_head.trunk.mlp.fc1.kernel"):
    assert k in decayed
  for k in ("fusion.q_proj.bias", "aggregator.frame_blocks.norm1.scale", "fusion.gamma.gamma",
            "aggregator.camera_token", "semantic_token", "aggregator.patch_embed.pos_embed"):
    assert k in params and k not in decayed, k


# ============================================================================ 8 devices

def _assert_same_step(metrics: dict, state: dict, reference: dict, what: str) -> None:
  want = reference["metrics"]
  assert metrics.keys() == want.keys()
  for k in want:
    np.testing.assert_allclose(metrics[k], want[k], rtol=2e-5, err_msg=f"{what}: {k}")
  # Adam's first update is lr g / (|g| + eps): for the few elements whose clipped gradient is near eps
  # (1e-8) it amplifies the gradient's relative summation noise, hence the looser update tolerance.
  assert_states_close(state, reference["state"], reference["init"], 1e-4, what, update_rtol=1e-3)


@pytest.mark.slow
def test_accumulation_equals_one_big_batch(reference, eight):
  """accum_steps 2 on the same 16 samples on a 1 x 8 mesh (fsdp 8: parameters and batch split 8 ways)
  against one step of the big batch on 1 device: the same loss, every loss term, gradient norm (before
  clipping) and new state (parameter updates and Adam moments, which hold the clipped gradient and its
  square) to float32 summation-order noise. The two micro-batches hold different samples, so dropping
  one, summing instead of averaging or a sign error is far beyond the tolerance."""
  batch = reference["batch"]
  assert not np.array_equal(batch["images"][:BATCH // 2], batch["images"][BATCH // 2:])
  assert reference["metrics"]["finite"] == 1.0
  assert reference["metrics"]["grad_norm"] > reference["config"].optim.clip_norm  # moments hold g / |g|
  _assert_same_step(eight["report"]["metrics"]["1x8"], eight["step_1x8"], reference, "accum 2 on 1 x 8")


@pytest.mark.slow
def test_data_fsdp_and_tensor_parallel_step_equals_1_device(reference, eight):
  """One step on data x fsdp x tensor = 2 x 2 x 2 (batch split over data and fsdp, parameters over fsdp
  and tensor) against the same step on 1 device: loss terms, gradient norm and new state to float32
  summation-order noise; the trainable parameters really are split over fsdp and tensor."""
  spec = eight["report"]["specs"]["2x2x2"]["aggregator.frame_blocks.mlp.fc1.kernel"]
  assert "fsdp" in spec and "tensor" in spec, spec
  _assert_same_step(eight["report"]["metrics"]["2x2x2"], eight["step_2x2x2"], reference, "2 x 2 x 2")


@pytest.mark.slow
def test_accumulation_keeps_each_micro_batch_spread_over_the_batch_axes(eight):
  """Each micro-batch is computed where its samples already are, spread over the 8 devices: the compiled
  step moves no images between devices (the micro-batches are strided slices of the device-local batch).
  Splitting [B] into [accum, B / accum] contiguously would put micro-batch i on devices
  i*8/accum .. (i+1)*8/accum - 1, and XLA would gather it to all devices first (this test caught that)."""
  assert eight["report"]["collectives"] == []


@pytest.mark.slow
def test_initialisation_is_the_same_on_every_mesh(reference, eight):
  """Parameters initialised in their shardings on 1 device, 1 x 8 (fsdp), 2 x 4 (data x tensor) and 2 x 2 x 2 are
  bit-identical to this process's 1-device initialisation; the meshes really lay them out differently."""
  specs = eight["report"]["specs"]
  key = "aggregator.frame_blocks.mlp.fc1.kernel"
  assert specs["1"][key] != specs["1x8"][key] != specs["2x4"][key], [specs[m][key] for m in specs]
  for name in ("1", "1x8", "2x4", "2x2x2"):
    init = eight[f"init_{name}"]
    assert init.keys() == reference["init"].keys()
    for k, v in reference["init"].items():
      np.testing.assert_array_equal(init[k], v, err_msg=f"{name}: {k}")


@pytest.mark.slow
@pytest.mark.parametrize("target", ["2x4", "1"])
def test_checkpoint_restores_onto_another_mesh(target, eight):
  """The state after one step on 1 x 8, saved by TrainCheckpoints and restored onto a 2 x 4 mesh and onto
  1 device: parameters, Adam moments, step and RNG bit-identical, each leaf in the target run's
  sharding, the data iterator state as saved."""
  restored = eight["report"]["restored"][target]
  assert restored["wrong_shardings"] == []
  assert restored["data_state"] == {"position": 1}
  got, want = eight[f"restored_{target}"], eight["step_1x8"]
  assert got.keys() == want.keys()
  for k, v in want.items():
    np.testing.assert_array_equal(got[k], v, err_msg=k)
