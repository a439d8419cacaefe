"""Random inputs for the I-Perceive model tests: images, frame masks and VLM KV in the model's layout."""

from __future__ import annotations

import numpy as np

from ipjax.model.config import IPerceiveConfig


def random_kv(cfg: IPerceiveConfig, rng: np.random.Generator, b: int, s: int, vlm_grid: tuple[int, int],
              t_img: int, t_txt: int, text_len: int | None = None) -> dict:
  """KV for `b` samples of `s` frames; image tokens beyond the grid and text beyond `text_len` are padding."""
  L, kvh, hd = len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim
  n_img = vlm_grid[0] * vlm_grid[1]
  text_len = t_txt if text_len is None else text_len
  kv = {
      "kv_image_k": rng.normal(size=(b, L, s, t_img, kvh, hd)).astype(np.float32),
      "kv_image_v": rng.normal(size=(b, L, s, t_img, kvh, hd)).astype(np.float32),
      "kv_image_mask": np.broadcast_to(np.arange(t_img) < n_img, (b, s, t_img)).copy(),
      "kv_image_grid": np.tile(np.asarray(vlm_grid, np.int32), (b, s, 1)),
      "kv_text_k": rng.normal(size=(b, L, t_txt, kvh, hd)).astype(np.float32),
      "kv_text_v": rng.normal(size=(b, L, t_txt, kvh, hd)).astype(np.float32),
      "kv_text_mask": np.broadcast_to(np.arange(t_txt) < text_len, (b, t_txt)).copy(),
  }
  return kv


def pad_kv(kv: dict, t_img: int, t_txt: int, rng: np.random.Generator) -> dict:
  """The same KV with extra (garbage-filled, masked) token slots up to t_img / t_txt."""
  out = dict(kv)
  for name, axis, t in (("kv_image_k", 3, t_img), ("kv_image_v", 3, t_img), ("kv_text_k", 2, t_txt), ("kv_text_v", 2, t_txt)):
    a = kv[name]
    extra = list(a.shape)
    extra[axis] = t - a.shape[axis]
    out[name] = np.concatenate([a, rng.normal(size=extra).astype(a.dtype) * 10], axis=axis)
  out["kv_image_mask"] = np.concatenate(
      [kv["kv_image_mask"], np.zeros(kv["kv_image_mask"].shape[:2] + (t_img - kv["kv_image_mask"].shape[2],), bool)], 2)
  out["kv_text_mask"] = np.concatenate(
      [kv["kv_text_mask"], np.zeros((kv["kv_text_mask"].shape[0], t_txt - kv["kv_text_mask"].shape[1]), bool)], 1)
  return out


def pad_frames(images: np.ndarray, kv: dict, s: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, dict]:
  """Pad the observed frames to `s` with garbage frames (masked), KV likewise."""
  b, s0 = images.shape[:2]
  extra = s - s0
  images = np.concatenate([images, rng.random((b, extra) + images.shape[2:], dtype=np.float32)], 1)
  mask = np.concatenate([np.ones((b, s0), bool), np.zeros((b, extra), bool)], 1)
  out = dict(kv)
  for name in ("kv_image_k", "kv_image_v"):
    a = kv[name]
    out[name] = np.concatenate([a, rng.normal(size=a.shape[:2] + (extra,) + a.shape[3:]).astype(a.dtype)], 2)
  out["kv_image_mask"] = np.concatenate([kv["kv_image_mask"], np.ones((b, extra, kv["kv_image_mask"].shape[2]), bool)], 1)
  out["kv_image_grid"] = np.concatenate([kv["kv_image_grid"], kv["kv_image_grid"][:, :extra]], 1)
  return images, mask, out
