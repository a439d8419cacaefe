"""The geometry stand-in for VGGT-1B: a tiny VGGT pre-trained by ipjax with VGGT's own losses.

The paper's I-Perceive starts its geometric pathway from pretrained VGGT-1B; the built-in tiny recipe
cannot download it, so this module pre-trains the recipe's tiny VGGT (`ipjax.model.vggt.VGGT`) on the
built-in synthetic frames and hands it over in VGGT's checkpoint format, through the same path as
VGGT-1B (`python -m convert.vggt` -> Orbax -> `--config.init.vggt_checkpoint`).

    python -m ipjax.geometry_standin --config configs/geometry_standin.py:tiny   # -> data/geometry_standin_tiny

Training: every frame of a sample is an input frame, as VGGT reconstructs all the frames it sees: the
observed frames then the target image, in the order of the loader's `pose_enc` (target last; padded
observed slots masked out of attention and losses). Losses are VGGT's (`ipjax.losses`: camera,
depth, points; points unprojected from depth), the optimizer is the trainer's (`ipjax.optim`).

OUT gets:
  model.safetensors      VGGT's state_dict (VGGT's key names, `ipjax.weights.vggt.export_vggt`)
  geometry_config.json   its GeometryConfig (what `python -m convert.vggt --config FILE` reads)
  orbax/                 the converted Orbax parameters (what `init.vggt_checkpoint` takes)
  metrics.jsonl          train losses (JSON lines)
  standin_config.json    the config it was built from (the cache key)
  report.json            val losses and pose errors: pre-trained vs untrained vs identity; timings.
                         Written last: its presence means the stand-in is complete.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax

from ipjax import geometry, losses
from ipjax.model.config import GeometryConfig, to_dict
from ipjax.model.vggt import VGGT
from ipjax.optim import make_train_optimizer
from ipjax.params import ModuleDef, dotted, params_of, undotted

SAFETENSORS = "model.safetensors"
CONFIG_JSON = "geometry_config.json"
ORBAX = "orbax"
REPORT = "report.json"
STANDIN_CONFIG = "standin_config.json"


class StandinError(RuntimeError):
  """A stand-in that cannot be built or reused, in one line."""


def geometry_config(section) -> GeometryConfig:
  """The stand-in's geometry: `GeometryConfig.tiny` with the section's overrides (tuples restored)."""
  overrides = {k: tuple(v) if isinstance(v, list) else v for k, v in dict(section.geometry).items()}
  return GeometryConfig.tiny(**overrides)


def loader_config(section, data_dir: str, train: bool) -> dict:
  """The pipeline's config: the I-Perceive recipe's frames and resize, no KV, targets for VGGT's losses."""
  d = dict(section.data)
  cfg = dict(sources=[dict(path=data_dir)], batch_size=d["batch_size"], max_frames=d["max_frames"],
             image_width=d["image_width"], patch_size=d["patch_size"], extra_frames=d["extra_frames"],
             load_kv=False, num_workers=d["num_workers"])
  if not train:
    cfg.update(batch_size=section.eval.batch_size, augment=False, shuffle=False, repeat=False, num_workers=0)
  else:
    cfg.update(augment=d["augment"])
  return cfg


# ============================================================================ batches -> VGGT

def vggt_inputs(batch: dict) -> tuple[jax.Array, jax.Array]:
  """(images `[B, T, H, W, 3]` in [0, 1], frame mask `[B, T]`): the observed frames then the target
  image as one more input frame, in the order of `pose_enc` (T = S + 1, target last)."""
  images = jnp.concatenate([batch["images"], batch["target_image"][:, None]], axis=1)
  images = images.astype(jnp.float32) / 255.0 if images.dtype == jnp.uint8 else images
  return images, batch["pose_mask"]


def loss_targets(batch: dict) -> dict:
  """The batch's VGGT targets with evaluation padding (`example_mask` False) masked out, and world
  points unprojected from depth (frame 0's camera is the world, as in `pose_enc`)."""
  ex = batch["example_mask"]
  pose_mask = batch["pose_mask"] & ex[:, None]
  depth_mask = batch["depth_mask"] & pose_mask[:, :, None, None]
  points = geometry.unproject_depth(batch["depth"], batch["extrinsics"], batch["intrinsics"])
  return {**batch, "pose_mask": pose_mask, "depth_mask": depth_mask, "world_points": points}


