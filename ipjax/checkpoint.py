"""Orbax storage of model parameters.

A parameter checkpoint is an Orbax PyTree checkpoint of a nested dict of arrays whose keys are the
ipjax parameter path components (`{"aggregator": {"frame_blocks": {"attn": ...}}}`), i.e.
`nnx.to_pure_dict(nnx.state(model, nnx.Param))` with string keys. The converters write it; training
starts from it; restoring goes into the current model's abstract state (and its shardings).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx


def nest(flat: Mapping[tuple[str, ...], object]) -> dict:
  """{("a", "b"): x} -> {"a": {"b": x}}."""
  tree: dict = {}
  for path, value in flat.items():
    node = tree
    for p in path[:-1]:
      node = node.setdefault(str(p), {})
    node[str(path[-1])] = value
  return tree


def flatten(tree: Mapping) -> dict[tuple[str, ...], object]:
  """Inverse of `nest`."""
  out = {}
  for key, value in tree.items():
    if isinstance(value, Mapping):
      for sub, v in flatten(value).items():
        out[(str(key),) + sub] = v
    else:
      out[(str(key),)] = value
  return out


def param_dict(model: nnx.Module) -> dict[tuple[str, ...], jax.Array]:
  """{path: array} of a model's parameters, with string path components."""
  return {tuple(str(p) for p in path): v[...] for path, v in nnx.to_flat_state(nnx.state(model, nnx.Param))}


def save_params(directory: str, params: Mapping[tuple[str, ...], object]) -> None:
  """Write `{path: array}` as an Orbax checkpoint at `directory` (must not exist)."""
  directory = os.path.abspath(directory)
  with ocp.StandardCheckpointer() as ckptr:
    ckptr.save(directory, nest(params))
    ckptr.wait_until_finished()


def load_params(directory: str, abstract: Mapping[tuple[str, ...], object] | None = None
                ) -> dict[tuple[str, ...], object]:
  """Read a parameter checkpoint. With `abstract` ({path: ShapeDtypeStruct, optionally sharded}) the
  arrays are restored into those shapes and shardings; without it, as numpy arrays on the host."""
  directory = os.path.abspath(directory)
  if not os.path.isdir(directory):
    raise FileNotFoundError(f"no parameter checkpoint at {directory}")
  with ocp.StandardCheckpointer() as ckptr:
    if abstract is None:
      meta = ckptr.metadata(directory).item_metadata
      target = jax.tree.map(lambda m: np.empty(m.shape, m.dtype), dict(meta))
      restored = ckptr.restore(directory, target)
    else:
      restored = ckptr.restore(directory, nest(abstract))
  return flatten(restored)


def load_into(model: nnx.Module, params: Mapping[tuple[str, ...], object]) -> None:
  """Copy `{path: array}` into a model's parameters; every parameter must be present, shapes equal."""
  state = nnx.state(model, nnx.Param)
  flat = nnx.to_flat_state(state)
  missing = [p for p, _ in flat if tuple(str(x) for x in p) not in params]
  if missing:
    raise KeyError(f"{len(missing)} parameter(s) missing from the checkpoint, e.g. {'.'.join(map(str, missing[0]))}")
  for path, var in flat:
    value = params[tuple(str(x) for x in path)]
    if tuple(value.shape) != tuple(var.shape):
      raise ValueError(f"{'.'.join(map(str, path))}: checkpoint shape {tuple(value.shape)} vs model {tuple(var.shape)}")
    var.set_value(jax.numpy.asarray(value, var.dtype))  # replaces abstract leaves too


class TrainCheckpoints:
  """Training checkpoints: asynchronous Orbax saves every `every` steps, the last `keep` kept.

  Each holds the train state (trainable params, optimizer state, step, RNG) and the data iterator
  state (JSON). `restore_latest` restores the newest complete checkpoint into the current state's
  shapes and shardings; one that fails to restore (partial or corrupt) is reported and the previous
  one is tried. (Orbax writes into a temporary directory and renames it when complete, so an
  interrupted save never looks like a checkpoint.)
  """

  def __init__(self, directory: str, every: int, keep: int, async_save: bool = True):
    self.every = every
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, save_interval_steps=every,
                                           enable_async_checkpointing=async_save, create=True)
    self.manager = ocp.CheckpointManager(os.path.abspath(directory), options=options)

  def save(self, step: int, state, data_state: dict, force: bool = False) -> bool:
    if not force and step % self.every:
      return False
    if step in self.manager.all_steps():
      return False
    return self.manager.save(step, args=ocp.args.Composite(
        state=ocp.args.StandardSave(state), data=ocp.args.JsonSave(data_state)), force=force)

  def restore_latest(self, state_like, shardings) -> tuple[object, dict] | None:
    """(state, data_state) of the newest usable checkpoint, or None when there is none."""
    abstract = jax.tree.map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state_like, shardings)
    for step in sorted(self.manager.all_steps(), reverse=True):
      try:
        restored = self.manager.restore(step, args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract), data=ocp.args.JsonRestore()))
        return restored["state"], restored["data"]
      except Exception as e:  # a corrupt or partial checkpoint: fall back to the previous one
        print(f"checkpoint at step {step} is unusable ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
              f"trying the previous one", flush=True)
    return None

  def wait(self) -> None:
    self.manager.wait_until_finished()

  def close(self) -> None:
    self.manager.close()
