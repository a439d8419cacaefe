"""Random Qwen3-VL models built offline: a tiny one for tests and the built-in dataset, and the 4B config.

`python -m ipjax.vlm.tiny OUT` writes a tiny random Qwen3-VL to the folder OUT with `save_pretrained`:
config.json + model.safetensors (36 decoder layers, so the real fusion layer indices 8, 15, 23, 35
work, at widths small enough for CPU tests), a byte-level BPE tokenizer with Qwen's special tokens
(tokenizer.json, tokenizer_config.json) and the released Qwen3-VL image-processor settings
(preprocessor_config.json). `ipjax.vlm.hf_kv.load_vlm(OUT)` loads it exactly as it loads a real
Qwen3-VL folder. Nothing is downloaded.

The tokenizer (`word_tokenizer`): ids 0-255 are the UTF-8 bytes (GPT-2 byte-to-unicode alphabet), then
BPE merges learnt from the built-in dataset's phrasing, so each of its words is one token as in Qwen's
real vocabulary, then Qwen's 14 special tokens in Qwen's order (e.g. <|im_start|>, <|vision_start|>,
<|image_pad|>). `byte_level_tokenizer()` alone has no merges (special tokens at 256-269). The ids
differ from the real tokenizer's (151643+), so code must read token ids from the tokenizer/config,
never hard-code them; the tiny model checks that.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys

import torch
from tokenizers import AddedToken
from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration
from transformers.convert_slow_tokenizer import bytes_to_unicode
from transformers.models.qwen2.tokenization_qwen2 import Qwen2Tokenizer
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

# Qwen2/3 special tokens, in the order of their ids (151643 ... 151656 in the real tokenizer).
SPECIAL_TOKENS = (
  "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|object_ref_start|>", "<|object_ref_end|>",
  "<|box_start|>", "<|box_end|>", "<|quad_start|>", "<|quad_end|>", "<|vision_start|>", "<|vision_end|>",
  "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>",
)

# Released Qwen3-VL preprocessor_config.json values (Qwen/Qwen3-VL-4B-Instruct).
QWEN3VL_IMAGE_PROCESSOR = dict(
  size={"shortest_edge": 65536, "longest_edge": 16777216}, patch_size=16, temporal_patch_size=2, merge_size=2,
  image_mean=[0.5, 0.5, 0.5], image_std=[0.5, 0.5, 0.5],
)


def byte_level_tokenizer(vocab: dict[str, int] | None = None, merges: list | None = None) -> Qwen2Tokenizer:
  """A Qwen2Tokenizer over raw bytes (plus `merges`, if given) and Qwen's special tokens (module docstring).

  vocab/merges: a byte-level BPE (GPT-2 alphabet) whose first 256 ids are the bytes; None: bytes only.
  """
  b2u = bytes_to_unicode()
  vocab = vocab or {b2u[b]: b for b in range(256)}
  # The constructor registers <|endoftext|> (unk/pad) first, so it follows the vocabulary as in Qwen's order.
  tok = Qwen2Tokenizer(vocab=vocab, merges=merges or [], unk_token="<|endoftext|>", eos_token="<|endoftext|>",
                       pad_token="<|endoftext|>")
  tok.add_tokens([AddedToken(t, special=True, normalized=False) for t in SPECIAL_TOKENS], special_tokens=True)
  tok.eos_token = "<|im_end|>"  # the Instruct model's eos
  ids = tok.convert_tokens_to_ids(list(SPECIAL_TOKENS))
  if ids != list(range(len(vocab), len(vocab) + len(SPECIAL_TOKENS))):
    raise RuntimeError(f"special token ids came out as {ids}; the tokenizers library changed its order")
  return tok


def word_tokenizer(corpus: list[str] | None = None) -> Qwen2Tokenizer:
  """The byte-level tokenizer plus BPE merges learnt from `corpus` (default: every phrasing of the built-in
  dataset, `ipjax.data.instructions.phrasing_corpus`), until every word in it is one token.

  Qwen's own BPE makes common English words single tokens; with bytes only, a random model's keys and
  values spread each word over its letters, and a model fusing them must first learn to spell. Text
  outside the corpus still tokenises, down to bytes. Same pre-tokenizer (Qwen's split regex +
  byte-level) as the real one.
  """
  from tokenizers import trainers
  if corpus is None:
    return _default_word_tokenizer()
  backend = byte_level_tokenizer().backend_tokenizer
  b2u = bytes_to_unicode()
  # The byte alphabet comes first, in byte order, so ids 0-255 stay the bytes whatever the corpus.
  trainer = trainers.BpeTrainer(vocab_size=1 << 16, min_frequency=1, show_progress=False,
                                initial_alphabet=[b2u[b] for b in range(256)], special_tokens=[])
  backend.train_from_iterator(corpus, trainer)
  model = json.loads(backend.to_str())["model"]
  learnt = sorted(model["vocab"].items(), key=lambda kv: kv[1])
  vocab = {b2u[b]: b for b in range(256)}
  for piece, _ in learnt:
    vocab.setdefault(piece, len(vocab))
  merges = [tuple(m.split(" ")) if isinstance(m, str) else tuple(m) for m in model["merges"]]
  return byte_level_tokenizer(vocab, merges)


@functools.lru_cache(maxsize=1)
def _default_word_tokenizer() -> Qwen2Tokenizer:
  from ipjax.data.instructions import phrasing_corpus
  from ipjax.data.schema import POINT_SCALE, instruction_json
  corpus = phrasing_corpus()
  # As the VLM reads them: the sample's instruction JSON, with and without a point.
  half = POINT_SCALE // 2
  corpus += [instruction_json(t, [half, half]) for t in corpus[:64]]
  corpus += [instruction_json(t) for t in corpus[:64]]
  return word_tokenizer(corpus)


def image_processor() -> Qwen2VLImageProcessorPil:
  """The PIL-backed (no torchvision) image processor with the released Qwen3-VL settings."""
  return Qwen2VLImageProcessorPil(**QWEN3VL_IMAGE_PROCESSOR)


def _token_ids(tok) -> dict[str, int]:
  ids = dict(zip(SPECIAL_TOKENS, tok.convert_tokens_to_ids(list(SPECIAL_TOKENS))))
  return dict(image_token_id=ids["<|image_pad|>"], video_token_id=ids["<|video_pad|>"],
              vision_start_token_id=ids["<|vision_start|>"], vision_end_token_id=ids["<|vision_end|>"])


def tiny_config(tok=None, text_overrides: dict | None = None, vision_overrides: dict | None = None
                ) -> Qwen3VLConfig:
  """36 decoder layers, hidden 64, 4 query / 2 KV heads (GQA 2) of head_dim 32; ViT depth 4, hidden 32.

  mrope_section [6, 5, 5] keeps Qwen3-VL's interleaved T/H/W layout (head_dim = 2 * sum(sections)).
  ~2 M parameters; one forward of two small frames takes ~0.1 s on one CPU core. The overrides replace
  entries of the text / vision config (e.g. a shallower, wider stand-in, configs/vlm_standin.py).
  """
  tok = tok or word_tokenizer()
  vocab = -(-len(tok) // 16) * 16
  text = dict(
    vocab_size=vocab, hidden_size=64, intermediate_size=128, num_hidden_layers=36, num_attention_heads=4,
    num_key_value_heads=2, head_dim=32, hidden_act="silu", rms_norm_eps=1e-6, max_position_embeddings=32768,
    rope_parameters={"rope_type": "default", "rope_theta": 5_000_000.0, "mrope_section": [6, 5, 5],
                     "mrope_interleaved": True},
    attention_bias=False, tie_word_embeddings=True,
  ) | dict(text_overrides or {})
  vision = dict(
    depth=4, hidden_size=32, intermediate_size=64, num_heads=2, hidden_act="gelu_pytorch_tanh", patch_size=16,
    temporal_patch_size=2, spatial_merge_size=2, in_channels=3,
    num_position_embeddings=256, deepstack_visual_indexes=[1, 2, 3],
  ) | dict(vision_overrides or {})
  vision.setdefault("out_hidden_size", text["hidden_size"])
  return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True, **_token_ids(tok))


def qwen3vl_4b_config() -> Qwen3VLConfig:
  """Qwen3-VL-4B-Instruct's architecture (its released config.json), for random-weight benchmarks."""
  text = dict(
    vocab_size=151936, hidden_size=2560, intermediate_size=9728, num_hidden_layers=36, num_attention_heads=32,
    num_key_value_heads=8, head_dim=128, hidden_act="silu", rms_norm_eps=1e-6, max_position_embeddings=262144,
    rope_parameters={"rope_type": "default", "rope_theta": 5_000_000.0, "mrope_section": [24, 20, 20],
                     "mrope_interleaved": True},
    attention_bias=False, tie_word_embeddings=True, bos_token_id=151643, eos_token_id=151645,
  )
  vision = dict(
    depth=24, hidden_size=1024, intermediate_size=4096, num_heads=16, hidden_act="gelu_pytorch_tanh",
    patch_size=16, temporal_patch_size=2, spatial_merge_size=2, in_channels=3, out_hidden_size=2560,
    num_position_embeddings=2304, deepstack_visual_indexes=[5, 11, 17],
  )
  return Qwen3VLConfig(text_config=text, vision_config=vision, tie_word_embeddings=True,
                       image_token_id=151655, video_token_id=151656, vision_start_token_id=151652,
                       vision_end_token_id=151653)