def pose_error_sums(pred_pose_enc: jax.Array | None, batch: dict) -> dict:
  """Sums and counts of rotation error (degrees) and camera-centre distance (normalised units) over
  (a) the observed frames other than the reference frame 0 and (b) the target frame.

  `pred_pose_enc [B, T, 9]`; None scores the identity (every camera at the reference camera)."""
  hw = batch["depth"].shape[-2:]
  gt = batch["extrinsics"]
  if pred_pose_enc is None:
    pred = jnp.broadcast_to(jnp.eye(4, dtype=gt.dtype)[:3], gt.shape)
  else:
    pred, _ = geometry.pose_encoding_to_extri_intri(pred_pose_enc, hw)
  rot = geometry.rotation_angle_deg(pred[..., :3, :3], gt[..., :3, :3])  # [B, T]
  trans = geometry.translation_distance(pred, gt)
  valid = batch["pose_mask"] & batch["example_mask"][:, None]
  observed = valid.at[:, 0].set(False).at[:, -1].set(False)
  target = jnp.zeros_like(valid).at[:, -1].set(valid[:, -1])
  out = {}
  for name, m in (("observed", observed), ("target", target)):
    m = m.astype(jnp.float32)
    out.update({f"{name}_r_err_deg": jnp.sum(rot * m), f"{name}_t_err": jnp.sum(trans * m),
                f"{name}_n": jnp.sum(m)})
  return out


LOSS_KEYS = ("total", "camera", "camera_T", "camera_R", "camera_FL", "depth", "point")


def make_steps(module: ModuleDef, loss_cfg: losses.LossConfig, tx: optax.GradientTransformation, patch: int):
  """(train_step(params, opt, batch) -> (params, opt, metrics), eval_step(params, batch) -> sums), jitted."""

  def loss_fn(params, batch):
    images, mask = vggt_inputs(batch)
    out = module.merge(params)(images, mask)
    return losses.total_loss(out, loss_targets(batch), loss_cfg, patch)

  def train_step(params, opt, batch):
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
    grad_norm = optax.global_norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)  # a non-finite step is skipped, as in training
    updates, new_opt = tx.update(grads, opt, params)
    new_params = optax.apply_updates(params, updates)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)
    metrics = {k: metrics[k] for k in LOSS_KEYS}
    metrics.update(grad_norm=grad_norm, finite=finite.astype(jnp.float32))
    return keep(new_params, params), keep(new_opt, opt), metrics

  def eval_step(params, batch):
    images, mask = vggt_inputs(batch)
    out = module.merge(params)(images, mask)
    _, metrics = losses.total_loss(out, loss_targets(batch), loss_cfg, patch)
    n = jnp.sum(batch["example_mask"].astype(jnp.float32))
    sums = {k: metrics[k] * n for k in LOSS_KEYS} | {"n": n}
    identity = {f"identity_{k}": v for k, v in pose_error_sums(None, batch).items()}
    return sums | pose_error_sums(out["pose_enc"], batch) | identity

  return jax.jit(train_step, donate_argnums=(0, 1)), jax.jit(eval_step)


def evaluate(eval_step, params, section, data_dir: str) -> dict:
  """Mean val losses (per sample) and pose errors (per frame) over `eval.batches` batches (0: all)."""
  from ipjax.data.pipeline import device_batch, make_loader
  totals: dict = {}
  with make_loader(loader_config(section, data_dir, train=False), section.eval.split) as loader:
    for i, batch in enumerate(loader):
      if section.eval.batches and i >= section.eval.batches:
        break
      for k, v in eval_step(params, device_batch(batch)).items():
        totals[k] = totals.get(k, 0.0) + float(v)
  out = {k: totals[k] / max(totals["n"], 1.0) for k in LOSS_KEYS}
  out["samples"] = int(totals["n"])
  for prefix in ("", "identity_"):
    for name in ("observed", "target"):
      n = max(totals[f"{prefix}{name}_n"], 1.0)
      out[f"{prefix}{name}_r_err_deg"] = totals[f"{prefix}{name}_r_err_deg"] / n
      out[f"{prefix}{name}_t_err"] = totals[f"{prefix}{name}_t_err"] / n
      out[f"{name}_frames"] = int(totals[f"{prefix}{name}_n"])
  return out


# ============================================================================ export

def write_vggt_checkpoint(params: dict, cfg: GeometryConfig, out_dir: str) -> str:
  """VGGT's state_dict as `out_dir/model.safetensors` (VGGT's key names) and the GeometryConfig beside
  it; returns the safetensors path."""
  from safetensors.numpy import save_file

  from ipjax.weights.vggt import export_vggt
  state_dict = export_vggt({undotted(k): np.asarray(v) for k, v in params.items()}, cfg)
  path = os.path.join(out_dir, SAFETENSORS)
  save_file({k: np.ascontiguousarray(v, np.float32) for k, v in state_dict.items()}, path)
  with open(os.path.join(out_dir, CONFIG_JSON), "w") as f:
    json.dump(to_dict(cfg), f, indent=2)
  return path


