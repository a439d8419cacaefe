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


class _SequentialNumpyHandler(ocp.type_handlers.NumpyHandler):
  """Orbax's numpy handler writing one array at a time, from the caller's buffer.

  The default handler deep-copies every host array before writing (a guard against the caller changing
  it during an asynchronous save) and then writes all arrays at once, so tensorstore's encode buffers
  for every array exist together: converting 282 MiB grew the peak by 0.57x of it over the arrays
  themselves, with the copy 1.57x; one at a time it grows by about the largest array. `save_params`
  returns only when the write is done, so the arrays cannot change meanwhile. The files are the same.
  (Overrides a private coroutine of Orbax's NumpyHandler; were it renamed, writes would only go back to
  being concurrent.)
  """

  def __init__(self):
    super().__init__(deepcopy_host_arrays=False)

  async def _background_serialize(self, values, infos, args=None):
    args = args or [None] * len(values)
    for value, info, arg in zip(values, infos, args):
      await super()._background_serialize([value], [info], [arg])
      _release_freed_memory()


def _release_freed_memory() -> None:
  """Hands memory freed inside glibc's malloc back to the system (`malloc_trim(0)`; a no-op elsewhere).

  Tensorstore encodes each array on one of its worker threads, and glibc keeps a thread's freed buffers
  in that thread's arena: without trimming, every worker ends up holding a buffer the size of the
  largest array it wrote (a bf16 Qwen3-VL save grew by 0.35x of the checkpoint instead of 0.1x)."""
  if _MALLOC_TRIM is not None:
    _MALLOC_TRIM(0)


def _malloc_trim():
  try:
    import ctypes
    return ctypes.CDLL("libc.so.6").malloc_trim
  except (OSError, AttributeError):
    return None


_MALLOC_TRIM = _malloc_trim()


def _params_handler() -> ocp.PyTreeCheckpointHandler:
  """Orbax's standard handlers, with numpy arrays written by `_SequentialNumpyHandler`."""
  handlers = [(ty, ocp.type_handlers.get_type_handler(ty)) for ty in (int, float, bytes, np.number, jax.Array, str)]
  registry = ocp.type_handlers.create_type_handler_registry(*handlers, (np.ndarray, _SequentialNumpyHandler()))
  return ocp.PyTreeCheckpointHandler(type_handler_registry=registry)


def save_params(directory: str, params: Mapping[tuple[str, ...], object]) -> None:
  """Write `{path: array}` as an Orbax checkpoint at `directory` (must not exist), synchronously; numpy
  arrays are written one at a time without copies (peak memory: the arrays plus about the largest one's
  write buffers)."""
  directory = os.path.abspath(directory)
  with ocp.Checkpointer(_params_handler()) as ckptr:
    ckptr.save(directory, args=ocp.args.PyTreeSave(nest(params)))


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


class ParamReader(Mapping):
  """A parameter checkpoint read on demand, for exporters that must not hold all of it.

  `shapes`, `dtypes` and `abstract` ({path: ShapeDtypeStruct}) come from the checkpoint's metadata
  without reading arrays. `reader[path]` restores (as numpy) that leaf and the leaves after it in
  `order` up to `batch_bytes` in one Orbax call, and keeps only that batch: walking the leaves in
  `order` holds about one batch (at least the largest leaf) at a time.
  """

  def __init__(self, directory: str, order: list[tuple[str, ...]] | None = None, batch_bytes: int = 256 * 2 ** 20):
    self.directory = os.path.abspath(directory)
    if not os.path.isdir(self.directory):
      raise FileNotFoundError(f"no parameter checkpoint at {self.directory}")
    with ocp.StandardCheckpointer() as ckptr:
      meta = flatten(dict(ckptr.metadata(self.directory).item_metadata))
    self.shapes = {p: tuple(m.shape) for p, m in meta.items()}
    self.dtypes = {p: np.dtype(m.dtype) for p, m in meta.items()}
    self.abstract = {p: jax.ShapeDtypeStruct(self.shapes[p], self.dtypes[p]) for p in meta}
    known = [p for p in (order or []) if p in meta]
    self.order = known + [p for p in meta if p not in set(known)]
    self._index = {p: i for i, p in enumerate(self.order)}
    self.batch_bytes = batch_bytes
    self._batch: dict[tuple[str, ...], np.ndarray] = {}

  def __getitem__(self, path: tuple[str, ...]) -> np.ndarray:
    path = tuple(path)
    if path not in self._batch:
      if path not in self._index:
        raise KeyError(path)
      self._batch = {}  # released before the next batch is read
      self._batch = self._restore(self._next_batch(path))
    return self._batch[path]

  def _next_batch(self, first: tuple[str, ...]) -> list[tuple[str, ...]]:
    batch, size = [], 0
    for p in self.order[self._index[first]:]:
      n = int(np.prod(self.shapes[p], dtype=np.int64)) * self.dtypes[p].itemsize
      if batch and size + n > self.batch_bytes:
        break
      batch.append(p)
      size += n
    return batch

  def _restore(self, paths: list[tuple[str, ...]]) -> dict[tuple[str, ...], np.ndarray]:
    item = nest({p: np.empty(self.shapes[p], self.dtypes[p]) for p in paths})  # np.empty touches no pages
    args = nest({p: ocp.RestoreArgs(restore_type=np.ndarray) for p in paths})
    with ocp.Checkpointer(ocp.PyTreeCheckpointHandler()) as ckptr:
      restored = ckptr.restore(self.directory, args=ocp.args.PyTreeRestore(
          item=item, restore_args=args, partial_restore=True))
    _release_freed_memory()  # tensorstore's read buffers, freed in its threads' arenas
    return flatten(restored)

  def __iter__(self):
    return iter(self.order)

  def __len__(self) -> int:
    return len(self.order)

  def __contains__(self, path) -> bool:
    return tuple(path) in self._index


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
