"""Qwen3-VL in JAX: forward time against transformers (CPU, small config), and the memory of LoRA
post-training of the real 4B architecture under fsdp=8 from XLA's memory analysis.

    python -m benchmarks.bench_vlm                          # both parts
    python -m benchmarks.bench_vlm --part forward --reps 5  # Flax vs transformers, 2 x 512^2 + instruction
    python -m benchmarks.bench_vlm --part memory            # 4B + LoRA, fsdp=8, compile only

forward: one random "small" Qwen3-VL (36 decoder layers, hidden 256, 8 / 4 heads; ViT depth 6,
hidden 64) is written once as an HF folder; transformers (the precompute job's hook path, stopping
after layer 35's V projection) and the jitted Flax model (stopping at the same point) each run in
their own process on the same processor outputs, alternating (torch, flax, torch, flax), each with
`--threads` CPU threads (default 1: on a CPU shared with other jobs more threads oversubscribe it and
time mostly the contention); the number to read is the ratio flax / torch measured in this run.
Writes benchmarks/results/vlm_forward.json.

memory: a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=8 builds the 4B model
abstractly (`nnx.eval_shape`, nothing allocated) with LoRA on q/k/v/o, shards every large parameter
over an 8-way 'fsdp' axis (ipjax.sharding), and compiles one training step: forward to the fused
layers' KV, a stand-in loss on them, gradients for the adapters only, and an Adam update through
`ipjax.optim.make_optimizer` (base weights frozen). Batch: 8 samples (one per device) of 2 x 512^2
frames plus an instruction (578 tokens). XLA's per-device memory analysis (arguments, outputs,
temporaries) is reported for float32 and bfloat16 frozen base weights, with and without
rematerialisation. Writes benchmarks/results/vlm_lora_memory_fsdp8.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import (guard_line, machine, matmul_gflops, noise_guard, peak_rss_gib, run_worker, table,
                               time_runs, write_json)

INSTRUCTION = '{"instruction": "walk to the left of the red chair and face the window", "point": [412, 230]}'


# The tiny config (ipjax.vlm.tiny.tiny_config) widened: 36 layers, hidden 256, 8 / 4 heads of 32; ViT depth 6,
# hidden 64.
SMALL_TEXT = dict(hidden_size=256, intermediate_size=768, num_attention_heads=8, num_key_value_heads=4)
SMALL_VISION = dict(depth=6, hidden_size=64, intermediate_size=128, num_heads=2, out_hidden_size=256,
                    deepstack_visual_indexes=[1, 3, 5])


# ----------------------------------------------------------------------------- forward workers

def write_small(folder: str, seed: int = 0) -> None:
  """The small random Qwen3-VL with its tokenizer and image processor, as an HF folder."""
  from ipjax.vlm import tiny
  tiny.write_tiny(folder, seed=seed, text_overrides=SMALL_TEXT, vision_overrides=SMALL_VISION)


def inputs_npz(folder: str, path: str) -> None:
  from ipjax.vlm import hf_kv
  vlm = hf_kv.load_processor(folder)
  rng = np.random.default_rng(0)
  frames = [rng.integers(0, 255, (512, 512, 3), np.uint8) for _ in range(2)]
  out = vlm(text=[hf_kv.build_prompt(vlm, 2, INSTRUCTION)], images=frames, return_tensors="np",
            size=hf_kv.policy_for(vlm).processor_size(), input_data_format="channels_last")
  np.savez(path, **{k: np.asarray(v) for k, v in out.items()})


def worker_torch(folder: str, npz: str, reps: int, threads: int) -> dict:
  import torch
  from ipjax.vlm import hf_kv
  torch.set_num_threads(threads)
  vlm = hf_kv.load_vlm(folder, dtype="fp32")
  inputs = {k: torch.from_numpy(v) for k, v in np.load(npz).items()}
  layers = (8, 15, 23, 35)

  @torch.inference_mode()
  def run():
    with hf_kv.KVCapture(vlm.model, layers, stop_early=True) as cap:
      vlm.model(**inputs, use_cache=False)
    return cap.keys[35]

  stats = time_runs(run, reps, warmup=1)
  params = sum(p.numel() for p in vlm.model.parameters())
  return dict(stats, impl="transformers", threads=torch.get_num_threads(), params=params,
              peak_rss_gib=peak_rss_gib(), seq=int(inputs["input_ids"].shape[1]))


def worker_jax(folder: str, npz: str, reps: int, threads: int) -> dict:
  import jax
  from ipjax.vlm import hf_checkpoint as wq
  from ipjax.model.init import from_params
  from ipjax.vlm import qwen3vl as q, qwen3vl_inputs as qi
  params, _, cfg = wq.import_hf(folder)
  model = from_params(lambda r: q.Qwen3VL(cfg, rngs=r), params)
  batch = qi.prepare_batch(dict(np.load(npz)), cfg)
  batch = jax.device_put(batch)
  fwd = jax.jit(lambda m, b: m(b))
  t0 = time.perf_counter()
  compiled = fwd.lower(model, batch).compile()
  compile_s = time.perf_counter() - t0
  stats = time_runs(lambda: jax.block_until_ready(compiled(model, batch)), reps, warmup=1)
  return dict(stats, impl="flax", threads=threads, compile_s=compile_s,
              params=int(sum(v.size for v in params.values())), peak_rss_gib=peak_rss_gib(),
              seq=int(batch["input_ids"].shape[1]))


def jax_thread_env(threads: int) -> dict:
  """XLA:CPU with `threads` intra-op threads (1: no Eigen pool), to match torch.set_num_threads."""
  if threads == 1:
    return {"XLA_FLAGS": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"}
  return {"XLA_FLAGS": f"intra_op_parallelism_threads={threads}"}


def bench_forward(reps: int, threads: int, rounds: int, guard: dict) -> dict:
  """`rounds` alternations torch, flax, torch, flax, ... (each a fresh process), so slow drifts in the
  machine's load hit both sides; per implementation the median over all its timed runs."""
  runs = {"torch": [], "jax": []}
  with tempfile.TemporaryDirectory() as tmp:
    folder, npz = os.path.join(tmp, "small"), os.path.join(tmp, "inputs.npz")
    write_small(folder)
    inputs_npz(folder, npz)
    for _ in range(rounds):
      for impl in ("torch", "jax"):
        env = jax_thread_env(threads) if impl == "jax" else {}
        args = ["--worker", impl, folder, npz, str(reps), str(threads)]
        runs[impl].append(run_worker("benchmarks.bench_vlm", args, env=env))
  rows = []
  for impl, results in runs.items():
    times = [t for r in results for t in r["runs"]]
    row = dict(results[0], runs=times, median_s=statistics.median(times), min_s=min(times))
    row["median_ms"], row["min_ms"] = round(1000 * row["median_s"], 1), round(1000 * row["min_s"], 1)
    row["rss_gib"] = round(max(r["peak_rss_gib"] for r in results), 2)
    rows.append(row)
  torch_row, jax_row = rows
  ratio = jax_row["median_s"] / torch_row["median_s"]
  print(table(rows, ["impl", "threads", "params", "seq", "median_ms", "min_ms", "rss_gib"]))
  print(f"flax / transformers median forward time: {ratio:.2f} (flax compile {jax_row['compile_s']:.1f} s)")
  print(guard_line(guard))
  payload = dict(rows=rows, ratio_flax_over_torch=ratio, ratio_of_min=jax_row["min_s"] / torch_row["min_s"],
                 machine=machine(), reps=reps, rounds=rounds, threads=threads, noise_guard=guard,
                 case="2 x 512x512 frames + instruction, KV at layers 8,15,23,35, fp32, batch 1")
  print("wrote", write_json("vlm_forward.json", payload))
  return payload


