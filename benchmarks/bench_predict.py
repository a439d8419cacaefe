"""Latency of one prediction (`ipjax.inference.Predictor.predict`), split into its VLM and geometric parts.

  python benchmarks/bench_predict.py [--checkpoint runs/tiny/model --vlm data/tiny_vlm] [--reps 5]
      [--frames 1,2,3] [--image 128x96] [--threads 1] [--out benchmarks/results/predict.json]

Without --checkpoint a random model of the tiny training size (`IPerceiveConfig.tiny`, KV shaped for
the tiny VLM) is created, with the tiny trainer's preprocessing (112 px wide, 4-16 VLM tokens per
frame); without --vlm the tiny random Qwen3-VL is written to a temporary folder. For each number of
observed frames: the VLM part (processor + hooked forward to the last fused layer, `Predictor.vlm_kv`),
the geometric part (the compiled forward alone, `Predictor.forward`), compilation (once per input
shape, excluded from both), and the whole `predict` call (median of --reps after one warm-up).
Timings on a shared machine are noisy; compare the parts within one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import numpy as np  # noqa: E402

from benchmarks.common import machine, table, time_runs, write_json  # noqa: E402


def build(args, tmp: str):
  import torch

  from ipjax.inference import InferenceSettings, Predictor, load_vlm
  if args.threads:
    torch.set_num_threads(args.threads)
  vlm_dir = args.vlm
  if vlm_dir is None:
    from ipjax.vlm.tiny import write_tiny
    vlm_dir = write_tiny(os.path.join(tmp, "tiny_vlm"), seed=0)
  if args.checkpoint:
    return Predictor.from_checkpoint(args.checkpoint, vlm_path=vlm_dir), "checkpoint " + args.checkpoint
  from ipjax.model.config import IPerceiveConfig
  from ipjax.model.init import create
  from ipjax.model.iperceive import IPerceive
  cfg = IPerceiveConfig.tiny(vlm_head_dim=32)  # the tiny VLM: 2 KV heads of 32
  model = create(lambda rngs: IPerceive(cfg, rngs=rngs))
  settings = InferenceSettings(image_width=112, vlm_max_tokens=16, vlm_min_tokens=4)
  return Predictor(model, cfg, settings, load_vlm(vlm_dir, cfg, settings)), "random tiny model"


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--checkpoint", default=None)
  p.add_argument("--vlm", default=None)
  p.add_argument("--frames", default="1,2,3", help="numbers of observed frames (start + context)")
  p.add_argument("--image", default="128x96", help="input image size WxH")
  p.add_argument("--reps", type=int, default=5)
  p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the VLM (0: torch's default)")
  p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/predict.json)")
  a = p.parse_args(argv)
  from ipjax.inference import Request, request_sample
  w, h = (int(v) for v in a.image.lower().split("x"))
  rng = np.random.default_rng(0)
  rows = []
  with tempfile.TemporaryDirectory() as tmp:
    t0 = time.perf_counter()
    predictor, what = build(a, tmp)
    load_s = time.perf_counter() - t0
    for n in (int(v) for v in a.frames.split(",")):
      images = [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]
      req = Request(images=images, instruction="look at the red chair from its left side",
                    point=(w / 3, h / 2))
      sample = request_sample(req)
      predictor.predict([req])  # compiles this shape
      compile_s = predictor.last_compile_s
      kvs, _ = predictor.vlm_kv([sample])
      batch = predictor.batch([sample], kvs)
      vlm = time_runs(lambda: predictor.vlm_kv([sample]), a.reps)
      geo = time_runs(lambda: predictor.forward(batch), a.reps)
      total = time_runs(lambda: predictor.predict([req]), a.reps)
      model_hw = batch["images"].shape[2:4]
      rows.append({"frames": n, "input": f"{w}x{h}", "model_input": f"{model_hw[1]}x{model_hw[0]}",
                   "vlm_ms": round(1e3 * vlm["median_s"], 1), "geometric_ms": round(1e3 * geo["median_s"], 1),
                   "predict_ms": round(1e3 * total["median_s"], 1),
                   "vlm_share": round(vlm["median_s"] / max(total["median_s"], 1e-12), 3),
                   "compile_s": round(compile_s, 1)})
  print(f"predict latency ({what}, torch threads {a.threads or 'default'}, median of {a.reps}):")
  print(table(rows, ["frames", "input", "model_input", "vlm_ms", "geometric_ms", "predict_ms", "vlm_share",
                     "compile_s"]))
  path = write_json(os.path.basename(a.out) if a.out else "predict.json",
                    {"what": what, "load_s": round(load_s, 1), "threads": a.threads, "rows": rows,
                     "machine": machine()})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
