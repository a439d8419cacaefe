"""Parameters as flat dicts `{dotted path: array}`, and the bridge to and from NNX modules.

The training loop, the optimizer, the trainability and sharding rules and the training checkpoints
all see one representation: a flat dict keyed by the parameter's dotted path
(`"aggregator.frame_blocks.attn.qkv.kernel"`), a plain pytree with string keys. `ModuleDef`
remembers a module's structure and rebuilds the module from such a dict, inside or outside
`jax.jit`. (The weight converters work on `{path tuple: array}`; `dotted` / `undotted` convert.)
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
from flax import nnx

Params = dict[str, jax.Array]


def dotted(path) -> str:
  return ".".join(str(p) for p in path)


def undotted(name: str) -> tuple[str, ...]:
  return tuple(name.split("."))


class ModuleDef:
  """The structure of an NNX module (graph definition and variable templates), without its values."""

  def __init__(self, module: nnx.Module):
    self.graphdef, state = nnx.split(module)
    self._template = [(dotted(path), path, var) for path, var in nnx.to_flat_state(state)]
    non_params = [name for name, _, v in self._template if not isinstance(v, nnx.Param)]
    if non_params:
      raise ValueError(f"module holds non-parameter state, not supported here: {non_params[:5]}")

  def shapes(self) -> dict[str, jax.ShapeDtypeStruct]:
    return {name: jax.ShapeDtypeStruct(v.shape, v.dtype) for name, _, v in self._template}

  def merge(self, params: Mapping[str, jax.Array]) -> nnx.Module:
    """The module with `params` as its parameters (every path must be present)."""
    state = nnx.from_flat_state([(raw, var.replace(params[name])) for name, raw, var in self._template])
    return nnx.merge(self.graphdef, state)


def params_of(module: nnx.Module) -> Params:
  """`{dotted path: array}` of a module's parameters (ShapeDtypeStructs for abstract modules)."""
  return {dotted(path): var.get_value() for path, var in nnx.to_flat_state(nnx.state(module, nnx.Param))}
