"""Training I-Perceive: one readable loop (just over 500 lines on purpose: big_vision's single loop, read
top to bottom, rather than split across files).

    python -m ipjax.train --config configs/pretrain.py:tiny --workdir runs/tiny
    python -m ipjax.train --config configs/pretrain.py --workdir runs/pretrain --config.optim.lr=1e-4

Sections: config and hosts -> built-in data -> mesh -> data -> model and optimizer (created in their
shardings) -> checkpoints -> train step -> evaluation -> loop. Parameters live in flat dicts
`{dotted path: array}` (ipjax/params.py); only the trainable subset is differentiated and held by
the optimizer, the frozen rest enters the step as constants.

Post-training (`vlm.in_loop`, configs/posttrain.py): the Flax Qwen3-VL (ipjax/vlm/qwen3vl.py, with LoRA
adapters when `vlm.lora.rank` > 0) is part of the parameters under the prefix `vlm.`; the step runs it on
the loader's `vlm_*` inputs up to the last fused layer (ipjax/vlm/inloop.py), which gives the same
`kv_*` arrays pre-training reads from disk, then the I-Perceive model and the losses. Its base weights
are frozen by the trainability rules like any other parameter (no gradient, no optimizer state).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from ipjax import compile_cache, geometry, losses, observe, sharding
from ipjax.builtin_data import BuiltinDataError, ensure_builtin_data
from ipjax.checkpoint import TrainCheckpoints
from ipjax.flops import xla_flops
from ipjax.model.config import GeometryConfig, IPerceiveConfig
from ipjax.model.inputs import model_inputs
from ipjax.model.iperceive import IPerceive
from ipjax.optim import make_train_optimizer, split_by_label
from ipjax.params import ModuleDef
from ipjax.posttrain import (VLM_PREFIX, PostTrainingError, export_vlm, init_from_pretrain_checkpoint,
                             load_vlm_params, split_vlm, vlm_config, vlm_factory)


class TrainingError(RuntimeError):
  """Stops the run with one clear line (bad config, bad data, too many non-finite steps)."""


# ============================================================================ config and hosts

def maybe_initialize_distributed() -> None:
  """`jax.distributed.initialize` when launched on several hosts (TPU pod, SLURM, or explicit env)."""
  multi = (os.environ.get("JAX_COORDINATOR_ADDRESS") or int(os.environ.get("SLURM_NTASKS", "1")) > 1
           or os.environ.get("TPU_WORKER_HOSTNAMES", "").count(",") > 0)
  if multi and not jax.distributed.is_initialized():
    jax.distributed.initialize(initialization_timeout=int(os.environ.get("IPJAX_INIT_TIMEOUT", "300")))


def geometry_config(model_cfg) -> GeometryConfig:
  sizes = {"vggt-1b": GeometryConfig, "tiny": GeometryConfig.tiny,
           "bench": lambda **kw: GeometryConfig(**{**BENCH_GEOMETRY, **kw})}
  if model_cfg.size not in sizes:
    raise TrainingError(f"unknown model.size {model_cfg.size!r}; choose from {sorted(sizes)}")
  return sizes[model_cfg.size](**dict(model_cfg.geometry))


BENCH_GEOMETRY = dict(embed_dim=256, dino_depth=4, dino_heads=4, depth=6, num_heads=4, dpt_layers=(1, 3, 4, 5),
                      camera_trunk_depth=2, camera_heads=4, dpt_features=64, dpt_out_channels=(32, 64, 128, 128))


def model_config(config, kv_manifest: dict | None, vlm_cfg=None) -> IPerceiveConfig:
  """The model from the config, with the VLM's KV shape read from the data's KV manifest (pre-training)
  or from the VLM's own config (`vlm_cfg`, a Qwen3VLConfig, when the VLM runs in the step)."""
  overrides = dict(config.model.iperceive)
  if kv_manifest:
    overrides.setdefault("vlm_layers", tuple(kv_manifest["layers"]))
    overrides.update(vlm_kv_heads=kv_manifest["kv_heads"], vlm_head_dim=kv_manifest["head_dim"])
  if vlm_cfg is not None:
    overrides.update(vlm_kv_heads=vlm_cfg.text.num_key_value_heads, vlm_head_dim=vlm_cfg.text.head_dim)
  for key in ("fusion_layers", "vlm_layers"):
    if key in overrides:
      overrides[key] = tuple(overrides[key])
  if kv_manifest and tuple(overrides["vlm_layers"]) != tuple(kv_manifest["layers"]):
    raise TrainingError(f"model.iperceive.vlm_layers {overrides['vlm_layers']} differ from the stored KV "
                        f"layers {tuple(kv_manifest['layers'])}")
  try:
    return IPerceiveConfig(geometry=geometry_config(config.model), **overrides)
  except (TypeError, ValueError) as e:
    raise TrainingError(f"bad model config: {e}") from None


