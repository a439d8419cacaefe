"""Creating models without op-by-op initialisation.

Eager NNX construction dispatches (and compiles) one random op per parameter shape, which takes
tens of seconds for VGGT on CPU. `create` traces the constructor once under `jax.jit` instead; with
`shardings` the parameters are created directly in their shardings (nothing built whole on one
device). `abstract` builds only shapes, for loading checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import jax
from flax import nnx

M = TypeVar("M", bound=nnx.Module)


def abstract(factory: Callable[[nnx.Rngs], M]) -> M:
  """The module with `jax.ShapeDtypeStruct` leaves: no memory, no compute."""
  return nnx.eval_shape(lambda: factory(nnx.Rngs(0)))


def create(factory: Callable[[nnx.Rngs], M], seed: int = 0, shardings=None) -> M:
  """`factory(rngs)` built by one jitted initialisation; `shardings` is a state-shaped pytree of
  shardings (or None for the default device)."""
  graphdef, _ = nnx.split(abstract(factory))

  @jax.jit
  def init(key):
    return nnx.split(factory(nnx.Rngs(key)))[1]

  if shardings is not None:
    init = jax.jit(init.__wrapped__, out_shardings=shardings)
  # RngBitGenerator keys: the threefry graph for ~1000 parameters takes XLA ~10 s to compile on CPU.
  return nnx.merge(graphdef, init(jax.random.key(seed, impl="unsafe_rbg")))


def from_params(factory: Callable[[nnx.Rngs], M], params) -> M:
  """The module with its parameters taken from `{path: array}` (e.g. a converted checkpoint): no
  random initialisation at all. Every parameter must be present with its shape."""
  from ipjax.checkpoint import load_into  # checkpoint imports orbax; keep this module light

  model = abstract(factory)
  load_into(model, params)
  return model
