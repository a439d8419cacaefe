"""Data throughput: the synthetic generator per core, and the Grain loader against a training step.

  python benchmarks/bench_data.py [--scenes 3] [--batches 30] [--out benchmarks/results/data.json]

Part 1: `ipjax.data.synthetic.generate_scene` in this process with BLAS/OpenMP threads pinned to 1
(one core), at 128x96 and 256x192 px (8 samples per scene, 0-5 context frames): samples/s, and
the time of one full render (RGB, depth, masks) of a frame.

Part 2: a 128x96 synthetic dataset (written to a temporary directory), read by `make_loader` at the
tiny training config (`configs/pretrain.py:tiny`'s data fields: images 112x84, batch 4, 3 observed
slots with extra context frames subsampled, 16 image and 256 text KV tokens; augmentation on, KV of
the tiny model's sizes) with 0 and 2 worker processes, and at full size (518x392, batch 8, KV of
Qwen3-VL-4B's size: 4 layers x 8 heads x 128, 192 image tokens per frame) with 2 workers:
batches/s after the first batch (worker start-up excluded). For the ratio the issue asks for, the
same tiny-config batch goes through a jitted forward+backward of `IPerceive.tiny()` with a plain pose
loss (no optimizer: a lower bound on the training step time). The JSON records the noise guard
(benchmarks/common.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
  os.environ.setdefault(var, "1")

import numpy as np  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json  # noqa: E402
from ipjax.data import records, synthetic  # noqa: E402
from ipjax.data.kv_store import KVWriter, SampleKV  # noqa: E402
from ipjax.data.pipeline import DataConfig, Source, make_loader  # noqa: E402
from ipjax.data.render import render  # noqa: E402


def bench_generator(width: int, scenes: int) -> dict:
  cfg = synthetic.SynthConfig(width=width, height=width * 3 // 4, samples_per_scene=8)
  n, frames = 0, 0
  t0 = time.perf_counter()
  last = None
  for i in range(scenes):
    last = synthetic.generate_scene(0, 100 + i, cfg)
    n += len(last[2])
    frames += sum(s.num_frames for s in last[2])
  dt = time.perf_counter() - t0
  scene, _, samples = last
  s = samples[0]
  t1 = time.perf_counter()
  reps = 5
  for _ in range(reps):
    render(scene, s.cam_to_world[-1], s.intrinsics[-1], s.frame_size)
  render_ms = (time.perf_counter() - t1) / reps * 1e3
  return {"what": f"generator {width}x{width * 3 // 4}", "samples": n, "frames": frames,
          "seconds": round(dt, 2),
          "samples_per_s_per_core": round(n / dt, 2), "render_ms_per_frame": round(render_ms, 1)}


def write_dataset(out: str, scenes: int) -> None:
  rc = synthetic.main(["--out", out, "--scenes", str(scenes), "--samples-per-scene", "8", "--workers", "2",
                       "--val-frac", "0", "--test-frac", "0"])
  if rc:
    raise SystemExit("dataset generation failed")


def write_kv(data_dir: str, kv_dir: str, layers, heads: int, dim: int, grid, text: int) -> None:
  src = records.open_split(data_dir, "train")
  rng = np.random.default_rng(0)
  t = grid[0] * grid[1]
  with KVWriter(kv_dir, "kv-0", image_policy="bench") as w:
    for i in range(len(src)):
      s = src.get(i)
      f = s.num_observed
      w.write(s.sample_id, SampleKV(
          layers=layers, image_k=rng.normal(size=(len(layers), f, t, heads, dim)).astype(np.float32),
          image_v=rng.normal(size=(len(layers), f, t, heads, dim)).astype(np.float32),
          image_grid=np.tile(grid, (f, 1)),
          text_k=rng.normal(size=(len(layers), text, heads, dim)).astype(np.float32),
          text_v=rng.normal(size=(len(layers), text, heads, dim)).astype(np.float32)))


def bench_loader(name: str, cfg: DataConfig, batches: int) -> tuple[dict, dict]:
  with make_loader(cfg, "train", seed=0) as loader:
    t0 = time.perf_counter()
    first = next(loader)
    startup = time.perf_counter() - t0
    t1 = time.perf_counter()
    for _ in range(batches):
      next(loader)
    dt = time.perf_counter() - t1
  mb = sum(v.nbytes for v in first.values()) / 2 ** 20
  return {"what": name, "workers": cfg.num_workers, "batch": cfg.batch_size,
          "image": f"{first['images'].shape[3]}x{first['images'].shape[2]}", "batch_MiB": round(mb, 1),
          "first_batch_s": round(startup, 2), "batches_per_s": round(batches / dt, 2),
          "samples_per_s": round(batches * cfg.batch_size / dt, 1)}, first


def bench_train_step(batch: dict, reps: int = 5) -> dict:
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from ipjax.model.config import IPerceiveConfig
  from ipjax.model.inputs import model_inputs
  from ipjax.model.iperceive import IPerceive

  cfg = IPerceiveConfig.tiny()
  model = IPerceive(cfg, rngs=nnx.Rngs(0))
  images, frame_mask, kv = model_inputs(batch, cfg.geometry.patch_size)  # as the train step reads a batch
  inputs = {"images": images, "frame_mask": frame_mask, "kv": kv, "target": jnp.asarray(batch["pose_enc"][:, -1])}

  def loss_fn(m, x):
    out = m(x["images"], x["frame_mask"], x["kv"])
    return jnp.mean((out["target_pose_enc"] - x["target"]) ** 2)

  step = nnx.jit(nnx.value_and_grad(loss_fn))
  t0 = time.perf_counter()
  jax.block_until_ready(step(model, inputs))
  compile_s = time.perf_counter() - t0
  t1 = time.perf_counter()
  for _ in range(reps):
    jax.block_until_ready(step(model, inputs))
  dt = (time.perf_counter() - t1) / reps
  return {"what": "IPerceive.tiny fwd+bwd", "batch": int(batch["images"].shape[0]),
          "compile_s": round(compile_s, 1),
          "step_s": round(dt, 3), "steps_per_s": round(1 / dt, 2)}


def main() -> None:
  p = argparse.ArgumentParser()
  p.add_argument("--scenes", type=int, default=3, help="scenes per generator measurement")
  p.add_argument("--batches", type=int, default=30)
  p.add_argument("--out", default="data.json")
  a = p.parse_args()
  guard = noise_guard({"jax": matmul_gflops("jax")})
  gen = [bench_generator(128, a.scenes), bench_generator(256, max(1, a.scenes - 1))]
  print(table(gen, ["what", "samples", "frames", "seconds", "samples_per_s_per_core", "render_ms_per_frame"]))
  loaders, train = [], None
  with tempfile.TemporaryDirectory() as tmp:
    data = os.path.join(tmp, "data")
    write_dataset(data, 6)
    tiny_kv, full_kv = os.path.join(tmp, "kv_tiny"), os.path.join(tmp, "kv_full")
    write_kv(data, tiny_kv, (8, 35), 2, 16, (4, 4), 24)
    tiny = DataConfig(sources=(Source(data, kv=tiny_kv),), batch_size=4, image_width=112, max_frames=3,
                      extra_frames="subsample", load_kv=True, kv_layers=(8, 35), max_image_tokens=16,
                      max_text_tokens=256, num_workers=0)
    row, first = bench_loader("tiny config", tiny, a.batches)
    loaders.append(row)
    tiny2 = DataConfig(**{**tiny.__dict__, "num_workers": 2})
    loaders.append(bench_loader("tiny config", tiny2, a.batches)[0])
    write_kv(data, full_kv, (8, 15, 23, 35), 8, 128, (12, 16), 48)
    full = DataConfig(sources=(Source(data, kv=full_kv),), batch_size=8, image_width=518, load_kv=True,
                      max_image_tokens=192, max_text_tokens=64, num_workers=2)
    loaders.append(bench_loader("full size", full, max(4, a.batches // 5))[0])
    print(table(loaders, ["what", "workers", "batch", "image", "batch_MiB", "first_batch_s", "batches_per_s",
                          "samples_per_s"]))
    train = bench_train_step(first)
    print(table([train], ["what", "batch", "compile_s", "step_s", "steps_per_s"]))
  ratio = loaders[1]["batches_per_s"] / train["steps_per_s"]
  print(f"loader (2 workers, tiny config) / tiny fwd+bwd step rate = {ratio:.1f}x")
  print(guard_line(guard))
  path = write_json(a.out, {"machine": machine(), "generator": gen, "loader": loaders, "train_step": train,
                            "loader_over_step": round(ratio, 2), "noise_guard": guard})
  print(f"wrote {path}")


if __name__ == "__main__":
  main()
