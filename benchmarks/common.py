"""Shared pieces of the benchmarks: isolated worker processes, timing, peak memory, tables, JSON, and the
noise guard every benchmark records (`noise_guard`)."""

from __future__ import annotations

import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

RESULTS = os.path.join(os.path.dirname(__file__), "results")
# The best f32 matmul peak each framework has reached on each machine, kept across runs: what the machine
# reaches alone, the reference of the noise guard.
ALONE_PEAKS = os.path.join(RESULTS, "alone_peaks.json")
# A run whose matmul peak is below this share of the machine's best is not a result (other work shared it).
NOISE_FLOOR = 0.7


def peak_rss_gib() -> float:
  """Peak resident memory of this process so far (Linux reports KiB)."""
  return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2 ** 20


def time_runs(fn: Callable[[], object], reps: int, warmup: int = 1) -> dict:
  """Median/min/max seconds of `fn` over `reps` runs after `warmup` untimed ones."""
  first = None
  for i in range(warmup):
    t0 = time.perf_counter()
    fn()
    if i == 0:
      first = time.perf_counter() - t0
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    fn()
    times.append(time.perf_counter() - t0)
  return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": times,
          "first_s": first}


def run_worker(module: str, args: list[str], env: dict | None = None) -> dict:
  """Run `python -m module args` in a fresh process and parse the JSON it prints on its last line.

  One process per measurement keeps the peak memory of each implementation its own.
  """
  full_env = dict(os.environ, **(env or {}))
  proc = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, env=full_env)
  if proc.returncode != 0:
    raise RuntimeError(f"{module} {' '.join(args)} failed:\n{proc.stderr[-4000:]}")
  return json.loads(proc.stdout.strip().splitlines()[-1])


def add_worker_arguments(parser) -> None:
  """The hidden `--worker NAME --worker-args JSON` pair a benchmark's parent passes to `run_worker`."""
  import argparse
  parser.add_argument("--worker", help=argparse.SUPPRESS)
  parser.add_argument("--worker-args", default="[]", help=argparse.SUPPRESS)


def run_as_worker(args, workers: dict) -> bool:
  """When this process is a worker, run `workers[args.worker](*args)` and print its JSON (the last line
  `run_worker` parses); returns whether it was one."""
  if not args.worker:
    return False
  print(json.dumps(workers[args.worker](*json.loads(args.worker_args))))
  return True


def machine() -> dict:
  import numpy
  info = {"python": platform.python_version(), "cpus": os.cpu_count(), "processor": platform.processor(),
          "numpy": numpy.__version__}
  try:
    import jax
    info["jax"] = jax.__version__
  except ImportError:
    pass
  return info


def write_json(name: str, payload: dict) -> str:
  os.makedirs(RESULTS, exist_ok=True)
  path = os.path.join(RESULTS, name)
  with open(path, "w") as f:
    json.dump(payload, f, indent=2)
  return path


def table(rows: list[dict], columns: list[str]) -> str:
  """A plain-text table of `rows` restricted to `columns`."""
  cells = [[str(r.get(c, "")) for c in columns] for r in rows]
  widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
  line = lambda vals: "  ".join(v.rjust(w) for v, w in zip(vals, widths))
  return "\n".join([line(columns), line(["-" * w for w in widths])] + [line(r) for r in cells])


def matmul_gflops(framework: str, n: int = 2048, reps: int = 10) -> float:
  """f32 n^3 matmul GFLOP/s of `framework` ("jax" or "torch", all cores), measured now."""
  import numpy as np
  a = np.random.default_rng(0).random((n, n), dtype=np.float32)
  if framework == "torch":
    import torch
    torch.set_num_threads(os.cpu_count())
    ta = torch.from_numpy(a)
    timing = time_runs(lambda: ta @ ta, reps, warmup=2)
  elif framework == "jax":
    import jax
    ja = jax.numpy.asarray(a)
    mm = jax.jit(lambda x: x @ x)
    timing = time_runs(lambda: mm(ja).block_until_ready(), reps, warmup=2)
  else:
    raise ValueError(f"unknown framework {framework!r}")
  return 2 * n ** 3 / timing["median_s"] / 1e9


def cpu_load() -> dict:
  """The load average and any training process now: whether other work shares the CPU."""
  load = os.getloadavg()
  train = subprocess.run(["pgrep", "-f", "ipjax.train"], capture_output=True, text=True).stdout.split()
  return {"loadavg_1_5_15": [round(v, 2) for v in load], "training_pids": train,
          "busy": bool(train) or load[0] > 1.5}


def machine_key() -> str:
  """The processor model and core count: peaks are only compared between runs on the same kind of machine."""
  name = platform.processor() or "unknown"
  try:
    with open("/proc/cpuinfo") as f:
      name = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), name)
  except OSError:
    pass
  return f"{name} x{os.cpu_count()}"


def noise_guard(peaks: dict[str, float], path: str = ALONE_PEAKS) -> dict:
  """Compare this run's matmul peaks ({framework: GFLOP/s}, measured in the same run) with the best this
  machine has reached (kept in `path`, raised when beaten); the verdict goes into every benchmark's JSON.

  `result` is False when any framework's peak is below NOISE_FLOOR of its best: other work shared the CPU
  and the timings are not a result. The first run on a machine is its own reference.
  """
  try:
    with open(path) as f:
      best_all = json.load(f)
  except (OSError, ValueError):
    best_all = {}
  key = machine_key()
  best = dict(best_all.get(key, {}))
  shares = {}
  for fw, gflops in peaks.items():
    ref = max(float(best.get(fw, 0.0)), float(gflops))
    shares[fw] = round(float(gflops) / ref, 3)
    best[fw] = round(ref, 1)
  best_all[key] = best
  try:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
      json.dump(best_all, f, indent=2, sort_keys=True)
  except OSError:
    pass
  ok = all(s >= NOISE_FLOOR for s in shares.values())
  return {"matmul_gflops": {k: round(float(v), 1) for k, v in peaks.items()}, "alone_gflops": best,
          "share_of_alone": shares, "machine": key, "load": cpu_load(), "result": ok}


def guard_line(guard: dict) -> str:
  """One line for the table's foot: the peaks against the machine's best, and the verdict."""
  parts = ", ".join(f"{fw} {g} of {guard['alone_gflops'][fw]} ({100 * guard['share_of_alone'][fw]:.0f}%)"
                    for fw, g in guard["matmul_gflops"].items())
  verdict = "a result" if guard["result"] else \
      f"NOT A RESULT: below {100 * NOISE_FLOOR:.0f}% of this machine's best (other work shared the CPU)"
  return f"matmul peak f32 2048^3, GFLOP/s: {parts}; load {guard['load']['loadavg_1_5_15'][0]}: {verdict}"