def convert_to_orbax(out_dir: str, cfg: GeometryConfig) -> str:
  """OUT/model.safetensors -> OUT/orbax, the user's path (`python -m convert.vggt` runs the same function)."""
  from ipjax.weights.vggt import convert_file
  orbax_dir = os.path.join(out_dir, ORBAX)
  try:
    convert_file(os.path.join(out_dir, SAFETENSORS), orbax_dir, cfg, os.path.join(out_dir, CONFIG_JSON))
  except (ValueError, OSError) as e:
    raise StandinError(f"converting {out_dir}/{SAFETENSORS} failed: {e}") from e
  return orbax_dir


# ============================================================================ the build

def _cache_key(section, data_dir: str) -> dict:
  """What the stand-in depends on: the section without where it goes (`out`) and how it logs (`log`)."""
  d = section.to_dict() if hasattr(section, "to_dict") else dict(section)
  d = {k: v for k, v in d.items() if k not in ("out", "log")}
  return json.loads(json.dumps({**d, "data_dir": data_dir}))


def build(section, data_dir: str, out_dir: str) -> tuple[dict, dict]:
  """Pre-train, export, convert and report into `out_dir` (any earlier outputs there are replaced);
  returns (the report, the trained parameters `{dotted path: array}`)."""
  from tqdm import tqdm

  from ipjax.data.pipeline import device_batch, make_loader
  from ipjax.model.init import create
  t_start, cpu_start = time.perf_counter(), time.process_time()
  if int(section.steps) < 1:
    raise StandinError(f"steps must be >= 1, got {section.steps}")
  cfg = geometry_config(section)
  os.makedirs(out_dir, exist_ok=True)
  for name in (REPORT, ORBAX, SAFETENSORS, CONFIG_JSON, "metrics.jsonl"):  # leftovers of an earlier build
    path = os.path.join(out_dir, name)
    shutil.rmtree(path) if os.path.isdir(path) else os.path.exists(path) and os.remove(path)
  with open(os.path.join(out_dir, STANDIN_CONFIG), "w") as f:
    json.dump(_cache_key(section, data_dir), f, indent=2)

  model = create(lambda rngs: VGGT(cfg, rngs=rngs), seed=section.seed)
  module = ModuleDef(model)
  params = params_of(model)
  steps = int(section.steps)
  tx, schedule = make_train_optimizer(ml_collections.ConfigDict(dict(section.optim)), steps)
  opt = jax.jit(tx.init)(params)
  loss_cfg = losses.LossConfig(**dict(section.loss), heatmap=0.0, visibility=0.0, coord=0.0, mask=0.0)
  train_step, eval_step = make_steps(module, loss_cfg, tx, cfg.patch_size)

  t0 = time.perf_counter()
  untrained = evaluate(eval_step, params, section, data_dir)
  eval_s = time.perf_counter() - t0
  log_every = int(section.log.every)
  window, first_loss, step_times, step_cpu = [], None, [], []
  bar = tqdm(total=steps, desc="geometry stand-in", disable=not section.log.progress, dynamic_ncols=True)
  with make_loader(loader_config(section, data_dir, train=True), "train", seed=section.seed) as loader, \
       open(os.path.join(out_dir, "metrics.jsonl"), "w") as log:
    for step in range(steps):
      batch = device_batch(next(loader))
      t, c = time.perf_counter(), time.process_time()
      params, opt, m = train_step(params, opt, batch)
      m = {k: float(v) for k, v in m.items()}  # waits for the step
      if step == 0:
        compile_s, compile_cpu_s, first_loss = time.perf_counter() - t, time.process_time() - c, m["total"]
      else:  # CPU seconds too: on a shared machine they say what the step costs, the wall time does not
        step_times.append(time.perf_counter() - t)
        step_cpu.append(time.process_time() - c)
      window.append(m)
      bar.update(1)
      if (step + 1) % log_every == 0 or step + 1 == steps:
        mean = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
        mean["lr"] = float(schedule(step))
        log.write(json.dumps({"step": step + 1, "split": "train", **mean}) + "\n")
        log.flush()
        bar.set_postfix(loss=f"{mean['total']:.3f}", camera=f"{mean['camera']:.3f}")
        window = []
  bar.close()
  train_s = time.perf_counter() - t_start - eval_s
  last_loss = mean["total"]

  t0 = time.perf_counter()
  trained = evaluate(eval_step, params, section, data_dir)
  eval_s += time.perf_counter() - t0
  write_vggt_checkpoint(params, cfg, out_dir)
  convert_to_orbax(out_dir, cfg)
  identity = {k.removeprefix("identity_"): v for k, v in trained.items() if k.startswith("identity_")}
  strip = lambda d: {k: v for k, v in d.items() if not k.startswith("identity_")}
  report = {
      "geometry": to_dict(cfg),
      "params": int(sum(np.prod(v.shape) for v in params.values())),
      "steps": steps, "batch_size": section.data.batch_size,
      "train_loss_first_step": first_loss, "train_loss_last_window": last_loss,
      "val": {"pretrained": strip(trained), "untrained": strip(untrained), "identity": identity},
      "seconds": {"first_step_with_compile": round(compile_s, 2),
                  "step_median": round(float(np.median(step_times)), 4) if step_times else None,
                  "train": round(train_s, 1), "eval": round(eval_s, 1),
                  "total": round(time.perf_counter() - t_start, 1)},
      # This process's CPU time (all its threads; the loader's worker processes not included).
      "cpu_seconds": {"first_step_with_compile": round(compile_cpu_s, 2),
                      "step_median": round(float(np.median(step_cpu)), 4) if step_cpu else None,
                      "total": round(time.process_time() - cpu_start, 1)},
      "devices": f"{jax.device_count()} x {jax.devices()[0].device_kind}",
  }
  with open(os.path.join(out_dir, REPORT), "w") as f:
    json.dump(report, f, indent=2)
  return report, params


