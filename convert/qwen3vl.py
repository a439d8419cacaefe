"""Qwen3-VL: HF folder <-> ipjax Orbax parameters, strict, and export of LoRA-merged weights.

    python -m convert.qwen3vl HF_DIR OUT
    python -m convert.qwen3vl --to-hf PARAMS OUT [--base HF_DIR] [--lora-alpha A] [--dtype bfloat16]
                              [--max-shard-gb 5]

Import: HF_DIR is a Qwen3-VL folder as released (config.json plus `model.safetensors` or sharded
`model-0000k-of-0000n.safetensors` with `model.safetensors.index.json`; bf16 or f32). OUT becomes an
Orbax parameter checkpoint (ipjax/checkpoint.py; float32) of `ipjax.vlm.qwen3vl.Qwen3VL`, plus
`hf_config.json` (the source config.json), `conversion_report.json` and the folder's tokenizer,
image-processor and chat-template files (`COPIED_FILES`: what the Flax VLM needs at inference, so
`ipjax.predict --vlm OUT` runs without torch). Strict: every tensor of the
base model (`model.visual.*`, `model.language_model.*`) must be present with its shape and is used
exactly once; missing, unexpected and mis-shaped keys are all listed. `lm_head.weight` (absent when
the embeddings are tied, as in the 4B) is skipped: the fusion never reads logits.

Export (`--to-hf`): PARAMS is such a checkpoint, or a trained LoRA model's parameters (adapters
`lora_a`/`lora_b` beside the base kernels; they are merged as W + alpha/rank * A B, so `--lora-alpha`
is required). OUT gets safetensors in HF key names and layout (dtype: `--dtype`, default the
config's own, e.g. bfloat16 for the release), the config.json, and, with `--base`, every other file
of the base folder (tokenizer, preprocessor, chat template) and its `lm_head.weight` if it has one;
transformers loads OUT with `Qwen3VLForConditionalGeneration.from_pretrained`. Import then export of
an unchanged checkpoint reproduces the source tensors bit for bit.

Layouts: Linear (out, in) <-> kernel (in, out); the Conv3d patch embedding (O, C, T, P, P) <->
(T, P, P, C, O); embeddings `weight` <-> `embedding`; LayerNorm `weight` <-> `scale`; RMSNorm weights
and names unchanged; the 24 vision blocks and 36 decoder layers are stacked on a leading axis.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from collections.abc import Mapping

import ml_dtypes
import numpy as np
from flax import nnx

from convert.mapping import ConversionError, KeyMap, LeafRule, ModelTable, build_key_maps, check_keys, \
  iter_flax_to_torch, torch_to_flax
from ipjax.vlm.qwen3vl import Qwen3VL, Qwen3VLConfig

QWEN3VL_TABLE = ModelTable(
  renames=(
    ("visual", "model.visual"), ("visual.blocks", "model.visual.blocks"),
    ("language_model", "model.language_model"), ("language_model.layers", "model.language_model.layers"),
  ),
  stacked=("visual.blocks", "language_model.layers"),
  leaf_rules={
    "Embed": {"embedding": LeafRule("weight")},
    "Conv3dPatch": {"kernel": LeafRule("weight", lambda w: w.transpose(2, 3, 4, 1, 0),
                                       lambda w: w.transpose(4, 3, 0, 1, 2)),
                    "bias": LeafRule("bias")},
  },
)
SKIPPED_PREFIXES = ("lm_head.",)
INDEX = "model.safetensors.index.json"
DTYPES = {"float32": np.dtype(np.float32), "bfloat16": np.dtype(ml_dtypes.bfloat16),
          "float16": np.dtype(np.float16)}
SAFETENSORS_DTYPES = {"F32": "float32", "BF16": "bfloat16", "F16": "float16", "F64": "float64"}


def abstract_model(cfg: Qwen3VLConfig) -> Qwen3VL:
  """Shapes only (no memory): the base model (no adapters) whose parameters the HF folder holds."""
  return nnx.eval_shape(lambda: Qwen3VL(cfg, kv_layers=(cfg.text.num_hidden_layers - 1,), rngs=nnx.Rngs(0)))


def key_maps(cfg: Qwen3VLConfig) -> tuple[list[KeyMap], nnx.State]:
  model = abstract_model(cfg)
  return build_key_maps(model, QWEN3VL_TABLE), nnx.state(model, nnx.Param)


class HFFolder:
  """Lazy access to the tensors of an HF folder (one safetensors file or an index of shards), as numpy."""

  def __init__(self, path: str):
    from safetensors import safe_open

    if not os.path.isdir(path):
      raise FileNotFoundError(f"not a folder: {path}")
    cfg_file = os.path.join(path, "config.json")
    if not os.path.isfile(cfg_file):
      raise FileNotFoundError(f"{path}: config.json is missing")
    with open(cfg_file) as f:
      self.config_dict = json.load(f)
    self.path = path
    index, single = os.path.join(path, INDEX), os.path.join(path, "model.safetensors")
    if os.path.isfile(index):
      with open(index) as f:
        weight_map = json.load(f)["weight_map"]
      files = sorted(set(weight_map.values()))
    elif os.path.isfile(single):
      files = ["model.safetensors"]
    else:
      raise FileNotFoundError(f"{path}: neither model.safetensors nor {INDEX}")
    self._files, self._where = {}, {}
    self.shapes, self.dtypes = {}, {}
    for name in files:
      full = os.path.join(path, name)
      if not os.path.isfile(full):
        raise FileNotFoundError(f"{path}: shard {name} named in the index is missing")
      handle = safe_open(full, framework="numpy")
      self._files[name] = handle
      for key in handle.keys():
        if key in self._where:
          raise ConversionError(f"{key} appears in both {self._where[key]} and {name}")
        sl = handle.get_slice(key)
        self._where[key] = name
        self.shapes[key] = tuple(sl.get_shape())
        self.dtypes[key] = SAFETENSORS_DTYPES.get(sl.get_dtype(), sl.get_dtype())

  def __getitem__(self, key: str) -> np.ndarray:
    return self._files[self._where[key]].get_tensor(key)

  def config(self) -> Qwen3VLConfig:
    return Qwen3VLConfig.from_hf(self.config_dict)


def import_hf(folder: HFFolder | str) -> tuple[dict[tuple[str, ...], np.ndarray], dict, Qwen3VLConfig]:
  """An HF Qwen3-VL folder -> ({ipjax path: float32 array}, strict report, config)."""
  folder = HFFolder(folder) if isinstance(folder, str) else folder
  cfg = folder.config()
  maps, abstract = key_maps(cfg)
  report = check_keys(maps, folder.shapes, SKIPPED_PREFIXES)
  params = torch_to_flax(maps, folder.__getitem__, abstract)
  report["params"] = int(sum(v.size for v in params.values()))
  report["source_dtypes"] = sorted(set(folder.dtypes.values()))
  return params, report, cfg


def merge_adapters(params: Mapping[tuple[str, ...], np.ndarray], lora_alpha: float | None
                   ) -> dict[tuple[str, ...], np.ndarray]:
  """Base parameters of a (possibly) LoRA-adapted checkpoint: adapters merged into their kernels."""
  from ipjax.vlm.lora import is_adapter, merge_lora

  a = [p for p in params if str(p[-1]) == "lora_a"]
  if not a:
    return {tuple(p): v for p, v in params.items()}
  if lora_alpha is None:
    raise ValueError(f"the checkpoint has {len(a)} LoRA adapters: pass --lora-alpha (scale = alpha / rank)")
  ranks = {np.shape(params[p])[-1] for p in a}
  if len(ranks) != 1:
    raise ValueError(f"adapters of different ranks {sorted(ranks)}")
  scale = float(lora_alpha) / ranks.pop()
  merged = merge_lora(params, scale)
  assert not any(is_adapter(p) for p in merged)
  return merged


def _shard_plan(maps: list[KeyMap], itemsize: int, max_bytes: int) -> list[list[KeyMap]]:
  shards, size = [[]], 0
  for m in maps:
    n = int(np.prod(m.torch_shape)) * itemsize
    if shards[-1] and size + n > max_bytes:
      shards.append([])
      size = 0
    shards[-1].append(m)
    size += n
  return shards


def export_hf(params: Mapping[tuple[str, ...], np.ndarray], config_dict: Mapping, out: str, *,
              base: str | None = None, dtype: str | None = None, lora_alpha: float | None = None,
              max_shard_bytes: int = 5 * 2 ** 30, progress=None) -> dict:
  """Writes an HF Qwen3-VL folder to `out` (must not exist yet, or be empty). Returns a small report."""
  from safetensors.numpy import save_file

  cfg = Qwen3VLConfig.from_hf(config_dict)
  base_params = merge_adapters(params, lora_alpha)
  maps, abstract = key_maps(cfg)
  want = {tuple(str(x) for x in p): tuple(v.shape) for p, v in nnx.to_flat_state(abstract)}
  got = {tuple(map(str, p)): tuple(np.shape(v)) for p, v in base_params.items()}
  missing, extra = sorted(set(want) - set(got)), sorted(set(got) - set(want))
  bad = sorted(p for p in set(want) & set(got) if want[p] != got[p])
  if missing or extra or bad:
    fmt = lambda ps: ", ".join(".".join(p) for p in ps[:5]) + (" ..." if len(ps) > 5 else "")
    raise ConversionError(f"parameters do not match the config: {len(missing)} missing ({fmt(missing)}), "
                          f"{len(extra)} unexpected ({fmt(extra)}), {len(bad)} mis-shaped ({fmt(bad)})")
  name = dtype or config_dict.get("dtype") or config_dict.get("torch_dtype") or "float32"
  if name not in DTYPES:
    raise ValueError(f"--dtype {name}: choose one of {sorted(DTYPES)}")
  np_dtype = DTYPES[name]
  if os.path.exists(out) and os.listdir(out):
    raise FileExistsError(f"output exists and is not empty, not overwriting: {out}")
  os.makedirs(out, exist_ok=True)

  extra_tensors = {}
  if base is not None:
    src = HFFolder(base)
    extra_tensors = {k: src[k] for k in src.shapes if k.startswith(SKIPPED_PREFIXES)}
    for entry in os.listdir(base):  # tokenizer, processor, chat template, generation config ...
      full = os.path.join(base, entry)
      if os.path.isfile(full) and not entry.endswith(".safetensors") and entry not in (INDEX, "config.json"):
        shutil.copy2(full, os.path.join(out, entry))
  cfg_out = dict(config_dict)
  cfg_out["dtype"] = name
  cfg_out.pop("torch_dtype", None)
  with open(os.path.join(out, "config.json"), "w") as f:
    json.dump(cfg_out, f, indent=2)

  flat = {tuple(map(str, p)): v for p, v in base_params.items()}
  shards = _shard_plan(maps, np_dtype.itemsize, max_shard_bytes)
  n = len(shards)
  names = ["model.safetensors"] if n == 1 else [f"model-{i + 1:05d}-of-{n:05d}.safetensors" for i in range(n)]
  weight_map, total = {}, 0
  for i, (shard, fname) in enumerate(zip(shards, names)):
    tensors = {k: np.ascontiguousarray(v.astype(np_dtype)) for k, v in iter_flax_to_torch(shard, flat)}
    if i == n - 1:  # tensors the model does not hold (an untied lm_head) ride in the last shard
      tensors.update({k: np.ascontiguousarray(v) for k, v in extra_tensors.items()})
    save_file(tensors, os.path.join(out, fname), metadata={"format": "pt"})
    for k, v in tensors.items():
      weight_map[k] = fname
      total += v.nbytes
    if progress is not None:
      progress(i + 1, n)
  if n > 1:
    with open(os.path.join(out, INDEX), "w") as f:
      index = {"metadata": {"total_size": total}, "weight_map": dict(sorted(weight_map.items()))}
      json.dump(index, f, indent=2)
  return {"tensors": len(weight_map), "bytes": total, "shards": n, "dtype": name}


# Tokenizer, image-processor and chat-template files an import copies beside the parameters, so the
# converted folder alone feeds the Flax VLM at inference (ipjax.vlm.flax_kv); config.json is not among them
# (a converted folder keeps the source config as hf_config.json, which is how it is told from an HF folder).
COPIED_FILES = ("tokenizer.json", "tokenizer_config.json", "preprocessor_config.json",
                "special_tokens_map.json", "vocab.json", "merges.txt", "chat_template.json",
                "chat_template.jinja", "generation_config.json")


def copy_processor_files(src: str, out: str) -> list[str]:
  """Copies the COPIED_FILES the HF folder `src` has into `out`; returns their names."""
  copied = [n for n in COPIED_FILES if os.path.isfile(os.path.join(src, n))]
  for name in copied:
    shutil.copy2(os.path.join(src, name), os.path.join(out, name))
  return copied


def _import_cli(args) -> int:
  from ipjax.checkpoint import save_params

  if os.path.exists(args.out):
    raise FileExistsError(f"output exists, not overwriting: {args.out}")
  t0 = time.time()
  folder = HFFolder(args.src)
  params, report, _ = import_hf(folder)
  save_params(args.out, params)
  with open(os.path.join(args.out, "hf_config.json"), "w") as f:
    json.dump(folder.config_dict, f, indent=2)
  report.update(source=os.path.abspath(args.src), seconds=round(time.time() - t0, 1))
  with open(os.path.join(args.out, "conversion_report.json"), "w") as f:
    json.dump(report, f, indent=2)
  copy_processor_files(args.src, args.out)
  print(f"converted {report['used']} tensors ({report['params']:,} params), skipped {report['skipped']} "
        f"(lm_head) -> {args.out} in {report['seconds']} s")
  return 0


def _export_cli(args) -> int:
  from tqdm import tqdm

  from ipjax.checkpoint import load_params

  cfg_file = os.path.join(args.base, "config.json") if args.base else os.path.join(args.src, "hf_config.json")
  if not os.path.isfile(cfg_file):
    raise FileNotFoundError(f"no config: {cfg_file} (pass --base HF_DIR)")
  with open(cfg_file) as f:
    config_dict = json.load(f)
  params = load_params(args.src)
  bars = []

  def progress(i, n):  # the bar starts with the first shard, so input errors stay one line
    if not bars:
      bars.append(tqdm(total=n, desc="writing shards", unit="shard"))
    bars[0].update(1)

  try:
    report = export_hf(params, config_dict, args.out, base=args.base, dtype=args.dtype,
                       lora_alpha=args.lora_alpha, max_shard_bytes=int(args.max_shard_gb * 2 ** 30),
                       progress=progress)
  finally:
    for bar in bars:
      bar.close()
  print(f"wrote {report['tensors']} tensors ({report['bytes'] / 1e9:.2f} GB {report['dtype']}, "
        f"{report['shards']} shard(s)) -> {args.out}")
  return 0


def main(argv: list[str] | None = None) -> int:
  parser = argparse.ArgumentParser(prog="python -m convert.qwen3vl", description=__doc__.split("\n\n")[0])
  parser.add_argument("src", help="HF Qwen3-VL folder (import) or an ipjax parameter checkpoint (--to-hf)")
  parser.add_argument("out", help="output: Orbax checkpoint folder (import) or HF folder (--to-hf)")
  parser.add_argument("--to-hf", action="store_true", help="export ipjax parameters to an HF folder")
  parser.add_argument("--base", help="--to-hf: HF folder to take config.json, tokenizer/processor files and "
                                     "lm_head from (default: the checkpoint's hf_config.json only)")
  parser.add_argument("--lora-alpha", type=float, help="--to-hf: LoRA alpha of the adapters to merge")
  parser.add_argument("--dtype", choices=sorted(DTYPES), help="--to-hf: tensor dtype (default: the config's)")
  parser.add_argument("--max-shard-gb", type=float, default=5.0, help="--to-hf: shard size limit")
  args = parser.parse_args(argv)
  try:
    return _export_cli(args) if args.to_hf else _import_cli(args)
  except (ConversionError, FileNotFoundError, FileExistsError, ValueError, KeyError, OSError) as e:
    msg = " ".join(line.strip() for line in str(e).splitlines()) or type(e).__name__
    print(f"convert.qwen3vl: error: {msg[:600]}{' ...' if len(msg) > 600 else ''}", file=sys.stderr)
    return 1


if __name__ == "__main__":
  sys.exit(main())
