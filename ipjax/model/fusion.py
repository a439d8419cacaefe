"""Cross-pathway fusion (paper eq. 2): semantic tokens read the VLM's keys and values.

    s' = s + gamma * Proj(Attn(W_Q s, K, V)),    gamma initialised to 0

Queries are projected from the semantic tokens to the VLM's KV heads and head size (more query
heads than KV heads is grouped-query attention); K and V are used as stored (keys after the VLM's
k_norm, before its rotary embedding). Each query head is RMS-normalised like the VLM's own queries,
so query and key scales match. Positions:

- observed frames: 2D rotary on queries and keys, both in the shared patch-grid frame (semantic token
  at its cell centre, VLM token mapped by `ipjax.grids.vlm_token_positions`);
- target frame: 1D rotary on the instruction keys only (the queries have no sequence position).

Padded KV tokens are masked, and a query row with no valid key gets a zero update.
`LinearFusion` is the paper's ablation: the mean of the valid (K, V) tokens, projected and gated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ipjax.model.attention import dot_product_attention
from ipjax.model.layers import LayerScale, layer_norm
from ipjax.model.rope import apply_rope_1d, apply_rope_2d, rope_tables, rope_tables_1d

Array = jax.Array


class CrossFusion(nnx.Module):
  def __init__(self, dim: int, kv_heads: int, head_dim: int, query_heads: int, *, dtype=jnp.float32,
               rope_base_2d: float = 100.0, rope_base_1d: float = 10000.0, attention_impl: str = "auto",
               rngs: nnx.Rngs):
    self.kv_heads, self.head_dim, self.query_heads = kv_heads, head_dim, query_heads
    self.dtype = dtype
    self.rope_base_2d, self.rope_base_1d = rope_base_2d, rope_base_1d
    self.attention_impl = attention_impl
    self.norm = layer_norm(dim, 1e-5, rngs)
    self.q_proj = nnx.Linear(dim, query_heads * head_dim, dtype=dtype, rngs=rngs)
    self.q_norm = nnx.RMSNorm(head_dim, epsilon=1e-6, dtype=jnp.float32, rngs=rngs)
    self.proj = nnx.Linear(query_heads * head_dim, dim, dtype=dtype, rngs=rngs)
    self.gamma = LayerScale(dim, 0.0)

  def __call__(self, s: Array, k: Array, v: Array, key_valid: Array, q_pos: Array | None,
               k_pos: Array) -> Array:
    """s `[N, Q, C]`; k, v `[N, T, kv_heads, head_dim]`; key_valid `[N, T]`.

    2D mode: q_pos `[Q, 2]`, k_pos `[N, T, 2]`. 1D mode (q_pos None): k_pos `[N, T]`. Returns s'.
    """
    n, nq, _ = s.shape
    q = self.q_proj(self.norm(s)).reshape(n, nq, self.query_heads, self.head_dim)
    q = self.q_norm(q).astype(self.dtype)
    k, v = k.astype(self.dtype), v.astype(self.dtype)
    if q_pos is not None:
      q = apply_rope_2d(q, *rope_tables(q_pos, self.head_dim, self.rope_base_2d))
      k = apply_rope_2d(k, *rope_tables(k_pos, self.head_dim, self.rope_base_2d))
    else:
      k = apply_rope_1d(k, *rope_tables_1d(k_pos, self.head_dim, self.rope_base_1d))
    groups = self.query_heads // self.kv_heads
    if groups > 1:  # query head h reads kv head h // groups
      k, v = jnp.repeat(k, groups, axis=2), jnp.repeat(v, groups, axis=2)
    out = dot_product_attention(q, k, v, key_mask=key_valid, implementation=self.attention_impl)
    out = self.proj(out.reshape(n, nq, -1))
    has_keys = key_valid.any(axis=-1)[:, None, None]
    return s + jnp.where(has_keys, self.gamma(out), 0.0)


class LinearFusion(nnx.Module):
  def __init__(self, dim: int, kv_heads: int, head_dim: int, *, dtype=jnp.float32, rngs: nnx.Rngs, **_):
    self.dtype = dtype
    self.proj = nnx.Linear(2 * kv_heads * head_dim, dim, dtype=dtype, rngs=rngs)
    self.gamma = LayerScale(dim, 0.0)

  def __call__(self, s: Array, k: Array, v: Array, key_valid: Array, q_pos=None, k_pos=None) -> Array:
    kv = jnp.concatenate([k, v], axis=-1).reshape(k.shape[0], k.shape[1], -1).astype(jnp.float32)
    w = key_valid.astype(jnp.float32)[..., None]
    pooled = (kv * w).sum(1) / jnp.maximum(w.sum(1), 1.0)  # [N, 2 * kv_heads * head_dim]
    # A row with no valid key (a padded frame) gets no update, not the projection's bias: as CrossFusion.
    has_keys = (w.sum(1) > 0).astype(self.dtype)  # [N, 1]
    return s + (self.gamma(self.proj(pooled.astype(self.dtype))) * has_keys)[:, None, :]
