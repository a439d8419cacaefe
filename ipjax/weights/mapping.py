"""Name and layout mapping between PyTorch state_dicts and ipjax (Flax NNX) parameters.

One table serves both directions. A model's table is a list of module renames (ipjax module path
<-> torch module path) plus the set of stacked (scanned) block groups; everything else has the same
name on both sides, because ipjax modules are named after the checkpoints they load. The leaf
names and layouts follow from the ipjax module's class (one rule per class, `LEAF_RULES`), never
from tensor shapes.

Stacked groups: ipjax keeps `depth` identical blocks as one module whose leaves carry a leading layer
axis (for `lax.scan`); torch has `group.{i}.<rest>`. The mapping expands one ipjax leaf into
`depth` torch keys.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterable, Mapping

import ml_dtypes
import numpy as np
from flax import nnx


def _linear_in(w: np.ndarray) -> np.ndarray:  # torch [out, in] -> flax [in, out]
  return w.T


def _conv_in(w: np.ndarray) -> np.ndarray:  # torch Conv2d [O, I, kh, kw] -> flax HWIO
  return w.transpose(2, 3, 1, 0)


def _conv_out(w: np.ndarray) -> np.ndarray:
  return w.transpose(3, 2, 0, 1)


def _convt_in(w: np.ndarray) -> np.ndarray:  # torch ConvTranspose2d [I, O, kh, kw] -> [kh, kw, I, O]
  return w.transpose(2, 3, 0, 1)


def _convt_out(w: np.ndarray) -> np.ndarray:
  return w.transpose(2, 3, 0, 1)


def _same(w: np.ndarray) -> np.ndarray:
  return w


@dataclasses.dataclass(frozen=True)
class LeafRule:
  torch_name: str
  to_flax: Callable[[np.ndarray], np.ndarray] = _same
  to_torch: Callable[[np.ndarray], np.ndarray] = _same


# ipjax module class name -> {flax leaf name: rule}. Classes not listed keep leaf names and layout.
LEAF_RULES: dict[str, dict[str, LeafRule]] = {
    "Linear": {"kernel": LeafRule("weight", _linear_in, _linear_in), "bias": LeafRule("bias")},
    "Conv": {"kernel": LeafRule("weight", _conv_in, _conv_out), "bias": LeafRule("bias")},
    "PatchProjection": {"kernel": LeafRule("weight", _conv_in, _conv_out), "bias": LeafRule("bias")},
    "StridedConvTranspose": {"kernel": LeafRule("weight", _convt_in, _convt_out), "bias": LeafRule("bias")},
    "LayerNorm": {"scale": LeafRule("weight"), "bias": LeafRule("bias")},
}


@dataclasses.dataclass(frozen=True)
class KeyMap:
  """One torch tensor <-> one ipjax leaf (or one layer of a stacked leaf)."""

  torch_key: str
  flax_path: tuple[str, ...]
  layer: int | None  # index on the leading axis of a stacked leaf
  rule: LeafRule
  torch_shape: tuple[int, ...]


@dataclasses.dataclass(frozen=True)
class ModelTable:
  """What differs between the two namings: renames of module paths, and the stacked groups.

  A stacked group that sits under a renamed prefix needs its own exact rename too (the group's torch
  path is looked up by the group's full ipjax path). `leaf_rules` adds or overrides `LEAF_RULES`
  entries for this model's own module classes.
  """

  renames: tuple[tuple[str, str], ...]  # (ipjax module path, torch module path), dotted
  stacked: tuple[str, ...]  # dotted ipjax paths of stacked block groups
  leaf_rules: Mapping[str, Mapping[str, LeafRule]] = dataclasses.field(default_factory=dict)


def _key(path: Iterable) -> str:
  return ".".join(str(p) for p in path)


def build_key_maps(abstract_model: nnx.Module, table: ModelTable) -> list[KeyMap]:
  """Every (torch key, ipjax leaf) pair of `abstract_model` (from `nnx.eval_shape`)."""
  module_class = {_key(path): type(mod).__name__ for path, mod in nnx.iter_modules(abstract_model)}
  renames = sorted(table.renames, key=lambda r: -len(r[0]))
  maps = []
  for path, var in nnx.to_flat_state(nnx.state(abstract_model, nnx.Param)):
    path = tuple(str(p) for p in path)
    module_path, leaf = _key(path[:-1]), path[-1]
    cls = module_class.get(module_path, "")
    rule = {**LEAF_RULES.get(cls, {}), **table.leaf_rules.get(cls, {})}.get(leaf, LeafRule(leaf))
    torch_module = module_path
    for src, dst in renames:
      if torch_module == src or torch_module.startswith(src + "."):
        torch_module = dst + torch_module[len(src):]
        break
    shape = tuple(var.shape)
    group = next((g for g in table.stacked if module_path == g or module_path.startswith(g + ".")), None)
    if group is None:
      maps.append(KeyMap(_key([torch_module, rule.torch_name]).lstrip("."), path, None, rule,
                         _torch_shape(rule, shape)))
      continue
    torch_group = group
    for src, dst in renames:
      if group == src:
        torch_group = dst
    rest = torch_module[len(torch_group):]
    for i in range(shape[0]):
      maps.append(KeyMap(f"{torch_group}.{i}{rest}.{rule.torch_name}", path, i, rule,
                         _torch_shape(rule, shape[1:])))
  return maps


def model_key_maps(abstract_model: nnx.Module, table: ModelTable) -> tuple[list[KeyMap], nnx.State]:
  """Every (torch key, ipjax leaf) pair of an abstract model and its abstract parameter state."""
  return build_key_maps(abstract_model, table), nnx.state(abstract_model, nnx.Param)


def _torch_shape(rule: LeafRule, flax_shape: tuple[int, ...]) -> tuple[int, ...]:
  return tuple(rule.to_torch(np.empty(flax_shape, np.uint8)).shape)


class ConversionError(ValueError):
  """A strict conversion found missing, unexpected or mis-shaped keys (all listed in the message)."""


def check_keys(maps: list[KeyMap], source_shapes: dict[str, tuple[int, ...]],
               skip_prefixes: tuple[str, ...] = ()) -> dict:
  """Strict report of a source state_dict against the mapping; raises ConversionError on any mismatch."""
  expected = {m.torch_key: m for m in maps}
  skipped = sorted(k for k in source_shapes if k.startswith(skip_prefixes))
  present = {k: s for k, s in source_shapes.items() if not k.startswith(skip_prefixes)}
  missing = sorted(set(expected) - set(present))
  unexpected = sorted(set(present) - set(expected))
  misshaped = sorted(f"{k}: checkpoint {tuple(present[k])} vs model {expected[k].torch_shape}"
                     for k in set(present) & set(expected) if tuple(present[k]) != expected[k].torch_shape)
  if missing or unexpected or misshaped:
    lines = []
    for name, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", misshaped)):
      if items:
        lines.append(f"{len(items)} {name} key(s):\n  " + "\n  ".join(items[:50])
                     + ("\n  ..." if len(items) > 50 else ""))
    raise ConversionError("checkpoint does not match the model:\n" + "\n".join(lines))
  return {"used": len(present), "skipped": len(skipped), "skipped_prefixes": list(skip_prefixes)}


def torch_to_flax(maps: list[KeyMap], get_tensor: Callable[[str], np.ndarray],
                  abstract_state: nnx.State, dtypes: Mapping[tuple[str, ...], np.dtype] | None = None
                  ) -> dict[tuple[str, ...], np.ndarray]:
  """Fill every ipjax leaf from `get_tensor(torch_key) -> np.ndarray`; returns {flax path: array}.

  Each leaf is built once, in its final dtype (the abstract state's, or `dtypes[path]` where given, e.g.
  `source_dtypes`' to keep a bf16 checkpoint bf16): stacked leaves are filled layer by layer into one
  preallocated array, so peak memory is the output plus one source tensor (when `get_tensor` returns a
  fresh array, not a view of a mapped file: ipjax/weights/tensor_files.py).
  """
  shapes = {tuple(str(p) for p in path): (v.shape, v.dtype)
            for path, v in nnx.to_flat_state(abstract_state)}
  dtypes = dtypes or {}
  out: dict[tuple[str, ...], np.ndarray] = {}
  for m in maps:
    value = m.rule.to_flax(np.asarray(get_tensor(m.torch_key)))
    shape, dtype = shapes[m.flax_path]
    dtype = dtypes.get(m.flax_path, dtype)
    if m.layer is None:
      out[m.flax_path] = np.ascontiguousarray(value, dtype=dtype)
    else:
      if m.flax_path not in out:
        out[m.flax_path] = np.empty(shape, dtype)
      out[m.flax_path][m.layer] = value
    del value  # the source tensor goes before the next one is read
  return out


def source_dtypes(maps: list[KeyMap], tensor_dtypes: Mapping[str, np.dtype]) -> dict[tuple[str, ...], np.dtype]:
  """{flax path: dtype} keeping each leaf in its source tensors' floating dtype (all layers of a stacked
  leaf sharing one); a leaf whose tensors disagree, or are not floating point, becomes float32."""
  seen: dict[tuple[str, ...], set] = {}
  for m in maps:
    seen.setdefault(m.flax_path, set()).add(np.dtype(tensor_dtypes[m.torch_key]))
  floats = {np.dtype(np.float16), np.dtype(ml_dtypes.bfloat16), np.dtype(np.float32), np.dtype(np.float64)}
  return {p: next(iter(d)) if len(d) == 1 and d <= floats else np.dtype(np.float32) for p, d in seen.items()}


def leaf_order(maps: list[KeyMap], siblings: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
  """The ipjax leaves in the order `maps` reads them (each once), each followed by its `siblings` (leaf
  names beside it, e.g. LoRA's "lora_a", "lora_b" beside a kernel): the order to stream a checkpoint in."""
  order: dict[tuple[str, ...], None] = {}
  for m in maps:
    order[m.flax_path] = None
    for name in siblings:
      order[m.flax_path[:-1] + (name,)] = None
  return list(order)


def leaf_shapes(params: Mapping[tuple[str, ...], object]) -> dict[tuple[str, ...], tuple[int, ...]]:
  """{path: shape} of parameters: from a lazy reader's `shapes` (ipjax.checkpoint.ParamReader) without
  reading any array, else from the arrays."""
  shapes = getattr(params, "shapes", None)
  if shapes is not None:
    return {tuple(p): tuple(s) for p, s in shapes.items()}
  return {tuple(p): tuple(np.shape(v)) for p, v in params.items()}


def iter_flax_to_torch(maps: list[KeyMap], flat_params: dict[tuple[str, ...], np.ndarray]
                       ) -> Iterable[tuple[str, np.ndarray]]:
  """(torch key, array in torch layout) pairs, one at a time (for streaming writers)."""
  for m in maps:
    value = np.asarray(flat_params[m.flax_path])
    if m.layer is not None:
      value = value[m.layer]
    yield m.torch_key, np.ascontiguousarray(m.rule.to_torch(value))
    del value  # before the next leaf is read: a lazy source then holds one leaf at a time


def flax_to_torch(maps: list[KeyMap], flat_params: dict[tuple[str, ...], np.ndarray]) -> dict[str, np.ndarray]:
  """Inverse of `torch_to_flax`: {torch key: array in torch layout}."""
  return dict(iter_flax_to_torch(maps, flat_params))
