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
  # The tiny random VLM it starts from, with architecture changes (`ipjax.vlm.tiny.tiny_config` overrides; the
  # main config's fused layers are `kv_layers`, which must name layers it has): 4 decoder layers of width 128
  # (KV shape unchanged: 2 heads of 32) run 0.29 s a step on 2 free cores against ~1.5 s for the default 36 of
  # width 64, which is what buys the steps the words need (below).
  c.text_arch = dict(num_hidden_layers=4, hidden_size=128, intermediate_size=256)
  c.vision_arch = {}
  c.kv_layers = (1, 3)  # the main command's fused layers (the KV probe reads these)
  # The instruction before the frames (ipjax/vlm/hf_kv.py), so that the frames' KV can depend on the words,
  # and a token-level grounding loss on that KV (weight; 0: answers only): with the paper's order the frames'
  # KV cannot say which object is meant, and answers alone (150 steps) did not teach the KV to mark it.
  c.prompt_order = "instruction_first"
  c.token_loss = 2.0
  # A category read-out of each image token at the first KV layer (weight; 0: off). Measured off: with it the
  # train token loss fell further (0.36 against 0.51 after 2000 steps) but the held-out words AUC did not move
  # (0.775 against 0.783; README "Semantics stand-in").
  c.category_loss = 0.0
  # Extra examples per training sample naming other objects in its frames by their own words
  # (`grounding.referring_examples`): the same frames with another target, so that only the words tell them
  # apart; `eval_referring` adds them to the held-out splits for the report's words AUC.
  c.referring = 2
  c.eval_referring = 2
  c.limit = 0  # samples per split (0: all)
  c.eval_splits = ("val", "test")
  # Samples per held-out split in the report (0: all): greedy decoding without a KV cache costs a full
  # forward per answer token, so the main command scores the first 40 of each.
  c.eval_limit = 40
  # Optimisation (ipjax.optim.make_train_optimizer: AdamW, warm-up + cosine, decay on matrices).
  # The words AUC stays near chance for the first ~600 steps (0.556 after 400) and reaches 0.78 after 2000.
  c.steps = 2000
  c.batch_size = 8
  c.lr = 3e-3
  c.end_lr = 1e-5
  c.warmup_steps = 50
  c.weight_decay = 0.01
  c.log_every = 10
  if variant == "smoke":
    # The default tiny architecture (the precompute and post-training tests' 36 layers), fewer examples.
    c.text_arch = {}
    c.kv_layers = (8, 35)
    c.token_loss = 1.0
    c.referring = c.eval_referring = 0
    c.limit = 6
    c.eval_limit = 0  # the same 6
    c.steps = 3
    c.batch_size = 2
    c.warmup_steps = 1
    c.log_every = 1
    c.max_entries = 1
    c.max_answer_tokens = 40
  return c
