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
- "blocked":    flash-style (FlashAttention-2, Dao 2023): tiles of BLOCK_Q queries x BLOCK_K keys, an
                online softmax over the key tiles (running max and sum, float32 accumulators), a custom
                VJP that recomputes each tile's scores in the backward, so no score matrix is stored in
                either pass. Choices measured on this project's 2-core AMD EPYC CPU with XLA's CPU backend
                (jax 0.10.2, float32, 16 heads of 64, VGGT-1B's global attention; shared machine, so
                timings were interleaved and compared within one run): head-major tiles `[B, H, tile, D]`
                with keys pre-transposed to `[B, H, D, tile]` (a token-major `[B, tile, H, D]` layout ran
                ~1.4x slower; untransposed keys made the score dot up to ~1.6x slower); tiles of 1024 queries x
                512 keys, each shrunk to a divisor of the token count where one lies within 2x (2632 tokens:
                658 x 376, no padding and no bias pass; padding to a full tile ran ~1.5x slower; 256-query
                tiles ran the forward 15-25% slower, smaller tiles slower still: per-op overhead outweighs
                keeping a tile in cache); scan loops (unrolling the key loop was slower); the score tile and
                the probabilities kept out of one fused YNNPACK op by optimisation barriers. The forward ran
                ~1.6x (1316 tokens) to ~1.8x (2632) faster than head_major but still takes ~2x torch's SDPA
                (a fused kernel whose per-head tiles stay in cache; a 1316-token score matrix written once
                to memory already costs XLA more than SDPA's whole forward); at 340 tokens it tied head_major.
- "auto":       cudnn on GPU for half-precision inputs; on CPU blocked from BLOCKED_MIN_TOKENS (1024) key
                tokens (VGGT's global attention over 4+ frames of 252 x 252), head_major below (frame
                attention, short global attention); xla elsewhere (TPU: XLA fuses well; a Pallas splash
                kernel can be registered in `IMPLEMENTATIONS`). `auto_choice` says which one runs.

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
  # The mask goes in as a mask (cuDNN adds it as a bias), not as sequence lengths: lengths assume the valid
  # keys come first, and in global attention the target frame's tokens come after padded observed frames.
  mask = None if key_mask is None else key_mask[:, None, None, :]
  return jax.nn.dot_product_attention(q, k, v, mask=mask, scale=scale, implementation="cudnn")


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


# Blocked (flash-style) attention: tiles of BLOCK_Q queries x BLOCK_K keys, an online softmax over the key
# tiles (running max, running sum, float32 accumulators), the backward recomputing each tile's scores from
# the saved row max and sum (FlashAttention-2, Dao 2023, Algorithm 2) so no score matrix is ever stored.
BLOCK_Q = 1024
BLOCK_K = 512
# "auto" on CPU switches from head_major to blocked at this many key tokens (blocked won clearly at 1316,
# tied at 340).
BLOCKED_MIN_TOKENS = 1024


def _tile_size(t: int, target: int) -> int:
  """The largest divisor of t in [target / 2, target] (no padding, no bias pass), else target (padded).

  VGGT's global attention has S * (h * w + 5) tokens, so a frame's token count often divides it.
  """
  if t <= target:
    return t
  return next((n for n in range(target, target // 2 - 1, -1) if t % n == 0), target)


def _tiles(x: Array, n: int, size: int) -> Array:
  """`[B, T, H, D]` -> `[n, B, H, size, D]`, T zero-padded to n * size."""
  b, t, h, d = x.shape
  x = jnp.pad(x, ((0, 0), (0, n * size - t), (0, 0), (0, 0)))
  return jnp.transpose(x.reshape(b, n, size, h, d), (1, 0, 3, 2, 4))


def _tile_scores(qt: Array, kt_t: Array, bias: Array | None) -> Array:
  """Scaled queries `[B, H, bq, D]` x transposed keys `[B, H, D, bk]` -> float32 scores `[B, H, bq, bk]`."""
  s = jnp.einsum("bhqd,bhdk->bhqk", qt, kt_t, preferred_element_type=jnp.float32)
  s = s if bias is None else s + bias[:, None, None, :]
  # Kept apart from the softmax that follows: fused into one XLA CPU (YNNPACK) op with the exp and the
  # next dot, a tile ran slower than as separate ops.
  return jax.lax.optimization_barrier(s)


def _flash_forward(qs: Array, kt: Array, vt: Array, bias: Array | None) -> tuple[Array, tuple[Array, Array]]:
  """qs `[nq, B, H, bq, D]` (already scaled), kt/vt `[nk, B, H, bk, D]`, bias `[nk, B, bk]` or None
  -> out `[nq, B, H, bq, D]` (v's dtype), each row's score max and 1 / softmax sum `[nq, B, H, bq]` float32
  (kept apart, not as log-sum-exp: a fully masked row's max is finfo.min, which absorbs the log)."""
  kt_t = jnp.swapaxes(kt, -1, -2)  # [nk, B, H, D, bk]

  def query_tile(q):
    def key_tile(carry, xs):
      m, l, acc = carry
      k_t, v, bb = xs
      s = _tile_scores(q, k_t, bb)
      m_new = jnp.maximum(m, s.max(-1))
      alpha = jnp.exp(m - m_new)  # m = -inf on the first tile gives 0: the first tile has a real key
      p = jnp.exp(s - m_new[..., None])
      l = l * alpha + p.sum(-1)
      p = jax.lax.optimization_barrier(p.astype(v.dtype))
      acc = acc * alpha[..., None] + jnp.einsum("bhqk,bhkd->bhqd", p, v, preferred_element_type=jnp.float32)
      return (m_new, l, acc), None

    rows = q.shape[:-1]
    init = (jnp.full(rows, -jnp.inf, jnp.float32), jnp.zeros(rows, jnp.float32),
            jnp.zeros(q.shape, jnp.float32))
    (m, l, acc), _ = jax.lax.scan(key_tile, init, (kt_t, vt, bias))
    inv_l = 1.0 / l
    return (acc * inv_l[..., None]).astype(vt.dtype), (m, inv_l)

  return jax.lax.map(query_tile, qs)


@jax.custom_vjp
def _flash(qs: Array, kt: Array, vt: Array, bias: Array | None) -> Array:
  return _flash_forward(qs, kt, vt, bias)[0]


def _flash_fwd(qs, kt, vt, bias):
  out, stats = _flash_forward(qs, kt, vt, bias)
  return out, (qs, kt, vt, bias, out, stats)


def _flash_bwd(res, dout):
  """Per key tile j (outer scan) and query tile i (inner scan): p = exp(s - m) / l, dv_j += p^T do_i,
  ds = p * (do_i v_j^T - rowsum(do_i * o_i)), dq_i += ds k_j, dk_j += ds^T q_i (FlashAttention-2, Alg. 2)."""
  qs, kt, vt, bias, out, (m, inv_l) = res
  delta = jnp.sum(dout.astype(jnp.float32) * out.astype(jnp.float32), -1)  # [nq, B, H, bq]

  def key_tile(dq, xs):
    k, k_t, v_t, bb = xs

    def query_tile(carry, ys):
      dk, dv = carry
      q, do, m_i, inv_l_i, delta_i, dq_i = ys
      p = jnp.exp(_tile_scores(q, k_t, bb) - m_i[..., None]) * inv_l_i[..., None]  # [B, H, bq, bk]
      dv = dv + jnp.einsum("bhqk,bhqd->bhkd", p.astype(do.dtype), do, preferred_element_type=jnp.float32)
      dp = jnp.einsum("bhqd,bhdk->bhqk", do, v_t, preferred_element_type=jnp.float32)
      ds = p * (dp - delta_i[..., None])
      if bb is not None:  # masked scores are constants (head_major's `where`): no gradient to q or k
        ds = jnp.where(bb[:, None, None, :] == 0.0, ds, 0.0)
      ds = ds.astype(q.dtype)
      dq_i = dq_i + jnp.einsum("bhqk,bhkd->bhqd", ds, k, preferred_element_type=jnp.float32)
      dk = dk + jnp.einsum("bhqk,bhqd->bhkd", ds, q, preferred_element_type=jnp.float32)
      return (dk, dv), dq_i

    zeros = jnp.zeros(k.shape, jnp.float32)
    (dk, dv), dq = jax.lax.scan(query_tile, (zeros, zeros), (qs, dout, m, inv_l, delta, dq))
    return dq, (dk, dv)

  xs = (kt, jnp.swapaxes(kt, -1, -2), jnp.swapaxes(vt, -1, -2), bias)
  dq, (dk, dv) = jax.lax.scan(key_tile, jnp.zeros(qs.shape, jnp.float32), xs)
  return dq.astype(qs.dtype), dk.astype(kt.dtype), dv.astype(vt.dtype), None


_flash.defvjp(_flash_fwd, _flash_bwd)


def _blocked(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  b, tq, h, d = q.shape
  tk = k.shape[1]
  bq, bk = _tile_size(tq, BLOCK_Q), _tile_size(tk, BLOCK_K)
  nq, nk = -(-tq // bq), -(-tk // bk)
  bias = None
  if key_mask is not None or nk * bk != tk:
    # Masked keys score finfo.min (as head_major: a fully masked row averages all real keys, no NaN);
    # padding keys score -inf, so they never enter any row's softmax.
    valid = jnp.ones((b, tk), bool) if key_mask is None else key_mask
    bias = jnp.where(valid, 0.0, jnp.finfo(jnp.float32).min).astype(jnp.float32)
    bias = jnp.pad(bias, ((0, 0), (0, nk * bk - tk)), constant_values=-jnp.inf)
    bias = jnp.moveaxis(bias.reshape(b, nk, bk), 1, 0)  # [nk, B, bk]
  qs = _tiles(q * jnp.asarray(scale, q.dtype), nq, bq)  # padded queries are dropped below
  out = _flash(qs, _tiles(k, nk, bk), _tiles(v, nk, bk), bias)  # [nq, B, H, bq, D]
  return jnp.transpose(out, (1, 0, 3, 2, 4)).reshape(b, nq * bq, h, d)[:, :tq]


def auto_choice(q: Array, k: Array) -> str:
  """The implementation "auto" runs for these `[B, T, H, D]` inputs on the default backend."""
  platform = jax.devices()[0].platform
  if platform == "gpu" and q.dtype in (jnp.bfloat16, jnp.float16):
    return "cudnn"
  if platform == "cpu":
    return "blocked" if k.shape[1] >= BLOCKED_MIN_TOKENS else "head_major"
  return "xla"


def _auto(q: Array, k: Array, v: Array, key_mask: Array | None, scale: float) -> Array:
  return IMPLEMENTATIONS[auto_choice(q, k)](q, k, v, key_mask, scale)


IMPLEMENTATIONS: dict[str, Callable[..., Array]] = {
    "xla": _xla, "cudnn": _cudnn, "head_major": _head_major, "chunked": _chunked, "blocked": _blocked,
    "auto": _auto,
}


def dot_product_attention(q: Array, k: Array, v: Array, *, key_mask: Array | None = None,
                          implementation: str = "auto") -> Array:
  """softmax(q k^T / sqrt(D)) v over `[B, T, H, D]` arrays; returns `[B, Tq, H, D]`."""
  if implementation not in IMPLEMENTATIONS:
    raise ValueError(f"unknown attention implementation {implementation!r}; choose from {sorted(IMPLEMENTATIONS)}")
  scale = 1.0 / float(q.shape[-1]) ** 0.5
  return IMPLEMENTATIONS[implementation](q, k, v, key_mask, scale)
