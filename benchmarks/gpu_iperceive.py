"""The full-size I-Perceive model on one GPU, in one command of under 5 minutes, one JSON out:

    python -m benchmarks.gpu_iperceive              # one H100 (or any one GPU); random weights, no downloads
    python -m benchmarks.gpu_iperceive --smoke      # the same code path on the CPU, tiny configs (minutes on a
                                                    # shared 2-core CPU, nearly all of it XLA compiling)

Sections, each in its own process (so each one's peak memory is its own, an out-of-memory error or a hang
costs only that section, and GPU memory is free again for the next), each run under what is left of one
time budget (`--budget-s`, 285 s) and skipped with a note when too little is left; a section that fails
records its error and the rest go on:

1. inference: Qwen3-VL-4B (random bf16 weights) computes the KV of 1..5 observed 392 x 518 frames and a
   48-token instruction, then I-Perceive (VGGT-1B geometry, fusion at 0/5/12/18, bf16 weights and compute,
   `attention_impl="auto"`: cuDNN flash attention on a GPU) predicts the target pose from it. Per frame
   count: the VLM's latency, the geometric model's latency given the KV, and the two chained (the KV stays
   on the device) = the whole prediction; XLA's memory plan of each program (weights + inputs +
   temporaries: each part apart) and the process's peak device memory (both models resident: included).
2. torch_step: the PyTorch reference (convert/torch_iperceive.py, random init) doing the same training
   step on the GPU: bf16 autocast, every loss, backward, gradient clipping and AdamW; no activation
   checkpointing (the reference has none), and its heads run under the autocast too (jax's in float32).
3. train_step: the real training step (`ipjax.train.build` on configs/pretrain.py's paper recipe: bf16
   compute, full remat, every parameter trained, the aggregator included) at 4 observed frames, batch 1.
   MFU = the step's model FLOPs (XLA's count of the same step without remat, so recomputation is not
   counted; HFU counts it) / step time / the device's bf16 dense peak (`--peak-tflops`, 989 for an H100
   SXM; in `--smoke` the f32 matmul peak measured in the run).
4. frames_per_device: the most observed frames per sample (batch 1) whose training step fits the device
   (jax's `bytes_limit` with XLA_PYTHON_CLIENT_MEM_FRACTION=0.95, or `--memory-gb`), from XLA's memory plan
   of the compiled step: doubling from the train-step size, then a linear fit of plan bytes against frames
   or bisection once a count does not fit, at most 4 compiles and 128 frames (SIZES); the largest fitting
   count is then run once to confirm it.

Also recorded: jax/torch of the step time (torch has no remat: jax recomputes the forward it drops), the
noise guard (benchmarks/common.py; the jax matmul peak measured on the device in each section), and the
issue's goals (5 frames <= 0.3 s and <= 10 GB, MFU >= 45%, >= 24 frames per device).
Writes benchmarks/results/gpu_iperceive.json (`--json`; `--smoke`: gpu_iperceive_smoke.json).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from benchmarks.bench_iperceive import FULL_HW, inputs, targets, vlm_grid
from benchmarks.common import (RESULTS, guard_line, machine, matmul_gflops, noise_guard, table, time_runs,
                               write_json)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GIB = 2 ** 30
# The aims on one H100 (recorded, not enforced): 1 start + 4 context frames at 518 px.
GOALS = {"inference_frames": 5, "latency_s": 0.3, "memory_gib": 10.0, "mfu": 0.45, "frames_per_device": 24}
SIZES = {
    # frames: inference frame counts; text_tokens: the instruction's tokens; fpd_*: the frames search;
    # memory_gb: what it fits into (0: the device's limit; the CPU has none).
    "full": dict(hw=FULL_HW, frames=(1, 2, 3, 4, 5), train_frames=4, text_tokens=48, reps=5, train_reps=3,
                 fpd_cap=128, fpd_probes=4, memory_gb=0.0, matmul_n=2048, budget_s=285.0),
    "smoke": dict(hw=(28, 42), frames=(1, 2), train_frames=1, text_tokens=8, reps=2, train_reps=1,
                  fpd_cap=2, fpd_probes=1, memory_gb=100.0, matmul_n=256, budget_s=240.0),
}
# --smoke: as few ops as keep every structure the full run exercises (compile time dominates on a CPU): a
# 3-layer Qwen3-VL (HF config.json layout, so no transformers import is needed), and a 2-layer geometry with
# the camera and grounding heads only (the DPT and mask heads cost most of a tiny model's compile).
SMOKE_VLM = {"model_type": "qwen3_vl", "image_token_id": 1030, "video_token_id": 1031, "vision_start_token_id": 1032,
             "vision_end_token_id": 1033, "tie_word_embeddings": True,
             "text_config": dict(vocab_size=1040, hidden_size=64, intermediate_size=128, num_hidden_layers=3,
                                 num_attention_heads=4, num_key_value_heads=2, head_dim=32,
                                 rope_parameters={"rope_type": "default", "rope_theta": 5e6,
                                                  "mrope_section": [6, 5, 5]}),
             "vision_config": dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=64,
                                   num_position_embeddings=256, deepstack_visual_indexes=[0, 1])}
SMOKE_GEOMETRY = dict(depth=2, dino_depth=1, dpt_layers=(0, 1, 1, 1), camera_trunk_depth=1, camera_iters=1,
                      depth_head=False, point_head=False)
SMOKE_IPERCEIVE = dict(fusion_layers=(0, 1), vlm_layers=(1, 2), mask_head=False)
# Seconds a section needs at least to be worth starting (process start, model build, one compile).
MIN_SECTION_S = {"full": 45.0, "smoke": 5.0}


# ----------------------------------------------------------------------------- shared by the workers

class Progress:
  """A worker's result dict, rewritten to `path` after every update, so the parent still reads what was
  measured when it has to kill the worker at the deadline."""

  def __init__(self, path: str):
    self.path, self.data = path, {}

  def update(self, **items) -> None:
    self.data.update(items)
    tmp = self.path + ".tmp"
    with open(tmp, "w") as f:
      json.dump(self.data, f, default=float)
    os.replace(tmp, self.path)


def error_text(e: BaseException) -> str:
  return f"{type(e).__name__}: {str(e)[:1500]}"


def is_oom(e: BaseException) -> bool:
  text = str(e)
  return "RESOURCE_EXHAUSTED" in text or "out of memory" in text.lower()


def device_memory() -> dict:
  """The default device's allocator statistics in GiB (empty on CPU, where jax keeps none)."""
  import jax
  stats = jax.devices()[0].memory_stats() or {}
  return {f"{k}_gib": stats[k] / GIB for k in ("bytes_in_use", "peak_bytes_in_use", "bytes_limit") if k in stats}


