"""What a run shows about itself: TensorBoard events and JSON lines for metrics, the resolved
config, library versions and mesh in the work dir, and the hardware peak that MFU is read against."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import time

import numpy as np

PACKAGES = ("jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "grain", "numpy", "transformers", "torch")


def versions() -> dict[str, str]:
  out = {"python": platform.python_version()}
  for name in PACKAGES:
    try:
      out[name] = importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
      out[name] = "not installed"
  return out


class MetricWriter:
  """Scalars to TensorBoard (`workdir/tb`) and to `workdir/metrics.jsonl`, from process 0 only."""

  def __init__(self, workdir: str, enabled: bool = True):
    self.enabled = enabled
    if not enabled:
      return
    from tensorboardX import SummaryWriter
    os.makedirs(workdir, exist_ok=True)
    self._tb = SummaryWriter(os.path.join(workdir, "tb"))
    self._jsonl = open(os.path.join(workdir, "metrics.jsonl"), "a")

  def write(self, step: int, scalars: dict[str, float], prefix: str = "train") -> None:
    if not self.enabled:
      return
    clean = {k: float(v) for k, v in scalars.items()}
    for k, v in clean.items():
      self._tb.add_scalar(f"{prefix}/{k}", v, step)
    self._jsonl.write(json.dumps({"step": step, "split": prefix, "time": time.time(), **clean}) + "\n")
    self._jsonl.flush()

  def close(self) -> None:
    if self.enabled:
      self._tb.close()
      self._jsonl.close()


def write_run_info(workdir: str, config_dict: dict, mesh_shape: dict) -> None:
  os.makedirs(workdir, exist_ok=True)
  with open(os.path.join(workdir, "config.json"), "w") as f:
    json.dump(config_dict, f, indent=2, default=str)
  with open(os.path.join(workdir, "run_info.json"), "w") as f:
    import jax
    json.dump({"versions": versions(), "mesh": mesh_shape, "process_count": jax.process_count(),
               "devices": [str(d) for d in jax.devices()]}, f, indent=2)


def measured_peak_flops(n: int = 2048, reps: int = 5) -> float:
  """f32 matmul FLOP/s of one device, measured now (the MFU reference when the config gives none)."""
  import jax
  a = jax.numpy.asarray(np.random.default_rng(0).random((n, n), dtype=np.float32))
  mm = jax.jit(lambda x: x @ x)
  mm(a).block_until_ready()
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    mm(a).block_until_ready()
    times.append(time.perf_counter() - t0)
  return 2 * n ** 3 / float(np.median(times))


# Validation pose errors beside those of not moving (the start pose): the floor a model must beat.
ERROR_PAIRS = (("target_r_err_deg", "start_r_err_deg", "rotation error (deg)"),
               ("target_t_err", "start_t_err", "translation error (normalised)"))


def error_series(last: dict[tuple[str, int], dict]) -> list[tuple[str, str, str, list, list, list]]:
  """(model key, start key, title, steps, model errors, start errors) per ERROR_PAIRS entry in the eval
  lines of `last` ((split, step) -> row), steps in order."""
  out = []
  for model_key, start_key, title in ERROR_PAIRS:
    evals = sorted((s, r) for (sp, s), r in last.items()
                   if sp == "eval" and model_key in r and start_key in r)
    if evals:
      out.append((model_key, start_key, title, [s for s, _ in evals], [r[model_key] for _, r in evals],
                  [r[start_key] for _, r in evals]))
  return out


def plot_metrics(workdir: str, out: str | None = None,
                 keys: tuple[str, ...] = ("total", "camera", "depth", "point", "mask", "heatmap")) -> str:
  """PNG of the train (and eval) losses in `workdir/metrics.jsonl`, then one panel per ERROR_PAIRS entry
  found in the eval lines (the model's target-pose error against the start pose's); returns its path."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  rows = [json.loads(line) for line in open(os.path.join(workdir, "metrics.jsonl"))]
  last: dict[tuple[str, int], dict] = {}
  for row in rows:  # steps redone after a resume: the last entry wins
    last[(row["split"], row["step"])] = row
  present = [k for k in keys if any(k in r for r in last.values())]
  pairs = error_series(last)
  n = max(len(present) + len(pairs), 1)
  fig, axes = plt.subplots(1, n, figsize=(3.2 * n, 3.0), squeeze=False)
  for ax, key in zip(axes[0], present):
    for split, style in (("train", "-"), ("eval", "o-")):
      pts = sorted((s, r[key]) for (sp, s), r in last.items() if sp == split and key in r)
      if pts:
        ax.plot(*zip(*pts), style, label=split, markersize=3)
    ax.set_title(key)
    ax.set_xlabel("step")
    ax.set_yscale("log" if all(r.get(key, 1) > 0 for r in last.values()) else "linear")
    ax.legend(fontsize=7)
  for ax, (model_key, start_key, title, steps, model, start) in zip(axes[0][len(present):], pairs):
    ax.plot(steps, model, "o-", color="tab:red", markersize=3, label=f"model ({model_key})")
    ax.plot(steps, start, "s--", color="tab:gray", markersize=3, label=f"not moving ({start_key})")
    ax.set_title(f"val {title}", fontsize=10)
    ax.set_xlabel("step")
    ax.legend(fontsize=6, title="lower is better", title_fontsize=6)
  fig.tight_layout()
  out = out or os.path.join(workdir, "losses.png")
  fig.savefig(out, dpi=110)
  plt.close(fig)
  return out


if __name__ == "__main__":
  import argparse
  parser = argparse.ArgumentParser(prog="python -m ipjax.observe", description="plot a run's losses")
  parser.add_argument("workdir")
  parser.add_argument("--out", default=None, help="PNG path (default WORKDIR/losses.png)")
  args = parser.parse_args()
  if not os.path.exists(os.path.join(args.workdir, "metrics.jsonl")):
    raise SystemExit(f"ipjax.observe: error: no metrics.jsonl in {args.workdir}")
  print(plot_metrics(args.workdir, args.out))