def kv_manifest(config) -> dict | None:
  if not config.data.load_kv or in_loop(config):
    return None
  path = os.path.join(config.data.sources[0]["kv"], "kv_manifest.json")
  if not os.path.exists(path):
    raise TrainingError(f"no KV manifest at {path}: run `python -m ipjax.precompute` for this data first")
  with open(path) as f:
    return json.load(f)


def in_loop(config) -> bool:
  """Whether the VLM runs inside the train step (post-training) rather than being read as stored KV."""
  return bool(config.vlm.get("in_loop", False))


def data_config(config) -> dict:
  """The loader's config: `config.data`, plus the VLM's per-sample inputs when the VLM is in the loop."""
  d = dict(config.data)
  if in_loop(config):
    from ipjax.vlm.inloop import LoaderInputs
    d.update(load_kv=False, sample_inputs=LoaderInputs(
        config.vlm.path, max_tokens=config.vlm.max_tokens, min_tokens=config.vlm.min_tokens,
        max_seq_len=config.vlm.max_seq_len, prompt_order=config.vlm.get("prompt_order", "frames_first")))
  return d


# ============================================================================ batches -> losses

def loss_targets(batch: dict) -> dict:
  """The batch's targets, with world points unprojected from depth when the pipeline left them out."""
  if "world_points" in batch:
    return batch
  points = geometry.unproject_depth(batch["depth"], batch["extrinsics"], batch["intrinsics"])
  return {**batch, "world_points": points}


def pose_errors(pred_pose_enc: jax.Array, batch: dict) -> dict:
  """Target-frame translation error (normalised units) and geodesic rotation error (degrees), and the
  same errors of the start pose (identity: the camera does not move), the floor a model must beat."""
  hw = batch["depth"].shape[-2:]
  pred_e, _ = geometry.pose_encoding_to_extri_intri(pred_pose_enc, hw)
  gt_e = batch["extrinsics"][:, -1]
  start_e = jnp.broadcast_to(jnp.eye(4, dtype=gt_e.dtype)[:3], gt_e.shape)
  return {"target_t_err": geometry.translation_distance(pred_e, gt_e).mean(),
          "target_r_err_deg": geometry.rotation_angle_deg(pred_e[..., :3, :3], gt_e[..., :3, :3]).mean(),
          "start_t_err": geometry.translation_distance(start_e, gt_e).mean(),
          "start_r_err_deg": geometry.rotation_angle_deg(start_e[..., :3, :3], gt_e[..., :3, :3]).mean()}


def best_hypothesis_errors(hypotheses: jax.Array, batch: dict) -> dict:
  """K > 1 target hypotheses `[B, K, 9]`: the errors of the hypothesis nearest the ground truth (each error
  minimised over the K on its own), an oracle bound beside `pose_errors`' top-1."""
  hw = batch["depth"].shape[-2:]
  pred_e, _ = geometry.pose_encoding_to_extri_intri(hypotheses, hw)  # [B, K, 3, 4]
  gt_e = jnp.broadcast_to(batch["extrinsics"][:, -1:], pred_e.shape)
  return {"best_of_k_t_err": geometry.translation_distance(pred_e, gt_e).min(1).mean(),
          "best_of_k_r_err_deg": geometry.rotation_angle_deg(pred_e[..., :3, :3], gt_e[..., :3, :3]).min(1).mean()}


