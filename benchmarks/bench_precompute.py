"""Throughput of the offline Qwen3-VL KV precompute, and the forward time of the real 4B architecture.

  python benchmarks/bench_precompute.py [--samples 24] [--frames 3] [--batch-sizes 1,4,8] [--threads 1]
      [--real-4b] [--out benchmarks/results/precompute.json]

Part 1 (always): the tiny random Qwen3-VL (36 layers) on this CPU. The whole job (`ipjax.precompute.run`:
decode, forward, slicing, bf16 shards, read-back verification) over a synthetic data directory of
`--samples` samples with `--frames` observed frames of 392 x 518 px (the default image policy gives
12 x 16 = 192 VLM tokens per frame) at each batch size; samples/s excludes loading the model. Also the
bare forward (hooks, early stop) per sample.

Part 2 (`--real-4b`): the Qwen3-VL-4B architecture (config in ipjax.vlm.tiny.qwen3vl_4b_config) with
random bf16 weights, built without any download, one sample of `--frames` frames + an instruction,
forward up to layer 35's V projection. Needs ~9 GB of RAM; it is skipped when less than 14 GiB is
available. Prints a table and writes JSON, with the noise guard (benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks.common import guard_line, matmul_gflops, noise_guard, peak_rss_gib  # noqa: E402
from ipjax import precompute  # noqa: E402
from ipjax.data import records  # noqa: E402
from ipjax.data.schema import Sample  # noqa: E402
from ipjax.vlm import hf_kv, tiny  # noqa: E402

LAYERS = (8, 15, 23, 35)
INSTRUCTION = "look at the wooden chair next to the window from its left side"


def make_samples(n: int, frames: int, h: int, w: int, seed: int = 0) -> list[Sample]:
  rng = np.random.default_rng(seed)
  out = []
  for i in range(n):
    f = frames + 1  # observed frames + the target
    c2w = np.tile(np.eye(4), (f, 1, 1))
    c2w[:, 0, 3] = np.arange(f) * 0.3
    k = np.array([[400.0, 0, w / 2], [0, 400.0, h / 2], [0, 0, 1]])
    images = rng.integers(0, 256, (f, h, w, 3), np.uint8)
    out.append(Sample(sample_id=f"b{i:04d}", scene_id="bench", images=images,
                      cam_to_world=c2w, intrinsics=np.tile(k, (f, 1, 1)),
                      instruction={"text": f"{INSTRUCTION} ({i})", "point": [100.0 + i, 200.0]}))
  return out


def mem_available_gib() -> float:
  with open("/proc/meminfo") as f:
    for line in f:
      if line.startswith("MemAvailable:"):
        return int(line.split()[1]) / 2 ** 20
  return float("nan")


def bench_tiny(args, tmp: str) -> dict:
  vlm_dir = tiny.write_tiny(os.path.join(tmp, "tiny"))
  data = os.path.join(tmp, "data")
  with records.ShardWriter(data, "train", "s0") as w:
    for s in make_samples(args.samples, args.frames, 392, 518):
      w.write(s)
  records.write_manifest(data, "bench", "1")
  rows = []
  for bs in [int(b) for b in args.batch_sizes.split(",")]:
    out = os.path.join(tmp, f"kv-bs{bs}")
    ns = precompute.build_parser().parse_args(
      ["--vlm", vlm_dir, "--data", data, "--out", out, "--batch-size", str(bs),
       "--threads", str(args.threads), "--quiet", "--dtype", "fp32"])
    s = precompute.run(ns, log=lambda *_: None)
    rows.append({"batch_size": bs, "samples": s.written, "seconds": s.seconds,
                 "samples_per_s": s.samples_per_s, "mb_per_sample": s.mb_per_sample,
                 "disk_mb": s.disk_bytes / 1e6})
  # The bare forward, one sample at a time (median of 5 after a warm-up).
  vlm = hf_kv.load_vlm(vlm_dir, dtype="fp32")
  item = (make_samples(1, args.frames, 392, 518)[0].observed_images(), json.dumps({"text": INSTRUCTION}))
  hf_kv.extract_kv(vlm, [item], LAYERS)
  times = []
  for _ in range(5):
    t = time.perf_counter()
    hf_kv.extract_kv(vlm, [item], LAYERS)
    times.append(time.perf_counter() - t)
  return {"job": rows, "forward_s": statistics.median(times),
          "params": sum(p.numel() for p in vlm.model.parameters())}


def bench_4b(args) -> dict:
  avail = mem_available_gib()
  if avail < 14:
    return {"skipped": f"only {avail:.1f} GiB of RAM available (need ~14 GiB for a 9 GB model plus headroom)"}
  started = time.strftime("%Y-%m-%d %H:%M:%S")
  t = time.perf_counter()
  full = tiny.random_model(tiny.qwen3vl_4b_config(), seed=0, dtype=torch.bfloat16)
  init_s = time.perf_counter() - t
  model = full.model
  params = sum(p.numel() for p in full.parameters())
  # Inputs from the tiny processor (same image processor settings and prompt), with its special-token ids
  # mapped to the real tokenizer's (tiny 256.. -> Qwen 151643..); byte ids are valid ids of the real vocab.
  with tempfile.TemporaryDirectory() as d:
    tok = tiny.byte_level_tokenizer()
    tok.save_pretrained(d)
    tiny.image_processor().save_pretrained(d)
    with open(os.path.join(d, "config.json"), "w") as f:
      f.write("{}")
    proc = hf_kv.load_processor(d)
  policy = hf_kv.policy_for(proc)
  vlm = hf_kv.VLM(model=model, processor=proc, policy=policy, ids=hf_kv.special_ids(proc),
                  device=torch.device("cpu"), dtype=torch.bfloat16)
  item = (make_samples(1, args.frames, 392, 518)[0].observed_images(), json.dumps({"text": INSTRUCTION}))
  inputs = hf_kv.prepare_inputs(vlm, [item])
  ids = inputs["input_ids"]
  inputs["input_ids"] = torch.where(ids >= 256, ids - 256 + 151643, ids)
  seq = int(ids.shape[1])
  times = []
  with torch.inference_mode():
    for _ in range(1 + args.repeats):
      t = time.perf_counter()
      with hf_kv.KVCapture(model, LAYERS, stop_early=True) as cap:
        model(**inputs, use_cache=False)
      times.append(time.perf_counter() - t)
      assert cap.keys[35].shape == (1, seq, 8, 128) and cap.keys[35].dtype == torch.bfloat16
      t = time.perf_counter()
      model.get_image_features(inputs["pixel_values"], inputs["image_grid_thw"])
      vision_s = time.perf_counter() - t
  return {"started": started, "mem_available_gib_before": round(avail, 1), "params": params, "init_s": init_s,
          "seq_len": seq, "first_forward_s": times[0], "forward_s": statistics.median(times[1:]),
          "forward_runs_s": times[1:], "vision_s": vision_s, "peak_rss_gib": peak_rss_gib()}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--samples", type=int, default=24)
  ap.add_argument("--frames", type=int, default=3, help="observed frames per sample")
  ap.add_argument("--batch-sizes", default="1,4,8")
  ap.add_argument("--threads", type=int, default=1)
  ap.add_argument("--real-4b", action="store_true")
  ap.add_argument("--repeats", type=int, default=2, help="timed 4B forwards after the first")
  ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "precompute.json"))
  args = ap.parse_args(argv)
  # On all cores (the machine's best alone is the reference), before torch is held to --threads.
  guard = noise_guard({"jax": matmul_gflops("jax"), "torch": matmul_gflops("torch")})
  torch.set_num_threads(args.threads)
  from transformers.utils import logging as hf_logging
  hf_logging.disable_progress_bar()
  hf_logging.set_verbosity_error()
  result = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "threads": args.threads, "torch": torch.__version__,
            "frames_per_sample": args.frames, "frame_hw": [392, 518], "vlm_tokens_per_frame": 192,
            "layers": list(LAYERS), "noise_guard": guard}
  with tempfile.TemporaryDirectory() as tmp:
    result["tiny"] = bench_tiny(args, tmp)
  print(f"\ntiny Qwen3-VL ({result['tiny']['params'] / 1e6:.2f} M params, fp32), {args.frames} frames of "
        f"392x518 per sample, {args.threads} thread(s)")
  print(f"{'batch':>5} {'samples':>7} {'samples/s':>10} {'vs bs=1':>8} {'MB/sample':>10}")
  base = result["tiny"]["job"][0]["samples_per_s"]
  for r in result["tiny"]["job"]:
    print(f"{r['batch_size']:>5} {r['samples']:>7} {r['samples_per_s']:>10.2f} "
          f"{r['samples_per_s'] / base:>8.2f} {r['mb_per_sample']:>10.3f}")
  print(f"bare forward, one sample: {result['tiny']['forward_s'] * 1e3:.0f} ms")
  if args.real_4b:
    result["qwen3vl_4b"] = r4 = bench_4b(args)
    if "skipped" in r4:
      print(f"\nQwen3-VL-4B: skipped ({r4['skipped']})")
    else:
      print(f"\nQwen3-VL-4B architecture, random bf16 weights ({r4['params'] / 1e9:.2f} B params), CPU, "
            f"{args.threads} thread(s), started {r4['started']} with {r4['mem_available_gib_before']} GiB "
            "free")
      print(f"  sequence {r4['seq_len']} tokens; init {r4['init_s']:.0f} s; first forward "
            f"{r4['first_forward_s']:.1f} s; forward (median of {args.repeats}) {r4['forward_s']:.1f} s, "
            f"of which vision ~{r4['vision_s']:.1f} s; peak RSS {r4['peak_rss_gib']:.1f} GiB")
      kv = precompute.storage_per_sample(args.frames, 192, 40)
      print(f"  storage for this sample at the default policy (+40 instruction tokens): "
            f"{kv / 2 ** 20:.2f} MiB")
  print(guard_line(guard))
  os.makedirs(os.path.dirname(args.out), exist_ok=True)
  with open(args.out, "w") as f:
    json.dump(result, f, indent=1)
  print(f"\nwrote {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
