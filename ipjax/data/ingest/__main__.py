"""Turn scans on disk into a dataset of samples (generated videos into post-training samples:
`python -m ipjax.recover_cameras`, which needs the VGGT model the data package does not import).

    python -m ipjax.data.ingest FORMAT SRC OUT [--scenes ID ...] [--workers N] [--samples-per-scene N]
        [--instructions template|vlm [--vlm-url URL --vlm-model NAME --vlm-cache DIR]] [--seed S] ...

Per scan (`ipjax.data.ingest.formats`): open it, fuse its depth into an occupancy grid
(`ipjax.data.ingest.fuse`), generate samples (`ipjax.data.ingest.generate`), then write, each step
atomically and in this order: OUT/<split>/<scan>.array_record + its index (`ipjax.data.records`),
OUT/scenes/<scan>.{occ.npz,inst.npz,scan.json} (what `ipjax.evaluate --data OUT` scores against) and
OUT/ingest/<scan>.json (the scan's report; its presence marks the scan done). A rerun skips the scans
that are done, so an interrupted run resumes; a scan that fails (cannot be opened, no usable depth) is
reported by id with the reason and retried by the next run; a frame that fails is skipped and listed.
Splits are by scan, from a hash of its id (stable when scans are added), or all of them `--split`.
At the end: OUT/manifest.json (every complete shard, `records.write_manifest`) and
OUT/ingest_summary.json (counts, failed scans, skipped frames and why, failed sample tries and why).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import multiprocessing as mp
import os
import re
import sys
import time
import zlib

PROG = "python -m ipjax.data.ingest"
STATUS_DIR = "ingest"
SUMMARY = "ingest_summary.json"


class UsageError(ValueError):
  """Bad command-line input: one line."""


def safe_id(scan_id: str) -> str:
  """The scan id as a file name (the samples' scene_id): characters outside [A-Za-z0-9._-] become '_'."""
  return re.sub(r"[^A-Za-z0-9._-]", "_", scan_id).lstrip(".") or "scan"


def split_of(scan_id: str, val_frac: float, test_frac: float) -> str:
  """test / val / train from a hash of the scan id: deterministic, and a scan keeps its split when others
  are added."""
  u = zlib.crc32(scan_id.encode()) / 2 ** 32
  return "test" if u < test_frac else "val" if u < test_frac + val_frac else "train"


@dataclasses.dataclass(frozen=True)
class Job:
  fmt: str
  src: str
  scan_id: str
  out: str
  split: str
  options: dict
  fuse_cfg: object
  gen_cfg: object
  seed: int
  image_format: str
  writer: tuple  # ("template",) or ("vlm", {VLMWriter keyword arguments})
  progress: bool


_WRITERS: dict[str, object] = {}  # one instruction writer per process and setting


def _writer(spec: tuple):
  key = json.dumps(spec, sort_keys=True, default=str)
  if key not in _WRITERS:
    if spec[0] == "vlm":
      from ipjax.data.ingest.vlm_writer import VLMWriter
      _WRITERS[key] = VLMWriter(**spec[1], progress=False)
    else:
      from ipjax.data.ingest.phrasing import TemplateWriter
      _WRITERS[key] = TemplateWriter()
  return _WRITERS[key]


def status_path(out: str, scan_id: str) -> str:
  return os.path.join(out, STATUS_DIR, safe_id(scan_id) + ".json")


def ingest_scan(job: Job) -> dict:
  """One scan end to end (module docstring); returns its report ({"failed": reason} when it failed)."""
  from ipjax.data import records
  from ipjax.data.ingest import fuse, generate
  from ipjax.data.ingest.formats import get_format
  from ipjax.data.synthetic import SCENES_DIR
  t0 = time.perf_counter()
  sid = safe_id(job.scan_id)
  try:
    scan = get_format(job.fmt).open_scan(job.src, job.scan_id, **job.options)
    scan = dataclasses.replace(scan, scan_id=sid)
    bar = None
    if job.progress:
      from tqdm import tqdm
      bar = tqdm(total=min(len(scan), job.fuse_cfg.max_frames), desc=f"fuse {sid}", unit="frame", leave=False,
                 dynamic_ncols=True)
    try:
      fused, report = fuse.fuse(scan, job.fuse_cfg, progress=bar.update if bar else None)
    finally:
      if bar:
        bar.close()
    samples, gen = generate.generate(scan, fused, report, job.gen_cfg, _writer(job.writer), job.seed)
    split_dir = os.path.join(job.out, job.split)
    index = os.path.join(split_dir, sid + ".json")
    if os.path.exists(index):  # an earlier run wrote this shard but not the report: write it anew
      os.remove(index)
    if samples:
      with records.ShardWriter(job.out, job.split, sid, image_format=job.image_format) as w:
        for s in samples:
          w.write(s)
    fused.save(os.path.join(job.out, SCENES_DIR))
  except Exception as e:  # noqa: BLE001 - one scan's failure must not stop the run; it is reported by id
    reason = getattr(e, "message", None) or str(e) or type(e).__name__
    return {"scan_id": job.scan_id, "failed": f"{type(e).__name__}: {reason}"}
  skipped = [{"frame_id": f, "reason": r, "stage": "adapter"} for f, r in scan.skipped]
  skipped += [{"frame_id": f, "reason": r, "stage": "fuse"} for f, r in report.skipped]
  skipped += [{"frame_id": f, "reason": r, "stage": "generate"} for f, r in gen.skipped_frames]
  status = {"scan_id": job.scan_id, "scene_id": sid, "split": job.split, "samples": len(samples),
            "hidden": gen.hidden, "frames": len(scan), "skipped_frames": skipped,
            "failed_tries": dict(gen.reasons), "instruction_sources": dict(gen.instruction_sources),
            "fusion": report.counts, "dropped_objects": [{"object_id": i, "reason": r} for i, r in report.dropped_objects],
            "seconds": round(time.perf_counter() - t0, 2)}
  os.makedirs(os.path.join(job.out, STATUS_DIR), exist_ok=True)
  records.write_json_atomic(status_path(job.out, job.scan_id), status)
  return status


def build_parser() -> argparse.ArgumentParser:
  from ipjax.data.ingest import fuse, generate
  from ipjax.data.ingest.formats import FORMATS
  fc, gc = fuse.FuseConfig(), generate.GenConfig()
  formats = "\n".join(f"  {n:12s} {f.description}" for n, f in FORMATS.items())
  p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog=f"formats:\n{formats}\n\nworld-model videos: python -m ipjax.recover_cameras --help")
  p.add_argument("format", metavar="FORMAT", help=f"one of {', '.join(FORMATS)}")
  p.add_argument("src", metavar="SRC", help="the format's data folder (or file)")
  p.add_argument("out", metavar="OUT", help="output data directory")
  p.add_argument("--scenes", nargs="+", default=None, metavar="ID", help="only these scans (default: all in SRC)")
  p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE",
                 help="a format option (repeatable), e.g. -o frame_step=2")
  p.add_argument("--workers", type=int, default=1, help="scans processed in parallel")
  p.add_argument("--samples-per-scene", type=int, default=gc.samples_per_scene)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--split", default=None, help="put every scan in this split (default: by hash of the id)")
  p.add_argument("--val-frac", type=float, default=0.1)
  p.add_argument("--test-frac", type=float, default=0.1)
  p.add_argument("--width", type=int, default=gc.width, help="stored frame width (height by aspect)")
  p.add_argument("--max-context", type=int, default=gc.max_context)
  p.add_argument("--p-hidden", type=float, default=gc.p_hidden, help="share of samples hiding the target at the start")
  p.add_argument("--window", type=int, default=gc.window, help="frames either side of the target for start/context")
  p.add_argument("--min-gap", type=int, default=gc.min_gap, help="frames between start and target at least")
  p.add_argument("--fuse-frames", type=int, default=fc.max_frames, help="frames fused per scan (evenly spaced)")
  p.add_argument("--fuse-stride", type=int, default=fc.stride,
                 help="depth pixels used per axis in fusion (default: samples a voxel apart at --max-depth)")
  p.add_argument("--max-depth", type=float, default=fc.max_depth, help="metres of depth trusted in fusion")
  p.add_argument("--image-format", choices=("png", "jpeg"), default="png")
  p.add_argument("--instructions", choices=("template", "vlm"), default="template",
                 help="who writes the instructions: the templates, or a VLM (--vlm-url, --vlm-model)")
  p.add_argument("--vlm-url", default=None, help="OpenAI-compatible endpoint, e.g. http://127.0.0.1:8000/v1")
  p.add_argument("--vlm-model", default=None, help="the served model's name")
  p.add_argument("--vlm-cache", default=None, help="answer cache folder (default OUT/vlm_cache)")
  p.add_argument("--vlm-workers", type=int, default=4, help="requests in flight per ingest worker")
  p.add_argument("--vlm-api-key", default=None, help="sent as a bearer token (hosted APIs)")
  p.add_argument("--vlm-timeout", type=float, default=120.0, help="seconds per request")
  p.add_argument("--vlm-retries", type=int, default=2, help="retries of a failed or malformed answer")
  p.add_argument("--quiet", action="store_true", help="no progress bars")
  return p


