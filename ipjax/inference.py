"""Running a trained I-Perceive model: loading a checkpoint, preprocessing, VLM KV, one forward pass.

Over 500 lines on purpose: one `Predictor` (checkpoint, settings, the VLM of either backend, request
checks, batching and the jitted forward) that predict, evaluate and closed_loop share, so every caller
prepares inputs exactly as training did.

    model, cfg = load_model("runs/tiny/model")
    predictor = Predictor.from_checkpoint("runs/tiny/model", vlm_path="data/tiny_vlm")
    [pred] = predictor.predict([Request(images=[start, ctx], instruction="look at the red chair")])
    pred.cam_to_world          # [4, 4] target camera-to-world in the start camera's frame

A checkpoint directory is what `ipjax.weights.iperceive.save_checkpoint` writes (the trainer writes one to
WORKDIR/model): an Orbax parameter checkpoint plus `model_config.json`. How images are prepared must
match training, so the preprocessing settings (`InferenceSettings`: the geometric image width, the
VLM's token budget per frame, the observed frames per sample in training) are read from, in order:
`inference.json` in the checkpoint directory
(`write_settings`), the trainer's resolved `config.json` in its parent (WORKDIR/config.json), else
the paper's defaults (518 px, 64-256 VLM tokens); command-line flags override them.

Every request goes through the loader's own per-sample transform (`ipjax.data.pipeline.prepare`)
and the trainer's batch adapter (`ipjax.model.inputs.model_inputs`), so inference sees exactly what
training saw: the resize rule (width -> image_width, height rounded to the patch size and
centre-cropped to max_height), the instruction as `Sample.instruction_json()` (the 2D point in 0-1000
coordinates), the VLM prompt and KV layout of the offline precompute (`ipjax.vlm.hf_kv`). With a Flax
VLM (`load_vlm(..., backend="flax")`, `ipjax.vlm.flax_kv`) that KV is computed inside the jitted forward,
one program with the geometric model, from numpy host inputs, and torch is never imported. A request
becomes a `Sample` whose target slot holds a copy of the start image as a placeholder: the target is
supervision only and never reaches the model.

Outputs: the model predicts the target camera as a world-to-camera pose encoding with the start
camera as the world, in normalised units (training divides translations by the scene scale). A
`Prediction` holds the camera-to-world pose in the start camera's frame; translations are metres
when the request gives a start-frame depth map (metres per model unit = the median ratio of the
given depth to the model's predicted start-frame depth) and the model's units otherwise; with a
start pose the prediction is also expressed in that pose's world frame. Evaluation
(`predict_samples`) un-normalises with the batch's `scale` instead (computed by the loader from the
observed frames' depth, the training normalisation).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ipjax import compile_cache, geometry, grids
from ipjax.data import pipeline
from ipjax.data.kv_store import SampleKV
from ipjax.data.schema import MAX_CONTEXT, Sample, SampleError
from ipjax.model.config import IPerceiveConfig
from ipjax.model.inputs import KV_KEYS
from ipjax.refine import RefineConfig
from ipjax.model.iperceive import AIM_VISIBILITY, IPerceive, grounded_points

MAX_OBSERVED = 1 + MAX_CONTEXT
SETTINGS_FILE = "inference.json"
TEXT_BUCKET = 128  # instruction KV is padded to a multiple of this, so few shapes compile
# VLM image tokens per frame are padded to a multiple of the token budget over this (`image_token_bucket`).
IMAGE_TOKEN_BUCKETS = 4
DEFAULT_FOV_DEG = 60.0  # horizontal FoV assumed for the placeholder intrinsics when none are given
MIN_IMAGE_SIDE = 32  # px: one VLM token covers 32 x 32 px, so a smaller side holds less than one token
UPSCALE_WARN = 1.25  # images upscaled more than this (to the model's width) get a warning
# A field of view outside this range (degrees) is degenerate: an untrained or collapsed camera head.
SANE_FOV_DEG = (1.0, 179.0)
# Batch keys the model reads (the rest of a loader batch is supervision or host-only).
MODEL_KEYS = ("images", "frame_mask", "crop_box") + KV_KEYS


class CheckpointError(ValueError):
  """A checkpoint directory that cannot be used; the message says which and why."""


class InputError(ValueError):
  """A bad request: the message names the field (images, instruction, point, start_depth, ...)."""

  def __init__(self, field: str, message: str):
    super().__init__(f"{field}: {message}")
    self.field = field


# ================================================================================ checkpoints

def read_config(checkpoint_dir: str) -> IPerceiveConfig:
  """The model config stored beside the parameters (`ipjax.weights.iperceive.read_checkpoint_config`)."""
  from ipjax.weights.iperceive import read_checkpoint_config
  if not os.path.isdir(checkpoint_dir):
    raise CheckpointError(f"{checkpoint_dir}: no such checkpoint directory")
  try:
    return read_checkpoint_config(checkpoint_dir)
  except FileNotFoundError as e:
    raise CheckpointError(str(e)) from None
  except (ValueError, TypeError, json.JSONDecodeError) as e:
    raise CheckpointError(f"{checkpoint_dir}: unreadable model config ({e})") from None


def load_model(checkpoint_dir: str, dtype=jnp.float32) -> tuple[IPerceive, IPerceiveConfig]:
  """(model, config) from a checkpoint directory; strict: every parameter present with its shape, none extra.

  dtype: the compute dtype (parameters stay float32).
  """
  from ipjax.weights.iperceive import abstract_iperceive, check_params
  from ipjax.weights.mapping import ConversionError
  from ipjax.checkpoint import load_params
  from ipjax.model.init import from_params

  cfg = read_config(checkpoint_dir)
  try:
    params = load_params(checkpoint_dir)
  except Exception as e:  # noqa: BLE001 -- Orbax raises many types for a missing or damaged checkpoint
    raise CheckpointError(f"{checkpoint_dir}: cannot read the parameters ({type(e).__name__}: "
                          f"{str(e).splitlines()[0][:200] if str(e) else ''})") from None
  try:
    check_params(params, nnx.state(abstract_iperceive(cfg), nnx.Param))
  except ConversionError as e:
    detail = " ".join(str(e).split())[:300]
    raise CheckpointError(f"{checkpoint_dir}: {detail}") from None
  model = from_params(lambda rngs: IPerceive(cfg, dtype=dtype, rngs=rngs), params)
  return model, cfg


@dataclasses.dataclass(frozen=True)
class InferenceSettings:
  """How requests are prepared; must match the model's training (module docstring)."""

  image_width: int = 518  # geometric image width (px); height by the loader's resize rule
  max_height: int | None = None  # None: image_width (taller frames are centre-cropped)
  vlm_max_tokens: int = grids.VLM_MAX_TOKENS  # VLM image policy: token budget per frame
  vlm_min_tokens: int = grids.VLM_MIN_TOKENS  # and its floor
  max_frames: int | None = None  # observed frames in training (evaluation's default); None: all
  max_text_tokens: int = grids.MAX_TEXT_TOKENS  # longest instruction in training (longer samples were skipped); paper: 64
  prompt_order: str = "frames_first"  # the VLM prompt of the KV the model was trained on (hf_kv.PROMPT_ORDERS)
  source: str = "defaults"  # where they were read from (informational)

  def to_json(self) -> dict:
    return {k: v for k, v in dataclasses.asdict(self).items() if k != "source"}


