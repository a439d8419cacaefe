"""Shared helpers for the parity tests: build the ipjax model and the PyTorch reference on the same
perturbed weights, and compare outputs by relative L2 error."""

from __future__ import annotations

import numpy as np


def rel_l2(a, b) -> float:
  a = np.asarray(a, np.float64)
  b = np.asarray(b, np.float64)
  return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def random_images(seed: int, b: int, s: int, h: int, w: int) -> np.ndarray:
  """`[B, S, H, W, 3]` float32 in [0, 1) (channels last, as ipjax takes them)."""
  return np.random.default_rng(seed).random((b, s, h, w, 3), dtype=np.float32)
