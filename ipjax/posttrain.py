"""Post-training (paper section 5.2, appendix C): the Flax Qwen3-VL inside the training step with LoRA on
its attention projections, started from a pre-training run's exported model.

What `ipjax.train` calls when `vlm.in_loop` (configs/posttrain.py): the VLM's architecture and module
(`vlm_config`, `vlm_factory`), its frozen base weights and fresh adapters in their shardings
(`load_vlm_params`), every I-Perceive parameter from the pre-training checkpoint (`init_from_pretrain_checkpoint`),
and the post-trained VLM's export (`export_vlm`). The VLM's parameters sit beside the model's in one
flat dict under the "vlm." prefix (`split_vlm`).
"""

from __future__ import annotations

import json
import os

import jax
import numpy as np

from ipjax.checkpoint import load_params
from ipjax.model.config import IPerceiveConfig
from ipjax.params import ModuleDef, dotted


class PostTrainingError(RuntimeError):
  """A post-training setup problem a user can fix (one line)."""


VLM_PREFIX = "vlm."


def split_vlm(params: dict) -> tuple[dict, dict]:
  """{dotted path: array} -> (I-Perceive params, VLM params with the "vlm." prefix removed)."""
  geo = {k: v for k, v in params.items() if not k.startswith(VLM_PREFIX)}
  vlm = {k[len(VLM_PREFIX):]: v for k, v in params.items() if k.startswith(VLM_PREFIX)}
  return geo, vlm


def vlm_config(config):
  """The Qwen3-VL architecture of `vlm.path` (its config.json)."""
  from ipjax.vlm.qwen3vl import Qwen3VLConfig
  try:
    return Qwen3VLConfig.from_pretrained(config.vlm.path)
  except (OSError, ValueError, KeyError) as e:
    raise PostTrainingError(f"vlm.path {config.vlm.path!r}: cannot read a Qwen3-VL config.json ({e})") from None


def vlm_factory(config, vlm_cfg, model_cfg: IPerceiveConfig, dtype):
  """The Flax Qwen3-VL of the step: KV of the fused layers, LoRA from `vlm.lora`, the model's dtype/remat."""
  from ipjax.vlm.lora import LoRAConfig
  from ipjax.vlm.qwen3vl import Qwen3VL
  layers = tuple(model_cfg.vlm_layers)
  if list(layers) != sorted(set(layers)) or layers[-1] >= vlm_cfg.text.num_hidden_layers:
    raise PostTrainingError(f"model vlm_layers {list(layers)} must increase and lie below the VLM's "
                        f"{vlm_cfg.text.num_hidden_layers} decoder layers")
  try:
    lora = LoRAConfig.from_mapping(config.vlm.lora)
  except (TypeError, ValueError) as e:
    raise PostTrainingError(f"bad vlm.lora: {e}") from None
  return lambda rngs: Qwen3VL(vlm_cfg, kv_layers=layers, dtype=dtype, attention_impl=config.model.attention,
                              remat=config.model.remat, lora=lora, rngs=rngs)


def load_vlm_params(config, vlm_abstract, vlm_module: ModuleDef, param_sh: dict) -> dict:
  """The VLM's parameters under "vlm.", in their shardings: base weights from `vlm.checkpoint` (Orbax, from
  `python -m convert.qwen3vl`) or imported from the HF folder `vlm.path`, plus fresh adapters (B = 0)."""
  from ipjax.params import undotted
  from ipjax.vlm.lora import adapter_state
  adapters = {dotted(k): v for k, v in adapter_state(vlm_abstract, seed=config.seed).items()}
  want = {k: v for k, v in vlm_module.shapes().items() if k not in adapters}
  if config.vlm.checkpoint:
    abstract = {undotted(k): jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=param_sh[VLM_PREFIX + k])
                for k, v in want.items()}
    try:
      base = {dotted(k): v for k, v in load_params(config.vlm.checkpoint, abstract).items()}
    except Exception as e:  # noqa: BLE001 -- Orbax raises many types for a missing or mismatched checkpoint
      raise _restore_error(f"vlm.checkpoint {config.vlm.checkpoint}: cannot restore the VLM weights",
                           e) from None
  else:
    from ipjax.weights.mapping import ConversionError
    from ipjax.vlm.hf_checkpoint import import_hf
    try:
      base = {dotted(k): v for k, v in import_hf(config.vlm.path)[0].items()}
    except (ConversionError, FileNotFoundError, ValueError) as e:
      raise PostTrainingError(f"vlm.path {config.vlm.path}: {' '.join(str(e).split())[:400]}") from None
  missing, extra = sorted(set(want) - set(base)), sorted(set(base) - set(want))
  if missing or extra:
    raise PostTrainingError(f"VLM weights do not match the model: missing {missing[:3]}, unexpected {extra[:3]}")
  out = {}
  for k, v in {**base, **adapters}.items():
    sh = param_sh[VLM_PREFIX + k]
    out[VLM_PREFIX + k] = v if isinstance(v, jax.Array) and v.sharding == sh else jax.device_put(
        np.asarray(v, np.float32), sh)
  n_base, n_lora = sum(int(np.prod(v.shape)) for v in want.values()), sum(v.size for v in adapters.values())
  print(f"VLM {config.vlm.path or config.vlm.checkpoint}: {n_base:,} base params (frozen), {n_lora:,} LoRA "
        f"params", flush=True)
  return out


