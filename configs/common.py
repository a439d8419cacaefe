"""Pieces shared by the training configs (configs are Python: `get_config(arg) -> ConfigDict`)."""

from __future__ import annotations

import ml_collections

from ipjax.grids import MAX_TEXT_TOKENS, VLM_MAX_TOKENS, VLM_MIN_TOKENS
from ipjax.model.config import FUSED_VLM_LAYERS

# Trainability rules: ordered (regex on the dotted parameter path, label); the first match wins.
# "frozen" parameters get no gradient and no optimizer state (ipjax/optim.py).
TRAIN_ALL = [(".*", "train")]
FREEZE_DINO = [(r"^aggregator\.patch_embed\.", "frozen"), (".*", "train")]
# Post-training: the VLM's LoRA adapters and the whole geometric model train; the VLM's base weights
# (every other `vlm.*` parameter) are frozen.
LORA_AND_GEOMETRY = [(r"^vlm\..*\.lora_[ab]$", "train"), (r"^vlm\.", "frozen"), (".*", "train")]


def base_config() -> ml_collections.ConfigDict:
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.workdir = ""  # --workdir on the command line wins
  c.model = ml_collections.ConfigDict(dict(
      size="vggt-1b",            # geometry size: vggt-1b | tiny | bench
      geometry={},               # GeometryConfig overrides
      iperceive={},              # IPerceiveConfig overrides (fusion layers, heads, ...)
      dtype="bfloat16",          # compute dtype; parameters stay float32
      attention="auto",          # ipjax/model/attention.py
      remat="full",              # none | dots | full
  ))
  c.init = ml_collections.ConfigDict(dict(
      vggt_checkpoint="",        # Orbax dir from `python -m convert.vggt`
      pretrain_checkpoint="",    # a run's exported `model/` dir (post-training starts from it)
  ))
  c.data = ml_collections.ConfigDict(dict(
      sources=[],                # [{"path": records dir, "weight": w, "kv": KV dir}, ...]
      batch_size=8, max_frames=6, image_width=518, patch_size=14, num_workers=4,
      load_kv=True, max_image_tokens=VLM_MAX_TOKENS, max_text_tokens=MAX_TEXT_TOKENS, on_error="skip",
  ))
  c.eval_data = ml_collections.ConfigDict(dict(split="val", batches=8))  # batches=0: no evaluation
  # Built-in dataset: generate synthetic scenes and their KV (with the VLM below) when missing.
  c.synthetic = ml_collections.ConfigDict(dict(generate=False, dir="", scenes=0, samples_per_scene=8,
                                               width=128, height=96, workers=2))
  c.vlm = ml_collections.ConfigDict(dict(
      path="", tiny_if_missing=False, layers=FUSED_VLM_LAYERS, threads=1,
      max_tokens=VLM_MAX_TOKENS, min_tokens=VLM_MIN_TOKENS,  # image policy (ipjax/grids.py)
      # The prompt (ipjax/vlm/hf_kv.py): "frames_first" (the paper's) or "instruction_first" (the frames' KV
      # then depends on the words); the KV precompute, the VLM in the loop and inference all use it.
      prompt_order="frames_first",
      # The VLM inside the train step (post-training, ipjax/vlm/inloop.py) instead of stored KV.
      in_loop=False,
      checkpoint="",             # base weights as an Orbax dir (`python -m convert.qwen3vl`); "": from `path`
      # LoRA on the text decoder's attention projections (ipjax/vlm/lora.py); rank 0: no adapters.
      lora=dict(rank=0, alpha=32.0, dropout=0.0, targets=("q_proj", "k_proj", "v_proj", "o_proj")),
      max_seq_len=0,             # padded prompt length; 0: frames x (tokens + 2) + instruction tokens + 16
      export_hf=True,            # at the end also write the LoRA-merged HF folder `WORKDIR/vlm_hf`
  ))
  # The built-in stand-ins for the pretrained parts (configs/pretrain.py:tiny): the semantics stand-in
  # replaces the VLM (`vlm_standin`, ipjax/vlm/grounding.py), the geometry stand-in initialises the
  # geometric pathway (`geometry_standin`, ipjax/geometry_standin.py); ipjax.train builds them when missing.
  c.standin = ml_collections.ConfigDict(dict(vlm=False, geometry=False))
  # Learning checks (benchmarks/bench_learning.py): "image" or "text" replaces the KV the model reads by
  # an oracle's that states the answer (ipjax/oracle_kv.py); "" reads the VLM's own.
  c.oracle_kv = ""
  c.optim = ml_collections.ConfigDict(dict(
      lr=2e-4, end_lr=1e-8, warmup_steps=8000, weight_decay=0.05, b1=0.9, b2=0.95, clip_norm=1.0,
      accum_steps=1, trainable=TRAIN_ALL,
  ))
  c.schedule = ml_collections.ConfigDict(dict(epochs=5.0, steps=0))  # steps > 0 overrides epochs
  c.loss = ml_collections.ConfigDict(dict(camera=1.0, depth=1.0, point=1.0, heatmap=1.0, visibility=0.5,
                                          coord=1.0, mask=1.0, target_centre=False,
                                          rotation_sign_invariant=False,
                                          # used only by K > 1 target hypotheses (ipjax/losses.py LossConfig)
                                          hypothesis_score=0.1, hypothesis_relax=0.05))
  c.mesh = ml_collections.ConfigDict(dict(data=-1, fsdp=1, tensor=1))
  c.ckpt = ml_collections.ConfigDict(dict(every=1000, keep=3, async_save=True))
  c.log = ml_collections.ConfigDict(dict(every=10, eval_every=5000, progress=True, mfu=True))
  c.nan = ml_collections.ConfigDict(dict(max_consecutive=20))
  c.peak_flops = 0.0  # per device; 0 = measure an f32 matmul at start
  # Tests: poison these steps' inputs; raise at a step (a crash); send SIGTERM at a step (preemption).
  c.debug = ml_collections.ConfigDict(dict(nan_at_steps=(), crash_at_step=-1, sigterm_at_step=-1))
  return c
