"""Latency of one prediction (`ipjax.inference.Predictor.predict`) with each VLM backend, split into its parts,
and what compiling costs: a second call at a nearby image size, and a fresh process with a warm compile cache.

  python benchmarks/bench_predict.py [--checkpoint runs/tiny/model --vlm data/tiny_vlm] [--reps 5]
      [--frames 1,2,3] [--image 128x96] [--nearby 136x102] [--backends torch,flax] [--threads 1]
      [--out benchmarks/results/predict.json]

Without --checkpoint a random model of the tiny training size (`IPerceiveConfig.tiny`, KV shaped for
the tiny VLM) is created, with the tiny trainer's preprocessing (112 px wide, 4-16 VLM tokens per
frame); without --vlm the tiny random Qwen3-VL is written to a temporary folder. Both backends read the
same weights: torch the HF folder through transformers, flax the same folder's safetensors imported into
the Flax Qwen3-VL (or a converted folder, which only flax reads). For each number of observed frames and
backend: `vlm_ms`, the host part of the VLM (torch: processor + hooked forward to the last fused layer,
`Predictor.vlm_kv`; flax: the torch-free processor only, `Predictor.flax_vlm_inputs`), `program_ms`, the
compiled program alone (`Predictor.forward`; torch: the geometric model; flax: the VLM and the geometric
model in one program), compilation (once per input shape, excluded from both), the whole `predict` call
(median of --reps after one warm-up), and flax / torch of the whole call.

Compiling: `nearby_compile_s` is the compile seconds of one more `predict` at the --nearby size in the same
process (0 when it shares the program of --image: `ipjax.inference.image_token_bucket`), `nearby_ms` that
call's time. For the first number of frames, two fresh processes each make one `predict` call: the first
with an empty persistent compile cache (`cold`), the second with the folder the first filled (`warm`,
`ipjax.compile_cache`); `compile_s` is that call's compile (or cache load) time, `first_call_s` the whole
call, `process_s` the process from start to exit (imports and model building included). Programs are
written to the cache whatever their compile time here (`jax_persistent_cache_min_compile_time_secs` 0:
the tiny model compiles in seconds; jax's default 1 s keeps out only trivial programs, and a full-size
model's 28-30 s compile is far above it).

The f32 matmul peak of JAX (and of torch when it is timed) is measured in the same run and judged against
the best this machine reached alone (`benchmarks.common.noise_guard`): a run below 70% of it is marked as not
a result. torch runs --threads threads; XLA uses every core, for the geometric model in both backends and
the Flax VLM. Timings on a shared machine are noisy: compare the backends within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from benchmarks.common import (cpu_load, guard_line, machine, matmul_gflops, noise_guard, run_worker,  # noqa: E402
                               table, time_runs, write_json)

BACKENDS = ("torch", "flax")
INSTRUCTION = "look at the red chair from its left side"


def size(text: str) -> tuple[int, int]:
  """(w, h) of a WxH argument."""
  w, h = (int(v) for v in text.lower().split("x"))
  return w, h


def request(n: int, wh: tuple[int, int], seed: int = 0):
  from ipjax.inference import Request
  w, h = wh
  rng = np.random.default_rng(seed)
  return Request(images=[rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)],
                 instruction=INSTRUCTION, point=(w / 3, h / 2))


def build(args, vlm_dir: str, backend: str, shared: dict):
  from ipjax.inference import InferenceSettings, Predictor, load_vlm
  if args.checkpoint:
    return Predictor.from_checkpoint(args.checkpoint, vlm_path=vlm_dir, vlm_backend=backend), \
        "checkpoint " + args.checkpoint
  if "model" not in shared:  # one random model for both backends
    from ipjax.model.config import IPerceiveConfig
    from ipjax.model.init import create
    from ipjax.model.iperceive import IPerceive
    cfg = IPerceiveConfig.tiny(vlm_head_dim=32)  # the tiny VLM: 2 KV heads of 32
    shared["model"] = create(lambda rngs: IPerceive(cfg, rngs=rngs)), cfg
  model, cfg = shared["model"]
  settings = InferenceSettings(image_width=112, vlm_max_tokens=16, vlm_min_tokens=4)
  return Predictor(model, cfg, settings, load_vlm(vlm_dir, cfg, settings, backend=backend)), "random tiny model"


def use_cache(folder: str) -> None:
  """The persistent compile cache at `folder` (before anything compiles), every program written to it."""
  import jax

  from ipjax import compile_cache
  compile_cache.enable(folder)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def first_call(a) -> int:
  """--first-call: in this fresh process, one predict with the cache at --cache; prints a JSON line."""
  use_cache(a.cache)
  from ipjax import compile_cache
  if a.threads and a.backends != "flax":
    import torch
    torch.set_num_threads(a.threads)
  predictor, _ = build(a, a.vlm, a.backends, {})
  t0 = time.perf_counter()
  predictor.predict([request(int(a.frames), size(a.image))])
  hits, misses = compile_cache.lookups()
  print(json.dumps({"compile_s": predictor.last_compile_s, "first_call_s": time.perf_counter() - t0,
                    "cache_hits": hits, "cache_misses": misses}))
  return 0


def fresh_processes(a, vlm_dir: str, backend: str, frames: int, folder: str) -> list[dict]:
  """A cold then a warm fresh process (`first_call`) sharing the cache `folder`."""
  args = ["--first-call", "--cache", folder, "--vlm", vlm_dir, "--backends", backend, "--frames", str(frames),
          "--image", a.image, "--threads", str(a.threads)] + (["--checkpoint", a.checkpoint] if a.checkpoint else [])
  rows = []
  for cache in ("cold", "warm"):
    t0 = time.perf_counter()
    r = run_worker("benchmarks.bench_predict", args, env={"PYTHONPATH": ROOT})
    rows.append({"backend": backend, "frames": frames, "input": a.image, "cache": cache,
                 "compile_s": round(r["compile_s"], 2), "first_call_s": round(r["first_call_s"], 2),
                 "process_s": round(time.perf_counter() - t0, 1),
                 "loaded": r["cache_hits"] > 0 and r["cache_misses"] == 0})
  return rows


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--checkpoint", default=None)
  p.add_argument("--vlm", default=None, help="HF Qwen3-VL folder (both backends) or a converted one (flax)")
  p.add_argument("--frames", default="1,2,3", help="numbers of observed frames (start + context)")
  p.add_argument("--image", default="128x96", help="input image size WxH")
  p.add_argument("--nearby", default="136x102", help="another input size WxH for the second-size call")
  p.add_argument("--backends", default="torch,flax", help="VLM backends to time, comma-separated")
  p.add_argument("--reps", type=int, default=5)
  p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the VLM (0: torch's default)")
  p.add_argument("--out", default=None, help="results file name, written into benchmarks/results/ (default predict.json)")
  p.add_argument("--first-call", action="store_true", help=argparse.SUPPRESS)  # the fresh-process worker
  p.add_argument("--cache", default=None, help=argparse.SUPPRESS)
  a = p.parse_args(argv)
  if a.first_call:
    return first_call(a)
  from ipjax.inference import request_sample, vlm_backend
  backends = [b for b in a.backends.split(",") if b]
  if any(b not in BACKENDS for b in backends):
    p.error(f"--backends {a.backends}: use {', '.join(BACKENDS)}")
  w, h = size(a.image)
  rows, fresh, loads = [], [], [cpu_load()]
  with tempfile.TemporaryDirectory() as tmp:
    use_cache(os.path.join(tmp, "cache"))  # this process's own, empty: its compile times are real compiles
    peaks = {"jax": matmul_gflops("jax")}
    vlm_dir = a.vlm
    if vlm_dir is None:
      from ipjax.vlm.tiny import write_tiny
      vlm_dir = write_tiny(os.path.join(tmp, "tiny_vlm"), seed=0)
    if vlm_backend(vlm_dir) == "flax" and "torch" in backends:  # a converted folder: flax only
      print(f"{vlm_dir} is a converted VLM: timing the flax backend only", file=sys.stderr)
      backends = ["flax"]
    if "torch" in backends:
      import torch
      peaks["torch"] = matmul_gflops("torch")  # all cores, as the guard's reference
      if a.threads:
        torch.set_num_threads(a.threads)
    frames = [int(v) for v in a.frames.split(",")]
    shared, load_s, what = {}, {}, ""
    for backend in backends:
      t0 = time.perf_counter()
      predictor, what = build(a, vlm_dir, backend, shared)
      load_s[backend] = round(time.perf_counter() - t0, 1)
      for n in frames:
        req = request(n, (w, h))
        sample = request_sample(req)
        predictor.predict([req])  # compiles this shape
        compile_s = predictor.last_compile_s
        kvs, _ = predictor.vlm_kv([sample])
        batch = predictor.batch([sample], kvs)
        vlm = time_runs(lambda: predictor.vlm_kv([sample]), a.reps)
        prog = time_runs(lambda: predictor.forward(batch), a.reps)
        total = time_runs(lambda: predictor.predict([req]), a.reps)
        t0 = time.perf_counter()
        [near] = predictor.predict([request(n, size(a.nearby), seed=1)])  # another size, once
        nearby_ms = 1e3 * (time.perf_counter() - t0)
        model_hw = batch["images"].shape[2:4]
        rows.append({"frames": n, "backend": backend, "input": f"{w}x{h}",
                     "model_input": f"{model_hw[1]}x{model_hw[0]}", "vlm_ms": round(1e3 * vlm["median_s"], 1),
                     "program_ms": round(1e3 * prog["median_s"], 1), "predict_ms": round(1e3 * total["median_s"], 1),
                     "predict_min_ms": round(1e3 * total["min_s"], 1), "compile_s": round(compile_s, 1),
                     "nearby": a.nearby, "nearby_model_input": f"{near.model_hw[1]}x{near.model_hw[0]}",
                     "nearby_compile_s": round(near.timings["compile"], 2), "nearby_ms": round(nearby_ms, 1)})
      fresh += fresh_processes(a, vlm_dir, backend, frames[0], os.path.join(tmp, f"fresh_{backend}"))
      loads.append(cpu_load())
  guard = noise_guard(peaks)
  for r in rows:  # flax / torch of the whole call, on the same frames
    ref = next((q for q in rows if q["frames"] == r["frames"] and q["backend"] == "torch"), None)
    r["vs_torch"] = round(r["predict_ms"] / ref["predict_ms"], 2) if ref else ""
  print(f"predict latency ({what}, torch threads {a.threads or 'default'}, XLA all cores, median of {a.reps}):")
  print(table(rows, ["frames", "backend", "input", "model_input", "vlm_ms", "program_ms", "predict_ms",
                     "predict_min_ms", "vs_torch", "compile_s", "nearby", "nearby_compile_s", "nearby_ms"]))
  print("\nfirst predict call of a fresh process, empty (cold) then filled (warm) compile cache:")
  print(table(fresh, ["backend", "frames", "input", "cache", "loaded", "compile_s", "first_call_s", "process_s"]))
  print(guard_line(guard))
  path = write_json(os.path.basename(a.out) if a.out else "predict.json",
                    {"what": what, "load_s": load_s, "threads": a.threads, "rows": rows, "fresh_process": fresh,
                     "noise_guard": guard, "cpu_samples": loads, "machine": machine()})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