# ----------------------------------------------------------------------------- memory (8 fake devices)

def synthetic_batch(cfg, batch_size: int, frames: int = 2, grid: int | tuple[int, int] = 16,
                    text: int = 48) -> dict:
  """prepare_batch() output for `batch_size` samples of `frames` frames of grid (h, w) tokens each (an int:
  square; (h*32) x (w*32) px) + `text` instruction tokens, in the chat layout: 3 turn tokens, per frame
  vision start, image tokens, vision end, the instruction, 2 closing tokens. Ids outside the special tokens
  are taken modulo the vocabulary, so the tiny VLM's small vocabulary works too."""
  from ipjax.vlm import qwen3vl_inputs as qi
  gh, gw = (grid, grid) if isinstance(grid, int) else grid
  vocab = cfg.text.vocab_size
  rows = []
  for _ in range(batch_size):
    ids = [151644 % vocab, 872 % vocab, 198]
    for _ in range(frames):
      ids += [cfg.vision_start_token_id] + [cfg.image_token_id] * (gh * gw) + [cfg.vision_end_token_id]
    ids += [(1000 + i) % vocab for i in range(text)] + [151645 % vocab, 198]
    rows.append(ids)
  ids = np.asarray(rows, np.int64)
  grid_thw = np.asarray([[1, 2 * gh, 2 * gw]] * (batch_size * frames))
  pixel = np.zeros((int(grid_thw.prod(-1).sum()), cfg.vision.patch_dim), np.float32)
  return qi.prepare_batch(dict(input_ids=ids, attention_mask=np.ones_like(ids), pixel_values=pixel,
                               image_grid_thw=grid_thw), cfg)