def plan_gib(compiled) -> dict:
  """XLA's memory plan of a compiled program: arguments, outputs, temporaries and their total, in GiB."""
  m = compiled.memory_analysis()
  arg, out, alias, temp = (int(m.argument_size_in_bytes), int(m.output_size_in_bytes),
                           int(m.alias_size_in_bytes), int(m.temp_size_in_bytes))
  return {"argument_gib": arg / GIB, "output_gib": out / GIB, "temp_gib": temp / GIB,
          "total_gib": (arg + out - alias + temp) / GIB}


def vlm_hf_config(smoke: bool) -> dict:
  """Qwen3-VL-4B's config.json (SMOKE_VLM with --smoke) as a dict. Read once by the driver (it needs
  transformers) and handed to the workers, which build the Flax config from it."""
  if smoke:
    return SMOKE_VLM
  from ipjax.vlm import tiny
  return json.loads(tiny.qwen3vl_4b_config().to_json_string())


def vlm_config(a: dict):
  from ipjax.vlm.qwen3vl import Qwen3VLConfig
  return Qwen3VLConfig.from_hf(a["vlm_hf"])


def train_config(smoke: bool, vlm_cfg, remat: str = "full"):
  """configs/pretrain.py's paper recipe on one device (bf16 compute, every parameter trained), fusing KV
  of `vlm_cfg`'s shape that comes with the batch; --smoke: SMOKE_GEOMETRY and SMOKE_IPERCEIVE."""
  from configs.pretrain import get_config
  c = get_config()
  c.mesh.update(dict(data=1, fsdp=1, tensor=1))
  c.data.load_kv = False  # no KV manifest to read: the KV shape is the VLM's
  c.schedule.steps = 1000
  iperceive = dict(vlm_kv_heads=vlm_cfg.text.num_key_value_heads, vlm_head_dim=vlm_cfg.text.head_dim)
  if smoke:
    c.model.size = "tiny"
    c.model.geometry = SMOKE_GEOMETRY
    iperceive.update(SMOKE_IPERCEIVE)
  c.model.iperceive = iperceive
  c.model.remat = remat
  return c


def train_batch(model_cfg, frames: int, hw: tuple[int, int]) -> dict[str, np.ndarray]:
  """One sample of `frames` observed frames with every loss's targets, as the loader gives it (uint8
  images, bf16 KV of the VLM's shape, full-frame crops)."""
  import ml_dtypes
  case = (frames, *hw)
  images, mask, kv = inputs(model_cfg, case)
  kv = {k: v.astype(ml_dtypes.bfloat16) if v.dtype == np.float32 else v for k, v in kv.items()}
  crop = np.tile(np.asarray([0.0, 0.0, 1.0, 1.0], np.float32), (1, frames, 1))
  return {"images": (images * 255).astype(np.uint8), "frame_mask": mask, "crop_box": crop, **kv,
          **targets(case)}


