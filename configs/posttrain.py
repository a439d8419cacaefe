"""Post-training (paper section 5.2, appendix C): from the pre-training checkpoint, 3 epochs with the VLM
in the training step and LoRA on the attention projections (q, k, v, o) of its text decoder, the semantic
mask and point-heatmap losses off (weight 0), every other head and loss as in pre-training.

    python -m ipjax.train --config configs/posttrain.py --workdir runs/posttrain \\
        --config.init.pretrain_checkpoint=runs/pretrain/model --config.data.sources='[...]'
    python -m ipjax.train --config configs/posttrain.py:tiny --workdir runs/posttrain_tiny \\
        --config.init.pretrain_checkpoint=runs/tiny/model            # CPU, after pretrain.py:tiny
    python -m ipjax.train --config configs/posttrain.py:smoke --workdir /tmp/post_smoke \\
        --config.init.pretrain_checkpoint=runs/smoke/model           # a few steps; tests

Each variant is the pre-training variant of the same name (configs/pretrain.py: same model, image sizes,
VLM layers and image policy, so the checkpoint fits) with the changes below. The pre-training checkpoint
is the `model/` directory a pre-training run exports (full parameters + model_config.json); its model
config must equal this run's. The VLM's base weights come from `vlm.path` (a local HF Qwen3-VL folder,
imported with `convert.qwen3vl`; `vlm.checkpoint` may name an already converted Orbax dir) and stay frozen;
the adapters start with B = 0, so step 0 reproduces the pre-trained model exactly.

Not given by the paper and chosen here: LoRA rank 16, alpha 32, dropout 0.05; learning rate 1e-4 with 500
warm-up steps (pre-training: 2e-4, 8000).
"""

from __future__ import annotations

from configs import pretrain
from configs.common import LORA_AND_GEOMETRY


def get_config(arg: str | None = None):
  variant = arg or "paper"
  if variant not in ("paper", "tiny", "smoke"):
    raise ValueError(f"unknown variant {variant!r}: use '', tiny or smoke")
  c = pretrain.get_config(None if variant == "paper" else variant)
  c.vlm.in_loop = True
  c.standin.geometry = False  # the geometry comes from the pre-training checkpoint (its VLM stand-in stays)
  c.vlm.lora = dict(rank=16, alpha=32.0, dropout=0.05, targets=("q_proj", "k_proj", "v_proj", "o_proj"))
  c.optim.trainable = LORA_AND_GEOMETRY
  c.loss.mask = 0.0
  c.loss.heatmap = 0.0
  c.data.load_kv = False  # the VLM's processed inputs instead (ipjax/vlm/inloop.py)
  c.data.sources = [{k: v for k, v in dict(s).items() if k != "kv"} for s in c.data.sources]
  if variant == "paper":
    # The enhanced post-training set (world-model refined CA-1M targets, ~96K samples); the user's path.
    c.data.sources = [dict(path="data/ca1m_post", weight=1.0)]
    c.vlm.path = "models/Qwen3-VL-4B-Instruct"
    c.init.pretrain_checkpoint = "runs/pretrain/model"
    c.schedule.epochs = 3.0
    c.optim.lr = 1e-4
    c.optim.warmup_steps = 500
    return c
  c.init.pretrain_checkpoint = f"runs/{variant}/model"
  c.vlm.lora = dict(c.vlm.lora, rank=4, alpha=8.0)  # the tiny VLM's projections are 64-128 wide
  if variant == "tiny":
    c.schedule.steps = 100
    c.optim.warmup_steps = 10
    c.ckpt.every = 50
    c.log.eval_every = 50
  return c
