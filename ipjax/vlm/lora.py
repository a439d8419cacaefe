"""LoRA adapters for the Qwen3-VL attention projections (post-training, paper section 5.2).

A targeted projection (`q_proj`, `k_proj`, `v_proj`, `o_proj` by default) becomes a `LoRALinear`:

    y = x W (+ b) + (alpha / rank) * dropout(x) A B,     W [in, out], A [in, rank], B [rank, out]

W (and b) keep `nnx.Linear`'s names and layout (`kernel`, `bias`, `nnx.Param`), so a base checkpoint
loads unchanged and the HF key table does not see the adapters. A and B are `nnx.LoRAParam`s named
`lora_a` / `lora_b`: their own parameters, which `LORA_RULES` (or any `ipjax.optim` rules) label
trainable while the base stays frozen. B starts at zero, so an untrained adapter changes nothing
(bit for bit: the added term is exactly +0). A is uniform in +-1/sqrt(in) (PEFT's Kaiming-uniform
with a = sqrt(5)).

Dropout acts on the adapter's input only (as PEFT) and needs an explicit key: the model passes
`dropout_key` down; without a key (evaluation) it is off.

`merge_lora` folds trained adapters into the base kernels (W + scale A B) for export to an HF folder;
`with_base_params` builds a LoRA model from base weights (e.g. a converted checkpoint) and fresh
adapters (`adapter_state`) without initialising the base.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Callable, Iterable, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

Array = jax.Array
DEFAULT_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")

# ipjax.optim rules: adapters train, everything else under the VLM is frozen.
LORA_RULES = ((r"(^|\.)lora_[ab]$", "lora"), (r".*", "frozen"))


@dataclasses.dataclass(frozen=True)
class LoRAConfig:
  """rank r, alpha (scale = alpha / r), dropout on the adapter input, and the projection names to adapt."""

  rank: int = 16
  alpha: float = 32.0
  dropout: float = 0.0
  targets: tuple[str, ...] = DEFAULT_TARGETS

  def __post_init__(self):
    if not (isinstance(self.rank, int) and self.rank > 0):
      raise ValueError(f"lora.rank must be a positive int, got {self.rank!r}")
    if not 0.0 <= self.dropout < 1.0:
      raise ValueError(f"lora.dropout must be in [0, 1), got {self.dropout}")
    object.__setattr__(self, "targets", tuple(self.targets))
    unknown = sorted(set(self.targets) - set(DEFAULT_TARGETS))
    if unknown or not self.targets:
      raise ValueError(f"lora.targets {list(self.targets)}: choose among {list(DEFAULT_TARGETS)}")

  @property
  def scale(self) -> float:
    return float(self.alpha) / self.rank

  @classmethod
  def from_mapping(cls, d: Mapping | None) -> "LoRAConfig | None":
    """From a dict / ml_collections ConfigDict (keys rank, alpha, dropout, targets); None or rank 0 ->
    None."""
    if d is None:
      return None
    d = dict(d)
    if int(d.get("rank", 1)) == 0:
      return None
    known = {f.name for f in dataclasses.fields(cls)}
    extra = sorted(set(d) - known)
    if extra:
      raise ValueError(f"unknown lora config field(s) {extra}; known: {sorted(known)}")
    return cls(**d)


def init_a(key: Array, shape: tuple[int, ...]) -> Array:
  """A `[..., in, rank]`: uniform in +-1/sqrt(in) (B is zero)."""
  bound = 1.0 / math.sqrt(shape[-2])
  return jax.random.uniform(key, shape, jnp.float32, -bound, bound)


class LoRALinear(nnx.Module):
  """`nnx.Linear` plus a low-rank adapter (module docstring). x `[..., in]` -> `[..., out]`."""

  def __init__(self, in_features: int, out_features: int, lora: LoRAConfig, *, use_bias: bool,
               dtype=jnp.float32, rngs: nnx.Rngs):
    self.in_features, self.out_features = in_features, out_features
    self.dtype = dtype
    self.scale = lora.scale
    self.dropout = lora.dropout
    self.kernel = nnx.Param(nnx.initializers.lecun_normal()(rngs.params(), (in_features, out_features)))
    self.bias = nnx.Param(jnp.zeros((out_features,), jnp.float32)) if use_bias else None
    self.lora_a = nnx.LoRAParam(init_a(rngs.params(), (in_features, lora.rank)))
    self.lora_b = nnx.LoRAParam(jnp.zeros((lora.rank, out_features), jnp.float32))

  def __call__(self, x: Array, dropout_key: Array | None = None) -> Array:
    x = x.astype(self.dtype)
    y = x @ self.kernel[...].astype(self.dtype)
    if self.bias is not None:
      y = y + self.bias[...].astype(self.dtype)
    xa = x
    if self.dropout > 0.0 and dropout_key is not None:
      keep = jax.random.bernoulli(dropout_key, 1.0 - self.dropout, x.shape)
      xa = jnp.where(keep, x / (1.0 - self.dropout), 0.0).astype(self.dtype)
    delta = (xa @ self.lora_a[...].astype(self.dtype)) @ self.lora_b[...].astype(self.dtype)
    return y + (self.scale * delta).astype(self.dtype)


def projection(name: str, in_features: int, out_features: int, *, lora: LoRAConfig | None, use_bias: bool,
               dtype=jnp.float32, rngs: nnx.Rngs) -> nnx.Module:
  """The projection `name`: a `LoRALinear` if `lora` targets it, else a plain `nnx.Linear`."""
  if lora is not None and name in lora.targets:
    return LoRALinear(in_features, out_features, lora, use_bias=use_bias, dtype=dtype, rngs=rngs)
  return nnx.Linear(in_features, out_features, use_bias=use_bias, dtype=dtype, rngs=rngs)


def apply(proj: nnx.Module, x: Array, dropout_key: Array | None = None) -> Array:
  """Calls a projection made by `projection` (only adapters take a dropout key)."""
  if isinstance(proj, LoRALinear):
    return proj(x, dropout_key)
  return proj(x)


def is_adapter(path: Iterable) -> bool:
  return str(tuple(path)[-1]) in ("lora_a", "lora_b")


def merge_lora(params: Mapping[tuple[str, ...], object], lora: LoRAConfig | float
               ) -> dict[tuple[str, ...], np.ndarray]:
  """{path: array} with adapters -> base {path: array}: kernel += scale * A @ B (float32), adapters dropped.

  lora: the LoRAConfig used in training, or its scale (alpha / rank). Stacked layers (leading layer
  axis on kernel, A and B) merge layer by layer via a batched matmul.
  """
  scale = lora.scale if isinstance(lora, LoRAConfig) else float(lora)
  out = {tuple(p): np.asarray(v) for p, v in params.items() if not is_adapter(p)}
  for path in params:
    if str(path[-1]) != "lora_a":
      continue
    base = tuple(path[:-1])
    a = np.asarray(params[path], np.float32)
    b = np.asarray(params[base + ("lora_b",)], np.float32)
    kernel = base + ("kernel",)
    if kernel not in out:
      raise KeyError(f"adapter {'.'.join(map(str, path))} has no base kernel")
    merged = np.asarray(out[kernel], np.float32) + scale * np.matmul(a, b)
    out[kernel] = merged.astype(np.asarray(out[kernel]).dtype)
  return out


def adapter_state(model: nnx.Module, seed: int = 0) -> dict[tuple[str, ...], np.ndarray]:
  """Fresh adapters for `model` (abstract or concrete): {path: array}, A uniform in +-1/sqrt(in), B zero.

  Only the adapters' shapes are read, so a 4B model's base weights are never initialised or touched.
  Host-side numpy draws (no XLA compile per shape), seeded per path so traversal order does not matter.
  """
  out = {}
  for path, var in nnx.to_flat_state(nnx.state(model, nnx.LoRAParam)):
    key = tuple(map(str, path))
    shape = tuple(var.shape)
    if key[-1] == "lora_a":
      rng = np.random.default_rng([seed, zlib.crc32(".".join(key).encode())])
      bound = 1.0 / math.sqrt(shape[-2])
      out[key] = rng.uniform(-bound, bound, shape).astype(np.float32)
    else:
      out[key] = np.zeros(shape, np.float32)
  return out


def with_base_params(factory: Callable[[nnx.Rngs], nnx.Module], base: Mapping[tuple[str, ...], object],
                     seed: int = 0) -> nnx.Module:
  """A LoRA model whose base weights are `base` ({path: array}, e.g. `convert.qwen3vl` output) and whose
  adapters are freshly initialised. Every base parameter must be present with its shape."""
  from ipjax.model.init import abstract  # keep this module light at import

  model = abstract(factory)
  flat = nnx.to_flat_state(nnx.state(model, nnx.Param))
  missing = [p for p, v in flat if not isinstance(v, nnx.LoRAParam) and tuple(map(str, p)) not in base]
  if missing:
    raise KeyError(f"{len(missing)} base parameter(s) missing, e.g. {'.'.join(map(str, missing[0]))}")
  adapters = adapter_state(model, seed)
  for path, var in flat:
    key = tuple(map(str, path))
    value = adapters[key] if isinstance(var, nnx.LoRAParam) else base[key]
    if tuple(value.shape) != tuple(var.shape):
      raise ValueError(f"{'.'.join(key)}: shape {tuple(value.shape)} vs model {tuple(var.shape)}")
    var.set_value(jnp.asarray(value, var.dtype))
  return model
