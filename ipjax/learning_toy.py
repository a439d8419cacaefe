"""A toy task where only the instruction decides the target: does the fused model use the words?

Each sample is one start frame showing two squares, a red and a blue one, at random patch cells of a
grey wall at depth 1, and an instruction naming one of them. The target camera turns in place to look
at the named square. The VLM is a random one: each word has a fixed random key/value code (the
instruction KV) and each VLM token of the image a fixed random linear function of its mean colour (the
image KV), as a random Qwen3-VL's features would be. So the only way to the target pose is to match the
word's code to the image's colour inside the geometric model, then turn toward where that colour is.

A model that ignores the words can at best look between the two squares: its rotation error is half the
angle between them (`ignore_words_error_deg`). `train_and_measure` trains a fused I-Perceive on fresh
samples with the real losses and optimizer and returns its held-out rotation error beside that floor.
"""

from __future__ import annotations

import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ipjax import geometry, losses
from ipjax.model.config import GeometryConfig, IPerceiveConfig
from ipjax.model.init import create
from ipjax.model.iperceive import IPerceive
from ipjax.params import ModuleDef, params_of

COLOURS = {"red": (0.9, 0.1, 0.1), "blue": (0.1, 0.2, 0.9)}
GREY = (0.5, 0.5, 0.5)


@dataclasses.dataclass(frozen=True)
class ToyConfig:
  grid: tuple[int, int] = (4, 6)      # patch grid of the start frame (rows, cols)
  patch: int = 14
  vlm_grid: tuple[int, int] = (2, 3)  # VLM tokens of the frame (2 x 2 patches each)
  text_tokens: int = 3                # "look at the <colour>": the colour word plus two fixed words
  focal: float = 60.0                 # pixels
  batch: int = 8
  steps: int = 300
  # 3e-3, not 1e-3: at 1e-3 the 300 steps ended at 0.60 of the floor (the test's bound) and flipped with
  # float rounding (0.71 with LLVM's optimisations off); at 3e-3 they end at 0.23-0.28 for seeds 0 and 1
  # and the control at 1.15-1.36 (measured as the test suite runs, LLVM's optimisations off).
  lr: float = 3e-3
  eval_samples: int = 64
  seed: int = 0


def toy_model_config(kv_heads: int = 2, head_dim: int = 16, **switches) -> IPerceiveConfig:
  """The test-size model without the heads the toy does not need (depth: the wall is flat; mask)."""
  return IPerceiveConfig.tiny(geometry=GeometryConfig.tiny(depth_head=False), fusion_layers=(0, 2),
                              vlm_layers=(8, 35), vlm_kv_heads=kv_heads, vlm_head_dim=head_dim, mask_head=False,
                              **switches)


