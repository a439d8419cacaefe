"""Post-training step time (the VLM with LoRA inside the step) against pre-training's (stored KV).

    python -m benchmarks.bench_posttrain --variant smoke --pretrain-checkpoint runs/smoke/model
    python -m benchmarks.bench_posttrain --variant tiny --pretrain-checkpoint runs/tiny/model

For configs/pretrain.py:VARIANT and configs/posttrain.py:VARIANT in one process: the real train step
(`ipjax.train.build`) compiled ahead of time on one loader batch, then timed over `--reps` steps after a
warm-up; the minimum and the median, and post/pre as a ratio of the minima (the steady numbers on a
shared machine), and the noise guard (benchmarks/common.py). Writes benchmarks/results/posttrain_<variant>.json.
"""

from __future__ import annotations

import argparse
import sys
import time

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json


def step_times(config, reps: int) -> dict:
  from ipjax import train as T
  from ipjax import builtin_data
  from ipjax.data.pipeline import make_loader
  builtin_data.ensure_builtin_data(config)
  run = T.build(config, "/tmp/bench_posttrain")
  with make_loader({**T.data_config(config), "num_workers": 0}, "train", seed=0) as loader:
    batch = T.device_batch(run, next(loader))
  t = time.perf_counter()
  step = run.train_step.lower(run.state, run.frozen, batch).compile()
  compile_s = time.perf_counter() - t
  state, times = run.state, []
  for _ in range(reps + 1):
    t = time.perf_counter()
    state, metrics = step(state, run.frozen, batch)
    float(metrics["total"])
    times.append(time.perf_counter() - t)
  times = sorted(times[1:])
  return dict(compile_s=round(compile_s, 1), step_s_min=round(times[0], 3),
              step_s_median=round(times[len(times) // 2], 3), steps_per_s=round(1 / times[0], 3))


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--variant", default="smoke", choices=["smoke", "tiny"])
  ap.add_argument("--pretrain-checkpoint", required=True, help="a pre-training run's model/ dir (same variant)")
  ap.add_argument("--reps", type=int, default=5)
  args = ap.parse_args(argv)
  import jax
  from configs import posttrain, pretrain
  guard = noise_guard({"jax": matmul_gflops("jax")})
  jax.config.update("jax_default_matmul_precision", "highest")
  rows = []
  for name, module in (("pretrain", pretrain), ("posttrain", posttrain)):
    config = module.get_config(args.variant)
    if name == "posttrain":
      config.init.pretrain_checkpoint = args.pretrain_checkpoint
    rows.append({"stage": name, **step_times(config, args.reps)})
    print(rows[-1], flush=True)
  ratio = round(rows[1]["step_s_min"] / rows[0]["step_s_min"], 2)
  print(table(rows, ["stage", "compile_s", "step_s_min", "step_s_median", "steps_per_s"]))
  print(f"post/pre step time: {ratio}x")
  print(guard_line(guard))
  path = write_json(f"posttrain_{args.variant}.json", {"variant": args.variant, "rows": rows,
                                                       "post_over_pre": ratio, "machine": machine(),
                                                       "noise_guard": guard})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
