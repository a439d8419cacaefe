"""Peak resident memory of the weight converters against the checkpoint's size (target: <= 1.3x).

    python -m benchmarks.bench_convert                  # full size: VGGT-1B, Qwen3-VL-4B, I-Perceive
    python -m benchmarks.bench_convert --size small     # same shapes' widths, a few layers (a quick check)
    python -m benchmarks.bench_convert --only vggt,qwen3vl

Each case writes a random-weight checkpoint with the model's real tensor names and shapes into a
temporary folder, tensor by tensor (the writer holds one tensor, and it is not what is measured), then
runs the converter as its own process (`python -m convert.X ...`) and records that child's peak
resident memory (its VmHWM, written at exit) and wall time:

  vggt            VGGT-1B model.safetensors, float32 (1403 tensors, no track head) -> Orbax
  qwen3vl         Qwen3-VL-4B HF folder, bf16, two shards + index + config.json -> Orbax (bf16)
  qwen3vl_export  that Orbax checkpoint -> HF folder (--to-hf); its shards must equal the source's bytes
  from_torch      I-Perceive (paper config) state_dict safetensors, float32 -> Orbax
  to_torch        that Orbax checkpoint -> safetensors; must equal the source file byte for byte

`ratio` is peak RSS / the checkpoint's size (the source's tensor bytes); `baseline` is the RSS of a
process that only imports the converter and starts jax, so `(peak - baseline) / size` is what the
conversion itself holds. Writes benchmarks/results/convert.json (convert_small.json for --size small)
with the noise guard (jax matmul peak measured in the same run). Full size needs about 30 GB of free
disk at once (the Qwen3-VL case) and 12 GB of free memory.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json

TARGET = 1.3
CASES = ("vggt", "qwen3vl", "qwen3vl_export", "from_torch", "to_torch")


def shard_bytes(size: str) -> int:
  return 4 * 2 ** 30 if size == "full" else 128 * 2 ** 20  # the released Qwen3-VL-4B comes in two shards


# ------------------------------------------------------------------------------------------------ configs

def geometry_config(size: str):
  from ipjax.model.config import GeometryConfig
  if size == "full":
    return GeometryConfig()
  # VGGT-1B's structure at half width and a few layers: every kind of tensor, ~0.3 GB.
  return GeometryConfig(embed_dim=512, dino_heads=8, num_heads=8, camera_heads=8, dino_depth=4, depth=4,
                        dpt_layers=(0, 1, 2, 3), camera_trunk_depth=2)


def iperceive_config(size: str):
  from ipjax.model.config import IPerceiveConfig
  if size == "full":
    return IPerceiveConfig()
  return IPerceiveConfig(geometry=geometry_config(size), fusion_layers=(0, 1, 2, 3))


def qwen3vl_config_dict(size: str) -> dict:
  """Qwen3-VL-4B's config.json (ipjax.vlm.tiny.qwen3vl_4b_config) in bf16; small: full widths, 2 decoder
  layers, 2 vision blocks, a 32k vocabulary."""
  from ipjax.vlm import tiny
  d = json.loads(json.dumps(tiny.qwen3vl_4b_config().to_dict()))
  d["dtype"] = "bfloat16"
  if size == "small":
    d["text_config"].update(num_hidden_layers=2, vocab_size=32000)
    d["vision_config"].update(depth=2, deepstack_visual_indexes=[0, 1])
  return d


# ------------------------------------------------------------------------------------------------ writers

def _random_tensors(specs, seed: int):
  """(name, array) of uniform values in +-0.05 for each (name, shape, dtype) of `specs`, one at a time."""
  rng = np.random.default_rng(seed)
  for name, shape, dtype in specs:
    x = rng.random(shape, dtype=np.float32)
    x -= 0.5
    x *= 0.1
    yield name, x.astype(dtype, copy=False)


def write_vggt(folder: str, size: str) -> tuple[str, list[str]]:
  from ipjax.model.config import to_dict
  from ipjax.weights.tensor_files import write_safetensors
  from ipjax.weights.vggt import vggt_key_maps
  cfg = geometry_config(size)
  maps, _ = vggt_key_maps(cfg)
  specs = [(m.torch_key, m.torch_shape, np.float32) for m in maps]
  src = os.path.join(folder, "model.safetensors")
  write_safetensors(src, specs, _random_tensors(specs, 0), {"format": "pt"})
  cfg_file = os.path.join(folder, "geometry_config.json")
  with open(cfg_file, "w") as f:
    json.dump(to_dict(cfg), f)
  return src, ["--config", cfg_file]


def write_qwen3vl(folder: str, size: str) -> str:
  """An HF folder as released: config.json, shards `model-0000k-of-0000n.safetensors` and the index, laid
  out as `export_hf` lays them out (so an exported folder must equal it byte for byte)."""
  from ipjax.vlm import hf_checkpoint as wq
  from ipjax.vlm.qwen3vl import Qwen3VLConfig
  from ipjax.weights.tensor_files import write_safetensors
  config_dict = qwen3vl_config_dict(size)
  maps, _ = wq.key_maps(Qwen3VLConfig.from_hf(config_dict))
  bf16 = wq.DTYPES["bfloat16"]
  shards = wq.shard_plan(maps, bf16.itemsize, shard_bytes(size))
  n = len(shards)
  os.makedirs(folder)
  weight_map, total = {}, 0
  for i, shard in enumerate(shards):
    name = "model.safetensors" if n == 1 else f"model-{i + 1:05d}-of-{n:05d}.safetensors"
    specs = [(m.torch_key, m.torch_shape, bf16) for m in shard]
    total += write_safetensors(os.path.join(folder, name), specs, _random_tensors(specs, i), {"format": "pt"})
    weight_map.update({m.torch_key: name for m in shard})
  if n > 1:
    with open(os.path.join(folder, wq.INDEX), "w") as f:
      json.dump({"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}, f, indent=2)
  with open(os.path.join(folder, "config.json"), "w") as f:
    json.dump(config_dict, f, indent=2)
  return folder


def write_iperceive(folder: str, size: str) -> str:
  from ipjax.weights.iperceive import METADATA_KEY, config_json, key_maps
  from ipjax.weights.tensor_files import write_safetensors
  cfg = iperceive_config(size)
  maps, _ = key_maps(cfg)
  specs = [(m.torch_key, m.torch_shape, np.float32) for m in maps]
  src = os.path.join(folder, "iperceive.safetensors")
  write_safetensors(src, specs, _random_tensors(specs, 1), {METADATA_KEY: config_json(cfg), "format": "pt"})
  return src


# ------------------------------------------------------------------------------------------------ running

def tensor_bytes(path: str) -> int:
  """The tensors' bytes of a safetensors file or of every .safetensors file in a folder (headers left out)."""
  from ipjax.weights.tensor_files import SafetensorsFile
  files = [path] if os.path.isfile(path) else \
      [os.path.join(path, f) for f in sorted(os.listdir(path)) if f.endswith(".safetensors")]
  total = 0
  for file in files:
    st = SafetensorsFile(file)
    total += sum(int(np.prod(st.shapes[k], dtype=np.int64)) * st.dtypes[k].itemsize for k in st.keys())
  return total