def random_model(config: Qwen3VLConfig, seed: int = 0, dtype: torch.dtype = torch.float32
                 ) -> Qwen3VLForConditionalGeneration:
  """A randomly initialised model in eval mode.

  Norm weights are perturbed away from 1 (HF initialises them to ones), so a test that forgets a
  norm weight, e.g. k_norm's, fails instead of passing by accident.
  """
  torch.manual_seed(seed)
  prev = torch.get_default_dtype()
  torch.set_default_dtype(dtype)
  try:
    model = Qwen3VLForConditionalGeneration(config)
  finally:
    torch.set_default_dtype(prev)
  gen = torch.Generator().manual_seed(seed + 1)
  with torch.no_grad():
    for name, p in model.named_parameters():
      if name.endswith("norm.weight") or "layernorm.weight" in name or name.endswith("norm1.weight") \
          or name.endswith("norm2.weight"):
        p.copy_(1.0 + 0.2 * torch.randn(p.shape, generator=gen, dtype=torch.float32).to(p.dtype))
  return model.eval()


def write_tiny(out: str, seed: int = 0, text_overrides: dict | None = None,
               vision_overrides: dict | None = None) -> str:
  """Builds the tiny random Qwen3-VL (`tiny_config`, with its overrides) and saves model, tokenizer and
  image processor to `out`."""
  os.makedirs(out, exist_ok=True)
  tok = word_tokenizer()
  model = random_model(tiny_config(tok, text_overrides, vision_overrides), seed=seed)
  model.save_pretrained(out)
  tok.save_pretrained(out)
  image_processor().save_pretrained(out)
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m ipjax.vlm.tiny", description=__doc__.split("\n")[0])
  ap.add_argument("out", help="folder to write (created if missing)")
  ap.add_argument("--seed", type=int, default=0)
  args = ap.parse_args(argv)
  from transformers.utils import logging as hf_logging
  hf_logging.disable_progress_bar()
  try:
    write_tiny(args.out, seed=args.seed)
  except OSError as e:
    print(f"error: cannot write {args.out}: {e}", file=sys.stderr)
    return 1
  print(f"wrote a tiny random Qwen3-VL to {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
