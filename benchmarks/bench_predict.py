"""Latency of one prediction (`ipjax.inference.Predictor.predict`) with each VLM backend, split into its parts.

  python benchmarks/bench_predict.py [--checkpoint runs/tiny/model --vlm data/tiny_vlm] [--reps 5]
      [--frames 1,2,3] [--image 128x96] [--backends torch,flax] [--threads 1]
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
(median of --reps after one warm-up), and flax / torch of the whole call. The f32 matmul peak of JAX and
of torch (2048^3, at the threads used) is measured in the same run and recorded. torch runs --threads
threads; XLA uses every core, for the geometric model in both backends and the Flax VLM. The machine's
load average and whether a training run is going are recorded too: timings on a shared machine are
noisy, so compare the backends within one run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from benchmarks.common import machine, table, time_runs, write_json  # noqa: E402

BACKENDS = ("torch", "flax")


def torch_matmul_gflops(n: int = 2048, reps: int = 5) -> float:
  import torch
  a = torch.rand(n, n)
  a @ a
  times = []
  for _ in range(reps):
    t0 = time.perf_counter()
    a @ a
    times.append(time.perf_counter() - t0)
  return 2 * n ** 3 / float(np.median(times)) / 1e9


def busy() -> dict:
  """The load average and any training process: whether the CPU was shared while measuring."""
  load = os.getloadavg()
  train = subprocess.run(["pgrep", "-f", "ipjax.train"], capture_output=True, text=True).stdout.split()
  return {"loadavg_1_5_15": [round(v, 2) for v in load], "training_pids": train,
          "busy": bool(train) or load[0] > 1.5}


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


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--checkpoint", default=None)
  p.add_argument("--vlm", default=None, help="HF Qwen3-VL folder (both backends) or a converted one (flax)")
  p.add_argument("--frames", default="1,2,3", help="numbers of observed frames (start + context)")
  p.add_argument("--image", default="128x96", help="input image size WxH")
  p.add_argument("--backends", default="torch,flax", help="VLM backends to time, comma-separated")
  p.add_argument("--reps", type=int, default=5)
  p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the VLM (0: torch's default)")
  p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/predict.json)")
  a = p.parse_args(argv)
  from ipjax import observe
  from ipjax.inference import Request, request_sample, vlm_backend
  backends = [b for b in a.backends.split(",") if b]
  if any(b not in BACKENDS for b in backends):
    p.error(f"--backends {a.backends}: use {', '.join(BACKENDS)}")
  w, h = (int(v) for v in a.image.lower().split("x"))
  rng = np.random.default_rng(0)
  rows, loads = [], [busy()]
  peaks = {"jax_gflops": round(observe.measured_peak_flops() / 1e9, 1)}
  with tempfile.TemporaryDirectory() as tmp:
    vlm_dir = a.vlm
    if vlm_dir is None:
      from ipjax.vlm.tiny import write_tiny
      vlm_dir = write_tiny(os.path.join(tmp, "tiny_vlm"), seed=0)
    if vlm_backend(vlm_dir) == "flax" and "torch" in backends:  # a converted folder: flax only
      print(f"{vlm_dir} is a converted VLM: timing the flax backend only", file=sys.stderr)
      backends = ["flax"]
    if "torch" in backends:
      import torch
      if a.threads:
        torch.set_num_threads(a.threads)
      peaks["torch_gflops"] = round(torch_matmul_gflops(), 1)
    frames = [int(v) for v in a.frames.split(",")]
    images = {n: [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)] for n in frames}
    shared, load_s, what = {}, {}, ""
    for backend in backends:
      t0 = time.perf_counter()
      predictor, what = build(a, vlm_dir, backend, shared)
      load_s[backend] = round(time.perf_counter() - t0, 1)
      for n in frames:
        req = Request(images=images[n], instruction="look at the red chair from its left side",
                      point=(w / 3, h / 2))
        sample = request_sample(req)
        predictor.predict([req])  # compiles this shape
        compile_s = predictor.last_compile_s
        kvs, _ = predictor.vlm_kv([sample])
        batch = predictor.batch([sample], kvs)
        vlm = time_runs(lambda: predictor.vlm_kv([sample]), a.reps)
        prog = time_runs(lambda: predictor.forward(batch), a.reps)
        total = time_runs(lambda: predictor.predict([req]), a.reps)
        model_hw = batch["images"].shape[2:4]
        rows.append({"frames": n, "backend": backend, "input": f"{w}x{h}",
                     "model_input": f"{model_hw[1]}x{model_hw[0]}", "vlm_ms": round(1e3 * vlm["median_s"], 1),
                     "program_ms": round(1e3 * prog["median_s"], 1), "predict_ms": round(1e3 * total["median_s"], 1),
                     "predict_min_ms": round(1e3 * total["min_s"], 1), "compile_s": round(compile_s, 1)})
      loads.append(busy())
  for r in rows:  # flax / torch of the whole call, on the same frames
    ref = next((q for q in rows if q["frames"] == r["frames"] and q["backend"] == "torch"), None)
    r["vs_torch"] = round(r["predict_ms"] / ref["predict_ms"], 2) if ref else ""
  shared_cpu = any(x["busy"] for x in loads)
  print(f"predict latency ({what}, torch threads {a.threads or 'default'}, XLA all cores, median of {a.reps}):")
  print(table(rows, ["frames", "backend", "input", "model_input", "vlm_ms", "program_ms", "predict_ms",
                     "predict_min_ms", "vs_torch", "compile_s"]))
  print(f"matmul peak f32 2048^3, GFLOP/s: jax {peaks['jax_gflops']}"
        + (f", torch {peaks['torch_gflops']} ({a.threads or 'default'} threads)" if "torch_gflops" in peaks else ""))
  if shared_cpu:
    print("note: the CPU was shared while measuring (load average "
          f"{max(x['loadavg_1_5_15'][0] for x in loads)}, training processes "
          f"{sorted({pid for x in loads for pid in x['training_pids']}) or 'none'}): the times are not a result")
  path = write_json(os.path.basename(a.out) if a.out else "predict.json",
                    {"what": what, "load_s": load_s, "threads": a.threads, "rows": rows, "matmul_peak": peaks,
                     "cpu": {"shared": shared_cpu, "samples": loads}, "machine": machine()})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
