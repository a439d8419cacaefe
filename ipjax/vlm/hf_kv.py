"""Keys and values of chosen Qwen3-VL decoder layers, captured from transformers with forward hooks.

For decoder layer l, with h the output of its `input_layernorm` (transformers' Qwen3VLTextAttention):
  K = k_norm(k_proj(h))  [B, S, kv_heads, head_dim]   (per-head RMSNorm, *before* M-RoPE)
  V = v_proj(h)          [B, S, kv_heads, head_dim]
without the GQA repeat. These are what the fusion cross-attends to (paper eq. 1-2), and they carry no
absolute M-RoPE position, so the geometric model can give them its own 2D/1D rotary positions. The
model's KV cache would hold rotated keys instead; tests check cache == M-RoPE(our K).

The prompt is Qwen3-VL's chat-template rendering of one user turn holding every observed frame in
order and then the instruction JSON (no system prompt, no generation prompt: tokens after the
instruction cannot change its KV in a causal model):
  <|im_start|>user\\n<|vision_start|><|image_pad|><|vision_end|>...(one per frame){instruction}<|im_end|>\\n
and the processor expands each <|image_pad|> into the frame's h * w tokens (row-major). Slices:
frame i = [s_i, s_i + h_i w_i) with s_i one past the i-th <|vision_start|>; instruction = one past the
last <|vision_end|> up to (not including) the next <|im_end|>.

Prompt order "instruction_first" (a recipe switch, not the paper's) puts the instruction right after the
turn header instead, `<|im_start|>user\\n{instruction}<|vision_start|>...<|vision_end|><|im_end|>\\n`,
so in a causal model the frames' keys and values depend on the words (which object is meant) while the
instruction's no longer see the frames; the instruction is then the tokens between the header and the
first <|vision_start|>. `locate_tokens` reads either order off the tokens.

Only the base `Qwen3VLModel` runs (no LM head), and the forward stops right after the last chosen
layer's V projection, so later layers are never computed.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import ml_dtypes
import numpy as np
import torch
from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.models.qwen3_vl.processing_qwen3_vl import Qwen3VLProcessor

from ipjax.data.kv_store import SampleKV
from ipjax.grids import VLM_MAX_TOKENS, VLM_MIN_TOKENS, VLMImagePolicy

# The prompt, special ids, image policy and token layout are torch-free (the Flax path uses them too);
# they are re-exported here, where the precompute job and its callers have always found them.
from ipjax.vlm.prompt import (PROMPT_ORDERS, USER_HEADER, PolicyMismatch, SpecialIds,  # noqa: F401
                              TokenLayout, VLMError, build_prompt, check_instruction, check_order,
                              locate_tokens, policy_for, special_ids)

DTYPES = {"bf16": torch.bfloat16, "fp32": torch.float32}


class NoVideoQwen3VLProcessor(Qwen3VLProcessor):
  """Qwen3VLProcessor without a video processor.

  The video processor needs torchvision, whose PyPI wheel does not import beside a CPU-only torch;
  images only need the PIL-backed image processor. The base class refuses `video_processor=None`.
  """

  def check_argument_for_proper_class(self, argument_name, argument):
    if argument_name == "video_processor" and argument is None:
      return None
    return super().check_argument_for_proper_class(argument_name, argument)


@dataclasses.dataclass
class VLM:
  """A loaded Qwen3-VL: the base model (eval, no LM head) and what is needed to feed it."""

  model: torch.nn.Module  # transformers Qwen3VLModel
  processor: NoVideoQwen3VLProcessor
  policy: VLMImagePolicy
  ids: SpecialIds
  device: torch.device
  dtype: torch.dtype

  @property
  def text_config(self):
    return self.model.config.text_config

  @property
  def num_layers(self) -> int:
    return int(self.text_config.num_hidden_layers)

  @property
  def kv_heads(self) -> int:
    return int(self.text_config.num_key_value_heads)

  @property
  def head_dim(self) -> int:
    return int(self.text_config.head_dim)


def _check_folder(path: str) -> None:
  if not os.path.isdir(path):
    raise VLMError(f"--vlm {path}: not a folder (a local Hugging Face Qwen3-VL folder is needed; nothing is "
                   f"downloaded)")
  for name in ("config.json", "tokenizer_config.json", "preprocessor_config.json"):
    if not os.path.isfile(os.path.join(path, name)):
      raise VLMError(f"--vlm {path}: {name} is missing")


def load_processor(path: str) -> NoVideoQwen3VLProcessor:
  """Tokenizer + PIL image processor from a local Qwen3-VL folder (real or `ipjax.vlm.tiny`)."""
  _check_folder(path)
  tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
  image_processor = Qwen2VLImageProcessorPil.from_pretrained(path, local_files_only=True)
  return NoVideoQwen3VLProcessor(image_processor, tokenizer, None)


def load_vlm(path: str, device: str = "cpu", dtype: str = "bf16", max_tokens: int = VLM_MAX_TOKENS,
             min_tokens: int = VLM_MIN_TOKENS) -> VLM:
  """Loads a local Qwen3-VL folder (no download) for KV extraction.

  device: "cpu", "cuda" or "cuda:N". dtype: "bf16" or "fp32" (the compute dtype; storage is bf16 anyway).
  """
  if dtype not in DTYPES:
    raise VLMError(f"--dtype {dtype}: use one of {sorted(DTYPES)}")
  processor = load_processor(path)
  full = Qwen3VLForConditionalGeneration.from_pretrained(path, dtype=DTYPES[dtype], local_files_only=True)
  if full.config.model_type != "qwen3_vl":
    raise VLMError(f"--vlm {path}: model_type {full.config.model_type!r}, expected 'qwen3_vl'")
  model = full.model.to(torch.device(device)).eval()  # the base model; the LM head is dropped with `full`
  del full
  ids = special_ids(processor)
  cfg = model.config
  if (cfg.image_token_id, cfg.vision_start_token_id, cfg.vision_end_token_id) != \
      (ids.image_pad, ids.vision_start, ids.vision_end):
    raise VLMError(f"--vlm {path}: config token ids (image {cfg.image_token_id}, vision_start "
                   f"{cfg.vision_start_token_id}, vision_end {cfg.vision_end_token_id}) disagree with the "
                   "tokenizer")
  return VLM(model=model, processor=processor, policy=policy_for(processor, max_tokens, min_tokens), ids=ids,
             device=torch.device(device), dtype=DTYPES[dtype])


def prepare_inputs(vlm: VLM, items: Sequence[tuple[np.ndarray, str]], order: str = "frames_first"):
  """Processor outputs for a batch of (frames uint8 [F, H, W, 3], instruction) pairs, padded on the right;
  `order` of the prompt (module docstring).

  Right padding keeps every valid token at the same index and (causal attention, M-RoPE positions from
  the attention mask) with the same KV as when the sample runs alone.
  """
  texts, images = [], []
  for frames, instruction in items:
    texts.append(build_prompt(vlm.processor, len(frames), instruction, order))
    images.extend(np.ascontiguousarray(f) for f in frames)
  return vlm.processor(text=texts, images=images, padding=True, padding_side="right", return_tensors="pt",
                       size=vlm.policy.processor_size(), input_data_format="channels_last")


class _StopForward(Exception):
  """Raised by the last needed hook to skip the rest of the forward."""


class KVCapture:
  """Context manager: hooks `k_norm` and `v_proj` of the chosen decoder layers of a Qwen3VLModel.

  After the forward, keys[l] and values[l] are [B, S, kv_heads, head_dim] tensors (compute dtype).
  With stop_early=True the forward is cut short after the last chosen layer's V projection; the
  context manager swallows that stop, so `with KVCapture(...) as cap: model(**inputs)` is the whole use.
  """

  def __init__(self, model: torch.nn.Module, layers: Sequence[int], stop_early: bool = False):
    lm = model.language_model
    n = len(lm.layers)
    self.layers = sorted(set(int(l) for l in layers))
    if not self.layers or self.layers[0] < 0 or self.layers[-1] >= n:
      raise VLMError(f"layers {list(layers)}: need indices in [0, {n - 1}]")
    self._model = model
    self._stop_early = stop_early
    self._attn = {l: lm.layers[l].self_attn for l in self.layers}
    self.keys: dict[int, torch.Tensor] = {}
    self.values: dict[int, torch.Tensor] = {}
    self._handles = []

  def _done(self):
    last = self.layers[-1]
    if self._stop_early and last in self.keys and last in self.values:
      raise _StopForward()

  def __enter__(self) -> "KVCapture":
    self.keys.clear()
    self.values.clear()
    for l, attn in self._attn.items():
      head_dim = attn.head_dim

      def on_k(_mod, _inp, out, l=l):
        self.keys[l] = out  # [B, S, kv_heads, head_dim]: k_norm runs on the head-split k_proj output
        self._done()

      def on_v(_mod, _inp, out, l=l, head_dim=head_dim):
        self.values[l] = out.view(*out.shape[:-1], -1, head_dim)
        self._done()

      self._handles.append(attn.k_norm.register_forward_hook(on_k))
      self._handles.append(attn.v_proj.register_forward_hook(on_v))
    return self

  def __exit__(self, exc_type, exc, tb) -> bool:
    for h in self._handles:
      h.remove()
    self._handles.clear()
    return exc_type is _StopForward


def to_numpy(x: torch.Tensor, storage_bf16: bool) -> np.ndarray:
  """A torch tensor as numpy: bf16 (rounded to nearest even by torch) as ml_dtypes.bfloat16, or float32."""
  x = x.detach().cpu()
  if storage_bf16:
    return x.to(torch.bfloat16).contiguous().view(torch.int16).numpy().view(ml_dtypes.bfloat16)
  return x.to(torch.float32).numpy()


@torch.inference_mode()
def extract_kv(vlm: VLM, items: Sequence[tuple[np.ndarray, str]], layers: Sequence[int],
               storage_bf16: bool = True, inputs=None, order: str = "frames_first") -> list[SampleKV]:
  """KV for a batch of (observed frames uint8 [F, H, W, 3], instruction) pairs, in one forward.

  inputs: `prepare_inputs(vlm, items, order)` when already made (e.g. on a loader thread while the model runs).
  """
  if inputs is None:
    inputs = prepare_inputs(vlm, items, order)
  inputs = {k: v.to(vlm.device) if hasattr(v, "to") else v for k, v in inputs.items()}
  with KVCapture(vlm.model, layers, stop_early=True) as cap:
    vlm.model(**inputs, use_cache=False)
  lay = cap.layers
  keys = torch.stack([cap.keys[l] for l in lay])  # [L, B, S, kv_heads, head_dim]
  values = torch.stack([cap.values[l] for l in lay])
  ids = inputs["input_ids"].cpu().numpy()
  mask = inputs["attention_mask"].cpu().numpy().astype(bool)
  grid_thw = inputs["image_grid_thw"].cpu().numpy()
  merge = int(vlm.processor.image_processor.merge_size)
  out, offset = [], 0
  for b, (frames, _) in enumerate(items):
    n = len(frames)
    layout = locate_tokens(ids[b][mask[b]], grid_thw[offset:offset + n], vlm.ids, merge)
    offset += n
    want = vlm.policy.grid(*frames.shape[1:3])
    if np.any(layout.grid != np.asarray(want)):
      raise PolicyMismatch(f"the processor gave token grids {layout.grid.tolist()} for {frames.shape[1]}x"
                           f"{frames.shape[2]} frames, the image policy {list(want)}")
    idx = torch.as_tensor(layout.image_index(), device=keys.device)  # [F, T]
    t0, t1 = layout.text
    out.append(SampleKV(
      layers=tuple(lay),
      image_k=to_numpy(keys[:, b, idx], storage_bf16), image_v=to_numpy(values[:, b, idx], storage_bf16),
      image_grid=layout.grid,
      text_k=to_numpy(keys[:, b, t0:t1], storage_bf16), text_v=to_numpy(values[:, b, t0:t1], storage_bf16),
      exact=not storage_bf16))
  return out
