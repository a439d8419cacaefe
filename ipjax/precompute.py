"""Offline Qwen3-VL keys and values for pre-training (paper eq. 1), written beside the samples.

Over 500 lines on purpose: the whole offline job (sharding over hosts and workers, resume, batching,
bad-sample handling, manifests), which must stay consistent with itself across restarts.

  python -m ipjax.precompute --vlm PATH --data DIR --out KV_DIR [--layers 8,15,23,35] [--split train]
      [--device cpu|cuda|cuda:N] [--dtype fp32|bf16 (default: fp32 on CPU, bf16 on CUDA)]
      [--kv-dtype bf16|fp8 (storage; default bf16)]
      [--batch-size K] [--shard-size N]
      [--host-index i --host-count n --worker-index j --worker-count m] [--max-vlm-tokens 256]
      [--prompt-order frames_first|instruction_first]

For every sample of the chosen splits: the observed frames (start, context; never the target) and the
instruction JSON go through the VLM as one prompt (ipjax.vlm.hf_kv); keys after `k_norm` (before
M-RoPE) and values after `v_proj` of the chosen decoder layers are sliced per frame (each frame's
h x w token grid, row-major, from the image policy in ipjax.grids) and for the instruction
tokens, and written to KV_DIR (ipjax.data.kv_store), keyed by sample id: as bf16, or with --kv-dtype fp8 as
float8 e4m3 with one scale per [layer, token, head] vector (about half the bytes; read back as bf16).

Scale-out: the samples are dealt round-robin to host_count x worker_count workers (global worker
g = host_index * worker_count + worker_index takes samples g, g + n*m, ...), each writing its own
shards, so any number of hosts can share one KV_DIR. `--device cuda` takes GPU worker_index % #GPUs.
Resume: samples already in a complete shard of KV_DIR are skipped, so rerunning the same command
finishes the job; a shard becomes complete when it is closed (every --shard-size samples, at the end,
or on SIGTERM/SIGINT, after which the job exits 143). Every closed shard is read back and compared
bit for bit with what was computed (fp8: with its quantised round trip). Samples with bad inputs are
reported by id (and in KV_DIR/reports/) and skipped, never written.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import hashlib
import json
import os
import re
import signal
import sys
import time
from collections.abc import Sequence

import numpy as np

from ipjax.grids import VLM_MAX_TOKENS, VLM_MIN_TOKENS
from ipjax.model.config import FUSED_VLM_LAYERS

PROMPT_VERSION = "qwen3vl-user-turn-frames-then-instruction-v1"
PROMPT_VERSIONS = {"frames_first": PROMPT_VERSION,
                   "instruction_first": "qwen3vl-user-turn-instruction-then-frames-v1"}  # hf_kv.PROMPT_ORDERS
EXIT_INTERRUPTED = 143
# When the VLM forward fails on this many samples in a row before any passes (or on all, if fewer), the
# fault is the setup (device, model, layers), not the samples: the job stops with exit 2.
FAILED_FORWARDS_FATAL = 8
FORWARD_FAILED = "VLM forward failed"


class FatalError(RuntimeError):
  """Stops the job: a problem with the setup or the output, not with one sample."""


@dataclasses.dataclass
class Item:
  """One sample ready for the VLM."""

  split: str
  sample_id: str
  frames: np.ndarray  # uint8 [F_obs, H, W, 3]
  instruction: str
  cost: int  # estimated sequence length, to batch similar samples together


@dataclasses.dataclass
class Summary:
  assigned: int = 0
  skipped_done: int = 0
  written: int = 0
  bad: dict[str, str] = dataclasses.field(default_factory=dict)
  bytes_written: int = 0  # sum of the stored arrays
  disk_bytes: int = 0  # size of the shard files written
  seconds: float = 0.0
  interrupted: bool = False
  shards: list[str] = dataclasses.field(default_factory=list)

  @property
  def samples_per_s(self) -> float:
    return self.written / self.seconds if self.seconds > 0 else 0.0

  @property
  def mb_per_sample(self) -> float:
    return self.bytes_written / self.written / 1e6 if self.written else 0.0


def parse_layers(text: str) -> tuple[int, ...]:
  try:
    layers = tuple(int(x) for x in text.split(","))
  except ValueError:
    raise FatalError(f"--layers {text!r}: expected comma-separated integers, e.g. 8,15,23,35") from None
  if not layers or len(set(layers)) != len(layers) or list(layers) != sorted(layers):
    raise FatalError(f"--layers {text!r}: need distinct layer indices in increasing order")
  if layers[0] < 0:  # checked here: deep inside, KVCapture would refuse it for every sample instead
    raise FatalError(f"--layers {text!r}: layer indices are zero-based, 0 .. (decoder layers - 1); no "
                     "negative ones")
  return layers


def default_dtype(device: str) -> str:
  """The compute dtype when --dtype is not given: fp32 on CPU (faster and closer to float32 there than
  bf16, which CPUs emulate), bf16 on CUDA (tensor cores; the paper's setting)."""
  return "fp32" if device == "cpu" else "bf16"


def worker_slot(host_index: int, host_count: int, worker_index: int, worker_count: int) -> tuple[int, int]:
  """(global worker id, total workers) after checking the indices."""
  if (host_count < 1 or worker_count < 1 or not 0 <= host_index < host_count
      or not 0 <= worker_index < worker_count):
    raise FatalError(f"need 0 <= --host-index ({host_index}) < --host-count ({host_count}) and "
                     f"0 <= --worker-index ({worker_index}) < --worker-count ({worker_count})")
  return host_index * worker_count + worker_index, host_count * worker_count


def resolve_device(device: str, worker_index: int) -> str:
  import torch
  if device == "cpu":
    return "cpu"
  if not re.fullmatch(r"cuda(:\d+)?", device):
    raise FatalError(f"--device {device!r}: use cpu, cuda or cuda:N")
  if not torch.cuda.is_available():
    raise FatalError(f"--device {device}: no CUDA device is available to torch")
  if device == "cuda":
    return f"cuda:{worker_index % torch.cuda.device_count()}"
  return device


def kv_digest(kv) -> str:
  """A hash of the stored bits of one sample's KV (layers, grid and the four bf16 arrays)."""
  h = hashlib.blake2b(digest_size=16)
  h.update(json.dumps(list(kv.layers)).encode())
  h.update(np.ascontiguousarray(kv.image_grid, np.int32).tobytes())
  for a in (kv.image_k, kv.image_v, kv.text_k, kv.text_v):
    h.update(str(a.shape).encode())
    h.update(np.ascontiguousarray(a).view(np.uint16).tobytes())
  return h.hexdigest()


def kv_nbytes(kv, kv_dtype: str = "bf16") -> int:
  """Bytes of one sample's stored arrays (fp8: codes and scales)."""
  from ipjax.data.kv_store import stored_nbytes
  return sum(stored_nbytes(a.shape, kv_dtype) for a in (kv.image_k, kv.image_v, kv.text_k, kv.text_v))


def storage_per_sample(num_frames: int, tokens_per_frame: int, text_tokens: int, layers: int = 4,
                       kv_heads: int = 8, head_dim: int = 128, kv_dtype: str = "bf16") -> int:
  """Bytes of one sample's stored K + V: 2 arrays x layers x tokens x kv_heads x (2 B x head_dim for bf16,
  head_dim x 1 B + a 4 B scale for fp8)."""
  from ipjax.data.kv_store import stored_nbytes
  tokens = num_frames * tokens_per_frame + text_tokens
  return 2 * stored_nbytes((layers, tokens, kv_heads, head_dim), kv_dtype)


def load_item(source, split: str, i: int, vlm) -> Item:
  """Decodes and checks sample i; raises SampleError (naming sample and field) if it cannot be used."""
  from ipjax.data.schema import SampleError
  from ipjax.vlm import hf_kv
  sample = source.get(i)
  frames = sample.observed_images()
  instruction = sample.instruction_json()
  why = hf_kv.check_instruction(vlm.processor, instruction)
  if why:
    raise SampleError(sample.sample_id, "instruction", why)
  h, w = sample.frame_size
  try:
    tokens = vlm.policy.tokens(h, w)
  except ValueError as e:
    raise SampleError(sample.sample_id, "images", str(e)) from None
  return Item(split, sample.sample_id, frames, instruction, len(frames) * (tokens + 2) + len(instruction))


class ShardSink:
  """Writes KV to rotating shards of one worker, closes and verifies them.

  Shards are named <prefix>-p<part>; a new run continues with the next part number, so nothing an
  earlier (possibly interrupted) run left behind is overwritten.
  """

  def __init__(self, out: str, prefix: str, shard_size: int, image_policy: str, extra: dict,
               summary: Summary, kv_dtype: str = "bf16"):
    from ipjax.data import kv_store
    self._kv_store = kv_store
    self.out, self.prefix, self.shard_size, self.kv_dtype = out, prefix, shard_size, kv_dtype
    self.image_policy, self.extra, self.summary = image_policy, extra, summary
    os.makedirs(out, exist_ok=True)
    parts = [int(m.group(1)) for name in os.listdir(out)
             if (m := re.fullmatch(re.escape(prefix) + r"-p(\d+)\..*", name))]
    self._next_part = max(parts, default=-1) + 1
    self._writer = None
    self._digests: dict[str, str] = {}

  def write(self, sample_id: str, kv) -> None:
    if self._writer is None:
      name = f"{self.prefix}-p{self._next_part:04d}"
      self._next_part += 1
      self._writer = self._kv_store.KVWriter(self.out, name, image_policy=self.image_policy, extra=self.extra,
                                             kv_dtype=self.kv_dtype)
    try:
      self._writer.write(sample_id, kv)
    except (ValueError, KeyError) as e:  # e.g. the directory's manifest was made with other layers / policy
      raise FatalError(str(e)) from None
    self._digests[sample_id] = kv_digest(self._kv_store.stored_kv(kv, self.kv_dtype))
    self.summary.bytes_written += kv_nbytes(kv, self.kv_dtype)
    if len(self._digests) >= self.shard_size:
      self.close()

  def close(self) -> None:
    """Closes the open shard (its index makes it visible) and checks every record reads back identically."""
    if self._writer is None:
      return
    writer, digests = self._writer, self._digests
    self._writer, self._digests = None, {}
    writer.close()
    self.summary.disk_bytes += os.path.getsize(writer.path)
    self.summary.shards.append(os.path.basename(writer.path))
    store = self._kv_store.KVStore(self.out)
    for sid, want in digests.items():
      try:
        got = kv_digest(store.get(sid))
      except self._kv_store.KVError as e:
        raise FatalError(f"verification of {writer.path} failed: {e}") from None
      if got != want:
        raise FatalError(f"verification of {writer.path} failed: sample {sid!r} reads back different bits")
    self.summary.written += len(digests)

  def abandon(self) -> None:
    """Closes the open shard without an index (after an error): readers ignore it, a rerun redoes it."""
    if self._writer is not None:
      self._writer.__exit__(RuntimeError, None, None)
      self._writer, self._digests = None, {}


class _Stop:
  """SIGTERM / SIGINT set a flag; the job stops after the current batch and closes its shard."""

  def __init__(self):
    self.requested = False
    self._old = {}

  def __enter__(self):
    for sig in (signal.SIGTERM, signal.SIGINT):
      self._old[sig] = signal.signal(sig, self._handle)
    return self

  def _handle(self, signum, _frame):
    self.requested = True

  def __exit__(self, *_):
    for sig, old in self._old.items():
      signal.signal(sig, old)


def _batches(items: list[Item], batch_size: int) -> list[list[Item]]:
  """Batches of similar sequence length (less padding); order inside the window does not matter."""
  items = sorted(items, key=lambda it: it.cost)
  return [items[k:k + batch_size] for k in range(0, len(items), batch_size)]


def _prepare(vlm, batch: list[Item], order: str):
  """Processor outputs for a batch (CPU work, run on the loader thread), or None if the processor fails."""
  from ipjax.vlm import hf_kv
  try:
    return hf_kv.prepare_inputs(vlm, [(it.frames, it.instruction) for it in batch], order)
  except Exception:  # noqa: BLE001 -- _extract redoes it sample by sample and reports the culprit
    return None


def _extract(vlm, batch: list[Item], layers, report, order: str, inputs=None) -> list[tuple[Item, object]]:
  """KV for a batch; a failing batch is retried sample by sample so only the bad sample is dropped."""
  from ipjax.vlm import hf_kv
  try:
    if inputs is None and len(batch) > 1:
      raise RuntimeError("the processor failed on this batch")
    outs = hf_kv.extract_kv(vlm, [(it.frames, it.instruction) for it in batch], layers, inputs=inputs,
                            order=order)
  except hf_kv.PolicyMismatch as e:
    raise FatalError(str(e)) from None
  except Exception as e:  # noqa: BLE001 -- a sample the processor or model rejects must not stop the job
    if len(batch) > 1:
      return [r for it in batch for r in _extract(vlm, [it], layers, report, order)]
    report(batch[0].sample_id, f"{FORWARD_FAILED}: {type(e).__name__}: {e}")
    return []
  good = []
  for it, o in zip(batch, outs):
    bad = [n for n in ("image_k", "image_v", "text_k", "text_v") if not np.isfinite(getattr(o, n)).all()]
    if bad:
      report(it.sample_id, f"non-finite values in {', '.join(bad)}")
      continue
    good.append((it, o))
  return good


def run(args: argparse.Namespace, log=print) -> Summary:
  """The whole job for one worker (see the module docstring)."""
  import torch
  from tqdm import tqdm

  from ipjax.data import kv_store, records
  from ipjax.data.schema import SampleError
  from ipjax.vlm import hf_kv

  from transformers.utils import logging as hf_logging
  hf_logging.disable_progress_bar()
  hf_logging.set_verbosity_error()

  layers = parse_layers(args.layers)
  gid, total = worker_slot(args.host_index, args.host_count, args.worker_index, args.worker_count)
  if args.batch_size < 1 or args.shard_size < 1:
    raise FatalError("--batch-size and --shard-size must be positive")
  if args.limit is not None and args.limit < 0:
    raise FatalError(f"--limit {args.limit}: must be 0 or more")
  if not 1 <= args.min_vlm_tokens <= args.max_vlm_tokens:  # before the VLM loads, not after
    raise FatalError(f"need 1 <= --min-vlm-tokens ({args.min_vlm_tokens}) <= --max-vlm-tokens "
                     f"({args.max_vlm_tokens})")
  if args.threads:
    torch.set_num_threads(args.threads)
  device = resolve_device(args.device, args.worker_index)
  dtype = args.dtype or default_dtype(device)
  try:
    manifest = records.read_manifest(args.data)
  except (FileNotFoundError, ValueError) as e:
    raise FatalError(f"--data: {e}") from None
  splits = args.split.split(",") if args.split else sorted(manifest["splits"])
  missing = [s for s in splits if s not in manifest["splits"]]
  if missing:
    raise FatalError(f"--data {args.data}: no split {missing[0]!r} (has {sorted(manifest['splits'])})")
  try:
    vlm = hf_kv.load_vlm(args.vlm, device=device, dtype=dtype, max_tokens=args.max_vlm_tokens,
                         min_tokens=args.min_vlm_tokens)
  except (hf_kv.VLMError, ValueError) as e:
    raise FatalError(str(e)) from None
  except OSError as e:
    raise FatalError(f"--vlm {args.vlm}: cannot load the model: {e}") from None
  if layers[-1] >= vlm.num_layers:
    raise FatalError(f"--layers {args.layers}: the VLM has {vlm.num_layers} decoder layers "
                     f"(0..{vlm.num_layers - 1})")

  extra = {"prompt": PROMPT_VERSIONS[args.prompt_order], "compute_dtype": dtype,
           "vlm_config": _config_digest(args.vlm), "vlm_num_layers": vlm.num_layers}
  want = {"layers": list(layers), "kv_heads": vlm.kv_heads, "head_dim": vlm.head_dim,
          "image_policy": vlm.policy.describe(), **extra, "kv_dtype": args.kv_dtype}
  _check_existing_manifest(args.out, want)
  done = kv_store.KVStore(args.out).has if os.path.isdir(args.out) else (lambda _sid: False)
  summary = Summary()
  todo: list[tuple[str, object, int]] = []
  sources = {}
  for split in splits:
    src = sources[split] = records.open_split(args.data, split)
    for i in range(gid, len(src), total):
      summary.assigned += 1
      if done(src.sample_id(i)):
        summary.skipped_done += 1
      else:
        todo.append((split, src, i))
  if args.limit is not None:
    todo = todo[:args.limit]

  sink = ShardSink(args.out, f"kv-{gid:05d}-of-{total:05d}", args.shard_size, vlm.policy.describe(), extra,
                   summary, args.kv_dtype)
  log(f"precompute: worker {gid} of {total} on {device} ({dtype}, stored as {args.kv_dtype}), layers "
      f"{list(layers)}, image policy "
      f"{vlm.policy.describe()}: {summary.assigned} samples assigned, {summary.skipped_done} already done, "
      f"{len(todo)} to do")

  bar = tqdm(total=summary.assigned, initial=summary.skipped_done, unit="sample", desc="precompute",
             file=sys.stderr, disable=args.quiet, dynamic_ncols=True)

  forwards = {"tried": 0, "failed": 0, "first": None}

  def report(sid: str, why: str) -> None:
    summary.bad[sid] = why
    if why.startswith(FORWARD_FAILED):
      forwards["failed"] += 1
      forwards["first"] = forwards["first"] or why
    bar.write(f"bad sample {sid!r}: {why} (skipped)")

  def check_systematic() -> None:
    """Stops the job when every forward so far failed and enough were tried to tell (see the constant)."""
    tried, failed = forwards["tried"], forwards["failed"]
    if written_before == 0 and tried and failed == tried >= min(FAILED_FORWARDS_FATAL, len(todo)):
      raise FatalError(f"the VLM forward failed on all of the first {tried} samples, none passed ("
                       f"{' '.join(str(forwards['first']).split())[:200]}): a problem of the setup (device, "
                       "model, --layers), not of the samples")

  def load(chunk):
    """Decodes, checks, batches and preprocesses one window of samples (on the loader thread)."""
    items = []
    for split, src, i in chunk:
      try:
        items.append(load_item(src, split, i, vlm))
      except SampleError as e:
        report(e.sample_id, str(e))
    return [(batch, _prepare(vlm, batch, args.prompt_order)) for batch in _batches(items, args.batch_size)]

  window = max(args.batch_size * 4, 1)
  chunks = [todo[k:k + window] for k in range(0, len(todo), window)]
  start = time.perf_counter()
  written_before = 0
  try:
    with _Stop() as stop, concurrent.futures.ThreadPoolExecutor(1) as pool:
      future = pool.submit(load, chunks[0]) if chunks else None
      for k in range(len(chunks)):
        batches = future.result()
        future = pool.submit(load, chunks[k + 1]) if k + 1 < len(chunks) else None
        bar.update(len(chunks[k]) - sum(len(b) for b, _ in batches))  # the bad ones
        for batch, inputs in batches:
          forwards["tried"] += len(batch)
          for it, kv in _extract(vlm, batch, layers, report, args.prompt_order, inputs):
            sink.write(it.sample_id, kv)
            written_before += 1
          check_systematic()
          bar.update(len(batch))
          elapsed = time.perf_counter() - start
          bar.set_postfix(done=written_before, bad=len(summary.bad),
                          sps=f"{written_before / max(elapsed, 1e-9):.2f}",
                          MB=f"{summary.bytes_written / max(written_before, 1) / 1e6:.2f}")
          if stop.requested:
            break
        if stop.requested:
          summary.interrupted = True
          if future is not None:
            future.cancel()
          break
      sink.close()
  except BaseException:
    sink.abandon()
    raise
  finally:
    bar.close()
  summary.seconds = time.perf_counter() - start
  _write_report(args, gid, total, layers, vlm, summary, dtype)
  return summary


def _check_existing_manifest(out: str, want: dict) -> None:
  """Refuses to add to a KV directory made with other layers, model, policy or dtype (checked up front, so a
  mismatched run neither skips samples as done nor computes anything)."""
  from ipjax.data import kv_store
  have = kv_store.read_manifest(out)
  if have is None:
    return
  diff = [f"{k} is {have.get(k)!r} there, {v!r} here" for k, v in want.items() if have.get(k) != v]
  if diff:
    raise FatalError(f"--out {out} holds KV made differently ({'; '.join(diff)}); use another --out")


def _config_digest(vlm_path: str) -> str:
  with open(os.path.join(vlm_path, "config.json"), "rb") as f:
    return hashlib.sha256(f.read()).hexdigest()[:16]


def _write_report(args, gid, total, layers, vlm, summary: Summary, dtype: str) -> None:
  os.makedirs(os.path.join(args.out, "reports"), exist_ok=True)
  stamp = time.strftime("%Y%m%d-%H%M%S")
  path = os.path.join(args.out, "reports", f"kv-{gid:05d}-of-{total:05d}-{stamp}.json")
  rep = {"worker": gid, "workers": total, "layers": list(layers), "image_policy": vlm.policy.describe(),
         "vlm": os.path.abspath(args.vlm), "device": str(vlm.device), "dtype": dtype,
         "kv_dtype": args.kv_dtype,
         "assigned": summary.assigned, "skipped_done": summary.skipped_done, "written": summary.written,
         "bad": summary.bad, "seconds": round(summary.seconds, 3),
         "samples_per_s": round(summary.samples_per_s, 4),
         "bytes_per_sample": summary.bytes_written / summary.written if summary.written else 0,
         "disk_bytes": summary.disk_bytes, "shards": summary.shards, "interrupted": summary.interrupted}
  with open(path, "w") as f:
    json.dump(rep, f, indent=1)


def build_parser() -> argparse.ArgumentParser:
  from ipjax.data.kv_store import KV_DTYPES
  ap = argparse.ArgumentParser(prog="python -m ipjax.precompute", description=__doc__.split("\n")[0],
                               formatter_class=argparse.RawDescriptionHelpFormatter)
  ap.add_argument("--vlm", required=True,
                  help="local Qwen3-VL folder (Hugging Face layout; nothing is downloaded)")
  ap.add_argument("--data", required=True, help="data directory (ipjax.data.records layout)")
  ap.add_argument("--out", required=True, help="KV directory to write (shared by all workers)")
  ap.add_argument("--layers", default=",".join(map(str, FUSED_VLM_LAYERS)),
                  help="zero-based VLM decoder layers")
  ap.add_argument("--split", default=None, help="comma-separated splits (default: every split in the data)")
  ap.add_argument("--device", default="cpu", help="cpu, cuda (GPU worker_index %% #GPUs) or cuda:N")
  ap.add_argument("--dtype", default=None, choices=["bf16", "fp32"],
                  help="compute dtype (default: fp32 on cpu, bf16 on cuda; storage: --kv-dtype)")
  ap.add_argument("--kv-dtype", default="bf16", choices=list(KV_DTYPES),
                  help="storage: bf16 (exact), or fp8 (e4m3 with per-token, per-head scales: about half the "
                       "bytes, read back as bf16)")
  ap.add_argument("--batch-size", type=int, default=1, help="samples per forward (padded on the right)")
  ap.add_argument("--shard-size", type=int, default=256,
                  help="samples per shard (a shard is the resume unit)")
  ap.add_argument("--host-index", type=int, default=0)
  ap.add_argument("--host-count", type=int, default=1)
  ap.add_argument("--worker-index", type=int, default=0, help="worker on this host")
  ap.add_argument("--worker-count", type=int, default=1, help="workers per host")
  ap.add_argument("--prompt-order", default="frames_first", choices=sorted(PROMPT_VERSIONS),
                  help="frames then instruction (the paper's), or the instruction first so that the frames' KV "
                       "depends on the words (a recipe switch; ipjax.vlm.hf_kv)")
  ap.add_argument("--max-vlm-tokens", type=int, default=VLM_MAX_TOKENS, help="image policy: token budget per frame")
  ap.add_argument("--min-vlm-tokens", type=int, default=VLM_MIN_TOKENS, help="image policy: token floor per frame")
  ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
  ap.add_argument("--limit", type=int, default=None, help="do at most this many samples (a quick check)")
  ap.add_argument("--fail-on-bad", action="store_true", help="exit 1 if any sample was bad")
  ap.add_argument("--quiet", action="store_true", help="no progress bar")
  return ap


def precompute_kv(vlm: str, data: str, out: str, **options) -> Summary:
  """The job as a library call. `options` are the command's flags by their argument names (layers="8,15",
  dtype="fp32", max_vlm_tokens=256, quiet=True, ...), defaults as on the command line; raises FatalError."""
  args = build_parser().parse_args(["--vlm", vlm, "--data", data, "--out", out])
  unknown = sorted(set(options) - set(vars(args)))
  if unknown:
    raise TypeError(f"precompute_kv: unknown options {unknown}")
  for name, value in options.items():
    setattr(args, name, value)
  return run(args)


def main(argv: Sequence[str] | None = None) -> int:
  args = build_parser().parse_args(argv)
  try:
    summary = run(args)
  except FatalError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  mb = summary.mb_per_sample
  print(f"precompute: wrote {summary.written} samples in {summary.seconds:.1f} s "
        f"({summary.samples_per_s:.2f} samples/s), {mb:.3f} MB of {args.kv_dtype} KV per sample, "
        f"{summary.disk_bytes / 1e6:.1f} MB on disk in {len(summary.shards)} shards; "
        f"{summary.skipped_done} already done, {len(summary.bad)} bad")
  for sid, why in sorted(summary.bad.items()):
    print(f"  bad {sid}: {why}")
  if summary.interrupted:
    print("precompute: interrupted; finished shards are kept, rerun the same command to resume",
          file=sys.stderr)
    return EXIT_INTERRUPTED
  if summary.bad and args.fail_on_bad:
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
