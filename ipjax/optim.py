"""Trainable versus frozen as one label function over parameter paths, and the optimizer built from it.

Rules are an ordered list of `(regex, label)`; a parameter's label is that of the first regex that
`re.search`es its dotted path (`language_model.layers.self_attn.q_proj.lora_a`, `fusion.0.gate`, ...).
The label `"frozen"` is reserved: frozen parameters get `optax.set_to_zero()`, which holds no state.
Every other label names an Optax transformation (e.g. separate learning rates for adapters and
heads). A path no rule matches is an error, so a new module cannot silently become trainable or
frozen; end the list with `(".*", ...)` to choose a default.

    rules = [(r"\\.lora_[ab]$", "lora"), (r"^vlm\\.", "frozen"), (r".*", "train")]
    tx = make_optimizer(rules, {"lora": optax.adamw(1e-4), "train": optax.adamw(3e-4)})

Freezing is `multi_transform` with `set_to_zero`, never plain `optax.masked` (which passes the raw
gradient through for unmasked leaves). To keep frozen weights out of the backward pass and out of
memory altogether, differentiate only the trainable subset: `trainable_filter(rules)` is an NNX
filter for `nnx.split(model, trainable_filter(rules), ...)` / `nnx.DiffState` / `nnx.Optimizer(wrt=...)`;
`make_optimizer`'s labels are computed from whatever tree it is given, the full parameter tree or
just that subset.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence

import jax
import optax

FROZEN = "frozen"
Rules = Sequence[tuple[str, str]]


def path_string(path) -> str:
  """Dotted path of a pytree key path (nested dicts, `nnx.State`, tuple-keyed flat dicts, lists).

  A trailing `.value` (an NNX Variable's payload) is dropped, so `nnx.State` and pure dicts agree.
  """
  parts = []
  for k in path:
    if isinstance(k, jax.tree_util.DictKey):
      parts.extend(map(str, k.key) if isinstance(k.key, tuple) else [str(k.key)])
    elif isinstance(k, jax.tree_util.SequenceKey):
      parts.append(str(k.idx))
    elif isinstance(k, jax.tree_util.GetAttrKey):
      parts.append(k.name)
    else:
      parts.append(str(k))
  if parts and parts[-1] == "value" and path and isinstance(path[-1], jax.tree_util.GetAttrKey):
    parts.pop()
  return ".".join(parts)


def label_of(path: str, rules: Rules) -> str:
  for pattern, label in rules:
    if re.search(pattern, path):
      return label
  raise ValueError(f"parameter {path!r} matches no trainability rule; add a rule (e.g. ('.*', 'frozen'))")


def trainable_labels(params, rules: Rules):
  """The label of every leaf of `params` (same tree structure, strings as leaves)."""
  return jax.tree_util.tree_map_with_path(lambda p, _: label_of(path_string(p), rules), params)


def trainable_filter(rules: Rules):
  """NNX filter `(path, variable) -> bool`: True for parameters whose label is not frozen."""

  def keep(path, _value) -> bool:
    return label_of(".".join(map(str, path)), rules) != FROZEN

  return keep


def make_optimizer(rules: Rules, transforms: Mapping[str, optax.GradientTransformation]
                   ) -> optax.GradientTransformation:
  """`optax.multi_transform` over the labels of `rules`; "frozen" -> `set_to_zero()` (no state).

  transforms: {label: transformation} for every non-frozen label the rules can give.
  """
  if FROZEN in transforms:
    raise ValueError(f"label {FROZEN!r} is reserved for set_to_zero")
  named = {label for _, label in rules} - {FROZEN}
  missing = sorted(named - set(transforms))
  if missing:
    raise ValueError(f"no transformation for label(s) {missing}")
  return optax.multi_transform({**transforms, FROZEN: optax.set_to_zero()},
                               lambda tree: trainable_labels(tree, rules))


def split_by_label(flat: Mapping[tuple[str, ...], object], rules: Rules) -> tuple[dict, dict]:
  """A flat `{path tuple or dotted path: array}` dict -> (trainable, frozen) dicts."""
  train, frozen = {}, {}
  for path, value in flat.items():
    name = path if isinstance(path, str) else ".".join(map(str, path))
    (frozen if label_of(name, rules) == FROZEN else train)[path] = value
  return train, frozen


# ------------------------------------------------------------------------------------------------ training

def decays(path: str) -> bool:
  """Weight decay applies to matrices only (Linear/conv kernels), not to biases, norms, gates or tokens."""
  return path.endswith(".kernel")


def make_train_optimizer(cfg, total_steps: int) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """AdamW with linear warm-up and cosine decay, global-norm clipping, decay on matrices only.

  `cfg` has lr, end_lr, warmup_steps, weight_decay, b1, b2, clip_norm and `trainable` (the rules).
  The transformation is built for the trainable subset of the parameters (a flat `{dotted path:
  array}` dict); every non-frozen label gets the same AdamW. Clipping sees all trainable gradients.
  """
  warmup = int(min(cfg.warmup_steps, max(total_steps - 1, 0)))
  schedule = optax.warmup_cosine_decay_schedule(
      init_value=cfg.end_lr, peak_value=cfg.lr, warmup_steps=warmup,
      decay_steps=max(total_steps, warmup + 1), end_value=cfg.end_lr)
  decay_mask = lambda tree: jax.tree_util.tree_map_with_path(lambda p, _: decays(path_string(p)), tree)
  adamw = optax.adamw(schedule, b1=cfg.b1, b2=cfg.b2, weight_decay=cfg.weight_decay, mask=decay_mask)
  rules = [tuple(r) for r in cfg.trainable]
  labels = {label for _, label in rules} - {FROZEN}
  tx = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), make_optimizer(rules, {l: adamw for l in labels}))
  return tx, schedule
