"""The built-in recipe's data (configs/pretrain.py :tiny / :smoke, `synthetic.generate`): when missing, the
synthetic scenes, the VLM (the tiny random Qwen3-VL or the semantics stand-in), its stored KV, the
geometry stand-in and any oracle KV, made by the library calls of the commands that make them by hand
(`ipjax.data.synthetic.generate`, `ipjax.precompute.precompute_kv`, ...). `resolve_builtin_paths` says
where each goes.
"""

from __future__ import annotations

import contextlib
import os

import jax

LOCK_FILE = ".ipjax-builtin-data.lock"
# KV folders this process has found or made complete: {job: fingerprint of its inputs and outputs}. The
# precompute job's own check loads the VLM (~7 s on a CPU) only to find nothing to do; a second run in one
# process (tests, sweeps, evaluation after training) skips it while no file it reads or wrote has changed.
_KV_UP_TO_DATE: dict[tuple, tuple] = {}


class BuiltinDataError(RuntimeError):
  """Making the built-in data failed (one line)."""


def oracle_kv_dir(kv_dir: str, kind: str) -> str:
  return f"{kv_dir.rstrip(os.sep)}_oracle_{kind}"


STANDIN_KV_SUFFIX = "_standin"


def resolve_builtin_paths(config) -> list:
  """Where the built-in parts live, set in `config` on every process (process 0 then makes them):

  - `standin.vlm`: the VLM is the semantics stand-in (`vlm_standin.out`) and the sources read its KV
    (their `kv` + "_standin"), not the tiny random VLM's;
  - `standin.geometry`: the model starts from the geometry stand-in's Orbax dir (unless
    `init.vggt_checkpoint` names another);
  - `oracle_kv`: the sources read an oracle's KV (ipjax/oracle_kv.py) made from theirs.

  Returns the sources' KV directories before the oracle (the VLM's own). Idempotent."""
  standin = config.get("standin") or {}
  oracle = config.get("oracle_kv", "")
  with config.unlocked():
    if standin.get("vlm"):
      config.vlm.path = config.vlm_standin.out
    if standin.get("geometry") and not config.init.vggt_checkpoint:
      from ipjax.geometry_standin import ORBAX
      config.init.vggt_checkpoint = os.path.join(config.geometry_standin.out, ORBAX)
    sources, vlm_kv = [], []
    for s in config.data.sources:
      kv = s.get("kv")
      if kv and config.get("resolved_kv") is None:
        kv = kv + STANDIN_KV_SUFFIX if standin.get("vlm") else kv
      vlm_kv.append(kv)
      sources.append({**s, "kv": oracle_kv_dir(kv, oracle) if kv and oracle else kv})
    if config.get("resolved_kv") is None:
      config.resolved_kv = vlm_kv
      config.data.sources = sources
  return list(config.resolved_kv)


@contextlib.contextmanager
def _exclusive(path: str):
  """An exclusive lock on the file `path` (created), held for the block: two runs that start at once on one
  machine (two trainings, parallel test workers) build the shared data once, the second finds it made."""
  import fcntl
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  with open(path, "a") as f:
    fcntl.flock(f, fcntl.LOCK_EX)
    try:
      yield
    finally:
      fcntl.flock(f, fcntl.LOCK_UN)


def ensure_builtin_data(config) -> None:
  """For the synthetic variants: generate the scenes, the VLM (the tiny random one or the semantics
  stand-in), its KV and the geometry stand-in when they are missing, and any oracle KV
  (`resolve_builtin_paths` says which). Runs under a lock beside the scenes' folder (LOCK_FILE)."""
  syn = config.synthetic
  if not (syn.generate and syn.dir):
    return _ensure(config)
  with _exclusive(os.path.join(os.path.dirname(os.path.abspath(syn.dir)), LOCK_FILE)):
    _ensure(config)


