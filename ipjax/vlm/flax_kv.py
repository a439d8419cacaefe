"""The VLM's keys and values at inference from the Flax Qwen3-VL, inside the jitted forward, without torch.

Two backends compute the KV that `ipjax.predict`, `ipjax.evaluate` and `ipjax.closed_loop` fuse
(`--vlm-backend`):

  flax   the Flax Qwen3-VL (`ipjax.vlm.qwen3vl`) runs inside the jitted forward with the geometric model,
         one program; the host side (tokenizer, image patches) is numpy (`ipjax.vlm.processor`), so torch
         and transformers are never imported.
  torch  transformers' Qwen3-VL computes the KV on the host first (`ipjax.vlm.hf_kv`, the precompute job's
         code), then the geometric model runs.

Which folder is which (`folder_kind`): a converted VLM (`python -m convert.qwen3vl HF_DIR OUT`, or a
post-training run's WORKDIR/vlm) is an Orbax parameter checkpoint with `hf_config.json` beside it and no
`config.json`; a Hugging Face folder has `config.json` and safetensors. Without `--vlm-backend` a
converted folder runs on flax and an HF folder on torch (what it did before). `flax` also takes an HF
folder (its safetensors imported by `ipjax.vlm.hf_checkpoint.import_hf`, no torch); `torch` needs an HF folder.

A converted folder's tokenizer and image-processor files (`processor.PROCESSOR_FILES`) are its own (the
converter copies them), else those of the HF folder it was made from (`conversion_report.json`'s
`source`, a post-training run's `lora.json` `base`). A post-training `vlm/` holds LoRA adapters beside
the base weights: they are merged at load (W + alpha / rank * A B, `ipjax.vlm.hf_checkpoint.merge_adapters`), as
its `vlm_hf/` export is.

What the VLM sees is what the torch backend gives it: the prompt of `prompt.build_prompt` over all
observed frames of the request (start, context), the image policy's resize, the precompute job's token
layout, through `inloop.sample_inputs` (post-training's fixed-size inputs). In the program
(`program_kv`), the KV of the frames the geometric batch keeps (all of them unless a sample has more than
the batch's frame slots: then the loader's subsampling, `pipeline.kept_observed`) is gathered into the
loader's `kv_*` keys and rounded to bfloat16, the dtype the model was trained on and the torch backend
hands over, so both backends feed the geometric model the same arrays up to float32 differences
between the two VLM implementations.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Mapping, Sequence

import numpy as np

from ipjax.grids import VLM_MAX_TOKENS, VLM_MIN_TOKENS
from ipjax.vlm.prompt import VLMError

BACKENDS = ("flax", "torch")
CONVERTED_CONFIG = "hf_config.json"  # what convert.qwen3vl writes beside the Orbax parameters
HF_CONFIG = "config.json"
ORBAX_MARKERS = ("_CHECKPOINT_METADATA", "_METADATA")
DTYPES = ("fp32", "bf16")
SEQ_BUCKET = 32  # the Flax VLM's prompt length is padded to a multiple of this (few program shapes)


def folder_kind(path: str) -> str:
  """"hf" (a Hugging Face Qwen3-VL folder) or "converted" (Orbax parameters of convert.qwen3vl)."""
  if not os.path.isdir(path):
    raise VLMError(f"--vlm {path}: not a folder")
  if os.path.isfile(os.path.join(path, HF_CONFIG)):
    return "hf"
  if os.path.isfile(os.path.join(path, CONVERTED_CONFIG)) and any(
      os.path.exists(os.path.join(path, m)) for m in ORBAX_MARKERS):
    return "converted"
  raise VLMError(f"--vlm {path}: neither a Hugging Face Qwen3-VL folder ({HF_CONFIG}) nor a converted one "
                 f"(Orbax parameters with {CONVERTED_CONFIG}, from python -m convert.qwen3vl)")


def resolve_backend(path: str, requested: str | None = None) -> str:
  """The backend for the VLM folder `path`: `requested`, checked, or the folder's default (module
  docstring)."""
  if requested is not None and requested not in BACKENDS:
    raise VLMError(f"--vlm-backend {requested}: use one of {list(BACKENDS)}")
  kind = folder_kind(path)
  if requested is None:
    return "flax" if kind == "converted" else "torch"
  if requested == "torch" and kind == "converted":
    raise VLMError(f"--vlm-backend torch needs a Hugging Face folder, and {path} is a converted (Orbax) VLM: "
                   "use --vlm-backend flax, or export it with python -m convert.qwen3vl --to-hf")
  return requested


def _source_folders(path: str) -> list[str]:
  """The HF folders a converted VLM came from, as its conversion report or LoRA record name them."""
  out = []
  for name, key in (("conversion_report.json", "source"), ("lora.json", "base")):
    file = os.path.join(path, name)
    if os.path.isfile(file):
      try:
        with open(file) as f:
          src = json.load(f).get(key)
      except (OSError, json.JSONDecodeError, AttributeError):
        src = None
      if isinstance(src, str):
        out.append(src)
  return out


def processor_folder(path: str) -> str:
  """Where the tokenizer and image-processor files of the VLM folder `path` are (module docstring)."""
  from ipjax.vlm.processor import PREPROCESSOR_CONFIG, TOKENIZER_FILE
  need = (TOKENIZER_FILE, PREPROCESSOR_CONFIG)
  candidates = [path] + (_source_folders(path) if folder_kind(path) == "converted" else [])
  for folder in candidates:
    if all(os.path.isfile(os.path.join(folder, n)) for n in need):
      return folder
  where = " nor in " + ", ".join(candidates[1:]) if candidates[1:] else ""
  raise VLMError(f"--vlm {path}: no {' and '.join(need)} here{where}; copy them from the Hugging Face folder "
                 "the VLM was converted from")


@dataclasses.dataclass
class FlaxVLM:
  """A loaded Flax Qwen3-VL for inference: the module and its host processing (`inloop._Processing`)."""

  model: object  # ipjax.vlm.qwen3vl.Qwen3VL, kv_layers = the fused layers
  proc: object  # ipjax.vlm.inloop._Processing: the torch-free processor, image policy, special ids, config
  path: str
  kind: str  # "hf" or "converted"

  @property
  def processor(self):
    return self.proc.processor

  @property
  def policy(self):
    return self.proc.policy

  @property
  def num_layers(self) -> int:
    return int(self.proc.cfg.text.num_hidden_layers)

  @property
  def kv_heads(self) -> int:
    return int(self.proc.cfg.text.num_key_value_heads)

  @property
  def head_dim(self) -> int:
    return int(self.proc.cfg.text.head_dim)


def read_config(path: str):
  """The Qwen3VLConfig of a VLM folder of either kind."""
  from ipjax.vlm.qwen3vl import Qwen3VLConfig
  name = HF_CONFIG if folder_kind(path) == "hf" else CONVERTED_CONFIG
  try:
    return Qwen3VLConfig.from_pretrained(os.path.join(path, name))
  except (OSError, ValueError, KeyError, TypeError) as e:
    raise VLMError(f"--vlm {path}: {name}: {' '.join(str(e).split())[:300]}") from None


def load_params(path: str) -> dict[tuple[str, ...], np.ndarray]:
  """The base VLM's parameters {path: float32 array} of a folder of either kind, LoRA adapters merged."""
  from ipjax.weights.mapping import ConversionError
  from ipjax.vlm.hf_checkpoint import import_hf, merge_adapters
  if folder_kind(path) == "hf":
    try:
      return import_hf(path)[0]
    except (ConversionError, FileNotFoundError, ValueError, KeyError) as e:
      raise VLMError(f"--vlm {path}: {' '.join(str(e).split())[:400]}") from None
  from ipjax.checkpoint import load_params as load_orbax
  try:
    params = load_orbax(path)
  except Exception as e:  # noqa: BLE001 -- Orbax raises many types for a missing or damaged checkpoint
    raise VLMError(f"--vlm {path}: cannot read the parameters ({type(e).__name__}: "
                   f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
  alpha = None
  if any(p[-1] == "lora_a" for p in params):
    file = os.path.join(path, "lora.json")
    try:
      with open(file) as f:
        alpha = float(json.load(f)["alpha"])
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
      raise VLMError(f"--vlm {path}: LoRA adapters but no readable alpha in {file}") from None
  try:
    return {p: np.asarray(v, np.float32) for p, v in merge_adapters(params, alpha).items()}
  except ValueError as e:
    raise VLMError(f"--vlm {path}: {e}") from None


def load(path: str, layers: Sequence[int], max_tokens: int = VLM_MAX_TOKENS, min_tokens: int = VLM_MIN_TOKENS,
         dtype: str = "fp32") -> FlaxVLM:
  """A VLM folder of either kind as a Flax Qwen3-VL returning the KV of `layers`, with its processing.

  dtype: the compute dtype, "fp32" or "bf16" (parameters stay float32; the KV is rounded to bf16 anyway).
  """
  import jax.numpy as jnp

  from ipjax.model.init import from_params
  from ipjax.vlm.inloop import _Processing
  from ipjax.vlm.processor import Processor
  from ipjax.vlm.prompt import policy_for, special_ids
  from ipjax.vlm.qwen3vl import Qwen3VL

  if dtype not in DTYPES:
    raise VLMError(f"--vlm-dtype {dtype}: use one of {list(DTYPES)}")
  kind = folder_kind(path)
  cfg = read_config(path)
  n = cfg.text.num_hidden_layers
  if not layers or min(layers) < 0 or max(layers) >= n:
    raise VLMError(f"--vlm {path}: {n} decoder layers, but the model reads layers {list(layers)}")
  processor = Processor.from_folder(processor_folder(path))
  ids = special_ids(processor)
  if (cfg.image_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) != \
      (ids.image_pad, ids.vision_start, ids.vision_end):
    raise VLMError(f"--vlm {path}: config token ids (image {cfg.image_token_id}, vision_start "
                   f"{cfg.vision_start_token_id}, vision_end {cfg.vision_end_token_id}) disagree with the "
                   "tokenizer")
  params = load_params(path)
  compute = jnp.float32 if dtype == "fp32" else jnp.bfloat16
  try:
    model = from_params(lambda rngs: Qwen3VL(cfg, kv_layers=tuple(layers), dtype=compute, rngs=rngs), params)
  except KeyError as e:
    raise VLMError(f"--vlm {path}: the weights do not fit its config ({e})") from None
  proc = _Processing(processor, policy_for(processor, max_tokens, min_tokens), ids, cfg)
  return FlaxVLM(model=model, proc=proc, path=path, kind=kind)


# ---------------------------------------------------------------------------------------------- host side

@dataclasses.dataclass
class VLMInputs:
  """The Flax VLM's host inputs for a batch of samples (`vlm_*` arrays `[B, ...]`, ipjax/vlm/inloop.py),
  in place of computed KV: what `Predictor.vlm_kv` returns with the Flax backend."""

  arrays: dict[str, np.ndarray]


def host_inputs(vlm: FlaxVLM, samples: Sequence, order: str, text_tokens: Sequence[int],
                text_bucket: int, image_tokens: int | None = None) -> VLMInputs:
  """`inloop.sample_inputs` of each sample's observed frames and instruction, padded to shared sizes: S =
  the most observed frames, Ti = the policy's tokens per frame, Tt = the longest instruction rounded up to
  a multiple of `text_bucket` (as the torch backend pads its KV, so both give one program shape), and the
  prompt length L = S (Ti + 2) + the longest instruction + 16 (the turn's tokens) rounded up to a multiple
  of SEQ_BUCKET: the VLM runs over L tokens, so it is not padded to Tt's slack.

  samples: `ipjax.data.schema.Sample`s; text_tokens: each instruction's token count; image_tokens: pad Ti up to
  this (the caller's bucket, so nearby frame sizes share one program; padded tokens are masked).
  """
  from ipjax.vlm.inloop import VLMInputSpec, sample_inputs
  policy = vlm.policy
  s, ti, longest = max(x.num_observed for x in samples), max(policy.tokens(*x.frame_size) for x in samples), \
      max(text_tokens)
  ti = max(ti, image_tokens or 0)
  tt = max(text_bucket, -(-longest // text_bucket) * text_bucket)
  seq = -(-(s * (ti + 2) + longest + 16) // SEQ_BUCKET) * SEQ_BUCKET
  spec = VLMInputSpec(path=vlm.path, max_frames=s, max_image_tokens=ti, max_text_tokens=tt,
                      max_tokens=policy.max_tokens, min_tokens=policy.min_tokens, max_seq_len=seq,
                      prompt_order=order)
  per = [sample_inputs(s.observed_images(), s.instruction_json(), spec, vlm.proc) for s in samples]
  return VLMInputs({k: np.stack([p[k] for p in per]) for k in per[0]})


def frame_keep(num_observed: Sequence[int], slots: int) -> dict[str, np.ndarray]:
  """Which of each sample's observed frames' KV fill the geometric batch's `slots` frame slots:
  vlm_keep int32 [B, slots] (indices into the VLM's frames), vlm_keep_valid bool [B, slots]."""
  from ipjax.data.pipeline import kept_observed
  keep = np.zeros((len(num_observed), slots), np.int32)
  valid = np.zeros((len(num_observed), slots), bool)
  for b, n in enumerate(num_observed):
    idx = kept_observed(n, slots, None) if n > slots else np.arange(n)
    keep[b, :len(idx)], valid[b, :len(idx)] = idx, True
  return {"vlm_keep": keep, "vlm_keep_valid": valid}


# ---------------------------------------------------------------------------------------------- on device

def program_kv(vlm, batch: Mapping) -> dict:
  """Inside jit: the Flax Qwen3-VL `vlm` on the batch's `vlm_*` inputs -> the loader's stored-KV keys for the
  kept frames (`frame_keep`): kv_image_k/v bfloat16 `[B, L, S, Ti, kv_heads, head_dim]`, kv_image_mask
  `[B, S, Ti]`, kv_image_grid `[B, S, 2]`, kv_text_k/v bfloat16 `[B, L, Tt, kv_heads, head_dim]`,
  kv_text_mask `[B, Tt]`; zero where padded."""
  import jax.numpy as jnp

  from ipjax.vlm.inloop import vlm_kv
  kv = vlm_kv(vlm, batch)
  keep, valid = batch["vlm_keep"], batch["vlm_keep_valid"]
  mask = jnp.take_along_axis(kv["kv_image_mask"], keep[:, :, None], axis=1) & valid[:, :, None]
  grid = jnp.take_along_axis(kv["kv_image_grid"], keep[:, :, None], axis=1) * valid[:, :, None]
  out = {"kv_image_mask": mask, "kv_image_grid": grid, "kv_text_mask": kv["kv_text_mask"]}
  for name in ("k", "v"):
    x = jnp.take_along_axis(kv[f"kv_image_{name}"], keep[:, None, :, None, None, None], axis=2)
    # bfloat16 as stored KV (round to nearest even, as torch's cast): what the model was trained on.
    out[f"kv_image_{name}"] = jnp.where(mask[:, None, :, :, None, None], x, 0).astype(jnp.bfloat16)
    out[f"kv_text_{name}"] = kv[f"kv_text_{name}"].astype(jnp.bfloat16)
  return out
