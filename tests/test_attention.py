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


@pytest.mark.parametrize("impl", ["xla", "head_major", "chunked"])
def test_outputs_match_reference(impl, qkv, monkeypatch):
  monkeypatch.setattr(A, "QUERY_CHUNK", 8)  # 37 queries: 5 blocks, the last one padded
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


def test_unknown_implementation_is_one_clear_error(qkv):
  with pytest.raises(ValueError, match="unknown attention implementation"):
    A.dot_product_attention(*(jnp.asarray(x) for x in qkv[:3]), implementation="flash")