def disk_bytes(path: str) -> int:
  if os.path.isfile(path):
    return os.path.getsize(path)
  return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs)


def file_digest(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    while chunk := f.read(64 * 2 ** 20):
      h.update(chunk)
  return h.hexdigest()


def same_files(a: str, b: str) -> bool:
  """Every .safetensors file of `a` (a file or folder) equals the one of the same name in `b`, byte for byte."""
  if os.path.isfile(a):
    return file_digest(a) == file_digest(b)
  names = sorted(f for f in os.listdir(a) if f.endswith(".safetensors"))
  return names == sorted(f for f in os.listdir(b) if f.endswith(".safetensors")) and \
      all(file_digest(os.path.join(a, n)) == file_digest(os.path.join(b, n)) for n in names)


# Runs a module as __main__ and, at exit, writes this process's peak resident memory (VmHWM, the
# high-water mark of its own address space since exec) to the file named by $BENCH_PEAK_FILE. ru_maxrss
# from wait4 would not do: it starts at the forking parent's resident size.
_PEAK_WRAPPER = """
import atexit, os, runpy, sys
def _peak():
  with open("/proc/self/status") as f:
    kib = int(f.read().split("VmHWM:")[1].split()[0])
  with open(os.environ["BENCH_PEAK_FILE"], "w") as f:
    f.write(str(kib * 1024))
atexit.register(_peak)
module, sys.argv = sys.argv[1], sys.argv[1:]
if module == "-c":
  exec(sys.argv[1])
else:
  runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def run_child(argv: list[str]) -> tuple[float, float, str]:
  """(peak RSS GiB, seconds, last output line) of `python -m MODULE args` (argv = [MODULE, *args]) or of
  `python -c CODE` (argv = ["-c", CODE]) in its own process."""
  with tempfile.TemporaryFile("w+") as log, tempfile.NamedTemporaryFile("r", suffix=".peak") as peak:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", _PEAK_WRAPPER, *argv], stdout=log, stderr=subprocess.STDOUT,
                          text=True, env=dict(os.environ, BENCH_PEAK_FILE=peak.name))
    seconds = time.perf_counter() - t0
    log.seek(0)
    lines = log.read().strip().splitlines()
    if proc.returncode != 0:
      raise RuntimeError(f"{' '.join(argv)[:200]} failed ({proc.returncode}):\n" + "\n".join(lines[-30:]))
    peak_bytes = int(open(peak.name).read())
  return peak_bytes / 2 ** 30, seconds, lines[-1] if lines else ""


def baseline_gib(module: str) -> float:
  """Peak RSS of a process that imports `module` and the checkpoint code and starts jax: the floor."""
  code = f"import {module}, ipjax.checkpoint, jax.numpy as jnp; jnp.zeros(1).block_until_ready()"
  return run_child(["-c", code])[0]


def record(case: str, module: str, argv: list[str], size_bytes: int, out: str, check=None) -> dict:
  peak, seconds, last = run_child([module, *argv])
  base = baseline_gib(module)
  gib = size_bytes / 2 ** 30
  row = {"case": case, "checkpoint_gib": round(gib, 3), "peak_rss_gib": round(peak, 3),
         "ratio": round(peak / gib, 3), "baseline_gib": round(base, 3),
         "excess_ratio": round((peak - base) / gib, 3), "seconds": round(seconds, 1),
         "output_disk_gib": round(disk_bytes(out) / 2 ** 30, 3), "target": TARGET,
         "meets_target": peak / gib <= TARGET, "converter_said": last[:200]}
  if check is not None:
    row["bit_identical"] = bool(check())
  print(f"  {case}: peak {peak:.2f} GiB for {gib:.2f} GiB ({peak / gib:.2f}x), {seconds:.0f} s", flush=True)
  return row


def run_cases(size: str, only: tuple[str, ...], work: str, rows: list[dict], save) -> list[dict]:
  """Runs the chosen cases, appending each row to `rows` and calling `save()` after each (a long full-size
  run keeps what it measured if stopped)."""

  def add(row: dict) -> None:
    rows.append(row)
    save()

  if "vggt" in only:
    d = os.path.join(work, "vggt")
    os.makedirs(d)
    src, extra = write_vggt(d, size)
    out = os.path.join(d, "orbax")
    add(record("vggt", "convert.vggt", [src, out, *extra], tensor_bytes(src), out))
    shutil.rmtree(d)
  if {"qwen3vl", "qwen3vl_export"} & set(only):
    d = os.path.join(work, "qwen3vl")
    src = write_qwen3vl(os.path.join(d, "hf"), size)
    ck, back = os.path.join(d, "orbax"), os.path.join(d, "hf_back")
    row = record("qwen3vl", "convert.qwen3vl", [src, ck], tensor_bytes(src), ck)
    if "qwen3vl" in only:
      add(row)
    if "qwen3vl_export" in only:
      shard_gb = str(shard_bytes(size) / 2 ** 30)  # the source's shard plan, so the files can be compared
      add(record("qwen3vl_export", "convert.qwen3vl", [ck, back, "--to-hf", "--max-shard-gb", shard_gb],
                         tensor_bytes(src), back, check=lambda: same_files(src, back)))
    shutil.rmtree(d)
  if {"from_torch", "to_torch"} & set(only):
    d = os.path.join(work, "iperceive")
    os.makedirs(d)
    src = write_iperceive(d, size)
    ck, back = os.path.join(d, "orbax"), os.path.join(d, "back.safetensors")
    row = record("from_torch", "convert.from_torch", [src, ck], tensor_bytes(src), ck)
    if "from_torch" in only:
      add(row)
    if "to_torch" in only:
      add(record("to_torch", "convert.to_torch", [ck, back], tensor_bytes(src), back,
                         check=lambda: same_files(src, back)))
    shutil.rmtree(d)
  return rows


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m benchmarks.bench_convert", description=__doc__.split("\n\n")[0])
  parser.add_argument("--size", choices=("full", "small"), default="full")
  parser.add_argument("--only", default=",".join(CASES), help=f"comma-separated cases of {', '.join(CASES)}")
  parser.add_argument("--workdir", default=None, help="where the checkpoints are written (default: a temp folder)")
  args = parser.parse_args(argv)
  only = tuple(c for c in args.only.split(",") if c)
  unknown = sorted(set(only) - set(CASES))
  if unknown:
    parser.error(f"unknown case(s) {unknown}: choose from {', '.join(CASES)}")
  peaks = {"jax": matmul_gflops("jax")}
  guard = noise_guard(peaks)
  name = "convert.json" if args.size == "full" else "convert_small.json"
  rows: list[dict] = []
  save = lambda: write_json(name, {"size": args.size, "target_ratio": TARGET, "rows": rows,  # noqa: E731
                                   "noise_guard": guard, "machine": machine()})
  work = tempfile.mkdtemp(prefix="bench_convert_", dir=args.workdir)
  try:
    run_cases(args.size, only, work, rows, save)
  finally:
    shutil.rmtree(work, ignore_errors=True)
  columns = ["case", "checkpoint_gib", "peak_rss_gib", "ratio", "baseline_gib", "excess_ratio", "seconds",
             "meets_target"] + (["bit_identical"] if any("bit_identical" in r for r in rows) else [])
  print(table(rows, columns))
  print(f"target: peak RSS <= {TARGET}x the checkpoint's size; shared machine: ratios compare within one run")
  print(guard_line(guard))
  print(f"wrote {save()}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
