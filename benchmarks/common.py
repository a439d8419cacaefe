"""Shared pieces of the benchmarks: isolated worker processes, timing, peak memory, tables, JSON."""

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
