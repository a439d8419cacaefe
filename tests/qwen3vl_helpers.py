"""Shared pieces of the Flax Qwen3-VL, converter and LoRA tests: a perturbed tiny HF folder, inputs and
the transformers oracle."""

from __future__ import annotations

import numpy as np
import torch

from ipjax.vlm import hf_kv, tiny

LAYERS = (8, 15, 23, 35)
INSTRUCTION = '{"instruction": "look at the red chair from its left", "point": [412, 230]}'


def write_perturbed_tiny(out: str, seed: int = 0, dtype: torch.dtype = torch.float32, untied: bool = False,
                         max_shard_size: str | None = None) -> str:
  """The tiny random Qwen3-VL folder with *every* tensor moved away from its init.

  HF initialises biases (and LayerNorm biases) to 0 and norm weights to 1; a converter that swapped
  or dropped one of those would pass a parity test on the raw init, so all tensors get noise.
  """
  tok = tiny.byte_level_tokenizer()
  cfg = tiny.tiny_config(tok)
  if untied:
    cfg.tie_word_embeddings = False
  model = tiny.random_model(cfg, seed=seed)
  gen = torch.Generator().manual_seed(seed + 7)
  with torch.no_grad():
    for _, p in model.named_parameters():
      p.add_(0.02 * torch.randn(p.shape, generator=gen))
  model = model.to(dtype)
  kwargs = {} if max_shard_size is None else {"max_shard_size": max_shard_size}
  model.save_pretrained(out, **kwargs)
  tok.save_pretrained(out)
  tiny.image_processor().save_pretrained(out)
  return out


def frames(seed: int, n: int, h: int, w: int) -> np.ndarray:
  """uint8 [n, h, w, 3] smooth random images (so the processor's resize is not all noise)."""
  rng = np.random.default_rng(seed)
  small = rng.integers(0, 255, (n, 4, 4, 3)).astype(np.float32)
  ys, xs = np.linspace(0, 3, h), np.linspace(0, 3, w)
  y0, x0 = np.floor(ys).astype(int).clip(0, 2), np.floor(xs).astype(int).clip(0, 2)
  fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
  out = []
  for im in small:
    a, b = im[y0][:, x0], im[y0][:, x0 + 1]
    c, d = im[y0 + 1][:, x0], im[y0 + 1][:, x0 + 1]
    out.append((a * (1 - fy) * (1 - fx) + b * (1 - fy) * fx + c * fy * (1 - fx) + d * fy * fx))
  noise = rng.integers(-20, 20, (n, h, w, 3))
  return np.clip(np.stack(out) + noise, 0, 255).astype(np.uint8)


def process(vlm: hf_kv.VLM, images: list[np.ndarray], texts: list[str], per_sample: list[int]):
  """Processor outputs for samples with `per_sample[i]` images each (images concatenated in order)."""
  prompts = [hf_kv.build_prompt(vlm.processor, n, t) for n, t in zip(per_sample, texts)]
  return vlm.processor(text=prompts, images=[np.ascontiguousarray(x) for x in images], padding=True,
                       padding_side="right", return_tensors="pt", size=vlm.policy.processor_size(),
                       input_data_format="channels_last")


@torch.inference_mode()
def hf_reference(vlm: hf_kv.VLM, inputs, layers=LAYERS):
  """transformers' pre-rotary K, V `[L, B, S, kv, hd]` (the precompute's hooks) and final hidden states."""
  with hf_kv.KVCapture(vlm.model, layers) as cap:
    out = vlm.model(**inputs, use_cache=False)
  k = np.stack([cap.keys[l].float().numpy() for l in layers])
  v = np.stack([cap.values[l].float().numpy() for l in layers])
  return k, v, out.last_hidden_state.float().numpy()


def rel(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / np.linalg.norm(b))