def create_cast(factory, dtype):
  """`factory(rngs)` with its floating-point parameters in `dtype`, drawn and cast inside one jit, so the
  float32 copy of a large model never exists whole on the device."""
  import jax
  import jax.numpy as jnp
  from flax import nnx

  from ipjax.model.init import abstract
  graphdef, _ = nnx.split(abstract(factory))

  @jax.jit
  def init(key):
    state = nnx.split(factory(nnx.Rngs(key)))[1]
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, state)

  return nnx.merge(graphdef, init(jax.random.key(0, impl="unsafe_rbg")))


def param_bytes(model) -> int:
  import jax
  from flax import nnx
  return int(sum(x.nbytes for x in jax.tree.leaves(nnx.state(model, nnx.Param))))


# ----------------------------------------------------------------------------- section workers

def worker_inference(a: dict, progress: Progress) -> None:
  """VLM KV, then the geometric model on it, for each frame count (module docstring, 1)."""
  import jax
  import jax.numpy as jnp

  from benchmarks.bench_vlm import synthetic_batch
  from ipjax import train as T
  from ipjax.model.iperceive import IPerceive
  from ipjax.vlm import qwen3vl as q, qwen3vl_inputs as qi
  size, smoke, deadline = SIZES[a["size"]], a["size"] == "smoke", a["deadline"]
  progress.update(matmul_gflops_jax=matmul_gflops("jax", size["matmul_n"]), device=str(jax.devices()[0]),
                  rows=[], notes=[])
  vlm_cfg = vlm_config(a)
  model_cfg = T.model_config(train_config(smoke, vlm_cfg), None)
  dtype = jnp.bfloat16
  t0 = time.perf_counter()
  vlm = create_cast(lambda r: q.Qwen3VL(vlm_cfg, kv_layers=model_cfg.vlm_layers, dtype=dtype, rngs=r), dtype)
  geo = create_cast(lambda r: IPerceive(model_cfg, dtype=dtype, attention_impl="auto", rngs=r), dtype)
  weights = param_bytes(vlm) + param_bytes(geo)
  progress.update(build_s=time.perf_counter() - t0, vlm_weights_gib=param_bytes(vlm) / GIB,
                  geometry_weights_gib=param_bytes(geo) / GIB, after_build=device_memory())
  h, w = size["hw"]
  gh, gw = vlm_grid(h, w)
  text = size["text_tokens"]

  def vlm_kv(m, batch, index):  # the loader's KV keys from the VLM's outputs, as ipjax.vlm.inloop.vlm_kv
    kv = qi.gather_kv(m(batch), index)
    t_img = kv["image_k"].shape[3]
    return {"kv_image_k": kv["image_k"], "kv_image_v": kv["image_v"],
            "kv_image_mask": jnp.broadcast_to(kv["frame_valid"][..., None], kv["frame_valid"].shape + (t_img,)),
            "kv_image_grid": kv["image_grid"], "kv_text_k": kv["text_k"], "kv_text_v": kv["text_v"],
            "kv_text_mask": kv["text_valid"]}

  vlm_fn = jax.jit(vlm_kv)
  geo_fn = jax.jit(lambda m, x, f, kv: m(x, f, kv)["target_pose_enc"])
  rng = np.random.default_rng(0)

  def lowered(s: int):
    """Both programs for `s` frames, lowered (tracing holds the GIL, so it stays on this thread)."""
    batch = synthetic_batch(vlm_cfg, 1, frames=s, grid=(gh, gw), text=text)
    ids = batch["input_ids"][0]
    n = ids.shape[0]
    index = {"image_index": np.flatnonzero(ids == vlm_cfg.image_token_id).reshape(1, s, gh * gw).astype(np.int32),
             "frame_valid": np.ones((1, s), bool), "image_grid": np.tile(np.int32([gh, gw]), (1, s, 1)),
             "text_index": np.arange(n - 2 - text, n - 2, dtype=np.int32)[None],  # before the 2 closing tokens
             "text_valid": np.ones((1, text), bool)}
    vargs = (vlm, jax.device_put(batch), jax.device_put(index))
    gargs = (jnp.asarray(rng.random((1, s, h, w, 3), dtype=np.float32)), jnp.ones((1, s), bool))
    vlow = vlm_fn.lower(*vargs)
    kv = jax.tree.map(lambda o: jax.ShapeDtypeStruct(o.shape, o.dtype), vlow.out_info)
    return vargs, vlow, gargs, geo_fn.lower(geo, *gargs, kv)

  frames = list(size["frames"])
  pending = {}
  # Compiles release the GIL: a few run at once on the host's cores while this thread lowers the next
  # frame count and times the ready ones.
  pool = ThreadPoolExecutor(max_workers=a["compile_threads"])
  submit = lambda low: pool.submit(low.compile)
  try:
    for s in frames:
      if time.time() > deadline:
        break
      try:
        t1 = time.perf_counter()
        vargs, vlow, gargs, glow = lowered(s)
        pending[s] = (vargs, gargs, time.perf_counter() - t1, submit(vlow), submit(glow), time.perf_counter())
      except Exception as e:  # noqa: BLE001 - recorded, the other frame counts go on
        progress.update(rows=progress.data["rows"] + [{"frames": s, "error": error_text(e)}])
    for s in frames:
      if s not in pending:
        progress.update(notes=progress.data["notes"] + [f"{s} frames: not lowered (error above or time budget)"])
        continue
      vargs, gargs, lower_s, vfut, gfut, submitted = pending.pop(s)
      row = {"frames": s, "lower_s": lower_s}
      try:
        vcomp = vfut.result(timeout=max(0.0, deadline - time.time()))
        gcomp = gfut.result(timeout=max(0.0, deadline - time.time()))
        row["compile_wall_s"] = time.perf_counter() - submitted
        kv = jax.block_until_ready(vcomp(*vargs))
        row["vlm"] = {**time_runs(lambda: jax.block_until_ready(vcomp(*vargs)), size["reps"]), **plan_gib(vcomp)}
        row["geometry"] = {**time_runs(lambda: jax.block_until_ready(gcomp(geo, *gargs, kv)), size["reps"]),
                           **plan_gib(gcomp)}
        row["total"] = time_runs(lambda: jax.block_until_ready(gcomp(geo, *gargs, vcomp(*vargs))), size["reps"])
        # Both models resident: their weights and this row's inputs, plus the larger of the two programs'
        # live temporaries and outputs (the KV is alive across both).
        resident = weights + sum(x.nbytes for x in jax.tree.leaves((vargs[1:], gargs)))
        v, g = row["vlm"], row["geometry"]
        row["included_plan_gib"] = resident / GIB + max(v["temp_gib"] + v["output_gib"],
                                                        v["output_gib"] + g["temp_gib"] + g["output_gib"])
        row["device_memory"] = device_memory()  # the peak so far: frame counts rise, so this count's peak
        row["vlm_image_tokens"], row["text_tokens"] = s * gh * gw, text
      except TimeoutError:
        row["error"] = "time budget spent before this frame count compiled"
      except Exception as e:  # noqa: BLE001
        row["error"] = error_text(e)
      progress.update(rows=progress.data["rows"] + [row])
  finally:
    pool.shutdown(wait=False, cancel_futures=True)