def write_settings(checkpoint_dir: str, settings: InferenceSettings) -> None:
  """Store the preprocessing settings with a checkpoint (read first by `read_settings`)."""
  with open(os.path.join(checkpoint_dir, SETTINGS_FILE), "w") as f:
    json.dump(settings.to_json(), f, indent=2)


DEFAULTS_NOTE = ("note: the checkpoint has no inference.json and no run config.json above it; preparing images "
                 "as the paper does (518 px wide, 64-256 VLM tokens per frame)")


def read_settings(checkpoint_dir: str) -> InferenceSettings:
  """The checkpoint's `inference.json`, else the trainer's WORKDIR/config.json above it, else defaults."""
  own = os.path.join(checkpoint_dir, SETTINGS_FILE)
  if os.path.isfile(own):
    with open(own) as f:
      data = json.load(f)
    try:
      return InferenceSettings(**data, source=own)
    except TypeError as e:
      raise CheckpointError(f"{own}: {e}") from None
  trainer = os.path.join(os.path.dirname(os.path.abspath(checkpoint_dir)), "config.json")
  if os.path.isfile(trainer):
    with open(trainer) as f:
      c = json.load(f)
    data, vlm = c.get("data", {}), c.get("vlm", {})
    d = InferenceSettings()
    return InferenceSettings(image_width=int(data.get("image_width", d.image_width)),
                             max_height=data.get("max_height", d.max_height),
                             vlm_max_tokens=int(vlm.get("max_tokens", d.vlm_max_tokens)),
                             vlm_min_tokens=int(vlm.get("min_tokens", d.vlm_min_tokens)),
                             max_frames=data.get("max_frames", d.max_frames),
                             max_text_tokens=int(data.get("max_text_tokens", d.max_text_tokens)),
                             prompt_order=vlm.get("prompt_order", d.prompt_order), source=trainer)
  return InferenceSettings()


# ================================================================================ requests

@dataclasses.dataclass
class Request:
  """One prediction request.

  images: RGB uint8 [H, W, 3] arrays, the start image first, then 0-5 context images, all one size.
  instruction: the instruction text. point: optional (x, y) in start-image pixels (corner origin).
  start_depth: optional planar depth of the start image in metres [Hd, Wd] (0 = unknown; the aspect
    ratio of the images), which makes the output metric.
  intrinsics: optional K [3, 3] of the images (pixels): the camera that moves, so the target's intrinsics
    in the output are these (the model's field of view is reported beside them).
  start_pose: optional camera-to-world [4, 4] of the start camera, for outputs in that world frame.
  """

  images: Sequence[np.ndarray]
  instruction: str
  point: tuple[float, float] | None = None
  start_depth: np.ndarray | None = None
  intrinsics: np.ndarray | None = None
  start_pose: np.ndarray | None = None


@dataclasses.dataclass
class Prediction:
  """The predicted target view of one request (module docstring for frames and units)."""

  cam_to_world: np.ndarray  # [4, 4] target in the start camera's frame
  fov_deg: tuple[float, float]  # (horizontal, vertical) predicted field of view
  # [3, 3] of the target view at the input image size: the request's intrinsics when given (the same
  # camera, moved), else from the predicted field of view with the principal point at the image centre.
  intrinsics: np.ndarray
  units: str  # "metres" or "normalised"
  scale: float | None  # metres per model unit (depth alignment), None without a start depth
  context_cam_to_world: np.ndarray  # [S, 4, 4] the model's poses of the observed frames (start first)
  start_fov_deg: tuple[float, float]  # the model's estimate of the start camera's FoV
  world_cam_to_world: np.ndarray | None  # [4, 4] in the start pose's world frame, when given
  input_hw: tuple[int, int]
  model_hw: tuple[int, int]
  timings: dict[str, float]
  intrinsics_source: str = "predicted"  # "given" (the request's) or "predicted" (see `intrinsics`)
  frames_used: int = 1  # observed frames the model saw (start + context)
  warnings: list[str] = dataclasses.field(default_factory=list)  # what makes the output doubtful
  # With refinement (`ipjax.refine`): status, metres moved, degrees turned, the constraints the unrefined
  # camera broke and its pose; `cam_to_world` is then the refined one.
  refinement: dict | None = None
  # K > 1 target hypotheses (`Predictor.ranked_hypotheses`), best first; the first is `cam_to_world` before any
  # refinement. Empty for a single-pose model.
  hypotheses: list[dict] = dataclasses.field(default_factory=list)

  def to_json(self) -> dict:
    """JSON-able dict: the pose as 4x4, quaternion (xyzw, of the camera-to-world rotation), translation
    (the camera centre) and field of view, in the start frame and (when given) the world frame."""
    def pose(c2w):
      c2w = np.asarray(c2w, np.float64)
      return {"cam_to_world": c2w.tolist(), "quaternion_xyzw": geometry.mat_to_quat(c2w[:3, :3]).tolist(),
              "translation": c2w[:3, 3].tolist()}

    out = {"target": {**pose(self.cam_to_world),
                      "fov_deg": {"horizontal": self.fov_deg[0], "vertical": self.fov_deg[1]},
                      "intrinsics": np.asarray(self.intrinsics).tolist(),
                      "intrinsics_source": self.intrinsics_source},
           "frame": "start camera (OpenCV axes: x right, y down, z forward)", "units": self.units,
           "scale_m_per_unit": self.scale,
           "observed": [pose(c) for c in self.context_cam_to_world],
           "start_fov_deg": {"horizontal": self.start_fov_deg[0], "vertical": self.start_fov_deg[1]},
           "input_hw": list(self.input_hw), "model_hw": list(self.model_hw), "frames_used": self.frames_used,
           "warnings": list(self.warnings), "timings_s": self.timings}
    if self.world_cam_to_world is not None:
      out["world"] = pose(self.world_cam_to_world)
    if self.refinement is not None:
      out["refinement"] = self.refinement
    if self.hypotheses:  # ranked by score, in the target's frame and units (and the world frame when given)
      out["hypotheses"] = [
          {"rank": h["rank"], "score": h["score"], "logit": h["logit"], **pose(h["cam_to_world"]),
           "fov_deg": {"horizontal": h["fov_deg"][0], "vertical": h["fov_deg"][1]},
           **({"world": pose(h["world_cam_to_world"])} if "world_cam_to_world" in h else {})}
          for h in self.hypotheses]
    return json_safe(out)


