"""The attention implementations against a float64 numpy reference: outputs and gradients, padded keys."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ipjax.model import attention as A
from tests.parity_utils import rel_l2


def reference(q, k, v, key_mask):
  s = np.einsum("bqhd,bkhd->bhqk", q, k) / np.sqrt(q.shape[-1])
  s = np.where(key_mask[:, None, None, :], s, -np.inf)
  p = np.exp(s - s.max(-1, keepdims=True))
  p /= p.sum(-1, keepdims=True)
  return np.einsum("bhqk,bkhd->bqhd", p, v)


@pytest.fixture
def qkv():
  rng = np.random.default_rng(0)
  q, k, v = (rng.normal(size=(2, n, 3, 8)).astype(np.float32) for n in (37, 29, 29))
  key_mask = np.ones((2, 29), bool)
  key_mask[1, 20:] = False  # a padded sample
  return q, k, v, key_mask


@pytest.mark.parametrize("impl", ["xla", "head_major", "chunked", "blocked"])
def test_outputs_match_reference(impl, qkv, monkeypatch):
  monkeypatch.setattr(A, "QUERY_CHUNK", 8)  # 37 queries: 5 blocks, the last one padded
  monkeypatch.setattr(A, "BLOCK_Q", 8)
  monkeypatch.setattr(A, "BLOCK_K", 8)  # 29 keys: 4 tiles, the last one padded
  q, k, v, key_mask = qkv
  got = A.dot_product_attention(*(jnp.asarray(x) for x in (q, k, v)), key_mask=jnp.asarray(key_mask),
                                implementation=impl)
  want = reference(*(x.astype(np.float64) for x in (q, k, v)), key_mask)
  assert rel_l2(np.asarray(got), want) < 1e-6


def test_chunked_gradients_equal_head_major(qkv, monkeypatch):
  monkeypatch.setattr(A, "QUERY_CHUNK", 8)
  q, k, v, key_mask = (jnp.asarray(x) for x in qkv)
  w = jnp.asarray(np.random.default_rng(1).normal(size=(2, 37, 3, 8)).astype(np.float32))

  def loss(impl):
    return lambda q, k, v: jnp.sum(w * A.dot_product_attention(q, k, v, key_mask=key_mask,
                                                               implementation=impl))

  want = jax.grad(loss("head_major"), argnums=(0, 1, 2))(q, k, v)
  got = jax.grad(loss("chunked"), argnums=(0, 1, 2))(q, k, v)
  for g, r in zip(got, want):
    assert rel_l2(np.asarray(g), np.asarray(r)) < 1e-6
  assert float(jnp.abs(want[1][1, 20:]).max()) == 0.0  # padded keys get no gradient


@pytest.mark.parametrize("tq,tk,bq,bk", [
    (64, 64, 16, 32),   # whole tiles
    (37, 29, 16, 8),    # neither a multiple of its tile: padded queries and keys
    (20, 45, 32, 64),   # one tile each, smaller than the tile
    (50, 50, 7, 13),    # odd tile sizes
])
@pytest.mark.parametrize("masked", [False, True])
def test_blocked_exact_against_float64(tq, tk, bq, bk, masked, monkeypatch):
  monkeypatch.setattr(A, "BLOCK_Q", bq)
  monkeypatch.setattr(A, "BLOCK_K", bk)
  rng = np.random.default_rng(tq * tk)
  q, k, v = (rng.normal(size=(2, n, 3, 16)).astype(np.float32) for n in (tq, tk, tk))
  key_mask = np.ones((2, tk), bool)
  if masked:
    key_mask[0, ::3] = False  # scattered holes, whole tiles masked for some tile sizes
    key_mask[1, tk // 2:] = False  # a padded sample
  got = A.dot_product_attention(*(jnp.asarray(x) for x in (q, k, v)),
                                key_mask=jnp.asarray(key_mask) if masked else None, implementation="blocked")
  want = reference(*(x.astype(np.float64) for x in (q, k, v)), key_mask)
  assert got.shape == (2, tq, 3, 16) and got.dtype == jnp.float32
  assert float(np.abs(np.asarray(got, np.float64) - want).max()) < 2e-6


def test_tile_size_divides_the_token_count_when_it_can():
  assert A._tile_size(2632, 256) == 188 and A._tile_size(2632, 512) == 376  # 8 frames of 329 tokens
  assert A._tile_size(1316, 512) == 329 and A._tile_size(300, 512) == 300
  assert A._tile_size(37, 16) == 16  # 37 is prime: padded to 3 tiles of 16


@pytest.mark.parametrize("masked", [False, True])
def test_blocked_gradients_equal_head_major(qkv, masked, monkeypatch):
  monkeypatch.setattr(A, "BLOCK_Q", 16)
  monkeypatch.setattr(A, "BLOCK_K", 8)
  q, k, v, key_mask = (jnp.asarray(x) for x in qkv)
  key_mask = key_mask if masked else None
  w = jnp.asarray(np.random.default_rng(1).normal(size=(2, 37, 3, 8)).astype(np.float32))

  def grads(impl):
    loss = lambda q, k, v: jnp.sum(w * A.dot_product_attention(q, k, v, key_mask=key_mask, implementation=impl))
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v)

  for g, r in zip(grads("blocked"), grads("head_major")):
    assert float(jnp.abs(g - r).max()) < 1e-5 * float(jnp.abs(r).max())
  if masked:
    assert float(jnp.abs(grads("blocked")[1][1, 20:]).max()) == 0.0  # padded keys get no gradient


def test_blocked_fully_masked_row_is_head_major_not_nan(monkeypatch):
  """A sample with every key masked: head_major averages all keys with no gradient to q or k; so does blocked."""
  monkeypatch.setattr(A, "BLOCK_Q", 8)
  monkeypatch.setattr(A, "BLOCK_K", 8)
  rng = np.random.default_rng(2)
  q, k, v, w = (jnp.asarray(rng.normal(size=(2, 13, 2, 8)).astype(np.float32)) for _ in range(4))
  key_mask = jnp.asarray(np.arange(13)[None, :] < np.array([[13], [0]]))  # sample 1: no valid key

  def run(impl):
    f = lambda q, k, v: A.dot_product_attention(q, k, v, key_mask=key_mask, implementation=impl)
    return (f(q, k, v), *jax.grad(lambda *a: jnp.sum(w * f(*a)), argnums=(0, 1, 2))(q, k, v))

  for got, want in zip(run("blocked"), run("head_major")):
    assert not bool(jnp.isnan(got).any())
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)


def test_blocked_half_precision_close_to_head_major():
  rng = np.random.default_rng(3)
  q, k, v = (jnp.asarray(rng.normal(size=(1, 300, 2, 16)), jnp.bfloat16) for _ in range(3))
  got = A.dot_product_attention(q, k, v, implementation="blocked")
  want = A.dot_product_attention(q, k, v, implementation="head_major")
  assert got.dtype == jnp.bfloat16
  assert rel_l2(np.asarray(got, np.float32), np.asarray(want, np.float32)) < 1e-2


def test_auto_on_cpu_picks_blocked_for_vggt_global_attention():
  """VGGT-1B (16 heads of 64): frame attention of a 252 x 252 frame (18 * 18 + 5 tokens) and global
  attention over 2 frames of 154 x 210 (340) stay head_major; global attention over 4 and 8 frames of
  252 x 252 (1316, 2632 tokens) runs blocked, as the module docstring states."""
  assert jax.devices()[0].platform == "cpu"
  pick = lambda t: A.auto_choice(jax.ShapeDtypeStruct((1, t, 16, 64), jnp.float32),
                                 jax.ShapeDtypeStruct((1, t, 16, 64), jnp.float32))
  assert [pick(t) for t in (329, 340, 1316, 2632)] == ["head_major", "head_major", "blocked", "blocked"]
  assert pick(A.BLOCKED_MIN_TOKENS - 1) == "head_major" and pick(A.BLOCKED_MIN_TOKENS) == "blocked"


def test_auto_runs_its_choice(monkeypatch):
  monkeypatch.setattr(A, "BLOCKED_MIN_TOKENS", 24)
  monkeypatch.setattr(A, "BLOCK_K", 8)
  rng = np.random.default_rng(4)
  for t, impl in ((23, "head_major"), (24, "blocked")):
    q, k, v = (jnp.asarray(rng.normal(size=(1, t, 2, 8)).astype(np.float32)) for _ in range(3))
    np.testing.assert_array_equal(np.asarray(A.dot_product_attention(q, k, v, implementation="auto")),
                                  np.asarray(A.dot_product_attention(q, k, v, implementation=impl)))


def test_unknown_implementation_is_one_clear_error(qkv):
  with pytest.raises(ValueError, match="unknown attention implementation"):
    A.dot_product_attention(*(jnp.asarray(x) for x in qkv[:3]), implementation="flash")