# ============================================================================ the run

@dataclasses.dataclass
class Run:
  """Everything `train` builds before the loop, exposed for tests and tools."""
  config: ml_collections.ConfigDict
  model_cfg: IPerceiveConfig
  mesh: jax.sharding.Mesh
  module: ModuleDef
  frozen: dict
  state: dict
  state_shardings: dict
  batch_sharding: jax.sharding.NamedSharding
  train_step: object
  eval_step: object
  tx: optax.GradientTransformation
  vlm_module: ModuleDef | None = None  # the Flax Qwen3-VL when it runs in the step (params under "vlm.")


def build(config, workdir: str, devices=None, abstract_only: bool = False) -> Run:
  """Mesh (over `devices`, default all), model, optimizer and steps; parameters created in their shardings.

  `abstract_only`: the state is ShapeDtypeStructs with shardings (nothing allocated), for compiling the
  steps and reading XLA's memory analysis of a model too large for this machine.
  """
  mesh = sharding.make_mesh(devices=devices, **dict(config.mesh))
  vlm_cfg = vlm_config(config) if in_loop(config) else None
  model_cfg = model_config(config, kv_manifest(config), vlm_cfg)
  dtype = jnp.dtype(config.model.dtype)
  factory = lambda rngs: IPerceive(model_cfg, dtype=dtype, attention_impl=config.model.attention,
                                   remat=config.model.remat, rngs=rngs)
  from ipjax.model.init import abstract
  module = ModuleDef(abstract(factory))
  geo_shapes = module.shapes()
  shapes = dict(geo_shapes)
  vlm_module = vlm_abstract = None
  if vlm_cfg is not None:
    vlm_abstract = abstract(vlm_factory(config, vlm_cfg, model_cfg, dtype))
    vlm_module = ModuleDef(vlm_abstract)
    shapes.update({VLM_PREFIX + k: v for k, v in vlm_module.shapes().items()})
  param_sh = sharding.param_shardings(shapes, mesh)
  geo_sh = {k: param_sh[k] for k in geo_shapes}
  rules = [tuple(r) for r in config.optim.trainable]

  # --- parameters: initialised directly in their shardings, then VGGT weights where given.
  @jax.jit
  def init_params(key):
    from flax import nnx
    from ipjax.params import params_of
    return params_of(factory(nnx.Rngs(key)))
  init_params = jax.jit(init_params.__wrapped__, out_shardings=geo_sh)
  with jax.set_mesh(mesh):
    if abstract_only:
      params = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=param_sh[k]) for k, v in shapes.items()}
    else:
      params = init_params(jax.random.key(config.seed, impl="unsafe_rbg"))
  if config.init.vggt_checkpoint and not abstract_only:
    params = init_from_vggt_checkpoint(module, params, config.init.vggt_checkpoint)
  if config.init.get("pretrain_checkpoint") and not abstract_only:
    params = init_from_pretrain_checkpoint(params, geo_sh, config.init.pretrain_checkpoint, model_cfg)
  if vlm_module is not None and not abstract_only:
    params.update(load_vlm_params(config, vlm_abstract, vlm_module, param_sh))
  trainable, frozen = split_by_label(params, rules)
  if not trainable:
    raise TrainingError("the trainability rules freeze every parameter")

  total_steps = config.schedule.steps
  tx, schedule = make_train_optimizer(config.optim, total_steps)
  init_opt = jax.jit(tx.init, in_shardings=({k: param_sh[k] for k in trainable},))
  with jax.set_mesh(mesh):
    opt_state = jax.eval_shape(init_opt, trainable) if abstract_only else init_opt(trainable)
  replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  state = {"params": trainable, "opt": opt_state, "step": jnp.zeros((), jnp.int32),
           "rng": jax.random.key_data(jax.random.key(config.seed))}
  # Moments follow their parameters' shardings; scalars (counts, step, RNG) are replicated on the mesh.
  on_mesh = lambda x: (x.sharding if isinstance(getattr(x, "sharding", None), jax.sharding.NamedSharding)
                       and x.sharding.mesh == mesh else replicated)
  if abstract_only:
    like_params = {v.shape: param_sh[k] for k, v in trainable.items()}  # moments: their parameter's sharding
    shard_of = lambda x: on_mesh(x) if not hasattr(x, "shape") or x.shape not in like_params else like_params[x.shape]
    state = jax.tree.map(lambda x: jax.ShapeDtypeStruct(jnp.shape(x), jnp.result_type(x), sharding=shard_of(x)), state)
  else:
    state = jax.device_put(state, jax.tree.map(on_mesh, state))
  state_sh = jax.tree.map(lambda x: x.sharding, state)
  batch_sh = sharding.batch_sharding(mesh)
  loss_cfg = losses.LossConfig(**dict(config.loss))
  patch = model_cfg.geometry.patch_size
  accum = config.optim.accum_steps
  from ipjax.vlm.lora import LoRAConfig
  lora = LoRAConfig.from_mapping(config.vlm.lora) if vlm_module is not None else None
  uses_dropout = lora is not None and lora.dropout > 0

  def forward(params, micro, key):
    """The model's outputs; with the VLM in the loop, its KV first (dropout on its adapters with `key`)."""
    geo, vlm = split_vlm(params)
    if vlm_module is not None:
      from ipjax.vlm.inloop import vlm_kv
      micro = {**micro, **vlm_kv(vlm_module.merge(vlm), micro, key)}
    return module.merge(geo)(*model_inputs(micro, patch))

  def loss_fn(p, frozen_p, micro, key):
    out = forward({**p, **frozen_p}, micro, key)
    total, metrics = losses.total_loss(out, loss_targets(micro), loss_cfg, patch)
    return total, metrics

  def train_step(state, frozen_p, batch):
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    # Dropout draws depend on (seed, step) only, so a resumed run repeats them.
    key = jax.random.fold_in(jax.random.wrap_key_data(state["rng"]), state["step"]) if uses_dropout else None
    if accum == 1:
      (loss, metrics), grads = grad_fn(state["params"], frozen_p, batch, key)
    else:  # micro-batches [accum, B / accum, ...], gradients averaged
      # Strided, not contiguous: micro-batch i takes samples i, i + accum, ..., so every micro-batch keeps
      # samples on every device of the batch axes (a contiguous split would put micro-batch i on 1/accum of
      # the devices, and XLA would gather it to all of them before the scan).
      micro = jax.tree.map(lambda x: jnp.swapaxes(x.reshape((x.shape[0] // accum, accum) + x.shape[1:]), 0, 1),
                           batch)
      micro_key = lambda i: None if key is None else jax.random.fold_in(key, i)

      def body(acc, xs):
        mb, i = xs
        (l, m), g = grad_fn(state["params"], frozen_p, mb, micro_key(i))
        return jax.tree.map(jnp.add, acc, (l, m, g)), None

      zeros = jax.eval_shape(lambda: grad_fn(state["params"], frozen_p, jax.tree.map(lambda x: x[0], micro),
                                             micro_key(0)))
      zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), ((zeros[0][0], zeros[0][1], zeros[1])))
      (loss, metrics, grads), _ = jax.lax.scan(body, zeros, (micro, jnp.arange(accum)))
      loss, metrics, grads = jax.tree.map(lambda x: x / accum, (loss, metrics, grads))
    grad_norm = optax.global_norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    updates, new_opt = tx.update(grads, state["opt"], state["params"])
    new_params = optax.apply_updates(state["params"], updates)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
    new_state = {"params": keep(new_params, state["params"]), "opt": keep(new_opt, state["opt"]),
                 "step": state["step"] + 1, "rng": state["rng"]}
    metrics = {**metrics, "grad_norm": grad_norm, "finite": finite.astype(jnp.float32),
               "lr": schedule(optimizer_steps(new_state["opt"]))}
    return new_state, metrics

  def eval_step(state, frozen_p, batch):
    out = forward({**state["params"], **frozen_p}, batch, None)
    _, metrics = losses.total_loss(out, loss_targets(batch), loss_cfg, patch)
    best = best_hypothesis_errors(out["target_hypotheses"], batch) if "target_hypotheses" in out else {}
    return {**metrics, **pose_errors(out["target_pose_enc"], batch), **best}

  frozen_sh = {k: param_sh[k] for k in frozen}
  train_step = jax.jit(train_step, in_shardings=(state_sh, frozen_sh, batch_sh),
                       out_shardings=(state_sh, replicated), donate_argnums=(0,))
  eval_step = jax.jit(eval_step, in_shardings=(state_sh, frozen_sh, batch_sh), out_shardings=replicated)
  return Run(config, model_cfg, mesh, module, frozen, state, state_sh, batch_sh, train_step, eval_step, tx,
             vlm_module=vlm_module)


def init_from_vggt_checkpoint(module: ModuleDef, params: dict, path: str) -> dict:
  """VGGT's weights (an Orbax checkpoint from `python -m convert.vggt`) into the I-Perceive parameters,
  keeping their shardings; prints the report of copied and new parameters."""
  from ipjax.model.init import init_from_vggt
  from ipjax.params import params_of
  model = module.merge(params)
  try:
    report = init_from_vggt(model, path)
  except (ValueError, FileNotFoundError) as e:
    raise TrainingError(f"cannot initialise from VGGT checkpoint {path}: {e}") from None
  counts = report["counts"]
  print("initialised from VGGT " + path + ": " + ", ".join(
      f"{name} {c['tensors']} tensors ({c['params']:,} params)" for name, c in counts.items()), flush=True)
  return params_of(model)


def export_model(run: "Run", state: dict, directory: str) -> None:
  """The full parameters (trainable and frozen) with the model config, as `ipjax.predict`,
  `ipjax.evaluate` and `python -m convert.to_torch` read them."""
  import shutil

  from ipjax.weights.iperceive import save_checkpoint
  from ipjax.params import undotted
  if jax.process_index() == 0 and os.path.exists(directory):
    shutil.rmtree(directory)
  geo, _ = split_vlm({**state["params"], **run.frozen})
  save_checkpoint(directory, {undotted(k): v for k, v in geo.items()}, run.model_cfg)


def optimizer_steps(opt_state) -> jax.Array:
  """Updates applied so far (the schedule's position; skipped non-finite steps do not count)."""
  return optax.tree_utils.tree_get_all_with_path(opt_state, "count")[0][1]


def device_batch(run: Run, batch: dict) -> dict:
  from ipjax.data.pipeline import device_batch as host_arrays
  local = host_arrays(batch)
  return {k: jax.make_array_from_process_local_data(run.batch_sharding, np.asarray(v)) for k, v in local.items()}


def train(config, workdir: str) -> dict:
  """The whole run; returns the last metrics. Resumes from `workdir` when it holds checkpoints."""
  from tqdm import tqdm

  from ipjax.data.pipeline import make_loader
  maybe_initialize_distributed()
  is_main = jax.process_index() == 0
  ensure_builtin_data(config)
  data_cfg = data_config(config)
  train_loader = make_loader(data_cfg, "train", jax.process_index(), jax.process_count(), seed=config.seed)
  if config.schedule.steps <= 0:  # epochs -> steps from the data's size
    n_train = sum(_split_count(s["path"], "train") for s in config.data.sources)
    with config.unlocked():
      config.schedule.steps = max(1, math.ceil(config.schedule.epochs * n_train / config.data.batch_size))
  run = build(config, workdir)
  if is_main:
    observe.write_run_info(workdir, config.to_dict(), dict(run.mesh.shape))
  writer = observe.MetricWriter(workdir, enabled=is_main)
  ckpts = TrainCheckpoints(os.path.join(workdir, "checkpoints"), config.ckpt.every, config.ckpt.keep,
                           config.ckpt.async_save)
  state = run.state
  restored = ckpts.restore_latest(state, run.state_shardings)
  if restored is not None:
    state, data_state = restored
    train_loader.set_state(data_state)
    print(f"resumed from step {int(state['step'])}", flush=True)

  # MFU: model FLOPs of one step from XLA's cost analysis, against the per-device peak.
  first = next(train_loader)
  step_flops = _step_flops(run, state, first) if config.log.mfu else 0.0
  peak = (config.peak_flops or observe.measured_peak_flops()) if config.log.mfu else 1.0
  tokens_per_step = _tokens_per_batch(run.model_cfg, first)
  pending = [first]

  stop = {"signal": None}
  previous_handler = signal.signal(signal.SIGTERM, lambda signum, _: stop.update(signal=signum))
  nan_at = set(config.debug.nan_at_steps)
  total, start_step = config.schedule.steps, int(state["step"])
  bar = tqdm(total=total, initial=start_step, disable=not (is_main and config.log.progress), desc="train",
             dynamic_ncols=True)
  bad_in_a_row, skipped_total, metrics, window = 0, 0, {}, []
  t_last = time.perf_counter()
  try:
    for step in range(start_step, total):
      batch = pending.pop() if pending else next(train_loader)
      if step == config.debug.crash_at_step:  # tests: die like a killed process, without saving
        raise RuntimeError(f"debug crash at step {step}")
      if step == config.debug.sigterm_at_step:  # tests: a preemption notice
        os.kill(os.getpid(), signal.SIGTERM)
      if step in nan_at:
        batch = {**batch, "images": np.full(batch["images"].shape, np.nan, np.float32)}
      if step == start_step and is_main:  # the first call compiles: minutes on a CPU, silent otherwise
        bar.write("compiling the train step (XLA's 'Very slow compile?' alarm, if printed, is only a timer)")
        t_compile = time.perf_counter()
      state, m = run.train_step(state, run.frozen, device_batch(run, batch))
      if step == start_step and is_main:
        jax.block_until_ready(m)
        bar.write(f"compiled and ran the first step in {time.perf_counter() - t_compile:.0f} s")
      window.append(m)
      if float(m["finite"]) == 0.0:
        bad_in_a_row += 1
        skipped_total += 1
        if bad_in_a_row >= config.nan.max_consecutive:
          raise TrainingError(f"{bad_in_a_row} non-finite steps in a row (last at step {step}: loss "
                              f"{float(m['total'])}, grad norm {float(m['grad_norm'])}); stopping. Lower the "
                              f"learning rate or check the data around this step.")
      else:
        bad_in_a_row = 0
      bar.update(1)
      done = step + 1
      if done % config.log.every == 0 or done == total:
        dt = (time.perf_counter() - t_last) / len(window)
        metrics = {k: float(np.mean([float(w[k]) for w in window])) for k in window[0]}
        metrics.update(steps_per_s=1 / dt, samples_per_s=config.data.batch_size / dt,
                       tokens_per_s=tokens_per_step / dt, skipped_steps=skipped_total,
                       mfu=step_flops / dt / (peak * jax.device_count()))
        writer.write(done, metrics)
        bar.set_postfix(loss=f"{metrics['total']:.3f}", lr=f"{metrics['lr']:.1e}")
        window, t_last = [], time.perf_counter()
      if config.eval_data.batches and (done % config.log.eval_every == 0 or done == total):
        ev = evaluate(run, state, config)
        writer.write(done, ev, prefix="eval")
        if is_main:
          bar.write(f"step {done}: eval " + ", ".join(f"{k} {v:.4f}" for k, v in sorted(ev.items())))
        t_last = time.perf_counter()
      if stop["signal"] is not None:
        ckpts.save(done, state, train_loader.get_state(), force=True)
        ckpts.wait()
        bar.write(f"received signal {stop['signal']}: saved step {done}, exiting")
        return metrics
      ckpts.save(done, state, train_loader.get_state(), force=done == total)
    export_model(run, state, os.path.join(workdir, "model"))
    if run.vlm_module is not None:
      export_vlm(config, split_vlm({**state["params"], **run.frozen})[1], workdir)
    if is_main:
      observe.plot_metrics(workdir)
  finally:
    bar.close()
    ckpts.wait()
    ckpts.close()
    writer.close()
    train_loader.close()
    signal.signal(signal.SIGTERM, previous_handler)
  return metrics


def evaluate(run: Run, state: dict, config) -> dict:
  """Mean losses and target pose errors over the first `eval_data.batches` batches of the eval split."""
  from ipjax.data.pipeline import make_loader
  data_cfg = {**data_config(config), "augment": False, "shuffle": False, "repeat": False, "num_workers": 0}
  results = []
  with make_loader(data_cfg, config.eval_data.split, jax.process_index(), jax.process_count()) as loader:
    for i, batch in enumerate(loader):
      if i >= config.eval_data.batches:
        break
      results.append(run.eval_step(state, run.frozen, device_batch(run, batch)))
  if not results:
    return {}
  return {k: float(np.mean([float(r[k]) for r in results])) for k in results[0]}


def _split_count(path: str, split: str) -> int:
  from ipjax.data import records
  return int(records.read_manifest(path)["splits"].get(split, {}).get("num_samples", 0))


def _tokens_per_batch(cfg: IPerceiveConfig, batch: dict) -> int:
  b, s, h, w = batch["images"].shape[:4]
  g = cfg.geometry
  hp, wp = h // g.patch_size, w // g.patch_size
  sem = math.ceil(hp / cfg.semantic_pool) * math.ceil(wp / cfg.semantic_pool)
  return b * (s + 1) * (g.patch_start_idx + sem + hp * wp)


def _step_flops(run: Run, state: dict, batch: dict) -> float:
  step = run.train_step.__wrapped__ if hasattr(run.train_step, "__wrapped__") else None
  abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), t)
  with jax.set_mesh(run.mesh):
    return xla_flops(step, abstract(state), abstract(run.frozen), abstract(device_batch(run, batch)))