def worker_torch(a: dict, progress: Progress) -> None:
  """The PyTorch reference's training step (module docstring, 2)."""
  import torch

  from convert import torch_losses as TL
  from convert.torch_iperceive import IPerceiveReference
  from ipjax import train as T
  size, smoke = SIZES[a["size"]], a["size"] == "smoke"
  device = "cuda" if torch.cuda.is_available() and not smoke else "cpu"
  if device == "cpu":  # benchmarks.common times torch's matmul on the CPU, which is then where the step runs
    progress.update(matmul_gflops_torch=matmul_gflops("torch", size["matmul_n"]))
  if smoke:  # tiny ops: more threads than free cores only spin (seconds per step on a shared CPU)
    torch.set_num_threads(1)
  # Factory calls without a device inside the reference (torch.ones, arange, ...) then land on the GPU too.
  torch.set_default_device(device)
  torch.backends.cuda.matmul.allow_tf32 = True  # as XLA's default for float32 dots on the GPU
  torch.backends.cudnn.allow_tf32 = True
  vlm_cfg = vlm_config(a)
  model_cfg = T.model_config(train_config(smoke, vlm_cfg), None)
  frames = size["train_frames"]
  t0 = time.perf_counter()
  torch.manual_seed(0)
  model = IPerceiveReference(model_cfg).to(device).train()
  opt = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.05)
  case = (frames, *size["hw"])
  images, mask, kv = inputs(model_cfg, case)
  x = torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous().to(device)
  m = torch.from_numpy(mask).to(device)
  kv = {k: torch.from_numpy(v).to(device) for k, v in kv.items()}
  batch = {k: torch.from_numpy(v).to(device) for k, v in targets(case).items()}
  patch = model_cfg.geometry.patch_size
  progress.update(device=device, frames=frames, batch=1, autocast="bfloat16", remat="none",
                  params=int(sum(p.numel() for p in model.parameters())), build_s=time.perf_counter() - t0)

  def step():
    opt.zero_grad(set_to_none=True)
    with torch.autocast(device, dtype=torch.bfloat16):
      loss, _ = TL.total_loss(model(x, m, kv), batch, TL.LossConfig(), patch)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
    opt.step()
    if device == "cuda":
      torch.cuda.synchronize()
    return float(loss)

  t1 = time.perf_counter()
  loss = step()
  progress.update(first_step_s=time.perf_counter() - t1, loss=loss)
  if device == "cuda":
    torch.cuda.reset_peak_memory_stats()
  progress.update(**time_runs(step, size["train_reps"]))
  if device == "cuda":
    progress.update(peak_allocated_gib=torch.cuda.max_memory_allocated() / GIB,
                    peak_reserved_gib=torch.cuda.max_memory_reserved() / GIB)