def worker_memory(remat: str, frozen_dtype: str, rank: int) -> dict:
  import jax
  import jax.numpy as jnp
  import optax
  from flax import nnx
  from jax.sharding import NamedSharding, PartitionSpec as P

  from ipjax import optim, sharding
  from ipjax.model.init import abstract
  from ipjax.vlm import qwen3vl as q, tiny
  from ipjax.vlm.lora import LoRAConfig

  n_dev = len(jax.devices())
  cfg = q.Qwen3VLConfig.from_hf(tiny.qwen3vl_4b_config().to_dict())
  lora = LoRAConfig(rank=rank, alpha=2.0 * rank)
  rules = ((r"\.lora_[ab]$", "lora"), (r".*", optim.FROZEN))
  model = abstract(lambda r: q.Qwen3VL(cfg, dtype=jnp.bfloat16, remat=remat, lora=lora, rngs=r))
  graphdef, train, frozen = nnx.split(model, optim.trainable_filter(rules), ...)
  if frozen_dtype == "bfloat16":
    frozen = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, jnp.bfloat16), frozen)
  mesh = sharding.make_mesh(fsdp=n_dev)
  stacked = ("visual.blocks", "language_model.layers")

  def with_sharding(tree):
    shardings = sharding.fsdp_shardings(tree, mesh, stacked_paths=stacked)
    return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh), tree, shardings)

  train, frozen = with_sharding(train), with_sharding(frozen)
  tx = optim.make_optimizer(rules, {"lora": optax.adamw(1e-4)})
  opt_state = jax.eval_shape(tx.init, train)
  opt_state = with_sharding(opt_state)

  batch = synthetic_batch(cfg, n_dev)
  # Batch-major arrays split over the devices; M-RoPE positions are [3, B, S]; token_index is global.
  spec = {"position_ids": P(None, "fsdp"), "token_index": P()}
  batch_sharding = {k: NamedSharding(mesh, spec.get(k, P("fsdp"))) for k in batch}
  abs_batch = {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=batch_sharding[k])
               for k, v in batch.items()}

  def step(train, opt_state, frozen, batch):
    def loss_fn(t):
      m = nnx.merge(graphdef, t, frozen)
      out = m(batch)
      k, v = out["k"].astype(jnp.float32), out["v"].astype(jnp.float32)
      return jnp.mean(jnp.square(k)) + jnp.mean(jnp.square(v))

    loss, grads = jax.value_and_grad(loss_fn)(train)
    updates, opt_state = tx.update(grads, opt_state, train)
    return optax.apply_updates(train, updates), opt_state, loss

  shard_of = lambda tree: jax.tree.map(lambda s: s.sharding, tree)
  jitted = jax.jit(step,
                   in_shardings=(shard_of(train), shard_of(opt_state), shard_of(frozen), batch_sharding),
                   out_shardings=(shard_of(train), shard_of(opt_state), NamedSharding(mesh, P())),
                   donate_argnums=(0, 1))
  t0 = time.perf_counter()
  with jax.set_mesh(mesh):
    lowered = jitted.lower(train, opt_state, frozen, abs_batch)
  lower_s = time.perf_counter() - t0
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t0 - lower_s
  mem = compiled.memory_analysis()
  size = lambda tree: int(sum(np.prod(s.shape) * np.dtype(s.dtype).itemsize for s in jax.tree.leaves(tree)))
  gib = lambda b: round(b / 2 ** 30, 3)
  arg, out, alias, temp = (int(mem.argument_size_in_bytes), int(mem.output_size_in_bytes),
                           int(mem.alias_size_in_bytes), int(mem.temp_size_in_bytes))
  return dict(devices=n_dev, remat=remat, frozen_dtype=frozen_dtype, lora_rank=rank, batch=n_dev,
              seq=int(batch["input_ids"].shape[1]),
              trainable_params=int(sum(np.prod(s.shape) for s in jax.tree.leaves(train))),
              frozen_params=int(sum(np.prod(s.shape) for s in jax.tree.leaves(frozen))),
              frozen_total_gib=gib(size(frozen)), opt_state_total_gib=gib(size(opt_state)),
              argument_gib=gib(arg), output_gib=gib(out), alias_gib=gib(alias), temp_gib=gib(temp),
              peak_per_device_gib=gib(arg + out - alias + temp), lower_s=round(lower_s, 1),
              compile_s=round(compile_s, 1), host_rss_gib=round(peak_rss_gib(), 2))


