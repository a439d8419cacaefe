"""Scaled dot-product attention with a selectable implementation.

Every caller passes `[batch, tokens, heads, head_dim]` (the layout `jax.nn.dot_product_attention`
wants; passing head-major arrays there silently attends over the wrong axis). Implementations:

- "xla":        `jax.nn.dot_product_attention(implementation="xla")`, portable reference.
- "cudnn":      `jax.nn.dot_product_attention(implementation="cudnn")`, fused flash kernel on NVIDIA GPUs
                (bf16/fp16 inputs).
- "head_major": explicit transpose to `[B, H, T, D]`, two batched matmuls and an fp32 softmax. On CPU
                this is ~1.6x faster than "xla" (the score matmul gets a contiguous layout).
- "chunked":    head_major over blocks of QUERY_CHUNK queries, one block at a time (`lax.map`), each
                block rematerialised in the backward pass: the exact softmax (every block sees all keys)
                with score memory O(chunk x T_k) instead of O(T_q x T_k). For long global attention
                where no fused kernel exists (CPU, or TPU without a Pallas kernel): VGGT-1B's global
                layers over 5 frames of 392x518 have 10,385 tokens, a 6.9 GB float32 score matrix.
- "auto":       cudnn on GPU for half-precision inputs, head_major on CPU, xla elsewhere (TPU: XLA fuses
                well; a Pallas splash kernel can be registered in `IMPLEMENTATIONS`).

`key_mask` `[B, T_k]` (True = attend) masks padded tokens (padded frames, padded KV tokens).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

Array = jax.Array


def _xla(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  mask = None if key_mask is None else key_mask[:, None, None, :]
  return jax.nn.dot_product_attention(q, k, v, mask=mask, scale=scale, implementation="xla")


def _cudnn(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  if key_mask is None:
    return jax.nn.dot_product_attention(q, k, v, scale=scale, implementation="cudnn")
  # cuDNN takes padding as sequence lengths; valid keys must come first (true for our padding).
  lengths = key_mask.sum(-1).astype(jnp.int32)
  q_len = jnp.full((q.shape[0],), q.shape[1], jnp.int32)
  return jax.nn.dot_product_attention(
      q, k, v, scale=scale, query_seq_lengths=q_len, key_value_seq_lengths=lengths, implementation="cudnn")


def _head_major(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  qh = jnp.swapaxes(q, 1, 2)  # [B, H, Tq, D]
  kh = jnp.swapaxes(k, 1, 2)
  vh = jnp.swapaxes(v, 1, 2)
  scores = jnp.einsum("bhqd,bhkd->bhqk", qh * jnp.asarray(scale, q.dtype), kh,
                      preferred_element_type=jnp.float32)
  if key_mask is not None:
    scores = jnp.where(key_mask[:, None, None, :], scores, jnp.finfo(jnp.float32).min)
  probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
  out = jnp.einsum("bhqk,bhkd->bhqd", probs, vh)
  return jnp.swapaxes(out, 1, 2)


QUERY_CHUNK = 1024


def _chunked(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  b, tq, h, d = q.shape
  if tq <= QUERY_CHUNK:
    return _head_major(q, k, v, key_mask, scale)
  n = -(-tq // QUERY_CHUNK)
  qp = jnp.pad(q, ((0, 0), (0, n * QUERY_CHUNK - tq), (0, 0), (0, 0)))  # padded queries are dropped below
  blocks = jnp.moveaxis(qp.reshape(b, n, QUERY_CHUNK, h, d), 1, 0)  # [n, B, chunk, H, D]
  block = jax.checkpoint(lambda qb: _head_major(qb, k, v, key_mask, scale))
  out = jax.lax.map(block, blocks)  # [n, B, chunk, H, D]
  return jnp.moveaxis(out, 0, 1).reshape(b, n * QUERY_CHUNK, h, d)[:, :tq]


def _auto(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  platform = jax.devices()[0].platform
  if platform == "gpu" and q.dtype in (jnp.bfloat16, jnp.float16):
    return _cudnn(q, k, v, key_mask, scale)
  if platform == "cpu":
    return _head_major(q, k, v, key_mask, scale)
  return _xla(q, k, v, key_mask, scale)


IMPLEMENTATIONS: dict[str, Callable[..., Array]] = {
    "xla": _xla, "cudnn": _cudnn, "head_major": _head_major, "chunked": _chunked, "auto": _auto,
}


def dot_product_attention(q: Array, k: Array, v: Array, *, key_mask: Array | None = None,
                          implementation: str = "auto") -> Array:
  """softmax(q k^T / sqrt(D)) v over `[B, T, H, D]` arrays; returns `[B, Tq, H, D]`."""
  if implementation not in IMPLEMENTATIONS:
    raise ValueError(f"unknown attention implementation {implementation!r}; choose from {sorted(IMPLEMENTATIONS)}")
  scale = 1.0 / float(q.shape[-1]) ** 0.5
  return IMPLEMENTATIONS[implementation](q, k, v, key_mask, scale)
