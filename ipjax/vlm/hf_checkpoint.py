"""Qwen3-VL's weights: the HF name table, strict import of a Hugging Face folder, and export of
(LoRA-merged) parameters back to one (command line: `python -m convert.qwen3vl`, convert/qwen3vl.py).

Import (`import_hf`, `python -m convert.qwen3vl HF_DIR OUT`): HF_DIR is a Qwen3-VL folder as released (config.json plus `model.safetensors` or sharded
`model-0000k-of-0000n.safetensors` with `model.safetensors.index.json`; bf16 or f32). OUT becomes an
Orbax parameter checkpoint (ipjax/checkpoint.py) of `ipjax.vlm.qwen3vl.Qwen3VL` in the source's dtype
(bf16 stays bf16; loaders convert it to float32 exactly), plus
`hf_config.json` (the source config.json), `conversion_report.json` and the folder's tokenizer,
image-processor and chat-template files (`COPIED_FILES`: what the Flax VLM needs at inference, so
`ipjax.predict --vlm OUT` runs without torch). Strict: every tensor of the
base model (`model.visual.*`, `model.language_model.*`) must be present with its shape and is used
exactly once; missing, unexpected and mis-shaped keys are all listed. `lm_head.weight` (absent when
the embeddings are tied, as in the 4B) is skipped: the fusion never reads logits.

Memory: the source is read one tensor at a time without mapping it, each output leaf is built once in
its final dtype, and the export reads the checkpoint leaf by leaf and writes each shard tensor by
tensor, so an import peaks near the checkpoint's size and an export well below it.

Export (`export_hf`, `--to-hf`): PARAMS is such a checkpoint, or a trained LoRA model's parameters (adapters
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

import itertools
import json
import os
import shutil
from collections.abc import Mapping

import ml_dtypes
import numpy as np
from flax import nnx

from ipjax.weights.mapping import ConversionError, KeyMap, LeafRule, ModelTable, check_keys, \
  iter_flax_to_torch, leaf_shapes, model_key_maps, source_dtypes, torch_to_flax
from ipjax.weights.tensor_files import SafetensorsFile, write_safetensors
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


def abstract_model(cfg: Qwen3VLConfig) -> Qwen3VL:
  """Shapes only (no memory): the base model (no adapters) whose parameters the HF folder holds."""
  return nnx.eval_shape(lambda: Qwen3VL(cfg, kv_layers=(cfg.text.num_hidden_layers - 1,), rngs=nnx.Rngs(0)))


def key_maps(cfg: Qwen3VLConfig) -> tuple[list[KeyMap], nnx.State]:
  return model_key_maps(abstract_model(cfg), QWEN3VL_TABLE)


class HFFolder:
  """The tensors of an HF folder (one safetensors file or an index of shards), read one at a time into
  fresh numpy arrays of their stored dtype (ipjax.weights.tensor_files.SafetensorsFile: no mapping, so
  nothing of the source stays resident)."""

  def __init__(self, path: str):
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
    self._files: dict[str, SafetensorsFile] = {}
    self._where: dict[str, str] = {}
    self.shapes: dict[str, tuple[int, ...]] = {}
    self.dtypes: dict[str, str] = {}  # numpy dtype names: "bfloat16", "float32", ...
    for name in files:
      full = os.path.join(path, name)
      if not os.path.isfile(full):
        raise FileNotFoundError(f"{path}: shard {name} named in the index is missing")
      handle = SafetensorsFile(full)
      self._files[name] = handle
      for key in handle.keys():
        if key in self._where:
          raise ConversionError(f"{key} appears in both {self._where[key]} and {name}")
        self._where[key] = name
        self.shapes[key] = handle.shapes[key]
        self.dtypes[key] = handle.dtypes[key].name

  def dtype(self, key: str) -> np.dtype:
    return self._files[self._where[key]].dtypes[key]

  def __getitem__(self, key: str) -> np.ndarray:
    return self._files[self._where[key]].read(key)

  def config(self) -> Qwen3VLConfig:
    return Qwen3VLConfig.from_hf(self.config_dict)


def import_hf(folder: HFFolder | str, keep_dtype: bool = False
              ) -> tuple[dict[tuple[str, ...], np.ndarray], dict, Qwen3VLConfig]:
  """An HF Qwen3-VL folder -> ({ipjax path: array}, strict report, config).

  The arrays are float32, or with `keep_dtype` each in its source tensors' dtype (bf16 stays bf16: what
  `python -m convert.qwen3vl` stores, half the memory and disk of float32, converted exactly on load).
  Each is built once in that dtype, reading one source tensor at a time.
  """
  folder = HFFolder(folder) if isinstance(folder, str) else folder
  cfg = folder.config()
  maps, abstract = key_maps(cfg)
  report = check_keys(maps, folder.shapes, SKIPPED_PREFIXES)
  dtypes = source_dtypes(maps, {k: DTYPES.get(d, np.dtype(np.float32)) for k, d in folder.dtypes.items()}) \
      if keep_dtype else None
  params = torch_to_flax(maps, folder.__getitem__, abstract, dtypes)
  report["params"] = int(sum(v.size for v in params.values()))
  report["source_dtypes"] = sorted(set(folder.dtypes.values()))
  return params, report, cfg


class MergedParams(Mapping):
  """The base parameters of a LoRA-adapted {path: array} (a dict or an `ipjax.checkpoint.ParamReader`):
  the adapters are left out and each adapted kernel is merged when it is read (W + scale * A B,
  `ipjax.vlm.lora.merge_lora`), the last merge kept, so a lazily read checkpoint stays lazy. `shapes`
  comes from the source's shapes, without reading arrays."""

  def __init__(self, params: Mapping[tuple[str, ...], np.ndarray], scale: float):
    from ipjax.vlm.lora import is_adapter

    self._params, self.scale = params, float(scale)
    shapes = leaf_shapes(params)
    self.shapes = {p: s for p, s in shapes.items() if not is_adapter(p)}
    self._adapted = {p[:-1] + ("kernel",) for p in shapes if str(p[-1]) == "lora_a"}
    for kernel in sorted(self._adapted):
      if kernel not in self.shapes:
        raise KeyError(f"adapter {'.'.join(kernel[:-1])}.lora_a has no base kernel")
    self._last: tuple[tuple[str, ...] | None, np.ndarray | None] = (None, None)

  def __getitem__(self, path: tuple[str, ...]) -> np.ndarray:
    from ipjax.vlm.lora import merge_lora

    path = tuple(path)
    if path not in self.shapes:
      raise KeyError(path)
    if path not in self._adapted:
      return self._params[path]
    if self._last[0] != path:
      self._last = (None, None)  # released before the next merge
      base = path[:-1]
      part = {p: self._params[p] for p in (path, base + ("lora_a",), base + ("lora_b",))}
      self._last = (path, merge_lora(part, self.scale)[path])
    return self._last[1]

  def __iter__(self):
    return iter(self.shapes)

  def __len__(self) -> int:
    return len(self.shapes)