def json_safe(x):
  """Nested lists/dicts with non-finite floats as None (JSON has no inf/NaN; an untrained camera head
  can emit a zero field of view, whose focal length is infinite)."""
  if isinstance(x, dict):
    return {k: json_safe(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [json_safe(v) for v in x]
  if isinstance(x, (float, np.floating)):
    return float(x) if math.isfinite(x) else None
  if isinstance(x, np.integer):
    return int(x)
  return x


def default_intrinsics(height: int, width: int, fov_w_deg: float = DEFAULT_FOV_DEG) -> np.ndarray:
  f = float(geometry.focal_from_fov(math.radians(fov_w_deg), width))
  return geometry.intrinsics_matrix(f, f, width / 2, height / 2)


def check_request(req: Request) -> None:
  """Raises InputError naming the field for anything the model cannot take."""
  images = list(req.images)
  if not images:
    raise InputError("images", "no images (give the start image first)")
  if len(images) > MAX_OBSERVED:
    raise InputError("images", f"{len(images)} images; at most {MAX_OBSERVED} (the start image and up to "
                               f"{MAX_CONTEXT} context images)")
  for i, im in enumerate(images):
    if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim != 3 or im.shape[2] != 3:
      raise InputError(f"images[{i}]", f"must be uint8 [H, W, 3] RGB, got {getattr(im, 'dtype', type(im))} "
                                       f"{list(getattr(im, 'shape', []))}")
    if im.shape[:2] != images[0].shape[:2]:
      raise InputError(f"images[{i}]", f"size {im.shape[1]}x{im.shape[0]} differs from the start image's "
                                       f"{images[0].shape[1]}x{images[0].shape[0]}; all images must have one "
                                       "size")
  h, w = images[0].shape[:2]
  if min(h, w) < MIN_IMAGE_SIDE:
    raise InputError("images", f"{w}x{h} is too small: at least {MIN_IMAGE_SIDE} px a side (one VLM token "
                               f"covers {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} px)")
  if not isinstance(req.instruction, str) or not req.instruction.strip():
    raise InputError("instruction", "empty instruction")
  if req.point is not None:
    p = np.asarray(req.point, np.float64)
    if p.shape != (2,) or not np.all(np.isfinite(p)) or not (0 <= p[0] <= w and 0 <= p[1] <= h):
      shown = ", ".join(f"{float(v):g}" for v in np.ravel(p))  # plain numbers, not numpy reprs
      raise InputError("point", f"({shown}) is not an (x, y) inside the {w}x{h} start image")
  if req.start_depth is not None:
    d = np.asarray(req.start_depth)
    if d.ndim != 2 or not np.issubdtype(d.dtype, np.floating):
      raise InputError("start_depth", f"must be a float [H, W] depth map in metres, got {d.dtype} "
                                      f"{list(d.shape)}")
    if abs(d.shape[1] / d.shape[0] - w / h) > 0.01 * (w / h):
      raise InputError("start_depth", f"{d.shape[1]}x{d.shape[0]} has another aspect ratio than the "
                                      f"{w}x{h} images")
    if np.any(d < 0) or np.any(np.isnan(d)):
      raise InputError("start_depth", "negative or NaN depth (use 0 for unknown)")
    if np.mean((d > 0) & np.isfinite(d)) < 0.01:
      raise InputError("start_depth", "less than 1% of the pixels have a valid depth")
  if req.intrinsics is not None:
    k = np.asarray(req.intrinsics, np.float64)
    if k.shape != (3, 3) or not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
      raise InputError("intrinsics", "must be a finite 3x3 pinhole matrix with positive focal lengths")
  if req.start_pose is not None:
    c = np.asarray(req.start_pose, np.float64)
    if c.shape != (4, 4) or not np.all(np.isfinite(c)):
      raise InputError("start_pose", "must be a finite 4x4 camera-to-world matrix")
    r = c[:3, :3]
    if (np.abs(r @ r.T - np.eye(3)).max() > 1e-4 or np.linalg.det(r) < 0
        or np.abs(c[3] - [0, 0, 0, 1]).max() > 1e-6):
      raise InputError("start_pose", "rotation is not orthonormal with det +1, or the last row is not "
                                     "[0, 0, 0, 1]")


def request_sample(req: Request, index: int = 0) -> Sample:
  """The request as a `Sample` (the target slot is a placeholder copy of the start image; identity poses)."""
  check_request(req)
  images = [np.ascontiguousarray(im) for im in req.images]
  h, w = images[0].shape[:2]
  frames = np.stack(images + [images[0]])
  n = len(frames)
  k = default_intrinsics(h, w) if req.intrinsics is None else np.asarray(req.intrinsics, np.float64)
  instruction = {"text": req.instruction}
  if req.point is not None:
    instruction["point"] = [float(req.point[0]), float(req.point[1])]
  sample = Sample(sample_id=f"request-{index}", scene_id="request", images=frames,
                  cam_to_world=np.tile(np.eye(4), (n, 1, 1)), intrinsics=np.tile(k, (n, 1, 1)),
                  instruction=instruction)
  try:
    return sample.validate()
  except SampleError as e:
    raise InputError(e.field, e.message) from None


# ================================================================================ the predictor

def _bucket(n: int, size: int) -> int:
  return max(size, -(-n // size) * size)


def image_token_bucket(n: int, max_tokens: int) -> int:
  """The VLM image tokens per frame a batch is padded to: n rounded up to a multiple of max_tokens /
  IMAGE_TOKEN_BUCKETS, at most max(n, max_tokens), so every frame size whose token grid falls in one band
  shares one compiled program.

  Why: the geometric height is VGGT's rule (a multiple of the patch set by the aspect ratio alone: 640x480,
  652x489, 1296x968 and 1280x960 all give 518x392), but the VLM's token grid (`grids.VLMImagePolicy`) tracks
  the absolute size below the budget (at 64-256 tokens: 480x360 -> 11 x 15 = 165 tokens, 500x375 -> 12 x 16
  = 192) and the aspect above it (4:3 -> 13 x 18 = 234, 3:2 -> 247, 16:9 -> 252), and the KV was padded to
  the exact count: one program per count. Bucketed, all of those above the budget give 256 (the budget,
  as the training loader pads, `DataConfig.max_image_tokens`) and sub-budget sizes share bands of 64
  (480x360 and 500x375 -> 192). This sizes the KV of the torch backend and of precomputed KV
  (`data_config`) and of the Flax VLM's inputs (`flax_kv.host_inputs`).

  What changes: only the masked padding of the image KV. The tokens, their positions and the geometric
  image are the same, so predictions agree with the exact padding to float32 rounding (the attention's
  sums run over more, masked, entries); a frame whose count is on a bucket (e.g. 518x518 -> 256, or the
  tiny policy's 64x48 -> 4) gives the identical program and results.
  """
  step = max(1, max_tokens // IMAGE_TOKEN_BUCKETS)
  return min(-(-n // step) * step, max(n, max_tokens))


class Predictor:
  """A model ready to predict: the jitted forward (compiled once per input shape; frame sizes share shapes
  through TEXT_BUCKET and `image_token_bucket`, and JAX's persistent cache keeps the programs across
  processes when `ipjax.compile_cache.enable` ran), the preprocessing settings, and optionally the VLM for
  on-the-fly KV.

  log: called with a line before and after each slow phase (VLM KV, compiling, the forward), so a
  command-line caller can say what is happening, with a live line on stderr while compiling when it is a
  terminal (`compile_cache.Compiling`); None (the default) says nothing.
  """

  def __init__(self, model: IPerceive, cfg: IPerceiveConfig,
               settings: InferenceSettings = InferenceSettings(), vlm=None,
               log: Callable[[str], None] | None = None):
    self.cfg, self.settings, self.vlm, self.log = cfg, settings, vlm, log
    from ipjax.vlm.flax_kv import FlaxVLM
    self.flax_vlm = isinstance(vlm, FlaxVLM)  # the VLM runs inside the jitted forward (backend "flax")
    self.patch = cfg.geometry.patch_size
    if settings.image_width % self.patch:
      raise CheckpointError(f"image width {settings.image_width} is not a multiple of the patch size "
                            f"{self.patch}")
    graphdef, self._state = nnx.split(model)
    patch = self.patch
    from ipjax.model.inputs import model_inputs
    # The Flax VLM (`ipjax.vlm.flax_kv`): its KV is computed in this same program from the batch's `vlm_*`
    # host inputs, so its parameters are the program's argument beside the geometric model's.
    vlm_graphdef = None
    if self.flax_vlm:
      vlm_graphdef, vlm_state = nnx.split(vlm.model)
      self._state = (self._state, vlm_state)

    def forward(state, batch, with_geometry: bool = False):
      if vlm_graphdef is not None:
        from ipjax.vlm.flax_kv import program_kv
        state, vlm_state = state
        batch = {**batch, **program_kv(nnx.merge(vlm_graphdef, vlm_state), batch)}
      images, frame_mask, kv = model_inputs(batch, patch)
      out = nnx.merge(graphdef, state)(images, frame_mask, kv)
      res = {"pose_enc": out["pose_enc"]}
      if "target_hypotheses" in out:  # K > 1 target hypotheses (IPerceiveConfig.target_hypotheses)
        res["target_hypotheses"], res["target_scores"] = out["target_hypotheses"], out["target_scores"]
      if "depth" in out:  # only the start frame's depth is used (depth alignment); XLA drops the rest
        res["start_depth"] = out["depth"][:, 0, ..., 0]
      if with_geometry and "world_points" in out:  # what `ipjax.refine` judges a view against
        s = frame_mask.shape[1]
        res["points"], res["points_conf"] = out["world_points"][:, :s], out["world_points_conf"][:, :s]
        if "grounding" in out:
          res["grounded_point"], res["grounded_vis"] = grounded_points(out["grounding"], out["world_points"],
                                                                       frame_mask)
      return res

    self._jit = jax.jit(forward, static_argnums=2)
    self._compiled: dict = {}
    self.last_compile_s = 0.0

  @classmethod
  def from_checkpoint(cls, checkpoint_dir: str, vlm_path: str | None = None,
                      settings: InferenceSettings | None = None, vlm_device: str = "cpu",
                      vlm_dtype: str = "fp32", dtype=jnp.float32,
                      vlm_backend: str | None = None) -> "Predictor":
    """vlm_backend: "flax", "torch" or None (the folder's default, `ipjax.vlm.flax_kv`)."""
    model, cfg = load_model(checkpoint_dir, dtype=dtype)
    settings = settings or read_settings(checkpoint_dir)
    vlm = load_vlm(vlm_path, cfg, settings, vlm_device, vlm_dtype, backend=vlm_backend) if vlm_path else None
    return cls(model, cfg, settings, vlm)

  def _say(self, line: str) -> None:
    if self.log is not None:
      self.log(line)

  @property
  def needs_kv(self) -> bool:
    return bool(self.cfg.fusion_layers)

  # ------------------------------------------------------------------------------ pieces

  def data_config(self, max_frames: int, kvs: Sequence[SampleKV] | None) -> pipeline.DataConfig:
    """The loader settings of evaluation (no augmentation) for a batch of `max_frames` observed slots."""
    kw = {}
    if kvs is not None:
      kw = dict(load_kv=True, kv_layers=tuple(self.cfg.vlm_layers),
                max_image_tokens=image_token_bucket(max(kv.num_image_tokens for kv in kvs),
                                                    self.settings.vlm_max_tokens),
                max_text_tokens=_bucket(max(kv.num_text_tokens for kv in kvs), TEXT_BUCKET))
    return pipeline.DataConfig(sources=(pipeline.Source("<memory>", kv="<memory>"),), batch_size=1,
                               max_frames=max_frames, image_width=self.settings.image_width,
                               patch_size=self.patch, max_height=self.settings.max_height, augment=False,
                               shuffle=False, repeat=False, num_workers=0, extra_frames="subsample", **kw)

  def vlm_kv(self, samples: Sequence[Sample]) -> tuple[list[SampleKV], float]:
    """KV of the samples' observed frames and instructions from the VLM (one forward), and its seconds.

    With the Flax VLM the KV is computed inside the jitted forward instead: this returns its host inputs
    (`flax_kv.VLMInputs`, which `batch` takes in place of KV) and the seconds of preparing them."""
    from ipjax.vlm import prompt as hf_kv  # check_instruction, without importing torch
    if self.vlm is None:
      raise InputError("vlm", "the model fuses VLM keys and values: give a VLM folder (--vlm) or "
                              "precomputed KV")
    for s in samples:
      why = hf_kv.check_instruction(self.vlm.processor, s.instruction_json())
      if why:
        raise InputError("instruction", why)
      # Tokenised alone, the instruction gives the tokens it has in the prompt (special tokens delimit it).
      n = len(self.vlm.processor.tokenizer(s.instruction_json(), add_special_tokens=False)["input_ids"])
      if n > self.settings.max_text_tokens:
        most = self.settings.max_text_tokens
        raise InputError("instruction", f"{n} tokens ({len(s.instruction['text'])} characters); the model "
                                        f"was trained on at most {most} (max_text_tokens): shorten it")
    if self.flax_vlm:
      return self.flax_vlm_inputs(samples)
    from ipjax.vlm import hf_kv
    t0 = time.perf_counter()
    self._say(f"VLM keys and values of {sum(s.num_observed for s in samples)} frames and the instruction ...")
    outs = hf_kv.extract_kv(self.vlm, [(s.observed_images(), s.instruction_json()) for s in samples],
                            self.cfg.vlm_layers, storage_bf16=True, order=self.settings.prompt_order)
    seconds = time.perf_counter() - t0
    self._say(f"VLM keys and values: {seconds:.1f} s")
    return outs, seconds

  def batch(self, samples: Sequence[Sample], kvs: Sequence[SampleKV] | None,
            max_frames: int | None = None) -> dict[str, np.ndarray]:
    """The loader's per-sample transform (`pipeline.prepare`, evaluation mode) stacked into one batch."""
    from ipjax.vlm.flax_kv import VLMInputs
    if isinstance(kvs, VLMInputs):  # the Flax VLM's inputs in place of KV
      return self.flax_batch(samples, kvs, max_frames)
    most = max(s.num_observed for s in samples)
    max_frames = min(max_frames, most) if max_frames else most  # subsample beyond it, never pad to it
    cfg = self.data_config(max_frames, kvs)
    rng = np.random.default_rng(0)  # unused without augmentation (and by context subsampling in evaluation)
    exs = [pipeline.prepare(s, cfg, rng, train=False, kv=None if kvs is None else kvs[i])
           for i, s in enumerate(samples)]
    shapes = {e["images"].shape for e in exs}
    if len(shapes) > 1:
      raise InputError("images", f"the requests' images resize to different shapes {sorted(shapes)}; "
                                 "predict them in separate batches")
    return {k: np.stack([e[k] for e in exs]) for k in exs[0]}

  def forward(self, batch: dict[str, np.ndarray], with_geometry: bool = False
              ) -> tuple[dict[str, np.ndarray], float]:
    """(outputs as numpy, seconds of the forward alone). Compiles ahead of time on a new input shape
    (its seconds in `last_compile_s`; loaded from the persistent cache when it holds the program), so the
    timing excludes compilation. with_geometry: also the observed frames' predicted points and the
    grounded target (`refine_inputs`), a second program."""
    inputs = {k: batch[k] for k in batch if k in MODEL_KEYS or k.startswith("vlm_")}  # vlm_*: the Flax VLM's
    key = (with_geometry,) + tuple((k, v.shape, str(v.dtype)) for k, v in sorted(inputs.items()))
    self.last_compile_s = 0.0
    if key not in self._compiled:
      hw = "x".join(map(str, inputs["images"].shape[-2:-4:-1]))
      what = "the VLM and the geometric model" if self.flax_vlm else "the geometric model"
      with compile_cache.Compiling(f"{what} for {inputs['images'].shape[1]} frames of {hw} px", self.log) as c:
        self._compiled[key] = self._jit.lower(self._state, inputs, with_geometry).compile()
      self.last_compile_s = c.seconds
    t0 = time.perf_counter()
    out = jax.block_until_ready(self._compiled[key](self._state, inputs))
    seconds = time.perf_counter() - t0
    self._say(f"{'VLM + geometric' if self.flax_vlm else 'geometric'} forward: {seconds:.2f} s")
    return {k: np.asarray(v) for k, v in out.items()}, seconds

  def flax_vlm_inputs(self, samples: Sequence[Sample]):
    """(`flax_kv.VLMInputs` of the samples, seconds): the Flax VLM's host inputs (tokens, image patches, the
    token layout), whose KV the jitted forward computes. Instructions are checked by `vlm_kv`."""
    from ipjax.vlm import flax_kv
    t0 = time.perf_counter()
    tok = self.vlm.processor.tokenizer
    counts = [len(tok(s.instruction_json(), add_special_tokens=False)["input_ids"]) for s in samples]
    bucket = image_token_bucket(max(self.vlm.policy.tokens(*s.frame_size) for s in samples),
                                self.settings.vlm_max_tokens)
    inputs = flax_kv.host_inputs(self.vlm, samples, self.settings.prompt_order, counts, TEXT_BUCKET, bucket)
    seconds = time.perf_counter() - t0
    self._say(f"VLM inputs of {sum(s.num_observed for s in samples)} frames and the instruction (its keys "
              f"and values are computed in the forward): {seconds:.2f} s")
    return inputs, seconds

  def flax_batch(self, samples: Sequence[Sample], inputs,
                 max_frames: int | None = None) -> dict[str, np.ndarray]:
    """`batch` without KV plus the Flax VLM's inputs (`flax_kv.VLMInputs`) and which observed frames'
    KV fill the batch's frame slots (the loader's subsampling beyond them)."""
    from ipjax.vlm import flax_kv
    out = self.batch(samples, None, max_frames)
    out.update(inputs.arrays)
    out.update(flax_kv.frame_keep([s.num_observed for s in samples], out["frame_mask"].shape[1]))
    return out

  def _kv_for(self, samples: Sequence[Sample], kvs) -> tuple[list[SampleKV] | None, float]:
    if kvs == "vlm" or (kvs is None and self.needs_kv):
      return self.vlm_kv(samples)
    return (list(kvs) if kvs is not None else None), 0.0

  def _decode(self, pose_enc: np.ndarray, hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pose encodings [..., 9] at model size hw -> (camera-to-world [..., 4, 4] in normalised units,
    (fov_w, fov_h) [..., 2] in radians)."""
    with np.errstate(divide="ignore"):  # intrinsics of a zero FoV are not used here
      w2c, _ = geometry.pose_encoding_to_extri_intri(np.asarray(pose_enc, np.float64), hw)
    return geometry.extrinsics_to_cam_to_world(w2c), np.stack([pose_enc[..., 8], pose_enc[..., 7]], -1)

  # ------------------------------------------------------------------------------ evaluation API

  def predict_samples(self, samples: Sequence[Sample], kvs: Sequence[SampleKV] | str | None = None,
                      max_frames: int | None = None, refine: RefineConfig | None = None) -> list[dict]:
    """Predictions for dataset samples (with poses and depth), metric through the batch's `scale`.

    kvs: precomputed KV per sample, "vlm" (computed now), or None (the VLM when the model needs KV).
    refine: move each predicted camera against the model's own geometry (`ipjax.refine`), judged with
    the sample's target intrinsics (the robot's camera).
    Returns per sample: `cam_to_world` [4, 4] in the sample's world frame (metres), `relative` [4, 4]
    in the start frame (metres), `fov_deg` (h, w) of the predicted view, `scale`, and `timings`; with
    refine also `refine` (status, metres moved, degrees turned, the constraints broken before); with K > 1
    target hypotheses also `hypotheses` (`ranked_hypotheses`, unrefined: `relative` in the start frame and
    `cam_to_world` in the world frame, metres).
    """
    kv_list, vlm_s = self._kv_for(samples, kvs)
    batch = self.batch(samples, kv_list, max_frames)
    out, geo_s = self.forward(batch, with_geometry=refine is not None)
    hw = batch["images"].shape[2:4]
    c2w, fov = self._decode(out["pose_enc"][:, -1], hw)
    res = []
    for i, s in enumerate(samples):
      rel = c2w[i].copy()
      scale = float(batch["scale"][i])
      rel[:3, 3] *= scale
      extra, t0 = {}, time.perf_counter()
      if "target_hypotheses" in out:  # ranked, unrefined; "relative": start frame, "cam_to_world": the world's
        extra["hypotheses"] = [
            {k: v for k, v in h.items() if k != "world_cam_to_world"}
            | {"relative": h["cam_to_world"], "cam_to_world": h["world_cam_to_world"]}
            for h in self.ranked_hypotheses(out, i, hw, scale, s.cam_to_world[0])]
      if refine is not None:
        r = self.refine_view(out, batch, i, rel, s.intrinsics[-1], s.frame_size, scale, refine)
        rel = r.cam_to_world
        extra["refine"] = {"status": r.status, "moved_m": r.moved_m, "turned_deg": r.turned_deg,
                           "before": r.before, "seconds": time.perf_counter() - t0}
      res.append({"relative": rel, "cam_to_world": np.asarray(s.cam_to_world[0], np.float64) @ rel,
                  "fov_deg": tuple(np.degrees(fov[i]).tolist()), "scale": scale,
                  "timings": {"vlm": vlm_s / len(samples), "geometric": geo_s / len(samples),
                              "compile": self.last_compile_s}, **extra})
    return res

  def refine_view(self, out: dict[str, np.ndarray], batch: dict[str, np.ndarray], i: int, target: np.ndarray,
                  k: np.ndarray, hw: tuple[int, int], scale: float, cfg: RefineConfig):
    """`ipjax.refine.refine` of one predicted target camera [4, 4] (start frame, metres; intrinsics k at
    image size hw) against the observed frames' predicted points and cameras, scaled by `scale` (metres
    per model unit). The target's location: the grounded point of the start frame where it sees the
    target, else of the frame that sees it best (as `target_aim`); none (no sight-line or view
    constraint) without grounding heads, or when no frame's visibility passes AIM_VISIBILITY: a target
    the model did not see has no location to keep in view."""
    from ipjax import refine
    if "points" not in out:
      raise InputError("refine", "the model has no point head, so there is no predicted geometry to refine "
                                 "against")
    n = int(batch["frame_mask"][i].sum())
    model_hw = tuple(out["points"].shape[2:4])
    cams, fov = self._decode(out["pose_enc"][i, :n], model_hw)
    cams[:, :3, 3] *= scale
    with np.errstate(divide="ignore"):
      ks = np.stack([geometry.intrinsics_matrix(geometry.focal_from_fov(fw, model_hw[1]),
                                                geometry.focal_from_fov(fh, model_hw[0]),
                                                model_hw[1] / 2, model_hw[0] / 2) for fw, fh in fov])
    geo = refine.Geometry(np.asarray(out["points"][i, :n], np.float64) * scale, out["points_conf"][i, :n],
                          cams, ks)
    point = None
    if "grounded_point" in out:
      vis = out["grounded_vis"][i, :n]
      src = 0 if vis[0] > AIM_VISIBILITY else int(np.argmax(vis))
      if vis[src] > AIM_VISIBILITY:
        point = np.asarray(out["grounded_point"][i, src], np.float64) * scale
    return refine.refine(target, k, hw, geo, point, np.zeros(3), cfg)

  # ------------------------------------------------------------------------------ user API

  def predict(self, requests: Sequence[Request], kvs: Sequence[SampleKV] | None = None,
              refine: RefineConfig | None = None) -> list[Prediction]:
    """Predictions for a batch of requests (images of one size after resizing; see `Request`).

    refine: move each predicted camera against the model's own geometry (`ipjax.refine`); it needs metric
    output (the request's start depth), and is skipped with a warning without it."""
    t0 = time.perf_counter()
    samples = [request_sample(r, i) for i, r in enumerate(requests)]
    if any(r.start_depth is not None for r in requests) and self.cfg.geometry.depth_head is False:
      raise InputError("start_depth", "the model has no depth head, so its output cannot be made metric")
    prep_s = time.perf_counter() - t0
    kv_list, vlm_s = self._kv_for(samples, kvs)
    t0 = time.perf_counter()
    batch = self.batch(samples, kv_list)
    prep_s += time.perf_counter() - t0
    out, geo_s = self.forward(batch, with_geometry=refine is not None)
    t0 = time.perf_counter()
    hw = tuple(batch["images"].shape[2:4])
    c2w, fov = self._decode(out["pose_enc"], hw)  # [B, S+1, 4, 4], [B, S+1, 2]
    preds = []
    for i, (req, s) in enumerate(zip(requests, samples)):
      n_obs = s.num_observed
      scale = None
      if req.start_depth is not None:
        scale = depth_alignment_scale(req.start_depth, out["start_depth"][i], s.frame_size, hw, self.settings)
      target = c2w[i, -1].copy()
      observed = c2w[i, :n_obs].copy()
      if scale is not None:
        target[:3, 3] *= scale
        observed[:, :3, 3] *= scale
      in_h, in_w = s.frame_size
      y0, x0, y1, x1 = grids.source_window(in_h, in_w, hw)
      fov_w, fov_h = (float(v) for v in fov[i, -1])
      if req.intrinsics is not None:  # the camera that moves: its own intrinsics, not an estimate
        k = np.asarray(req.intrinsics, np.float64)
      else:
        with np.errstate(divide="ignore"):  # a zero FoV (untrained head) has an infinite focal length
          k = geometry.intrinsics_matrix(geometry.focal_from_fov(fov_w, x1 - x0),
                                         geometry.focal_from_fov(fov_h, y1 - y0), in_w / 2, in_h / 2)
      warnings = self._warnings(n_obs, (in_h, in_w), (math.degrees(fov_w), math.degrees(fov_h)),
                                given_k=req.intrinsics is not None)
      refinement = None
      if refine is not None and scale is None:
        warnings.append("--refine needs metric output (a start depth): the prediction is not refined")
      elif refine is not None:
        r = self.refine_view(out, batch, i, target, k, (in_h, in_w), scale, refine)
        refinement = {"status": r.status, "moved_m": r.moved_m, "turned_deg": r.turned_deg,
                      "before": r.before, "unrefined_cam_to_world": target.tolist()}
        target = r.cam_to_world
      world = None
      if req.start_pose is not None:
        world = np.asarray(req.start_pose, np.float64) @ target
      preds.append(Prediction(
          cam_to_world=target, fov_deg=(math.degrees(fov_w), math.degrees(fov_h)), intrinsics=np.asarray(k),
          units="metres" if scale is not None else "normalised", scale=scale, context_cam_to_world=observed,
          start_fov_deg=tuple(float(math.degrees(v)) for v in fov[i, 0]), world_cam_to_world=world,
          input_hw=(in_h, in_w), model_hw=hw,
          timings={"vlm": vlm_s / len(requests), "geometric": geo_s / len(requests),
                   "preprocess": prep_s / len(requests), "compile": self.last_compile_s},
          intrinsics_source="given" if req.intrinsics is not None else "predicted", frames_used=n_obs,
          warnings=warnings, refinement=refinement))
      preds[-1].hypotheses = self.ranked_hypotheses(out, i, hw, scale, req.start_pose)
    post_s = time.perf_counter() - t0
    for p in preds:
      p.timings["postprocess"] = post_s / len(requests)
    return preds

  def ranked_hypotheses(self, out: dict[str, np.ndarray], i: int, hw: tuple[int, int], scale: float | None,
                        start_pose: np.ndarray | None = None) -> list[dict]:
    """Sample i's K target hypotheses (IPerceiveConfig.target_hypotheses > 1), best score first; the first is
    the model's prediction (before any refinement). Per hypothesis: `rank` (1 = best), `index` (its slot in
    the model), `score` (softmax probability over the K), `logit`, `cam_to_world` [4, 4] in the start camera's
    frame (translations times `scale`, metres per model unit, when given), `fov_deg` (horizontal, vertical),
    and with a `start_pose` (camera-to-world [4, 4]) `world_cam_to_world`. [] for a single-pose model."""
    if "target_hypotheses" not in out:
      return []
    logits = np.asarray(out["target_scores"][i], np.float64)  # [K]
    probs = np.exp(logits - logits.max())
    probs /= probs.sum()
    c2w, fov = self._decode(out["target_hypotheses"][i], hw)  # [K, 4, 4], [K, 2] radians
    ranked = []
    for rank, k in enumerate(np.argsort(-logits, kind="stable")):  # ties: the lower slot, as the model's argmax
      pose = c2w[k].copy()
      if scale is not None:
        pose[:3, 3] *= scale
      h = {"rank": rank + 1, "index": int(k), "score": float(probs[k]), "logit": float(logits[k]),
           "cam_to_world": pose, "fov_deg": tuple(float(v) for v in np.degrees(fov[k]))}
      if start_pose is not None:
        h["world_cam_to_world"] = np.asarray(start_pose, np.float64) @ pose
      ranked.append(h)
    return ranked

  def _warnings(self, frames: int, input_hw: tuple[int, int], fov_deg: tuple[float, float],
                given_k: bool) -> list[str]:
    """What makes one prediction doubtful, in words: inputs outside what training saw, a degenerate FoV."""
    out = []
    most = self.settings.max_frames
    if most and frames > most:
      out.append(f"{frames} images given; the model was trained with at most {most} observed frames per "
                 "sample (settings.max_frames); all are used")
    h, w = input_hw
    if self.settings.image_width > UPSCALE_WARN * w:
      out.append(f"the {w}x{h} images are upscaled {self.settings.image_width / w:.1f}x to the model's "
                 f"{self.settings.image_width} px width: detail is interpolated, not seen")
    for name, v in zip(("horizontal", "vertical"), fov_deg):
      if not (math.isfinite(v) and SANE_FOV_DEG[0] <= v <= SANE_FOV_DEG[1]):
        out.append(f"the predicted {name} field of view is {v:.1f} deg, degenerate (an untrained or "
                   "collapsed camera head)" + ("" if given_k else ": its focal length in target.intrinsics is "
                                     "meaningless (null when infinite)"))
    return out


def depth_alignment_scale(depth: np.ndarray, pred_depth: np.ndarray, image_hw: tuple[int, int],
                          model_hw: tuple[int, int], settings: InferenceSettings) -> float:
  """Metres per model unit: median of given / predicted start-frame depth over pixels valid in both.

  depth: metres [Hd, Wd] at the images' aspect; it is brought to the model's view with the images'
  crop and a nearest resize (the loader's depth rule). pred_depth: [h, w] the model's start depth.
  """
  d = np.asarray(depth, np.float32)
  hd, wd = d.shape
  y0, x0, y1, x1 = grids.source_window(hd, wd, model_hw)
  view = pipeline._resize(d[y0:y1, x0:x1], model_hw, nearest=True)  # the loader's depth resize
  pred = np.asarray(pred_depth, np.float64)
  valid = (view > 0) & np.isfinite(view) & (pred > 1e-6) & np.isfinite(pred)
  if valid.mean() < 0.01:
    raise InputError("start_depth", "fewer than 1% of the pixels have both a given and a predicted depth")
  return float(np.median(view[valid] / pred[valid]))


def load_vlm(path: str, cfg: IPerceiveConfig, settings: InferenceSettings, device: str = "cpu",
             dtype: str = "fp32", backend: str | None = None):
  """The VLM for on-the-fly KV, checked against the model (layers, KV heads, head size).

  backend: "torch" (transformers, `hf_kv.VLM`), "flax" (`flax_kv.FlaxVLM`, run inside the jitted forward;
  `device` does not apply) or None: the folder's default (`vlm_backend`)."""
  if vlm_backend(path, backend) == "flax":
    return load_flax_vlm(path, cfg, settings, dtype)
  from transformers.utils import logging as hf_logging

  from ipjax.vlm import hf_kv
  hf_logging.disable_progress_bar()
  hf_logging.set_verbosity_error()
  try:
    vlm = hf_kv.load_vlm(path, device=device, dtype=dtype, max_tokens=settings.vlm_max_tokens,
                         min_tokens=settings.vlm_min_tokens)
  except OSError as e:
    raise InputError("vlm", f"{path}: cannot load the model ({e})") from None
  except hf_kv.VLMError as e:
    raise InputError("vlm", str(e)) from None
  shape = (vlm.kv_heads, vlm.head_dim)
  if max(cfg.vlm_layers) >= vlm.num_layers or shape != (cfg.vlm_kv_heads, cfg.vlm_head_dim):
    raise InputError("vlm", f"{path}: {vlm.num_layers} layers with {vlm.kv_heads} KV heads of "
                            f"{vlm.head_dim}, but the model reads layers {list(cfg.vlm_layers)} with "
                            f"{cfg.vlm_kv_heads} heads of {cfg.vlm_head_dim}")
  return vlm


def vlm_backend(path: str, requested: str | None = None) -> str:
  """"flax" or "torch" for the VLM folder `path`: `requested` if it fits the folder, else the folder's default
  (a converted VLM: flax; a Hugging Face folder: torch; `ipjax.vlm.flax_kv.resolve_backend`)."""
  from ipjax.vlm import flax_kv
  try:
    return flax_kv.resolve_backend(path, requested)
  except flax_kv.VLMError as e:
    raise InputError("vlm", str(e)) from None


def load_flax_vlm(path: str, cfg: IPerceiveConfig, settings: InferenceSettings, dtype: str = "fp32"):
  """The Flax Qwen3-VL of a converted or Hugging Face folder (`flax_kv.load`, no torch), checked against the
  model as `load_vlm` checks the torch one."""
  from ipjax.vlm import flax_kv
  try:
    text = flax_kv.read_config(path).text
    if max(cfg.vlm_layers) >= text.num_hidden_layers or \
        (text.num_key_value_heads, text.head_dim) != (cfg.vlm_kv_heads, cfg.vlm_head_dim):
      raise InputError("vlm", f"{path}: {text.num_hidden_layers} layers with {text.num_key_value_heads} KV "
                              f"heads of {text.head_dim}, but the model reads layers {list(cfg.vlm_layers)} "
                              f"with {cfg.vlm_kv_heads} heads of {cfg.vlm_head_dim}")
    return flax_kv.load(path, cfg.vlm_layers, settings.vlm_max_tokens, settings.vlm_min_tokens, dtype)
  except flax_kv.VLMError as e:
    raise InputError("vlm", str(e)) from None