def _ensure(config) -> None:
  syn, vlm = config.synthetic, config.vlm
  base_kv = resolve_builtin_paths(config)
  oracle = config.get("oracle_kv", "")
  standin = config.get("standin") or {}
  if not syn.generate or jax.process_index() != 0:
    if oracle and jax.process_index() == 0:
      _write_oracles(config, base_kv, oracle)
    return
  from ipjax.data import synthetic
  if not os.path.exists(os.path.join(syn.dir, "manifest.json")):
    print(f"generating {syn.scenes} synthetic scenes into {syn.dir}", flush=True)
    cfg = synthetic.SynthConfig(width=syn.width, height=syn.height, samples_per_scene=syn.samples_per_scene)
    try:
      synthetic.generate(syn.dir, syn.scenes, cfg, seed=config.seed, workers=syn.workers)
    except (OSError, ValueError) as e:
      raise BuiltinDataError(f"synthetic data generation failed: {e}") from None
  if standin.get("vlm"):
    from ipjax.vlm.grounding import ensure_vlm_standin
    ensure_vlm_standin(config.vlm_standin, syn.dir, vlm.path, progress=config.log.progress)
  elif not os.path.exists(os.path.join(vlm.path, "config.json")):
    if not vlm.tiny_if_missing:
      raise BuiltinDataError(f"no VLM at {vlm.path!r} (a local Hugging Face Qwen3-VL folder)")
    from ipjax.vlm.tiny import write_tiny
    print(f"writing the tiny random Qwen3-VL to {vlm.path}", flush=True)
    write_tiny(vlm.path, seed=config.seed)
  from ipjax import precompute
  for source, kv_dir in zip(config.data.sources, base_kv):
    if kv_dir:
      options = dict(layers=",".join(map(str, vlm.layers)), dtype="fp32", threads=vlm.threads,
                     max_vlm_tokens=vlm.max_tokens, min_vlm_tokens=vlm.min_tokens,
                     prompt_order=vlm.get("prompt_order", "frames_first"))
      job = (*map(os.path.abspath, (vlm.path, source["path"], kv_dir)), tuple(sorted(options.items())))
      if job in _KV_UP_TO_DATE and _KV_UP_TO_DATE[job] == _fingerprint(*job[:3]):
        continue
      try:
        summary = precompute.precompute_kv(vlm.path, source["path"], kv_dir, quiet=True, **options)
      except precompute.FatalError as e:
        raise BuiltinDataError(f"KV precompute for {source['path']} failed: {e}") from None
      if summary.interrupted:
        raise BuiltinDataError(f"KV precompute for {source['path']} was interrupted; rerun to resume")
      if not summary.bad:
        _KV_UP_TO_DATE[job] = _fingerprint(*job[:3])
  if oracle:
    _write_oracles(config, base_kv, oracle)
  if standin.get("geometry"):
    from ipjax.geometry_standin import StandinError, ensure_geometry_standin
    try:
      ensure_geometry_standin(config.geometry_standin, syn.dir)
    except StandinError as e:
      raise BuiltinDataError(str(e)) from None


def _fingerprint(*dirs: str) -> tuple:
  """(name, size, mtime) of every file in `dirs` and their sub-folders: changes when any is written,
  replaced or removed."""
  out = []
  for d in dirs:
    for root, _, files in os.walk(d):
      for name in sorted(files):
        try:
          st = os.stat(os.path.join(root, name))
        except FileNotFoundError:
          continue
        out.append((os.path.join(root, name), st.st_size, st.st_mtime_ns))
  return tuple(out)


def _write_oracles(config, base_kv: list, kind: str) -> None:
  from ipjax import oracle_kv
  for source, kv_dir in zip(config.data.sources, base_kv):
    if kv_dir and not os.path.exists(os.path.join(source["kv"], "kv_manifest.json")):
      print(f"writing the {kind} oracle KV of {source['path']} to {source['kv']}", flush=True)
      try:
        oracle_kv.write_oracle(source["path"], kv_dir, kind, source["kv"], progress=config.log.progress)
      except (ValueError, FileNotFoundError) as e:
        raise BuiltinDataError(f"oracle KV for {source['path']}: {e}") from None