class ToyVLM:
  """The random VLM: fixed codes per word and a fixed random map from a token's mean colour to K/V."""

  def __init__(self, mcfg: IPerceiveConfig, seed: int = 7):
    rng = np.random.default_rng(seed)
    self.shape = (len(mcfg.vlm_layers), mcfg.vlm_kv_heads, mcfg.vlm_head_dim)
    words = list(COLOURS) + ["look", "at"]
    self.word_k = {w: rng.standard_normal(self.shape).astype(np.float32) for w in words}
    self.word_v = {w: rng.standard_normal(self.shape).astype(np.float32) for w in words}
    self.colour_k = rng.standard_normal((4,) + self.shape).astype(np.float32)  # RGB + bias -> code
    self.colour_v = rng.standard_normal((4,) + self.shape).astype(np.float32)

  def image_kv(self, image: np.ndarray, vlm_grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """`image [H, W, 3]` -> K, V `[L, h*w, heads, dim]` from each token box's mean colour."""
    h, w = vlm_grid
    hh, ww = image.shape[0] // h, image.shape[1] // w
    mean = image[:h * hh, :w * ww].reshape(h, hh, w, ww, 3).mean((1, 3)).reshape(h * w, 3)
    feat = np.concatenate([mean * 2 - 1, np.ones((h * w, 1), np.float32)], -1)  # [T, 4]
    k = np.einsum("tc,clhd->lthd", feat, self.colour_k) / 2
    v = np.einsum("tc,clhd->lthd", feat, self.colour_v) / 2
    return k, v

  def text_kv(self, colour: str) -> tuple[np.ndarray, np.ndarray]:
    words = ["look", "at", colour]
    return (np.stack([self.word_k[x] for x in words], 1), np.stack([self.word_v[x] for x in words], 1))


def _look_pose(direction: np.ndarray) -> np.ndarray:
  """World-to-camera `[3, 4]` of a camera at the origin looking along `direction` (start camera axes)."""
  c2w = geometry.look_at_cam_to_world(np.zeros(3), direction, up=(0.0, -1.0, 0.0))
  return geometry.invert_rigid(c2w)[:3]


def make_batch(cfg: ToyConfig, vlm: ToyVLM, rng: np.random.Generator, n: int, shuffle_words: bool = False
               ) -> tuple[dict, dict]:
  """(model inputs, loss targets + `directions`) for `n` toy samples; frames: start, then the target.

  `shuffle_words`: the instruction names either square's colour at random (the control)."""
  gh, gw = cfg.grid
  p = cfg.patch
  hh, ww = gh * p, gw * p
  k = geometry.intrinsics_matrix(cfg.focal, cfg.focal, ww / 2, hh / 2)
  kinv = np.linalg.inv(k)
  images = np.empty((n, 1, hh, ww, 3), np.float32)
  mask = np.zeros((n, 2, hh, ww), bool)
  point = np.zeros((n, 2, 2), np.float32)
  visible = np.zeros((n, 2), bool)
  ext = np.tile(np.eye(4)[:3], (n, 2, 1, 1))
  dirs = np.zeros((n, 2, 3))  # [named, other]
  kv = {name: [] for name in ("kv_image_k", "kv_image_v", "kv_text_k", "kv_text_v")}
  names = list(COLOURS)
  for i in range(n):
    img = np.broadcast_to(np.asarray(GREY, np.float32), (hh, ww, 3)).copy()
    a, b = rng.choice(len(names), 2, replace=False)
    cells = rng.choice(gh * gw, 2, replace=False)
    for j, (c, cell) in enumerate(zip((a, b), cells)):
      r, col = divmod(int(cell), gw)
      img[r * p:(r + 1) * p, col * p:(col + 1) * p] = COLOURS[names[c]]
      centre = np.array([(col + 0.5) * p, (r + 0.5) * p, 1.0])
      dirs[i, j] = kinv @ centre
      if j == 0:
        mask[i, 0, r * p:(r + 1) * p, col * p:(col + 1) * p] = True
        point[i, 0] = centre[:2] / (ww, hh)
    images[i, 0] = img
    visible[i, 0] = True
    ext[i, 1] = _look_pose(dirs[i, 0])
    ik, iv = vlm.image_kv(img, cfg.vlm_grid)
    tk, tv = vlm.text_kv(names[b if shuffle_words and rng.random() < 0.5 else a])
    kv["kv_image_k"].append(ik[:, None])
    kv["kv_image_v"].append(iv[:, None])
    kv["kv_text_k"].append(tk)
    kv["kv_text_v"].append(tv)
  kv = {name: np.stack(v).astype(np.float32) for name, v in kv.items()}
  t_img = cfg.vlm_grid[0] * cfg.vlm_grid[1]
  kv.update(kv_image_mask=np.ones((n, 1, t_img), bool), kv_text_mask=np.ones((n, cfg.text_tokens), bool),
            kv_image_grid=np.tile(np.asarray(cfg.vlm_grid, np.int32), (n, 1, 1)))
  intr = np.tile(k, (n, 2, 1, 1)).astype(np.float32)
  depth = np.ones((n, 2, hh, ww), np.float32)
  depth_mask = np.zeros((n, 2, hh, ww), bool)
  depth_mask[:, 0] = True  # the target frame's view is supervised only through its pose
  targets = {
      "pose_enc": np.asarray(geometry.extri_intri_to_pose_encoding(ext, intr, (hh, ww)), np.float32),
      "pose_mask": np.ones((n, 2), bool), "depth": depth, "depth_mask": depth_mask,
      "world_points": np.asarray(geometry.unproject_depth(depth, ext, intr), np.float32),
      "target_mask": mask, "target_visible": visible, "target_point": point,
      "has_target_mask": np.ones((n,), bool), "extrinsics": ext.astype(np.float32), "directions": dirs}
  inputs = {"images": images, "frame_mask": np.ones((n, 1), bool), "kv": kv}
  return inputs, targets


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  cos = (a * b).sum(-1) / (np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1))
  return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def ignore_words_error_deg(targets: dict) -> float:
  """The floor without the words: looking midway between the two squares, half their angle away."""
  return float(np.mean(_angle_deg(targets["directions"][:, 0], targets["directions"][:, 1]) / 2))


