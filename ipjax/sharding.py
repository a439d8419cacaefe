"""Device mesh and parameter shardings.

One mesh with named axes (data, fsdp, tensor), made with explicit `axis_types` so behaviour does not
change with the jax version. `fsdp_shardings` is the simple fully-sharded rule: every parameter
big enough to matter is split along its largest dimension that the fsdp axis divides (stacked layers
keep their leading layer axis whole, so `lax.scan` slices a sharded layer); the rest is replicated.
A logical-axis rules table for tensor parallelism belongs here too when training needs it.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

AXES = ("data", "fsdp", "tensor")


def make_mesh(data: int = 1, fsdp: int = -1, tensor: int = 1, devices: Sequence | None = None,
              axis_type: AxisType = AxisType.Auto) -> Mesh:
  """A (data, fsdp, tensor) mesh over `devices` (default all); one size may be -1 (the rest)."""
  devices = list(jax.devices() if devices is None else devices)
  sizes = [data, fsdp, tensor]
  if sizes.count(-1) > 1:
    raise ValueError("at most one mesh axis size may be -1")
  known = int(np.prod([s for s in sizes if s != -1]))
  if -1 in sizes:
    if len(devices) % known:
      raise ValueError(f"{len(devices)} devices do not split into {sizes}")
    sizes[sizes.index(-1)] = len(devices) // known
  if int(np.prod(sizes)) != len(devices):
    raise ValueError(f"mesh {dict(zip(AXES, sizes))} needs {int(np.prod(sizes))} devices, "
                     f"have {len(devices)}")
  return jax.make_mesh(tuple(sizes), AXES, axis_types=(axis_type,) * 3, devices=devices)


def fsdp_spec(shape: Sequence[int], axis_size: int, axis: str = "fsdp", min_size: int = 2 ** 14,
              stacked: bool = False) -> P:
  """PartitionSpec splitting the largest dim divisible by `axis_size` (not dim 0 if `stacked`)."""
  shape = tuple(shape)
  if axis_size == 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
    return P()
  first = 1 if stacked and len(shape) > 1 else 0
  dims = sorted(range(first, len(shape)), key=lambda d: -shape[d])
  for d in dims:
    if shape[d] % axis_size == 0:
      spec = [None] * len(shape)
      spec[d] = axis
      return P(*spec)
  return P()


def fsdp_shardings(tree, mesh: Mesh, axis: str = "fsdp", stacked_paths: Sequence[str] = (),
                   min_size: int = 2 ** 14):
  """NamedShardings for every array-like leaf of `tree` (arrays or ShapeDtypeStructs).

  stacked_paths: substrings of dotted leaf paths whose leaves carry a leading layer axis.
  """
  from ipjax.optim import path_string

  size = mesh.shape[axis]

  def one(path, leaf):
    name = path_string(path)
    stacked = any(s in name for s in stacked_paths)
    return NamedSharding(mesh, fsdp_spec(np.shape(leaf), size, axis, min_size, stacked))

  return jax.tree_util.tree_map_with_path(one, tree)


# ------------------------------------------------------------------------------------------------ rules table

# Logical axes of parameters, by the dotted path's ending: (regex, names of the trailing dims).
# Leading dims beyond these (stacked layers) are "layers". First match wins; no match -> the plain
# FSDP rule above (largest divisible dim over fsdp).
PARAM_AXES: tuple[tuple[str, tuple[str, ...]], ...] = (
    (r"attn\.qkv\.kernel$", ("embed", "qkv")),
    (r"attn\.qkv\.bias$", ("qkv",)),
    (r"attn\.proj\.kernel$", ("heads", "embed")),
    (r"mlp\.(linear_)?fc1\.kernel$", ("embed", "mlp")),  # linear_: Qwen3-VL's vision MLPs
    (r"mlp\.(linear_)?fc1\.bias$", ("mlp",)),
    (r"mlp\.(linear_)?fc2\.kernel$", ("mlp", "embed")),
    (r"fusion\.q_proj\.kernel$", ("embed", "qkv")),
    (r"fusion\.proj\.kernel$", ("heads", "embed")),
    (r"poseLN_modulation\.linear\.kernel$", ("embed", "mlp")),
    (r"pose_branch\.fc1\.kernel$", ("embed", "mlp")),
    (r"(q|k|v)_proj\.kernel$", ("embed", "heads")),
    (r"o_proj\.kernel$", ("heads", "embed")),  # [heads x head_dim, width], as its LoRA A below
    (r"(gate|up)_proj\.kernel$", ("embed", "mlp")),
    (r"down_proj\.kernel$", ("mlp", "embed")),
    # Qwen3-VL (post-training: the VLM under "vlm."): the decoder's q/k/v/o and SwiGLU match the rules
    # above, the vision tower's qkv/proj/MLPs those of the ViT; the LoRA adapters (A: in x rank,
    # B: rank x out; the rank is tiny and stays whole) are here.
    (r"(q|k|v)_proj\.lora_a$", ("embed", "lora_rank")),
    (r"(q|k|v)_proj\.lora_b$", ("lora_rank", "heads")),
    (r"o_proj\.lora_a$", ("heads", "lora_rank")),
    (r"o_proj\.lora_b$", ("lora_rank", "embed")),
    (r"embed_tokens\.embedding$", ("vocab", "embed")),
)

# Logical axis -> mesh axis (MaxText-style). FSDP shards the model width; tensor parallelism splits
# attention heads and MLP hidden units.
LOGICAL_AXIS_RULES: dict[str, str | None] = {
    "layers": None, "embed": "fsdp", "qkv": "tensor", "heads": "tensor", "mlp": "tensor",
    "lora_rank": None, "vocab": "tensor",
}


def logical_axes(path: str, ndim: int) -> tuple[str, ...] | None:
  import re
  for pattern, names in PARAM_AXES:
    if re.search(pattern, path) and ndim >= len(names):
      return ("layers",) * (ndim - len(names)) + names
  return None


def param_spec(path: str, shape: Sequence[int], mesh: Mesh) -> P:
  """PartitionSpec of one parameter: the rules table, else plain FSDP; a mesh axis is used only where it
  divides the dim, and at most once."""
  names = logical_axes(path, len(shape))
  if names is None:
    stacked = any(g in path for g in ("blocks.", "trunk.", "fusion.", "layers."))
    return fsdp_spec(shape, mesh.shape.get("fsdp", 1), stacked=stacked)
  spec, used = [], set()
  for dim, name in zip(shape, names):
    axis = LOGICAL_AXIS_RULES.get(name)
    if axis is None or axis in used or mesh.shape.get(axis, 1) == 1 or dim % mesh.shape[axis]:
      spec.append(None)
    else:
      spec.append(axis)
      used.add(axis)
  return P(*spec)


def param_shardings(shapes: dict, mesh: Mesh) -> dict:
  """{dotted path: NamedSharding} for {dotted path: array or ShapeDtypeStruct}."""
  return {path: NamedSharding(mesh, param_spec(path, tuple(s.shape), mesh)) for path, s in shapes.items()}


def batch_sharding(mesh: Mesh) -> NamedSharding:
  """Batches split their leading axis over data and fsdp."""
  return NamedSharding(mesh, P(("data", "fsdp")))
