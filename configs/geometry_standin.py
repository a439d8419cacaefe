"""The geometry stand-in for VGGT-1B: a tiny VGGT pre-trained by ipjax on the built-in synthetic data with
VGGT's own losses (camera, depth, points), saved in VGGT's checkpoint format (README "Geometry stand-in").

    python -m ipjax.geometry_standin --config configs/geometry_standin.py:tiny   # -> data/geometry_standin_tiny
    python -m ipjax.geometry_standin --config configs/geometry_standin.py:smoke --data DIR --out /tmp/standin

Variants: "tiny" (the geometry of configs/pretrain.py:tiny, on its data and image size; about 5 minutes on
a 2-core CPU), "smoke" (the geometry of configs/pretrain.py:smoke, a few steps; tests).
"""

from __future__ import annotations

import ml_collections

from configs.common import TRAIN_ALL
from configs.pretrain import get_config as pretrain_config


def standin_section(pre: ml_collections.ConfigDict, variant: str = "tiny") -> ml_collections.ConfigDict:
  """The stand-in for the I-Perceive config `pre` (configs/pretrain.py): its geometry, frames, image size and
  data. A pretrain config may embed it (`c.geometry_standin = standin_section(c, variant)`, imported inside
  its get_config: this module imports configs.pretrain)."""
  c = ml_collections.ConfigDict()
  c.seed = 0
  c.data_dir = pre.synthetic.dir  # the records it trains on (train split) and reports on (eval.split)
  c.out = "data/geometry_standin_" + variant
  # GeometryConfig.tiny overrides: the I-Perceive model that loads the stand-in has exactly this geometry.
  c.geometry = dict(pre.model.geometry)
  # The loader's settings of the I-Perceive recipe (same frames, same resize), every frame of a sample
  # (observed and target) an input frame.
  c.data = dict(batch_size=4, image_width=pre.data.image_width, patch_size=pre.data.patch_size,
                max_frames=pre.data.max_frames, extra_frames=pre.data.extra_frames,
                num_workers=pre.data.num_workers, augment=True)
  c.eval = dict(split="val", batch_size=8, batches=0)  # batches=0: the whole split
  c.loss = dict(camera=1.0, depth=1.0, point=1.0)
  c.optim = dict(lr=1e-3, end_lr=1e-6, warmup_steps=20, weight_decay=0.05, b1=0.9, b2=0.999, clip_norm=1.0,
                 trainable=TRAIN_ALL)
  # 100 steps of 4: a step costs 1.4 CPU s and one of 8 3.4 (one core), the compile 80 s and the two
  # evaluations, export and conversion about 65 s more, so this fits 5 minutes on 2 cores (README).
  c.steps = 100
  c.log = dict(every=10, progress=True)
  if variant == "smoke":
    c.data.update(batch_size=2, num_workers=0)
    c.eval.update(batch_size=2, batches=2)
    c.optim.update(warmup_steps=1)
    c.steps = 4
    c.log.update(every=1, progress=False)
  return c


def get_config(arg: str | None = None) -> ml_collections.ConfigDict:
  variant = arg or "tiny"
  if variant not in ("tiny", "smoke"):
    raise ValueError(f"unknown variant {variant!r}: use tiny or smoke")
  return standin_section(pretrain_config(variant), variant)
