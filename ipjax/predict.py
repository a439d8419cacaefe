"""Predict the view that fulfils an instruction, from your own images.

    python -m ipjax.predict --checkpoint runs/tiny/model --vlm data/tiny_vlm \\
        --images start.jpg ctx1.jpg --instruction "look at the red chair from its left side" \\
        [--point 412,230] [--start-depth start_depth.png] [--intrinsics fx,fy,cx,cy] \\
        [--start-pose pose.txt | --start-pose r00,r01,...,r33] [--refine] [--plot out.png] [--out result.json]

Images of any size (all one size), the start image first, then up to 5 context images. They are
prepared by the loader's rule with the checkpoint's settings (`ipjax.inference`), the VLM's keys and
values are computed on the fly from `--vlm` (a local Qwen3-VL folder, or one converted by
`python -m convert.qwen3vl`; `--vlm-backend flax` runs the Flax VLM inside the jitted forward, without
torch, the default for a converted folder; `torch` runs transformers, the default for a Hugging Face
folder; `ipjax.vlm.flax_kv`), and one forward pass predicts
the target camera. Printed and written (`--out`) as JSON: the target's 4x4 camera-to-world,
quaternion (xyzw), translation and field of view in the start camera's frame (OpenCV axes); metric
when `--start-depth` is given (a 16-bit PNG in millimetres, `--depth-scale` units per metre, or a
float .npy in metres), in the world frame as well when `--start-pose` (the start camera-to-world in
OpenCV axes: 16 numbers row-major, a text file with the matrix, or a JSON file in one of the shapes of
POSE_FORMS; write `--start-pose=-0.5,...` when the first number is negative) is given. With
`--intrinsics` the target's intrinsics are the given ones (the same camera, moved). `--plot` draws the
inputs and a top-down view (start-camera x-z plane) of the start, context and predicted cameras.
`--refine` (with `--start-depth`) moves the predicted camera the least that keeps it `--body-radius`
metres from the model's own predicted surfaces, in space the observed cameras saw through, with the
grounded target in sight and in view (`ipjax.refine`); the JSON's `refinement` says what it changed.
A model with K > 1 target hypotheses (IPerceiveConfig.target_hypotheses) predicts its highest-scoring one as
`target`; the JSON's `hypotheses` lists all K ranked by score (softmax probability; rank 1 is the target,
before any refinement), and `--plot` draws the others too.

Progress (each phase and its seconds, a live line while the model compiles) and warnings (inputs outside
what the model was trained on, a degenerate predicted field of view; also in the JSON's `warnings`) go to
stderr; stdout is the JSON. The compiled program is kept in a persistent compilation cache
(`ipjax.compile_cache`: `--compile-cache DIR`, else JAX_COMPILATION_CACHE_DIR, $IPJAX_COMPILE_CACHE or
~/.cache/ipjax/jax; `--no-compile-cache`), so the next run at the same input shape loads it instead of
compiling; nearby image sizes share a shape (`ipjax.inference.image_token_bucket`).
Bad input (an unreadable image, images of different sizes or under 32 px, a missing checkpoint, more
than 6 images, an empty or over-long instruction...) exits with status 2 and one line naming it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time

import numpy as np

from ipjax import compile_cache
from ipjax.data.schema import MAX_CONTEXT

MAX_IMAGES = 1 + MAX_CONTEXT
PROG = "ipjax.predict"


class UsageError(ValueError):
  """A bad command-line input: the message is the one line shown."""


def read_image(path: str) -> np.ndarray:
  import cv2
  if not os.path.isfile(path):
    raise UsageError(f"--images {path}: no such file")
  img = cv2.imread(path, cv2.IMREAD_COLOR)
  if img is None:
    raise UsageError(f"--images {path}: cannot read it as an image")
  return np.ascontiguousarray(img[:, :, ::-1])


def read_depth(path: str, units_per_metre: float) -> np.ndarray:
  """Depth in metres [H, W] from a 16-bit PNG (units_per_metre, 0 = unknown) or a float .npy (metres)."""
  import cv2
  if not os.path.isfile(path):
    raise UsageError(f"--start-depth {path}: no such file")
  if path.endswith(".npy"):
    try:
      d = np.load(path, allow_pickle=False)
    except ValueError as e:
      raise UsageError(f"--start-depth {path}: cannot read it as .npy ({e})") from None
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
      raise UsageError(f"--start-depth {path}: expected a float [H, W] array in metres, got {d.dtype} "
                       f"{list(d.shape)}")
    return np.where(np.isfinite(d), d, 0.0).astype(np.float32)
  d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
  if d is None:
    raise UsageError(f"--start-depth {path}: cannot read it as an image")
  if d.ndim != 2 or d.dtype != np.uint16:
    raise UsageError(f"--start-depth {path}: expected a single-channel 16-bit PNG, got {d.dtype} "
                     f"{list(d.shape)}")
  return (d.astype(np.float32) / units_per_metre).astype(np.float32)


def parse_numbers(text: str, flag: str, count: int | tuple[int, ...]) -> np.ndarray:
  counts = (count,) if isinstance(count, int) else count
  want = " or ".join(map(str, counts))
  try:
    values = np.array([float(v) for v in text.replace(";", ",").split(",")], np.float64)
  except ValueError:
    raise UsageError(f"{flag} {text!r}: expected {want} comma-separated numbers") from None
  if len(values) not in counts or not np.all(np.isfinite(values)):
    raise UsageError(f"{flag} {text!r}: expected {want} finite comma-separated numbers")
  return values


POSE_FORMS = ("a 4x4 or 3x4 matrix (rows), 16 or 12 numbers row-major, {\"cam_to_world\": matrix} (OpenCV "
              "axes), or a transforms.json frame {\"transform_matrix\": matrix} (OpenGL axes)")
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])  # camera axes: y up, z back -> y down, z forward


def as_matrix(m, where: str) -> np.ndarray:
  """A camera-to-world [4, 4] from nested rows or flat numbers (4x4, 3x4, 16, 12); UsageError otherwise."""
  try:
    a = np.asarray(m, np.float64)
  except (ValueError, TypeError):
    raise UsageError(f"{where}: not a matrix of numbers; expected {POSE_FORMS}") from None
  if a.shape in ((16,), (12,)):
    a = a.reshape(-1, 4)
  if a.shape == (3, 4):
    a = np.concatenate([a, [[0.0, 0.0, 0.0, 1.0]]])
  if a.shape != (4, 4):
    raise UsageError(f"{where}: got an array of shape {list(a.shape)}; expected {POSE_FORMS}")
  return a


def pose_from_json(obj, where: str, start_image: str | None = None) -> np.ndarray:
  """The start camera-to-world (OpenCV axes) from the JSON shapes in POSE_FORMS.

  A whole transforms.json (a "frames" list) is accepted when one frame's file_path names the start image
  (same file name without extension); transforms.json matrices are OpenGL/NeRF camera axes, converted.
  """
  if isinstance(obj, dict) and "frames" in obj and isinstance(obj["frames"], list):
    stem = os.path.splitext(os.path.basename(start_image or ""))[0]
    hits = [f for f in obj["frames"] if isinstance(f, dict)
            and os.path.splitext(os.path.basename(str(f.get("file_path", ""))))[0] == stem]
    if len(hits) != 1:
      raise UsageError(f"{where}: a transforms.json with {len(obj['frames'])} frames, {len(hits)} of them "
                       f"with the start image's name {stem!r}; give that frame alone or its matrix")
    obj = hits[0]
  if isinstance(obj, dict):
    if "cam_to_world" in obj:
      return as_matrix(obj["cam_to_world"], where)
    if "transform_matrix" in obj:
      return as_matrix(obj["transform_matrix"], where) @ OPENGL_TO_OPENCV
    raise UsageError(f"{where}: a JSON object with keys {sorted(obj)[:8]}; expected {POSE_FORMS}")
  return as_matrix(obj, where)


def read_pose(text: str, start_image: str | None = None) -> np.ndarray:
  """The start camera-to-world [4, 4] (OpenCV axes) from 16 comma-separated numbers, a text file with the
  matrix, or a JSON file in one of the shapes of POSE_FORMS."""
  where = f"--start-pose {text}"
  if os.path.isfile(text):
    try:
      if text.endswith(".json"):
        with open(text) as f:
          return pose_from_json(json.load(f), where, start_image)
      m = np.loadtxt(text, dtype=np.float64)
    except UsageError:
      raise
    except (ValueError, OSError) as e:  # json.JSONDecodeError is a ValueError
      raise UsageError(f"{where}: cannot read it ({' '.join(str(e).split())[:200]}); expected "
                       f"{POSE_FORMS}") from None
    return as_matrix(m, where)
  if text.endswith(".json") or os.sep in text:
    raise UsageError(f"{where}: no such file")
  return parse_numbers(text, "--start-pose", 16).reshape(4, 4)


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", required=True, help="model checkpoint directory (WORKDIR/model of a run)")
  p.add_argument("--vlm", default=None,
                 help="Qwen3-VL for the KV (models with fusion need it): a local Hugging Face folder, or one "
                      "converted by python -m convert.qwen3vl")
  p.add_argument("--vlm-backend", default=None, choices=("flax", "torch"),
                 help="flax: the Flax VLM inside the jitted forward, no torch; torch: transformers (default: "
                      "flax for a converted --vlm, torch for a Hugging Face folder)")
  p.add_argument("--images", nargs="+", required=True, help="start image, then 0-5 context images")
  p.add_argument("--instruction", required=True)
  p.add_argument("--point", default=None, help="x,y: a start-image pixel that disambiguates the target")
  p.add_argument("--start-depth", default=None, help="start-image depth: 16-bit PNG or float .npy in metres")
  p.add_argument("--depth-scale", type=float, default=1000.0, help="PNG depth units per metre (1000: mm)")
  p.add_argument("--intrinsics", default=None, help="fx,fy,cx,cy of the images, in pixels")
  p.add_argument("--start-pose", default=None, help="start camera-to-world: 16 numbers row-major, or a file")
  p.add_argument("--refine", action="store_true",
                 help="move the predicted camera clear of the predicted surfaces, in observed free space, with "
                      "the target in sight (ipjax.refine; needs --start-depth)")
  p.add_argument("--body-radius", type=float, default=0.15, help="metres --refine keeps from surfaces")
  p.add_argument("--plot", default=None, help="PNG of the inputs and a top-down view of the cameras")
  p.add_argument("--out", default=None, help="write the result JSON here")
  p.add_argument("--image-width", type=int, default=None, help="override the checkpoint's image width")
  p.add_argument("--vlm-max-tokens", type=int, default=None, help="override the VLM token budget per frame")
  p.add_argument("--vlm-min-tokens", type=int, default=None, help="override the VLM token floor per frame")
  p.add_argument("--vlm-device", default="cpu",
                 help="torch device of the VLM: cpu, cuda, cuda:N (torch backend)")
  p.add_argument("--vlm-dtype", default="fp32", choices=("fp32", "bf16"))
  p.add_argument("--threads", type=int, default=0,
                 help="torch CPU threads for the VLM (0: torch's default; torch backend)")
  compile_cache.add_arguments(p)
  return p


def gather_request(a: argparse.Namespace):
  """Reads and checks every input file before any model is loaded (fast failure)."""
  from ipjax.inference import Request, check_request
  if len(a.images) > MAX_IMAGES:
    raise UsageError(f"--images: {len(a.images)} images; at most {MAX_IMAGES} (the start image and up to "
                     f"{MAX_CONTEXT} context images)")
  images = [read_image(p) for p in a.images]
  for path, im in zip(a.images[1:], images[1:]):
    if im.shape != images[0].shape:
      raise UsageError(f"--images: {path} is {im.shape[1]}x{im.shape[0]} but {a.images[0]} is "
                       f"{images[0].shape[1]}x{images[0].shape[0]}; all images must have one size")
  if not a.instruction.strip():
    raise UsageError("--instruction is empty")
  point = tuple(float(v) for v in parse_numbers(a.point, "--point", 2)) if a.point else None
  depth = read_depth(a.start_depth, a.depth_scale) if a.start_depth else None
  k = None
  if a.intrinsics:
    fx, fy, cx, cy = parse_numbers(a.intrinsics, "--intrinsics", 4)
    k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
  pose = read_pose(a.start_pose, a.images[0]) if a.start_pose else None
  req = Request(images=images, instruction=a.instruction, point=point, start_depth=depth, intrinsics=k,
                start_pose=pose)
  check_request(req)
  return req


def check_checkpoint(path: str) -> None:
  from ipjax.weights.iperceive import CONFIG_FILE
  if not os.path.isdir(path):
    raise UsageError(f"--checkpoint {path}: no such directory")
  if not os.path.isfile(os.path.join(path, CONFIG_FILE)):
    raise UsageError(f"--checkpoint {path}: not a model checkpoint (no {CONFIG_FILE})")


def check_vlm_backend(a: argparse.Namespace, resolve) -> str | None:
  """The VLM backend of the command line ("flax", "torch", None without --vlm); resolve is
  `ipjax.inference.vlm_backend` (the folder's kind decides the default). Shared by ipjax.evaluate and
  ipjax.closed_loop."""
  if a.vlm_backend and not a.vlm:
    raise UsageError(f"--vlm-backend {a.vlm_backend} needs --vlm")
  backend = resolve(a.vlm, a.vlm_backend) if a.vlm else None
  if backend == "flax" and getattr(a, "vlm_device", "cpu") != "cpu":
    raise UsageError(f"--vlm-device {a.vlm_device} is the torch backend's; the Flax VLM runs inside the "
                     "jitted forward, on JAX's device")
  return backend


def settings_for(a: argparse.Namespace):
  import dataclasses

  from ipjax.inference import read_settings
  s = read_settings(a.checkpoint)
  over = {k: v for k, v in (("image_width", a.image_width), ("vlm_max_tokens", a.vlm_max_tokens),
                            ("vlm_min_tokens", a.vlm_min_tokens)) if v is not None}
  return dataclasses.replace(s, **over, source=s.source + (" + flags" if over else "")) if over else s


def plot_prediction(path: str, req, pred, image_names) -> None:
  """Inputs (point marked) and a top-down view of the cameras in the start frame's x-z plane."""
  from ipjax import plots
  plt = plots.pyplot()
  n = len(req.images)
  # Constrained layout keeps room for the map's axis label and tick labels, which otherwise slid under
  # the context photo beside it; the map gets a wider column for its labels.
  fig, axes = plt.subplots(1, n + 1, figsize=(3.2 * n + 4.0, 3.4), layout="constrained",
                           gridspec_kw={"width_ratios": [1.0] * n + [1.25]})
  for i, (ax, im) in enumerate(zip(axes[:n], req.images)):
    ax.imshow(im)
    ax.set_title(("start: " if i == 0 else f"context {i}: ") + os.path.basename(image_names[i]), fontsize=8)
    ax.axis("off")
  if req.point is not None:
    axes[0].plot(req.point[0], req.point[1], "x", color="red", ms=10, mew=2)
  fov_start = math.radians(pred.start_fov_deg[0])
  if req.intrinsics is not None:
    fov_start = 2 * math.atan(req.images[0].shape[1] / 2 / float(req.intrinsics[0, 0]))
  cams = [(np.eye(4), fov_start, "tab:blue", "start")]
  for i, c in enumerate(pred.context_cam_to_world[1:]):
    cams.append((c, fov_start, "tab:gray", "context (predicted)" if i == 0 else None))
  cams.append((pred.cam_to_world, math.radians(pred.fov_deg[0]), "tab:red", "target (predicted)"))
  for j, h in enumerate(pred.hypotheses[1:]):  # K > 1: the lower-ranked hypotheses
    cams.append((h["cam_to_world"], math.radians(h["fov_deg"][0]), "tab:orange",
                 "other hypotheses" if j == 0 else None))
  units = "m" if pred.units == "metres" else "model units"
  plots.topdown(axes[n], cams, (0, 2), (f"x ({units})", f"z forward ({units})"))
  axes[n].set_title("top-down, start camera frame", fontsize=8)
  axes[n].tick_params(labelsize=7)
  fig.suptitle(req.instruction, fontsize=9)
  plots.save(fig, path)


def compact_json(obj) -> str:
  """Indented JSON with every innermost list of numbers on one line (matrix rows stay readable)."""
  text = json.dumps(obj, indent=2)
  return re.sub(r"\[\s+([-+\d.eE,\snul]+?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text)


def say(line: str) -> None:
  """Progress and warnings go to stderr, so stdout holds only the JSON."""
  print(f"{PROG}: {line}", file=sys.stderr, flush=True)


class Phase:
  """`with Phase("loading the model"):` says what starts and, at the end, how long it took."""

  def __init__(self, what: str):
    self.what = what

  def __enter__(self):
    say(f"{self.what} ...")
    self.t0 = time.perf_counter()
    return self

  def __exit__(self, exc_type, *_):
    if exc_type is None:
      say(f"{self.what}: {time.perf_counter() - self.t0:.1f} s")


def main(argv=None) -> int:
  a = build_parser().parse_args(argv)
  compile_cache.enable(a.compile_cache, a.no_compile_cache)
  t_start = time.perf_counter()
  from ipjax.inference import CheckpointError, InputError, Predictor, load_model, load_vlm, vlm_backend
  try:
    req = gather_request(a)
    check_checkpoint(a.checkpoint)
    if a.refine and a.start_depth is None:
      raise UsageError("--refine needs --start-depth (the refinement keeps distances in metres)")
    backend = check_vlm_backend(a, vlm_backend)
    if a.threads and backend != "flax":
      import torch
      torch.set_num_threads(a.threads)
    settings = settings_for(a)
    if settings.source == "defaults":
      from ipjax.inference import DEFAULTS_NOTE
      print(DEFAULTS_NOTE, file=sys.stderr)
    with Phase(f"loading the model from {a.checkpoint}"):
      model, cfg = load_model(a.checkpoint)
    if cfg.fusion_layers and not a.vlm:
      raise UsageError(f"--vlm is required: the model fuses VLM keys and values at layers "
                       f"{list(cfg.fusion_layers)}")
    vlm = None
    if a.vlm:
      where = "the Flax VLM" if backend == "flax" else f"the VLM (torch) on {a.vlm_device}"
      with Phase(f"loading {where} from {a.vlm} ({a.vlm_dtype})"):
        vlm = load_vlm(a.vlm, cfg, settings, a.vlm_device, a.vlm_dtype, backend=backend)
    predictor = Predictor(model, cfg, settings, vlm, log=say)
    refine = None
    if a.refine:
      from ipjax.refine import RefineConfig
      refine = RefineConfig(radius=a.body_radius)
    [pred] = predictor.predict([req], refine=refine)
  except (UsageError, CheckpointError, InputError) as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  for w in pred.warnings:
    say(f"warning: {w}")
  if pred.units != "metres":
    say("note: without --start-depth the translations are in the model's normalised units, not metres")
  say(f"done in {time.perf_counter() - t_start:.1f} s")
  result = {"instruction": a.instruction, "images": list(a.images),
            "point": list(req.point) if req.point else None,
            "checkpoint": a.checkpoint, "settings": {**settings.to_json(), "source": settings.source},
            "vlm_backend": backend,
            **pred.to_json()}
  text = compact_json(result)
  print(text)
  try:
    if a.out:
      os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
      with open(a.out, "w") as f:
        f.write(text + "\n")
    if a.plot:
      plot_prediction(a.plot, req, pred, a.images)
  except OSError as e:
    print(f"{PROG}: error: cannot write the output: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