def _configs(a: argparse.Namespace):
  from ipjax.data.ingest import fuse, generate
  if a.workers < 1 or a.samples_per_scene < 1:
    raise UsageError("--workers and --samples-per-scene must be positive")
  if not (0 <= a.val_frac and 0 <= a.test_frac and a.val_frac + a.test_frac <= 1):
    raise UsageError("--val-frac and --test-frac must be non-negative and sum to at most 1")
  if a.split is not None and not re.fullmatch(r"[A-Za-z0-9_-]+", a.split):
    raise UsageError(f"--split {a.split!r}: use letters, digits, - and _")
  if a.instructions == "vlm" and not (a.vlm_url and a.vlm_model):
    raise UsageError("--instructions vlm needs --vlm-url and --vlm-model")
  try:
    fc = fuse.FuseConfig(max_frames=a.fuse_frames, stride=a.fuse_stride, max_depth=a.max_depth)
    gc = generate.GenConfig(width=a.width, samples_per_scene=a.samples_per_scene, max_context=a.max_context,
                            p_hidden=a.p_hidden, window=a.window, min_gap=a.min_gap)
  except ValueError as e:
    raise UsageError(str(e)) from None
  return fc, gc


def main(argv=None) -> int:
  argv = list(sys.argv[1:] if argv is None else argv)
  a = build_parser().parse_args(argv)
  from ipjax.data.ingest.formats import get_format
  try:
    fc, gc = _configs(a)
    fmt = get_format(a.format)
    options = fmt.parse_options(a.option)
    if not os.path.exists(a.src):
      raise UsageError(f"SRC {a.src}: no such file or folder")
    found = fmt.list_scans(a.src)
    if a.scenes:
      unknown = [s for s in a.scenes if s not in found]
      if unknown:
        raise UsageError(f"--scenes: {', '.join(unknown)} not in {a.src} ({len(found)} scans there)")
      found = [s for s in found if s in a.scenes]
    if not found:
      raise UsageError(f"SRC {a.src}: no {a.format} scans")
    clash = [ids for ids in collections.Counter(map(safe_id, found)).items() if ids[1] > 1]
    if clash:
      raise UsageError(f"scan ids {clash[0][0]!r} collide as file names")
    writer = ("template",)
    if a.instructions == "vlm":
      from ipjax.data.ingest.vlm_writer import VLMWriter
      kwargs = dict(url=a.vlm_url, model=a.vlm_model, cache_dir=a.vlm_cache or os.path.join(a.out, "vlm_cache"),
                    workers=a.vlm_workers, api_key=a.vlm_api_key, timeout_s=a.vlm_timeout, retries=a.vlm_retries)
      VLMWriter(**kwargs, progress=False)  # bad settings fail here, with one line, not in every worker
      writer = ("vlm", kwargs)
    os.makedirs(a.out, exist_ok=True)
  except (UsageError, ValueError, OSError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  return run(a, fmt.name, found, options, fc, gc, writer)


def run(a: argparse.Namespace, fmt: str, scan_ids: list[str], options: dict, fc, gc, writer: tuple) -> int:
  from tqdm import tqdm

  from ipjax.data import records
  from ipjax.data.ingest import generate
  from ipjax.data.synthetic import SCENES_DIR
  t0 = time.time()
  todo = [s for s in scan_ids if not os.path.exists(status_path(a.out, s))]
  resumed = len(scan_ids) - len(todo)
  progress_inner = not a.quiet and a.workers == 1
  jobs = [Job(fmt, a.src, s, a.out, a.split or split_of(s, a.val_frac, a.test_frac), options, fc, gc, a.seed,
              a.image_format, writer, progress_inner) for s in todo]
  failed = []
  with tqdm(total=len(scan_ids), initial=resumed, desc=f"ingest {fmt}", unit="scan", disable=a.quiet,
            dynamic_ncols=True) as bar:
    if a.workers == 1 or len(jobs) <= 1:
      results = map(ingest_scan, jobs)
      pool = None
    else:
      pool = mp.get_context("spawn").Pool(min(a.workers, len(jobs)))
      results = pool.imap_unordered(ingest_scan, jobs)
    try:
      for st in results:
        if "failed" in st:
          failed.append(st)
          tqdm.write(f"{PROG}: scan {st['scan_id']}: skipped: {st['failed']}", file=sys.stderr)
        else:
          bar.set_postfix(samples=st["samples"])
        bar.update(1)
    finally:
      if pool is not None:
        pool.close()
        pool.join()

  statuses = []
  status_dir = os.path.join(a.out, STATUS_DIR)
  for s in scan_ids:
    if os.path.exists(status_path(a.out, s)):
      with open(status_path(a.out, s)) as f:
        statuses.append(json.load(f))
  manifest = records.write_manifest(
      a.out, generate.GENERATOR, generate.GENERATOR_VERSION,
      extra={"scenes_dir": SCENES_DIR, "source_format": fmt, "seed": a.seed,
             "config": {"fuse": dataclasses.asdict(fc), "generate": dataclasses.asdict(gc),
                        "val_frac": a.val_frac, "test_frac": a.test_frac, "split": a.split,
                        "instructions": a.instructions, "format_options": options}})
  reasons, sources, skipped_why = collections.Counter(), collections.Counter(), collections.Counter()
  for st in statuses:
    reasons.update(st["failed_tries"])
    sources.update(st["instruction_sources"])
    skipped_why.update(f"{x['stage']}: {x['reason']}" for x in st["skipped_frames"])
  summary = {"format": fmt, "src": os.path.abspath(a.src), "scans": len(scan_ids),
             "scans_done": len(statuses), "scans_done_before": resumed, "scans_failed": len(failed),
             "failed": [{"scan_id": f["scan_id"], "reason": f["failed"]} for f in failed],
             "samples": manifest["num_samples"],
             "samples_by_split": {k: v["num_samples"] for k, v in manifest["splits"].items()},
             "hidden_target_samples": sum(st["hidden"] for st in statuses),
             "frames_skipped": sum(len(st["skipped_frames"]) for st in statuses),
             "frames_skipped_by_reason": dict(skipped_why), "failed_tries_by_reason": dict(reasons),
             "instruction_sources": dict(sources), "status_dir": status_dir,
             "seconds": round(time.time() - t0, 1)}
  records.write_json_atomic(os.path.join(a.out, SUMMARY), summary)
  counts = ", ".join(f"{k} {v}" for k, v in summary["samples_by_split"].items()) or "none"
  print(f"{summary['samples']} samples ({counts}) from {len(statuses)} of {len(scan_ids)} scans in {a.out} "
        f"({resumed} done before, {len(failed)} failed, {summary['frames_skipped']} frames skipped; "
        f"{os.path.join(a.out, SUMMARY)})")
  return 1 if failed and not statuses else 0


if __name__ == "__main__":
  sys.exit(main())
