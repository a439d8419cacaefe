"""The semantics stand-in for Qwen3-VL: the tiny Qwen3-VL trained to ground the instruction's target on the
built-in synthetic scenes (ipjax/vlm/grounding.py).

    python -m ipjax.vlm.grounding --config configs/vlm_standin.py:tiny --data data/synthetic_tiny --out DIR

Variants: "tiny" (the main command's data and image policy: frames 96 x 128, 4-16 VLM tokens per frame,
up to 6 observed frames), "smoke" (a few steps on a few samples; tests).
"""

from __future__ import annotations

import ml_collections


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = arg or "tiny"
  if variant not in ("tiny", "smoke"):
    raise ValueError(f"unknown variant {variant!r}: use tiny or smoke")
  c = ml_collections.ConfigDict()
  c.seed = 0
  # Inputs: the precompute job's image policy (configs/pretrain.py:tiny `vlm.max_tokens, vlm.min_tokens`).
  c.max_tokens, c.min_tokens = 16, 4
  c.max_frames = 6  # the synthetic scenes' start + up to 5 context frames (precompute feeds them all)
  c.max_image_tokens = 12  # the policy's 3 x 4 grid for 96 x 128 frames (padding beyond it only costs time)
  c.max_text_tokens = 40  # the built-in instructions take <= ~30 tokens
  c.max_entries = 2  # answer entries (visible frames) kept in the training text
  c.answer_box = False  # state bbox_2d too (an entry then takes ~48 tokens instead of ~25)
  c.max_answer_tokens = 64  # header + 2 point-only entries of ~25 tokens + <|im_end|>
  c.kv_layers = (8, 35)  # the main command's fused layers (the KV probe reads these)
  # The instruction before the frames (ipjax/vlm/hf_kv.py), so that the frames' KV can depend on the words,
  # and a token-level grounding loss on that KV (weight; 0: answers only): with the paper's order the frames'
  # KV cannot say which object is meant, and answers alone (150 steps) did not teach the KV to mark it.
  c.prompt_order = "instruction_first"
  c.token_loss = 1.0
  # Architecture changes to the tiny random VLM it starts from (`ipjax.vlm.tiny.tiny_config` overrides; then
  # kv_layers and the main config's vlm.layers must name layers it has), and extra examples per training
  # sample naming other objects in its frames (`grounding.referring_examples`). Both off: 4 layers of width
  # 128 ran 1.0 s a step against 1.98, and 600 steps of it with 2 referring examples reached a held-out
  # token AUC of 0.78 / 0.75 (val / test) against 0.73 / 0.73 here, not the named object either (README).
  c.text_arch = {}
  c.vision_arch = {}
  c.referring = 0
  c.limit = 0  # samples per split (0: all)
  c.eval_splits = ("val", "test")
  # Samples per held-out split in the report (0: all): greedy decoding without a KV cache costs a full
  # forward per answer token, so the main command scores the first 40 of each.
  c.eval_limit = 40
  # Optimisation (ipjax.optim.make_train_optimizer: AdamW, warm-up + cosine, decay on matrices).
  c.steps = 150
  c.batch_size = 8
  c.lr = 3e-3
  c.end_lr = 1e-5
  c.warmup_steps = 20
  c.weight_decay = 0.01
  c.log_every = 10
  if variant == "smoke":
    c.limit = 6
    c.eval_limit = 0  # the same 6
    c.steps = 3
    c.batch_size = 2
    c.warmup_steps = 1
    c.log_every = 1
    c.max_entries = 1
    c.max_answer_tokens = 40
  return c