def worker_train(a: dict, progress: Progress) -> None:
  """The real training step, its MFU, then the frames-per-device search (module docstring, 3 and 4)."""
  import jax

  from ipjax import train as T
  from ipjax.flops import xla_flops
  size, smoke, deadline = SIZES[a["size"]], a["size"] == "smoke", a["deadline"]
  gflops = matmul_gflops("jax", size["matmul_n"])
  progress.update(matmul_gflops_jax=gflops, device=str(jax.devices()[0]))
  vlm_cfg = vlm_config(a)
  config = train_config(smoke, vlm_cfg)
  t0 = time.perf_counter()
  with tempfile.TemporaryDirectory() as workdir:
    run = T.build(config, workdir)
  hw, frames = size["hw"], size["train_frames"]
  abstract = lambda t: jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), t)
  params = {**run.state["params"], **run.frozen}
  train = {"frames": frames, "batch": 1, "remat": config.model.remat, "dtype": config.model.dtype,
           "params": int(sum(v.size for v in params.values())),
           "trained_params": int(sum(v.size for v in run.state["params"].values())),
           "aggregator_trained": any(k.startswith("aggregator.") for k in run.state["params"]),
           "build_s": time.perf_counter() - t0}
  progress.update(train_step=train)

  def batch_for(n: int, concrete: bool):
    b = train_batch(run.model_cfg, n, hw)
    if concrete:
      return T.device_batch(run, b)
    return {k: jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=run.batch_sharding) for k, v in b.items()}

  batch = batch_for(frames, True)
  t1 = time.perf_counter()
  with jax.set_mesh(run.mesh):
    lowered = run.train_step.lower(run.state, run.frozen, batch)
  train["lower_s"] = time.perf_counter() - t1
  with ThreadPoolExecutor(max_workers=1) as pool:  # XLA compiles while this thread counts the FLOPs
    t1 = time.perf_counter()
    future = pool.submit(lowered.compile)
    # Model FLOPs: the same step built without remat (abstract: nothing allocated), so recomputation is
    # not counted; XLA counts the fusion's lax.cond branch at every layer (<1% of the step at full size).
    plain = T.build(train_config(smoke, vlm_cfg, remat="none"), "", abstract_only=True)
    with jax.set_mesh(plain.mesh):
      train["model_flops"] = xla_flops(plain.train_step.__wrapped__, plain.state, plain.frozen, abstract(batch))
    train["flops_s"] = time.perf_counter() - t1
    compiled = future.result()
    train["compile_wall_s"] = time.perf_counter() - t1
  train["memory_plan"] = plan_gib(compiled)
  progress.update(train_step=train)
  state = run.state
  holder = {}

  def step():
    nonlocal state
    state, holder["metrics"] = compiled(state, run.frozen, batch)
    jax.block_until_ready(holder["metrics"])

  train.update(time_runs(step, size["train_reps"]))
  train["loss"] = float(holder["metrics"]["total"])
  peak = a["peak_tflops"] * 1e12 if not smoke else gflops * 1e9
  train["mfu_reference"] = (f"{a['peak_tflops']} TFLOP/s bf16 dense (--peak-tflops)" if not smoke
                            else "f32 matmul peak measured in this section")
  train["mfu"] = train["model_flops"] / train["median_s"] / peak
  train["device_memory"] = device_memory()
  progress.update(train_step=train)

  # --- frames per device: compile-only probes of XLA's memory plan against the device's limit
  fpd = {"cap": size["fpd_cap"], "probes": [], "notes": []}
  progress.update(frames_per_device=fpd)
  try:
    frames_search(run, state, compiled, train, fpd, batch_for, size, deadline, a, progress)
  except Exception as e:  # noqa: BLE001 - the train step's numbers stand
    fpd["error"] = error_text(e)
    progress.update(frames_per_device=fpd)


