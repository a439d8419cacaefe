"""Transformer building blocks shared by DINOv2, the aggregator and the camera head.

Module and parameter names follow VGGT's PyTorch checkpoint (`norm1`, `attn.qkv`, `attn.q_norm`,
`ls1.gamma`, `mlp.fc1`, ...), so the converter is a table of renames and layout transforms.

Numerics (those of VGGT's released code, which parity depends on): exact (erf) GELU, LayerNorm eps set explicitly (1e-6 in DINOv2,
1e-5 elsewhere), softmax scale 1/sqrt(head_dim). Matmuls run in `dtype` (the compute dtype); norms,
LayerScale and the residual stream stay float32, as VGGT's under autocast (the fp32 gamma promotes).
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.model.attention import dot_product_attention
from ipjax.model.rope import apply_rope_2d

Array = jax.Array


def gelu(x: Array) -> Array:
  """Exact GELU (torch.nn.GELU()); jax's default is the tanh approximation."""
  return jax.nn.gelu(x, approximate=False)


def layer_norm(dim: int, eps: float, rngs: nnx.Rngs, use_affine: bool = True) -> nnx.LayerNorm:
  return nnx.LayerNorm(dim, epsilon=eps, dtype=jnp.float32, use_bias=use_affine, use_scale=use_affine,
                       use_fast_variance=False, rngs=rngs)


class LayerScale(nnx.Module):
  """Per-channel residual gate `x * gamma`."""

  def __init__(self, dim: int, init: float):
    self.gamma = nnx.Param(jnp.full((dim,), init, jnp.float32))

  def __call__(self, x: Array) -> Array:
    return x.astype(jnp.float32) * self.gamma[...]


class Mlp(nnx.Module):
  """fc1 -> exact GELU -> fc2."""

  def __init__(self, dim: int, hidden: int, out: int | None = None, *, dtype=jnp.float32, rngs: nnx.Rngs):
    self.fc1 = nnx.Linear(dim, hidden, dtype=dtype, rngs=rngs)
    self.fc2 = nnx.Linear(hidden, out or dim, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array) -> Array:
    return self.fc2(gelu(self.fc1(x)))


class Attention(nnx.Module):
  """Multi-head self-attention with fused qkv, optional QK-norm and optional 2D RoPE.

  The qkv output axis is ordered (q, k, v), heads contiguous inside each, as in VGGT.
  """

  def __init__(self, dim: int, num_heads: int, *, qk_norm: bool, dtype=jnp.float32,
               attention_impl: str = "auto", rngs: nnx.Rngs):
    self.num_heads = num_heads
    self.head_dim = dim // num_heads
    self.dtype = dtype
    self.attention_impl = attention_impl
    self.qkv = nnx.Linear(dim, 3 * dim, dtype=dtype, rngs=rngs)
    self.q_norm = layer_norm(self.head_dim, 1e-5, rngs) if qk_norm else None
    self.k_norm = layer_norm(self.head_dim, 1e-5, rngs) if qk_norm else None
    self.proj = nnx.Linear(dim, dim, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array, rope: tuple[Array, Array] | None = None,
               key_mask: Array | None = None) -> Array:
    """x `[B, T, C]`, rope tables `[T, head_dim]` each, key_mask `[B, T]` -> `[B, T, C]`."""
    b, t, c = x.shape
    qkv = self.qkv(x).reshape(b, t, 3, self.num_heads, self.head_dim)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]  # [B, T, H, D]
    if self.q_norm is not None:
      q = self.q_norm(q).astype(self.dtype)
      k = self.k_norm(k).astype(self.dtype)
    if rope is not None:
      q = apply_rope_2d(q, *rope)
      k = apply_rope_2d(k, *rope)
    out = dot_product_attention(q, k, v, key_mask=key_mask, implementation=self.attention_impl)
    return self.proj(out.reshape(b, t, c))


class Block(nnx.Module):
  """Pre-norm ViT block: `x += ls1(attn(norm1(x))); x += ls2(mlp(norm2(x)))`."""

  def __init__(self, dim: int, num_heads: int, *, mlp_ratio: float = 4.0, qk_norm: bool = False,
               eps: float = 1e-5, layerscale_init: float = 0.01, dtype=jnp.float32,
               attention_impl: str = "auto", rngs: nnx.Rngs):
    self.norm1 = layer_norm(dim, eps, rngs)
    self.attn = Attention(dim, num_heads, qk_norm=qk_norm, dtype=dtype, attention_impl=attention_impl,
                          rngs=rngs)
    self.ls1 = LayerScale(dim, layerscale_init)
    self.norm2 = layer_norm(dim, eps, rngs)
    self.mlp = Mlp(dim, int(dim * mlp_ratio), dtype=dtype, rngs=rngs)
    self.ls2 = LayerScale(dim, layerscale_init)

  def __call__(self, x: Array, rope: tuple[Array, Array] | None = None,
               key_mask: Array | None = None) -> Array:
    x = x + self.ls1(self.attn(self.norm1(x), rope, key_mask))
    return x + self.ls2(self.mlp(self.norm2(x)))


def stacked_blocks(depth: int, rngs: nnx.Rngs, **block_kwargs) -> Block:
  """`depth` Blocks with every parameter stacked on a leading layer axis (for `scan_blocks`)."""

  @nnx.split_rngs(splits=depth)
  @nnx.vmap(in_axes=(0,), out_axes=0)
  def make(r: nnx.Rngs) -> Block:
    return Block(rngs=r, **block_kwargs)

  return make(rngs)


def remat_policy(name: str):
  """Rematerialisation policy by name: 'none' (keep everything), 'full' (save nothing), 'dots'."""
  policies = {
      "full": jax.checkpoint_policies.nothing_saveable,
      "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
  }
  if name == "none":
    return None
  if name not in policies:
    raise ValueError(f"unknown remat policy {name!r}; choose none, full or dots")
  return policies[name]


_UNROLL_SCANS = contextvars.ContextVar("unroll_scans", default=False)


@contextlib.contextmanager
def unrolled_scans():
  """Trace block scans fully unrolled: XLA's cost analysis counts a while-loop body only once, so
  FLOP counting lowers the model inside this context (the compiled program keeps the loop)."""
  token = _UNROLL_SCANS.set(True)
  try:
    yield
  finally:
    _UNROLL_SCANS.reset(token)


def scan(body, carry, xs):
  """`jax.lax.scan` over stacked layers (unrolled inside `unrolled_scans()`)."""
  return jax.lax.scan(body, carry, xs, unroll=True if _UNROLL_SCANS.get() else 1)