def ensure_geometry_standin(section, data_dir: str | None = None) -> str:
  """The stand-in's Orbax directory (`section.out/orbax`), built first when it is missing.

  Cached like the built-in data: a complete stand-in (`report.json` present) built from the same config
  is reused without any work; one built from another config is an error (delete the directory to
  rebuild), so a stale model is never used silently. `data_dir` defaults to `section.data_dir`."""
  data_dir = data_dir or section.data_dir
  out = section.out
  want = _cache_key(section, data_dir)
  if os.path.exists(os.path.join(out, REPORT)):
    with open(os.path.join(out, STANDIN_CONFIG)) as f:
      have = json.load(f)
    if have != want:
      diff = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
      raise StandinError(f"{out} holds a geometry stand-in built from another config (differs in "
                         f"{', '.join(diff)}); delete it to rebuild")
    return os.path.join(out, ORBAX)
  if not os.path.exists(os.path.join(data_dir, "manifest.json")):
    raise StandinError(f"no data at {data_dir} (generate it first: python -m ipjax.data.synthetic)")
  print(f"pre-training the geometry stand-in into {out}", flush=True)
  report, _ = build(section, data_dir, out)
  v = report["val"]
  print(f"geometry stand-in: val camera {v['untrained']['camera']:.3f} -> {v['pretrained']['camera']:.3f}, "
        f"depth {v['untrained']['depth']:.3f} -> {v['pretrained']['depth']:.3f}, observed-frame rotation "
        f"error {v['pretrained']['observed_r_err_deg']:.2f} deg (identity "
        f"{v['identity']['observed_r_err_deg']:.2f}) "
        f"in {report['seconds']['total']:.0f} s", flush=True)
  return os.path.join(out, ORBAX)


# ============================================================================ command line

def main(argv=None) -> int:
  from absl import flags
  from ml_collections import config_flags
  flag_values = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "config file, e.g. configs/geometry_standin.py:tiny",
                                  flag_values=flag_values, lock_config=False)
  flags.DEFINE_string("out", None, "output directory (default: the config's `out`)", flag_values=flag_values)
  flags.DEFINE_string("data", None, "data directory (default: the config's `data_dir`)",
                      flag_values=flag_values)
  try:
    flag_values(sys.argv if argv is None else ["ipjax.geometry_standin", *argv])
  except (flags.Error, ValueError, FileNotFoundError, AttributeError) as e:
    print(f"ipjax.geometry_standin: error: {e}".splitlines()[0], file=sys.stderr)
    return 2
  section = flag_values.config
  if section is None:
    print("ipjax.geometry_standin: error: --config is required (e.g. configs/geometry_standin.py:tiny)",
          file=sys.stderr)
    return 2
  if flag_values.out:
    section.out = flag_values.out
  try:
    orbax_dir = ensure_geometry_standin(section, flag_values.data)
  except (StandinError, ValueError, FileNotFoundError) as e:
    print(f"ipjax.geometry_standin: error: {str(e).splitlines()[0][:500]}", file=sys.stderr)
    return 2
  print(f"geometry stand-in: {orbax_dir} (report: {os.path.join(section.out, REPORT)})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