# ============================================================================ command line

def main(argv=None) -> int:
  from absl import flags
  from ml_collections import config_flags
  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "config file, e.g. configs/pretrain.py:tiny",
                                  flag_values=flag_values, lock_config=True)
  flags.DEFINE_string("workdir", None, "where checkpoints, logs and metrics go", flag_values=flag_values)
  flags.DEFINE_string("compile_cache", None, "persistent compilation cache folder (ipjax.compile_cache)",
                      flag_values=flag_values)
  flags.DEFINE_bool("no_compile_cache", False, "compile without the persistent cache", flag_values=flag_values)
  try:
    flag_values(sys.argv if argv is None else ["ipjax.train", *argv])
  except (flags.Error, ValueError, FileNotFoundError, AttributeError) as e:
    print(f"ipjax.train: error: {e}".splitlines()[0], file=sys.stderr)
    return 2
  config = flag_values.config
  if config is None:
    print("ipjax.train: error: --config is required (e.g. --config configs/pretrain.py:tiny)", file=sys.stderr)
    return 2
  workdir = flag_values.workdir or config.workdir
  if not workdir:
    print("ipjax.train: error: --workdir is required", file=sys.stderr)
    return 2
  compile_cache.enable(flag_values.compile_cache, flag_values.no_compile_cache)
  try:
    metrics = train(config, workdir)
  except (TrainingError, PostTrainingError, BuiltinDataError, ValueError, FileNotFoundError, KeyError) as e:
    print(f"ipjax.train: error: {str(e).splitlines()[0][:500]}", file=sys.stderr)
    return 1
  print("final: " + ", ".join(f"{k} {v:.4g}" for k, v in sorted(metrics.items())))
  return 0


if __name__ == "__main__":
  sys.exit(main())