def bench_memory(variants: list[tuple[str, str]], rank: int, guard: dict) -> dict:
  env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=8", "JAX_PLATFORMS": "cpu"}
  rows = []
  for remat, dtype in variants:
    print(f"compiling 4B + LoRA step: remat={remat}, frozen {dtype} ...", flush=True)
    rows.append(run_worker("benchmarks.bench_vlm", ["--worker", "memory", remat, dtype, str(rank)], env=env))
  print(table(rows, ["remat", "frozen_dtype", "lora_rank", "batch", "seq", "argument_gib", "temp_gib",
                     "output_gib", "alias_gib", "peak_per_device_gib", "compile_s"]))
  print(guard_line(guard))
  payload = dict(rows=rows, machine=machine(), noise_guard=guard,
                 note="per-device bytes from compiled.memory_analysis() on 8 fake CPU devices; fsdp=8, "
                      "compute bf16")
  print("wrote", write_json("vlm_lora_memory_fsdp8.json", payload))
  return payload


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_vlm", description=__doc__.split("\n\n")[0])
  ap.add_argument("--part", choices=["forward", "memory", "all"], default="all")
  ap.add_argument("--reps", type=int, default=5, help="forward: timed runs per process")
  ap.add_argument("--rounds", type=int, default=2, help="forward: alternating torch/flax process pairs")
  ap.add_argument("--threads", type=int, default=1, help="forward: CPU threads for each framework")
  ap.add_argument("--rank", type=int, default=16, help="LoRA rank for the memory part")
  ap.add_argument("--variants", default="none:float32,full:float32,full:bfloat16",
                  help="memory part: comma-separated remat:frozen_dtype")
  ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
  args = ap.parse_args(argv)
  if args.worker:
    kind, rest = args.worker[0], args.worker[1:]
    if kind == "torch":
      res = worker_torch(rest[0], rest[1], int(rest[2]), int(rest[3]))
    elif kind == "jax":
      res = worker_jax(rest[0], rest[1], int(rest[2]), int(rest[3]))
    else:
      res = worker_memory(rest[0], rest[1], int(rest[2]))
    print(json.dumps(res))
    return 0
  # The noise guard on all cores (what the machine reaches alone is its reference), in this driver process;
  # torch's only where torch is timed (the forward part).
  forward = args.part in ("forward", "all")
  guard = noise_guard({"jax": matmul_gflops("jax"), **({"torch": matmul_gflops("torch")} if forward else {})})
  if forward:
    bench_forward(args.reps, args.threads, args.rounds, guard)
  if args.part in ("memory", "all"):
    bench_memory([tuple(v.split(":")) for v in args.variants.split(",")], args.rank, guard)
  return 0


if __name__ == "__main__":
  sys.exit(main())