def frames_search(run, state, compiled, train: dict, fpd: dict, batch_for, size: dict, deadline: float, a: dict,
                  progress: Progress) -> None:
  """Fills `fpd`: compile-only probes of the step's memory plan, bounded (module docstring, 4)."""
  import jax
  frames = train["frames"]
  memory_gb = a["memory_gb"] or size["memory_gb"]
  limit = memory_gb * 1e9 if memory_gb else device_memory().get("bytes_limit_gib", 0) * GIB
  fpd["limit_gib"] = limit / GIB
  if not limit:
    raise RuntimeError("no device memory limit known (pass --memory-gb)")
  points = {frames: train["memory_plan"]["total_gib"] * GIB}  # frames -> plan bytes
  executables = {frames: compiled}
  lo, hi = (frames, None) if points[frames] <= limit else (0, frames)
  probe_s = train["compile_wall_s"]
  for _ in range(size["fpd_probes"]):
    fits = sorted(n for n, b in points.items() if b <= limit)
    if len(fits) >= 2:  # plan bytes are affine in frames (activations, per frame; weights and moments, fixed)
      n0, n1 = fits[-2], fits[-1]
      per_frame = (points[n1] - points[n0]) / (n1 - n0)
      guess = n1 + int((limit - points[n1]) // per_frame) if per_frame > 0 else size["fpd_cap"]
    else:
      guess = 2 * max(lo, 1)
    if hi is None:  # no count known not to fit: grow (at most 4x), or check the one past a predicted maximum
      cand = min(guess, size["fpd_cap"], 4 * max(lo, 1))
      cand = cand if cand > lo else lo + 1
    else:  # bisect, or take the prediction where it falls strictly between
      cand = guess if lo < guess < hi else (lo + hi) // 2
    if cand <= lo or cand > size["fpd_cap"] or (hi is not None and cand >= hi):
      break
    if time.time() + 1.5 * probe_s > deadline:
      fpd["notes"].append(f"stopped before probing {cand} frames: time budget")
      break
    t1 = time.perf_counter()
    probe = {"frames": cand}
    try:
      with jax.set_mesh(run.mesh):
        probe_step = run.train_step.lower(state, run.frozen, batch_for(cand, False)).compile()
      plan = plan_gib(probe_step)
      points[cand] = plan["total_gib"] * GIB
      if points[cand] <= limit:
        executables[cand] = probe_step  # holds no device buffers; the confirming run reuses it
      probe.update(plan_gib=plan["total_gib"], fits=points[cand] <= limit)
    except Exception as e:  # noqa: BLE001 - a compile that runs out of memory is a "does not fit"
      if not is_oom(e):
        probe["error"] = error_text(e)
        fpd["probes"].append(probe)
        break
      probe.update(fits=False, error=error_text(e))
    probe_s = probe["compile_s"] = time.perf_counter() - t1
    fpd["probes"].append(probe)
    if probe["fits"]:
      lo = cand
    else:
      hi = cand
    progress.update(frames_per_device=fpd)
    if lo == size["fpd_cap"] or (hi is not None and hi - lo <= 1):
      break
  fpd["max_frames"] = lo
  fpd["first_not_fitting"] = hi
  fpd["limited_by"] = ("memory" if hi is not None and hi - lo <= 1 else "cap" if lo == size["fpd_cap"]
                       else "probes or time (the largest count known to fit)")
  progress.update(frames_per_device=fpd)
  # One real step at the largest count, last of all (the step donates the state it is given, so an
  # out-of-memory failure here leaves nothing to go on with).
  if lo > frames and lo in executables:
    try:
      t1 = time.perf_counter()
      state, metrics = executables[lo](state, run.frozen, batch_for(lo, True))
      fpd["confirm"] = {"frames": lo, "first_step_s": time.perf_counter() - t1,
                        "finite": bool(jax.device_get(metrics["finite"])), **device_memory()}
    except Exception as e:  # noqa: BLE001
      fpd["confirm"] = {"frames": lo, "error": error_text(e)}
  progress.update(frames_per_device=fpd)




WORKERS = {"inference": worker_inference, "torch": worker_torch, "train": worker_train}


# ----------------------------------------------------------------------------- driver

def run_section(name: str, wargs: dict, timeout: float, env: dict, tmp: str) -> dict:
  """`name`'s worker in a fresh process, killed after `timeout` s; what it wrote, plus its error if any.

  (Not benchmarks.common.run_worker: that waits without a limit and keeps nothing of a failed worker.)"""
  out = os.path.join(tmp, f"{name}.json")
  cmd = [sys.executable, "-m", "benchmarks.gpu_iperceive", "--worker", name, "--worker-args", json.dumps(wargs),
         "--worker-out", out]
  t0 = time.time()
  error = None
  try:
    proc = subprocess.run(cmd, cwd=ROOT, env={**os.environ, **env}, capture_output=True, text=True,
                          timeout=max(1.0, timeout))
    if proc.returncode:
      error = f"exit {proc.returncode}: {proc.stderr[-3000:]}"
  except subprocess.TimeoutExpired:
    error = f"killed at the time budget after {timeout:.0f} s (what it had measured is kept)"
  result = {}
  if os.path.exists(out):
    with open(out) as f:
      result = json.load(f)
  result["section_s"] = time.time() - t0
  if error:
    result["error"] = error
  return result


def summary(res: dict) -> tuple[list[dict], list[str]]:
  """Table rows of the inference section and lines for the rest."""
  rows = []
  for r in res.get("inference", {}).get("rows", []):
    if "error" in r:
      rows.append({"frames": r["frames"], "vlm_s": "error", "geometry_s": r["error"][:60]})
      continue
    mem = r.get("device_memory", {})
    rows.append({"frames": r["frames"], "vlm_s": f"{r['vlm']['median_s']:.3f}",
                 "geometry_s": f"{r['geometry']['median_s']:.3f}", "total_s": f"{r['total']['median_s']:.3f}",
                 "vlm_plan_GiB": f"{r['vlm']['total_gib']:.2f}", "geometry_plan_GiB": f"{r['geometry']['total_gib']:.2f}",
                 "included_plan_GiB": f"{r['included_plan_gib']:.2f}",
                 "peak_GiB": f"{mem['peak_bytes_in_use_gib']:.2f}" if "peak_bytes_in_use_gib" in mem else "n/a"})
  lines = []
  t, p = res.get("train_step", {}), res.get("torch_step", {})
  if "median_s" in t:
    lines.append(f"train step ({t['frames']} frames, batch 1, remat {t['remat']}): {t['median_s']:.3f} s, "
                 f"{t['model_flops'] / 1e12:.2f} TFLOP, MFU {100 * t['mfu']:.1f}%")
  if "median_s" in p:
    lines.append(f"torch reference step ({p['device']}, autocast bf16, no remat): {p['median_s']:.3f} s")
  if res.get("jax_over_torch") is not None:
    lines.append(f"jax / torch step time: {res['jax_over_torch']:.2f}")
  f = res.get("frames_per_device", {})
  if "max_frames" in f:
    lines.append(f"frames per device (batch 1, limit {f['limit_gib']:.1f} GiB): {f['max_frames']} "
                 f"(limited by {f['limited_by']})")
  for name in ("inference", "torch_step", "train_step", "frames_per_device"):
    if res.get(name, {}).get("error"):
      lines.append(f"{name}: {res[name]['error'].strip().splitlines()[-1][:200]}")
  return rows, lines


def goals(res: dict) -> dict:
  """The issue's aims against this run's numbers (None where the run did not measure them)."""
  row = next((r for r in res.get("inference", {}).get("rows", [])
              if r.get("frames") == GOALS["inference_frames"] and "total" in r), None)
  peak = row and row["included_plan_gib"]
  mfu = res.get("train_step", {}).get("mfu")
  fpd = res.get("frames_per_device", {}).get("max_frames")
  return {"aims": GOALS,
          "latency_met": None if row is None else row["total"]["median_s"] <= GOALS["latency_s"],
          "memory_met": None if peak is None else peak <= GOALS["memory_gib"],
          "mfu_met": None if mfu is None else mfu >= GOALS["mfu"],
          "frames_per_device_met": None if fpd is None else fpd >= GOALS["frames_per_device"]}


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  parser.add_argument("--smoke", action="store_true", help="tiny configs on the CPU (tests)")
  parser.add_argument("--budget-s", type=float, help="wall-clock budget of the whole run (285 s; smoke 240 s)")
  parser.add_argument("--peak-tflops", type=float, default=989.0, help="the device's bf16 dense peak, for MFU")
  parser.add_argument("--memory-gb", type=float, default=0.0,
                      help="device memory the frames search fits into (0: jax's bytes_limit)")
  parser.add_argument("--compile-threads", type=int, default=2, help="inference programs compiled at once")
  parser.add_argument("--sections", default="inference,torch,train", help="comma list of inference, torch, train")
  parser.add_argument("--json", help="output path (default benchmarks/results/gpu_iperceive[_smoke].json)")
  parser.add_argument("--worker", help=argparse.SUPPRESS)
  parser.add_argument("--worker-args", default="{}", help=argparse.SUPPRESS)
  parser.add_argument("--worker-out", help=argparse.SUPPRESS)
  args = parser.parse_args(argv)
  if args.worker:
    WORKERS[args.worker](json.loads(args.worker_args), Progress(args.worker_out))
    # Done and written: exit now rather than wait for compiles the deadline cancelled.
    sys.stdout.flush()
    os._exit(0)

  size_name = "smoke" if args.smoke else "full"
  budget = args.budget_s or SIZES[size_name]["budget_s"]
  start = time.time()
  deadline = start + budget
  path = args.json or os.path.join(RESULTS, f"gpu_iperceive{'_smoke' if args.smoke else ''}.json")
  # Smoke peaks (small matmuls on a CPU) get their own reference file, beside the output.
  alone = os.path.join(os.path.dirname(os.path.abspath(path)), "alone_peaks_smoke.json") if args.smoke else None
  # Workers: the CPU for --smoke; on a GPU jax may take 95% of its memory (the frames search measures
  # against it), and each section's process frees it for the next.
  env = {"JAX_PLATFORMS": "cpu"} if args.smoke else {"XLA_PYTHON_CLIENT_MEM_FRACTION": "0.95"}
  env["PYTHONPATH"] = os.pathsep.join(p for p in (ROOT, os.environ.get("PYTHONPATH", "")) if p)
  res: dict = {"machine": machine(), "smoke": args.smoke, "budget_s": budget, "sizes": SIZES[size_name],
               "skipped": []}
  wanted = [s for s in args.sections.split(",") if s]
  vlm_hf = None
  names = {"inference": "inference", "torch": "torch_step", "train": "train_step"}
  with tempfile.TemporaryDirectory() as tmp:
    for section in ("inference", "torch", "train"):  # priority order; the open-ended frames search last
      if section not in wanted:
        continue
      left = deadline - time.time()
      if left < MIN_SECTION_S[size_name]:
        res["skipped"].append(f"{section}: skipped, {left:.0f} s of the {budget:.0f} s budget left")
        continue
      vlm_hf = vlm_hf or vlm_hf_config(args.smoke)
      # The train section keeps back time for nothing after it; the others leave the later ones room.
      share = {"inference": 0.45, "torch": 0.25, "train": 1.0}[section]
      section_deadline = time.time() + (left if section == "train" else max(MIN_SECTION_S[size_name], share * left))
      wargs = {"size": size_name, "deadline": section_deadline - 5.0, "compile_threads": args.compile_threads,
               "peak_tflops": args.peak_tflops, "memory_gb": args.memory_gb, "vlm_hf": vlm_hf}
      print(f"[{time.time() - start:5.0f} s] {section} ...", flush=True)
      out = run_section(section, wargs, section_deadline - time.time(), env, tmp)
      if section == "train":
        res["frames_per_device"] = fpd = out.pop("frames_per_device", {})
        if "max_frames" not in fpd and "error" not in fpd:
          fpd["error"] = out.get("error", "not reached")
        res["train_step"] = {**out.pop("train_step", {}), **out}
      else:
        res[names[section]] = out
  t, p = res.get("train_step", {}), res.get("torch_step", {})
  res["jax_over_torch"] = t["median_s"] / p["median_s"] if "median_s" in t and "median_s" in p else None
  peaks = {}
  jax_peaks = [s["matmul_gflops_jax"] for s in (res.get("inference", {}), t) if "matmul_gflops_jax" in s]
  if jax_peaks:
    peaks["jax"] = min(jax_peaks)  # the lower of the sections' readings: the more disturbed one decides
  if "matmul_gflops_torch" in p:
    peaks["torch"] = p["matmul_gflops_torch"]
  elif p:
    res["torch_guard_note"] = "torch's step ran on the GPU; benchmarks.common.matmul_gflops times torch on the CPU"
  res["noise_guard"] = noise_guard(peaks, **({"path": alone} if alone else {})) if peaks else None
  res["goals"] = goals(res)
  res["elapsed_s"] = time.time() - start
  rows, lines = summary(res)
  if rows:
    print(table(rows, ["frames", "vlm_s", "geometry_s", "total_s", "vlm_plan_GiB", "geometry_plan_GiB",
                       "included_plan_GiB", "peak_GiB"]))
  for line in lines + [f"skipped: {s}" for s in res["skipped"]]:
    print(line)
  if res["noise_guard"]:
    print(guard_line(res["noise_guard"]))
  print(f"{res['elapsed_s']:.0f} s; wrote {write_json(path, res)}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