def merge_adapters(params: Mapping[tuple[str, ...], np.ndarray], lora_alpha: float | None
                   ) -> Mapping[tuple[str, ...], np.ndarray]:
  """Base parameters of a (possibly) LoRA-adapted checkpoint: adapters merged into their kernels as each
  is read (`MergedParams`); without adapters, `params` itself."""
  shapes = leaf_shapes(params)
  a = [p for p in shapes if str(p[-1]) == "lora_a"]
  if not a:
    return params
  if lora_alpha is None:
    raise ValueError(f"the checkpoint has {len(a)} LoRA adapters: pass --lora-alpha (scale = alpha / rank)")
  ranks = {shapes[p][-1] for p in a}
  if len(ranks) != 1:
    raise ValueError(f"adapters of different ranks {sorted(ranks)}")
  return MergedParams(params, float(lora_alpha) / ranks.pop())


def shard_plan(maps: list[KeyMap], itemsize: int, max_bytes: int) -> list[list[KeyMap]]:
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
  """Writes an HF Qwen3-VL folder to `out` (must not exist yet, or be empty). Returns a small report.

  `params` is a dict or an `ipjax.checkpoint.ParamReader` (read leaf by leaf, in the order the shards
  are written); each shard is streamed tensor by tensor (`ipjax.weights.tensor_files.write_safetensors`),
  so beyond `params` itself at most one stacked leaf (and one tensor) is held.
  """
  cfg = Qwen3VLConfig.from_hf(config_dict)
  base_params = merge_adapters(params, lora_alpha)
  maps, abstract = key_maps(cfg)
  want = {tuple(str(x) for x in p): tuple(v.shape) for p, v in nnx.to_flat_state(abstract)}
  got = leaf_shapes(base_params)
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

  src, extra_keys = None, []
  if base is not None:
    src = HFFolder(base)
    extra_keys = [k for k in src.shapes if k.startswith(SKIPPED_PREFIXES)]
    for entry in os.listdir(base):  # tokenizer, processor, chat template, generation config ...
      full = os.path.join(base, entry)
      if os.path.isfile(full) and not entry.endswith(".safetensors") and entry not in (INDEX, "config.json"):
        shutil.copy2(full, os.path.join(out, entry))
  cfg_out = dict(config_dict)
  cfg_out["dtype"] = name
  cfg_out.pop("torch_dtype", None)
  with open(os.path.join(out, "config.json"), "w") as f:
    json.dump(cfg_out, f, indent=2)

  shards = shard_plan(maps, np_dtype.itemsize, max_shard_bytes)
  n = len(shards)
  names = ["model.safetensors"] if n == 1 else [f"model-{i + 1:05d}-of-{n:05d}.safetensors" for i in range(n)]
  weight_map, total = {}, 0
  for i, (shard, fname) in enumerate(zip(shards, names)):
    specs = [(m.torch_key, m.torch_shape, np_dtype) for m in shard]
    tensors = iter_flax_to_torch(shard, base_params)
    if i == n - 1 and extra_keys:  # tensors the model does not hold (an untied lm_head) ride in the last shard
      specs += [(k, src.shapes[k], src.dtype(k)) for k in extra_keys]
      tensors = itertools.chain(tensors, ((k, src[k]) for k in extra_keys))
    write_safetensors(os.path.join(out, fname), specs, tensors, metadata={"format": "pt"})
    for k, shape, dt in specs:
      weight_map[k] = fname
      total += int(np.prod(shape, dtype=np.int64)) * np.dtype(dt).itemsize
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
