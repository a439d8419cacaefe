"""Shared pieces of the inference / evaluation / closed-loop tests: a tiny random checkpoint, the tiny
VLM, a small synthetic dataset with its KV, and one Predictor per (checkpoint, VLM) for the session
(so its compiled forwards are reused across test modules)."""

from __future__ import annotations

import numpy as np

from ipjax.inference import InferenceSettings, Predictor, write_settings
from ipjax.model.config import IPerceiveConfig

# The tiny VLM (ipjax.vlm.tiny) has 2 KV heads of 32 channels; the tiny trainer config's image settings.
TINY_SETTINGS = InferenceSettings(image_width=112, vlm_max_tokens=16, vlm_min_tokens=4)
LAYERS = "8,35"


def tiny_model_config() -> IPerceiveConfig:
  return IPerceiveConfig.tiny(vlm_head_dim=32)


def random_params(cfg: IPerceiveConfig, seed: int = 0) -> dict[tuple[str, ...], np.ndarray]:
  """Random parameters drawn in numpy (no jitted initialisation to compile): unit norm scales, zero
  biases, fan-in scaled kernels (so activations stay O(1) and the depth head's exp finite), LayerScale
  and fusion gates at 0.1 (so the KV changes the output)."""
  from ipjax.model.init import abstract
  from ipjax.model.iperceive import IPerceive
  from ipjax.params import params_of, undotted
  rng = np.random.default_rng(seed)
  out = {}
  for name, spec in sorted(params_of(abstract(lambda r: IPerceive(cfg, rngs=r))).items()):
    leaf, shape = name.split(".")[-1], tuple(spec.shape)
    if leaf == "scale":
      v = np.ones(shape)
    elif leaf == "bias":
      v = np.zeros(shape)
    elif leaf == "gamma":
      v = np.full(shape, 0.1)
    elif leaf == "kernel":  # conv [kh, kw, in, out], linear [(layers,) in, out]
      fan_in = int(np.prod(shape[:-1])) if len(shape) == 4 else shape[-2]
      v = rng.normal(0.0, 1.0 / np.sqrt(fan_in), shape)
    else:
      v = rng.normal(0.0, 0.02, shape)
    out[undotted(name)] = v.astype(np.float32)
  return out


def write_checkpoint(directory: str, cfg: IPerceiveConfig | None = None, seed: int = 0,
                     settings: InferenceSettings = TINY_SETTINGS) -> str:
  from ipjax.weights.iperceive import save_checkpoint
  cfg = cfg or tiny_model_config()
  save_checkpoint(directory, random_params(cfg, seed), cfg)
  write_settings(directory, settings)
  return directory


def write_dataset(directory: str, scenes: int = 3, samples_per_scene: int = 2, seed: int = 0) -> str:
  """Small synthetic data (64x48 frames, 0-1 context frames); scenes 1.. are the test split."""
  from ipjax.data import synthetic
  rc = synthetic.main(["--out", directory, "--scenes", str(scenes), "--samples-per-scene",
                       str(samples_per_scene), "--width", "64", "--height", "48", "--max-context", "1",
                       "--workers", "1", "--seed", str(seed), "--val-frac", "0",
                       "--test-frac", str((scenes - 1) / scenes - 1e-6)])
  assert rc == 0
  return directory


def write_kv(data_dir: str, vlm_dir: str, out: str) -> str:
  from ipjax import precompute
  rc = precompute.main(["--vlm", vlm_dir, "--data", data_dir, "--out", out, "--layers", LAYERS,
                        "--dtype", "fp32", "--threads", "1",
                        "--max-vlm-tokens", str(TINY_SETTINGS.vlm_max_tokens),
                        "--min-vlm-tokens", str(TINY_SETTINGS.vlm_min_tokens), "--quiet"])
  assert rc == 0
  return out


_PREDICTORS: dict = {}


def shared_predictor(checkpoint: str, vlm_dir: str | None) -> Predictor:
  key = (checkpoint, vlm_dir)
  if key not in _PREDICTORS:
    _PREDICTORS[key] = Predictor.from_checkpoint(checkpoint, vlm_path=vlm_dir)
  return _PREDICTORS[key]


def session_dirs(tmp_path_factory) -> dict[str, str]:
  """The tiny VLM, a checkpoint, a dataset and its KV, built once per session (cached on the factory)."""
  cache = getattr(tmp_path_factory, "_ipjax_eval_dirs", None)
  if cache is None:
    import torch

    from ipjax.vlm.tiny import write_tiny
    torch.set_num_threads(1)  # the tiny VLM is far faster on one thread than fighting over shared cores
    root = tmp_path_factory.mktemp("eval")
    vlm = write_tiny(str(root / "tiny_vlm"), seed=0)
    data = write_dataset(str(root / "data"))
    cache = {"vlm": vlm, "ckpt": write_checkpoint(str(root / "ckpt")), "data": data,
             "kv": write_kv(data, vlm, str(root / "kv")), "root": str(root)}
    tmp_path_factory._ipjax_eval_dirs = cache
  return cache
