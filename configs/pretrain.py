"""Pre-training (paper section 5.2, appendix C): VLM frozen (its KV precomputed), every head and
loss on, 5 epochs over the mixed pre-training data, initialised from VGGT-1B when given.

    python -m ipjax.train --config configs/pretrain.py --workdir runs/pretrain \\
        --config.init.vggt_checkpoint=ckpt/vggt1b --config.data.sources='[...]'
    python -m ipjax.train --config configs/pretrain.py:tiny --workdir runs/tiny   # CPU, minutes
    python -m ipjax.train --config configs/pretrain.py:smoke --workdir /tmp/smoke # a few steps

Variants: "" (the paper's recipe), "tiny" (a small model on the built-in synthetic dataset,
generated with its KV from the tiny random VLM when missing), "smoke" (tiny, a few steps; tests).
"""

from __future__ import annotations

from configs.common import base_config


def get_config(arg: str | None = None):
  c = base_config()
  variant = arg or "paper"
  if variant == "paper":
    # Real scans (ScanNet, CA-1M) and simulation (HSSD) mixed by weight; paths are the user's.
    c.data.sources = [dict(path="data/scannet_ca1m", weight=0.7, kv="kv/scannet_ca1m"),
                      dict(path="data/hssd", weight=0.3, kv="kv/hssd")]
    c.data.batch_size = 32
    c.mesh.fsdp = -1
    c.mesh.data = 1
    return c
  if variant not in ("tiny", "smoke"):
    raise ValueError(f"unknown variant {variant!r}: use '', tiny or smoke")

  # The paper's architecture and losses, with switches on (README "The recipe in miniature" has their
  # ablation): observed frames also read the instruction; the target camera stays at the start camera and
  # turns to the grounded point (the start frame's when it sees the target, else that of the frame that sees
  # it best; always, whatever the visibility): the box-aware "face the target" baseline with the model's own
  # grounding for the box. The loss switches (the target's translation loss on its camera centre, a rotation
  # loss blind to q vs -q) shape the camera head's target pose where target_aim is off (bench_learning's
  # oracle_text rung).
  c.model.size = "tiny"
  c.model.dtype = "float32"
  c.model.remat = "none"
  switches = dict(observed_read_text=True, target_aim=True, target_stand="start", target_aim_always=True)
  # K target-pose hypotheses (IPerceiveConfig.target_hypotheses), 1 as in the paper; listed so that the
  # command line can set it: --config.model.iperceive.target_hypotheses=2 (which needs
  # --config.model.iperceive.target_stand=camera_head, README "Several hypotheses").
  switches["target_hypotheses"] = 1
  from configs.vlm_standin import get_config as vlm_standin_config
  c.vlm_standin = vlm_standin_config(variant)
  vlm_layers = tuple(c.vlm_standin.kv_layers)  # the stand-in's KV layers, fused whichever VLM gives the KV
  c.model.iperceive = dict(fusion_layers=(0, 2), vlm_layers=vlm_layers, **switches)
  c.loss.target_centre = True
  c.loss.rotation_sign_invariant = True
  if variant == "tiny":
    # 64 channels and 6 layers (the test size has 32 and 4): its depth and point losses kept falling
    # where the test size's flattened; with ~100 tokens per frame the step costs little more.
    c.model.geometry = dict(embed_dim=64, num_heads=4, dino_heads=4, depth=6, dpt_layers=(1, 3, 4, 5),
                            camera_heads=4)
    c.model.iperceive = dict(fusion_layers=(0, 3), vlm_layers=vlm_layers, **switches)
  c.vlm.layers = vlm_layers
  c.vlm.tiny_if_missing = True
  c.synthetic.generate = True
  c.synthetic.dir = "data/synthetic_tiny"
  c.synthetic.scenes = 96  # 608 train / 80 val / 80 test samples: 24 scenes were too few to generalise
  c.synthetic.samples_per_scene = 8
  c.vlm.path = "data/tiny_vlm"
  c.vlm.max_tokens, c.vlm.min_tokens = 16, 4
  c.data.sources = [dict(path="data/synthetic_tiny", weight=1.0, kv="data/synthetic_tiny_kv")]
  c.data.image_width = 112
  c.data.max_frames = 3
  c.data.extra_frames = "subsample"  # the scenes have up to 5 context frames: keep the start and a subset
  c.data.batch_size = 4
  c.data.num_workers = 2
  c.data.max_image_tokens = 16
  c.data.max_text_tokens = 256
  c.optim.lr = 1e-3
  c.optim.warmup_steps = 20
  c.optim.b2 = 0.999
  c.schedule.epochs = 0.0
  c.schedule.steps = 600  # a 1500-step run ended where this one does (README, "Evaluate")
  c.ckpt.every = 200
  c.log.every = 10
  c.log.eval_every = 200
  c.eval_data.batches = 4
  if variant == "smoke":
    c.synthetic.dir = "data/synthetic_smoke"
    c.synthetic.scenes = 6
    c.synthetic.samples_per_scene = 4
    c.data.sources = [dict(path="data/synthetic_smoke", weight=1.0, kv="data/synthetic_smoke_kv")]
    c.data.batch_size = 2
    c.data.num_workers = 0
    c.optim.warmup_steps = 2
    c.schedule.steps = 6
    c.ckpt.every = 3
    c.log.every = 1
    c.log.eval_every = 6
    c.eval_data.batches = 1
    c.log.progress = False
  # Both stand-ins in the main command; the smoke variant's tests use the random tiny VLM and geometry
  # (tests/test_standins_wiring.py turns the smoke stand-ins on).
  c.standin.vlm = c.standin.geometry = variant == "tiny"
  from configs.geometry_standin import standin_section  # imported here: that module imports this one
  c.geometry_standin = standin_section(c, variant)
  c.vlm_standin.out = f"data/vlm_standin_{variant}"
  # The main command puts the instruction before the frames, so the frames' KV can say which object the words
  # mean (README "The recipe in miniature"); the smoke variant keeps the paper's order. The stand-in trains on
  # the prompt its KV is stored from.
  c.vlm.prompt_order = "instruction_first" if variant == "tiny" else "frames_first"
  c.vlm_standin.prompt_order = c.vlm.prompt_order
  return c
