"""Creating models without op-by-op initialisation.

Eager NNX construction dispatches (and compiles) one random op per parameter shape, which takes
tens of seconds for VGGT on CPU. `create` traces the constructor once under `jax.jit` instead; with
`shardings` the parameters are created directly in their shardings (nothing built whole on one
device). `abstract` builds only shapes, for loading checkpoints. `init_from_vggt` starts an
I-Perceive model from VGGT-1B weights.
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


# VGGT's modules inside the I-Perceive model: every parameter under these must come from VGGT.
VGGT_PARTS = ("aggregator", "camera_head", "depth_head", "point_head")
# New tokens that start as copies of a VGGT tensor: the latent target frame's camera and register
# tokens take VGGT's slot 1 (the "any frame but the first" tokens), so at initialisation the target is
# an ordinary non-reference frame to the camera head; the camera head then reads a pose for it at once.
DERIVED_FROM_VGGT = {
    ("target_camera_token",): (("aggregator", "camera_token"), 1),
    ("target_register_token",): (("aggregator", "register_token"), 1),
}


def init_from_vggt(model: nnx.Module, vggt_params) -> dict:
  """Initialise an I-Perceive model (built with `create`) from VGGT weights, in place.

  vggt_params: `{path: array}` of the geometric pathway (as `convert.vggt` imports it) or the
  directory of an Orbax parameter checkpoint written by `python -m convert.vggt`.

  - copied: every model parameter under VGGT's modules (`VGGT_PARTS`) takes VGGT's value; each must
    exist in `vggt_params` with the same shape (a missing or mis-shaped one is an error, listed);
  - derived: `target_camera_token` / `target_register_token` take slot 1 of VGGT's camera / register
    tokens (`DERIVED_FROM_VGGT`);
  - initialised: every other new parameter keeps the model's own initialisation, except that the
    fusion gates (`fusion...gamma`) are set to zero, so the fused model starts as VGGT plus tokens;
  - unused: VGGT parameters the model has no place for (e.g. a head the config switches off).

  Returns the report: for each of copied / derived / initialised / zeroed / unused, the dotted names,
  and `counts` {category: {"tensors", "params"}}.
  """
  import numpy as np

  from ipjax.checkpoint import load_params

  if isinstance(vggt_params, str):
    vggt_params = load_params(vggt_params)
  vggt = {tuple(str(p) for p in k): v for k, v in vggt_params.items()}
  flat = {tuple(str(p) for p in path): var for path, var in nnx.to_flat_state(nnx.state(model, nnx.Param))}
  dot = ".".join
  copied, derived, initialised, zeroed, problems = [], {}, [], [], []
  for path, var in flat.items():
    if path[0] in VGGT_PARTS:
      if path not in vggt:
        problems.append(f"missing {dot(path)}")
      elif tuple(vggt[path].shape) != tuple(var.shape):
        problems.append(f"mis-shaped {dot(path)}: VGGT {tuple(vggt[path].shape)} vs model {tuple(var.shape)}")
      else:
        copied.append(path)
    elif path in DERIVED_FROM_VGGT:
      src, slot = DERIVED_FROM_VGGT[path]
      if src not in vggt:
        problems.append(f"missing {dot(src)} (source of {dot(path)})")
      elif tuple(vggt[src][:, slot:slot + 1].shape) != tuple(var.shape):
        problems.append(f"mis-shaped {dot(src)}[:, {slot}]: VGGT {tuple(vggt[src][:, slot:slot + 1].shape)} "
                        f"vs model {dot(path)} {tuple(var.shape)}")
      else:
        derived[path] = src
    elif path[0] == "fusion" and path[-1] == "gamma":
      zeroed.append(path)
    else:
      initialised.append(path)
  if problems:
    raise ValueError(f"VGGT weights do not fit the I-Perceive model ({len(problems)} problem(s)): "
                     + "; ".join(problems[:20]) + ("; ..." if len(problems) > 20 else ""))
  def put(path, value) -> None:  # keeps the parameter's sharding (a model created with shardings)
    var = flat[path]
    var.set_value(jax.device_put(np.asarray(value, var.dtype), getattr(var[...], "sharding", None)))

  for path in copied:
    put(path, vggt[path])
  for path in derived:
    src, slot = DERIVED_FROM_VGGT[path]
    put(path, np.asarray(vggt[src])[:, slot:slot + 1])
  for path in zeroed:
    put(path, np.zeros(flat[path].shape))
  unused = sorted(set(vggt) - set(copied) - {src for src, _ in derived.values()})

  def count(paths, table) -> dict:
    return {"tensors": len(paths), "params": int(sum(np.prod(table[p].shape, dtype=np.int64) for p in paths))}

  return {
      "copied": sorted(dot(p) for p in copied),
      "derived": {dot(p): f"{dot(src)}[:, {DERIVED_FROM_VGGT[p][1]}]" for p, src in sorted(derived.items())},
      "initialised": sorted(dot(p) for p in initialised),
      "zeroed": sorted(dot(p) for p in zeroed),
      "unused": sorted(dot(p) for p in unused),
      "counts": {"copied": count(copied, flat), "derived": count(list(derived), flat),
                 "initialised": count(initialised, flat), "zeroed": count(zeroed, flat),
                 "unused": count(unused, vggt)},
  }