def init_from_pretrain_checkpoint(params: dict, shardings: dict, path: str,
                                  model_cfg: IPerceiveConfig) -> dict:
  """Every I-Perceive parameter from a pre-training run's exported `model/` directory (Orbax parameters +
  model_config.json, as `export_model` writes it), into its sharding; the saved model config must equal
  this run's."""
  from ipjax.weights.iperceive import CONFIG_FILE, read_checkpoint_config
  from ipjax.model.config import to_dict
  from ipjax.params import undotted
  if not os.path.isfile(os.path.join(path, CONFIG_FILE)):
    raise PostTrainingError(f"init.pretrain_checkpoint {path}: no {CONFIG_FILE} there (give the model/ "
                        f"directory a pre-training run exports)")
  try:
    saved = read_checkpoint_config(path)
  except (ValueError, TypeError) as e:
    raise PostTrainingError(f"init.pretrain_checkpoint {path}: unreadable model config ({e})") from None
  as_json = lambda cfg: json.loads(json.dumps(to_dict(cfg)))  # noqa: E731 -- tuples -> lists, as stored
  diff = _config_diff(as_json(saved), as_json(model_cfg))
  if diff:
    raise PostTrainingError(f"init.pretrain_checkpoint {path}: its model differs from this config's: "
                        + "; ".join(diff[:5]))
  geo, _ = split_vlm(params)
  abstract = {undotted(k): jax.ShapeDtypeStruct(v.shape, v.dtype, sharding=shardings[k])
              for k, v in geo.items()}
  try:
    restored = load_params(path, abstract)
  except Exception as e:  # noqa: BLE001 -- Orbax raises many types for a missing or damaged checkpoint
    raise _restore_error(f"init.pretrain_checkpoint {path}: cannot restore the parameters", e) from None
  print(f"initialised from pre-training checkpoint {path}: {len(restored)} tensors", flush=True)
  return {**params, **{dotted(k): v for k, v in restored.items()}}


def _restore_error(what: str, e: Exception) -> PostTrainingError:
  """One line for a failed Orbax restore: what failed, and the first line of Orbax's message."""
  first = str(e).splitlines()[0][:200] if str(e) else ""
  return PostTrainingError(f"{what} ({type(e).__name__}: {first})")


def _config_diff(have, want, prefix: str = "") -> list[str]:
  if isinstance(have, dict) and isinstance(want, dict):
    return [d for k in sorted(set(have) | set(want))
            for d in _config_diff(have.get(k), want.get(k), f"{prefix}{k}.")]
  return [] if have == want else [f"{prefix[:-1]} is {have!r} there, {want!r} here"]


def export_vlm(config, vlm: dict, workdir: str) -> None:
  """The post-trained VLM: `WORKDIR/vlm/`, its parameters `vlm` ({dotted path: array}, without the "vlm." prefix) (base weights and LoRA adapters, the Orbax layout
  of `python -m convert.qwen3vl`) with `hf_config.json` and `lora.json`; and with `vlm.export_hf`
  `WORKDIR/vlm_hf/`, the adapters merged into an HF folder (what `ipjax.predict --vlm` takes). The same
  merge by hand: `python -m convert.qwen3vl --to-hf WORKDIR/vlm OUT --base VLM_DIR --lora-alpha ALPHA`."""
  import shutil

  from ipjax.checkpoint import save_params
  from ipjax.params import undotted
  out = os.path.join(workdir, "vlm")
  is_main = jax.process_index() == 0
  if is_main and os.path.exists(out):
    shutil.rmtree(out)
  save_params(out, {undotted(k): v for k, v in vlm.items()})
  with open(os.path.join(config.vlm.path, "config.json")) as f:
    hf_config = json.load(f)
  lora = dict(config.vlm.lora)
  if is_main:
    with open(os.path.join(out, "hf_config.json"), "w") as f:
      json.dump(hf_config, f, indent=2)
    with open(os.path.join(out, "lora.json"), "w") as f:
      json.dump({**lora, "targets": list(lora["targets"]), "base": os.path.abspath(config.vlm.path)}, f,
                indent=2)
  if not config.vlm.export_hf or not is_main:
    return
  if jax.process_count() > 1:
    print(f"multi-host run: merge the adapters with `python -m convert.qwen3vl --to-hf {out} OUT "
          f"--base {config.vlm.path} --lora-alpha {lora['alpha']}`", flush=True)
    return
  from ipjax.vlm.hf_checkpoint import export_hf
  hf = os.path.join(workdir, "vlm_hf")
  if os.path.exists(hf):
    shutil.rmtree(hf)
  export_hf({undotted(k): np.asarray(v) for k, v in vlm.items()}, hf_config, hf, base=config.vlm.path,
            lora_alpha=float(lora["alpha"]) if int(lora["rank"]) > 0 else None)