def rotation_error_deg(pred_pose_enc: np.ndarray, targets: dict, hw: tuple[int, int]) -> float:
  pred, _ = geometry.pose_encoding_to_extri_intri(np.asarray(pred_pose_enc, np.float64), hw)
  return float(np.mean(geometry.rotation_angle_deg(pred[..., :3, :3], targets["extrinsics"][:, 1, :3, :3])))


def train_and_measure(cfg: ToyConfig = ToyConfig(), shuffle_words: bool = False, **switches) -> dict:
  """Trains a fused tiny I-Perceive on the toy task; returns held-out errors and timings.

  `shuffle_words`: the control, the instruction names a random colour of the two (the words carry no
  information about which square is the target), so the model cannot beat the floor.
  """
  mcfg = toy_model_config(**switches)
  vlm = ToyVLM(mcfg)
  model = create(lambda r: IPerceive(mcfg, rngs=r), seed=cfg.seed)
  module, params = ModuleDef(model), params_of(model)
  loss_cfg = losses.LossConfig()
  tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(cfg.lr, weight_decay=0.0))
  opt = tx.init(params)
  hw = (cfg.grid[0] * cfg.patch, cfg.grid[1] * cfg.patch)
  loss_keys = ("pose_enc", "pose_mask", "depth", "depth_mask", "world_points", "target_mask", "target_visible",
               "target_point", "has_target_mask")

  def loss_fn(p, inputs, targets):
    out = module.merge(p)(inputs["images"], inputs["frame_mask"], inputs["kv"])
    return losses.total_loss(out, targets, loss_cfg, cfg.patch)

  @jax.jit
  def step(p, o, inputs, targets):
    (loss, metrics), grads = jax.value_and_grad(loss_fn, has_aux=True)(p, inputs, targets)
    updates, o = tx.update(grads, o, p)
    return optax.apply_updates(p, updates), o, metrics

  predict = jax.jit(lambda p, inputs: module.merge(p)(inputs["images"], inputs["frame_mask"],
                                                         inputs["kv"])["target_pose_enc"])
  rng = np.random.default_rng(cfg.seed + 1)
  t0 = time.perf_counter()
  for _ in range(cfg.steps):
    inputs, targets = make_batch(cfg, vlm, rng, cfg.batch, shuffle_words)
    params, opt, metrics = step(params, opt, inputs, {k: targets[k] for k in loss_keys})
  train_s = time.perf_counter() - t0
  inputs, targets = make_batch(cfg, vlm, np.random.default_rng(cfg.seed + 10_000), cfg.eval_samples,
                               shuffle_words)
  pred = np.asarray(predict(params, inputs))
  return {"rotation_error_deg": rotation_error_deg(pred, targets, hw),
          "ignore_words_error_deg": ignore_words_error_deg(targets),
          "final_losses": {k: float(v) for k, v in metrics.items()}, "train_s": train_s}
