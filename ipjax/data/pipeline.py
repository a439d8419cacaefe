"""The Grain input pipeline: the one loader the trainer and the evaluator use.

Over 500 lines on purpose: the one loader, from a record to a device batch (resize, augmentation,
normalisation, every head's target, padding, KV), kept together so the order of the steps is visible.

    loader = make_loader(config, split="train", host_index=jax.process_index(),
                         host_count=jax.process_count(), seed=0)
    batch = next(loader)            # dict of numpy arrays, leading batch axis
    state = loader.get_state()      # JSON-able; save it with the checkpoint
    loader.set_state(state)         # continues exactly where `state` was taken

`config` is a `DataConfig` or any mapping with its fields (an ml_collections ConfigDict works).

What it does, in order:

1. Index stream. Training (`repeat=True`): per source directory, a deterministic global shuffle of
   its split (`grain.MapDataset.shuffle`, reshuffled every epoch), repeated forever, mixed across
   sources with `weights`. Evaluation (`repeat=False`): every sample once, in order, sources one
   after another; the last batch is padded with copies flagged `example_mask = False`.
2. Host slice: host h of n reads stream elements h, h + n, h + 2n, ... (disjoint, covering).
3. Batches of `batch_size` consecutive elements are assembled inside worker processes
   (`num_workers`, Grain `mp_prefetch`; 0 = in this process). Every random draw comes from a
   generator seeded by (seed, host, position in the stream), so the data does not depend on the
   number of workers and resuming from a state gives the same batches.
4. Per sample: decode, resize (rule below), photometric augmentation, poses relative to the start
   camera and scene-scale normalisation, targets for every head, padding to `max_frames`, and the
   VLM KV when `load_kv`.

Resize rule (VGGT's "crop" preprocessing, `ipjax.grids.resize_rule`, one definition for every user):
a stored H x W frame becomes `image_width` wide and `round(H * image_width / W / patch_size) *
patch_size` high (Python rounding), and a height above `max_height` (default: `image_width`) is
centre-cropped to it. 1296x968, 1024x768, 640x480 -> 518x392; 128x96 -> 518x392; portrait 768x1024
-> 518x518 (cropped). Augmentation may first zoom in by a centred crop (`crop_scale`). The crop
actually applied is returned as `crop_box`; intrinsics are scaled and shifted exactly (pixel
coordinates are corner-origin, `ipjax.data.schema`).

Geometry normalisation (VGGT's training code): extrinsics E_i (world-to-camera) become
E_i E_0^-1, so the start camera is the identity; then translations, depth and points are divided
by `scale` = the mean distance from the start camera of the valid depth points of the start and
context frames (never the target's), clamped to [1e-6, 1e6]; 1 when the sample has no depth.
Multiply by `scale` to get metres back.

Batch keys (B = batch_size, S = max_frames observed slots, T = S + 1 with the target at index S,
H x W the resized size; padded observed frames sit after the valid ones and are masked):

  images              uint8 [B, S, H, W, 3]   observed frames (start first); /255 on device for [0, 1]
                                               (float32 in [0, 1] when image_dtype="float32")
  frame_mask          bool [B, S]             valid observed frames
  num_observed        int32 [B]
  target_image        uint8 [B, H, W, 3]      supervision only, never a model input
  extrinsics          float32 [B, T, 3, 4]    normalised world-to-camera (start = identity; padded = identity)
  intrinsics          float32 [B, T, 3, 3]    at H x W
  pose_enc            float32 [B, T, 9]       absT_quaR_FoV of extrinsics/intrinsics at (H, W)
  pose_mask           bool [B, T]             frame_mask plus the target (always valid)
  depth               float32 [B, T, H, W]    normalised planar depth, 0 where unknown
  depth_mask          bool [B, T, H, W]       depth > 0 on valid frames
  world_points        float32 [B, T, H, W, 3] only with world_points=True (else compute on device with
                                               ipjax.geometry.unproject_depth)
  target_mask         bool [B, T, H, W]       pixels of the target object (instance masks)
  target_visible      bool [B, T]             the target has pixels in the frame
  target_point        float32 [B, T, 2]       (x, y) in [0, 1] of the target pixel nearest its mask centroid
  has_target_mask     bool [B]                the sample has instance masks and a target id
  instruction_point   float32 [B, 2]          the instruction's 2D point, (x, y) in [0, 1] of the start view
  has_instruction_point bool [B]
  scale               float32 [B]             metres per normalised unit
  crop_box            float32 [B, S, 4]       (y0, x0, y1, x1) of each observed frame, [0, 1] stored-frame
                                               coordinates
  example_mask        bool [B]                False for evaluation padding
  skipped             int32 [B]               bad samples replaced in this slot (on_error="skip")
  source, index       int32 [B]               which source directory and sample index
  sample_id           str [B]                 host-only (drop before device_put: `device_batch`)
  instruction         str [B]                 host-only: Sample.instruction_json()
 with sample_inputs set (post-training, the VLM in the step): whatever it returns per sample, e.g. the VLM's
 processed inputs (`vlm_*` keys, `ipjax.vlm.inloop.LoaderInputs`: prompt tokens, M-RoPE positions, patch
 rows, token layout)
 with load_kv=True (L fused VLM layers, Ti = max_image_tokens, Tt = max_text_tokens):
  kv_image_k, kv_image_v  bfloat16 [B, L, S, Ti, kv_heads, head_dim]
  kv_image_mask       bool [B, S, Ti]         valid image tokens (row-major h x w grid)
  kv_image_grid       int32 [B, S, 2]         (h, w) of each frame's VLM token grid, 0 for padded frames
  kv_text_k, kv_text_v    bfloat16 [B, L, Tt, kv_heads, head_dim]
  kv_text_mask        bool [B, Tt]

Bad data: a sample that fails to decode or validate raises `SampleError` naming the sample and
field (on_error="raise", the default), or is replaced by the next good sample of the stream and
counted in `skipped` (on_error="skip"), with a warning naming it. A sample with more observed frames
than `max_frames` is an error too, unless extra_frames="subsample" (the start and a subset of the
context frames are kept, with their KV).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from ipjax import geometry
from ipjax.grids import MAX_TEXT_TOKENS, VLM_MAX_TOKENS, resize_rule, source_window
from ipjax.data import records
from ipjax.data.kv_store import BF16, KVError, KVStore, SampleKV
from ipjax.data.schema import MAX_CONTEXT, Sample, SampleError

log = logging.getLogger(__name__)
HOST_KEYS = ("sample_id", "instruction")


@dataclasses.dataclass(frozen=True)
class Source:
  path: str  # a data directory (records.open_split)
  weight: float = 1.0
  kv: str | None = None  # its KV directory (kv_store.KVStore), needed when load_kv


@dataclasses.dataclass(frozen=True)
class DataConfig:
  sources: tuple[Source, ...]
  batch_size: int = 8
  max_frames: int = 1 + MAX_CONTEXT  # observed slots S (start + context)
  image_width: int = 518
  patch_size: int = 14
  max_height: int | None = None  # None: image_width (VGGT crops taller frames to square)
  image_dtype: str = "uint8"
  shuffle: bool = True
  repeat: bool = True  # False: one pass, for evaluation
  num_workers: int = 2
  worker_buffer_size: int = 2
  # Augmentation (train only; set augment=False for evaluation).
  augment: bool = True
  crop_scale: tuple[float, float] = (0.85, 1.0)  # centred zoom crop, side fraction
  p_jitter: float = 0.9
  brightness: float = 0.3
  contrast: float = 0.3
  saturation: float = 0.3
  hue: float = 0.05
  p_same_jitter: float = 0.7  # one jitter for all frames, else per frame
  p_grayscale: float = 0.05
  normalize_scale: bool = True
  world_points: bool = False
  load_kv: bool = False
  kv_layers: tuple[int, ...] | None = None  # expected VLM layers (checked when given)
  max_image_tokens: int = VLM_MAX_TOKENS
  max_text_tokens: int = MAX_TEXT_TOKENS
  on_error: str = "raise"  # or "skip"
  max_skips: int = 16  # per slot, before giving up
  # A sample with more observed frames than max_frames: "error", or "subsample" its context frames
  # (random ones in order when training, evenly spaced otherwise; the KV frames follow, an approximation
  # since the VLM saw all of them).
  extra_frames: str = "error"
  # Extra per-sample inputs computed in the workers from the sample as the model sees it (its kept observed
  # frames at their stored resolution, unaugmented): the VLM in the loop (post-training) passes
  # `ipjax.vlm.inloop.LoaderInputs`, the VLM's processed inputs in place of stored KV. It must be picklable
  # and raise SampleError for a bad sample. The loader does not import the VLM: the caller brings it.
  sample_inputs: Callable[[Sample, "DataConfig"], dict[str, np.ndarray]] | None = None

  def __post_init__(self):
    if not self.sources:
      raise ValueError("data config needs at least one source")
    if self.batch_size < 1 or self.max_frames < 1 or self.max_frames > 1 + MAX_CONTEXT:
      raise ValueError(f"batch_size >= 1 and 1 <= max_frames <= {1 + MAX_CONTEXT} required")
    if self.image_width % self.patch_size:
      raise ValueError(f"image_width {self.image_width} is not a multiple of patch_size {self.patch_size}")
    if self.max_height is not None and self.max_height % self.patch_size:
      raise ValueError(f"max_height {self.max_height} is not a multiple of patch_size {self.patch_size}")
    if self.on_error not in ("raise", "skip"):
      raise ValueError(f"on_error must be 'raise' or 'skip', got {self.on_error!r}")
    if self.extra_frames not in ("error", "subsample"):
      raise ValueError(f"extra_frames must be 'error' or 'subsample', got {self.extra_frames!r}")
    if self.image_dtype not in ("uint8", "float32"):
      raise ValueError(f"image_dtype must be 'uint8' or 'float32', got {self.image_dtype!r}")
    if self.load_kv and any(s.kv is None for s in self.sources):
      raise ValueError("load_kv needs a kv directory for every source")
    if self.load_kv and self.sample_inputs is not None:
      raise ValueError("load_kv (stored KV) and sample_inputs (the VLM's inputs) exclude each other")

  @classmethod
  def from_any(cls, config) -> "DataConfig":
    if isinstance(config, DataConfig):
      return config
    d = dict(config.to_dict() if hasattr(config, "to_dict") else config)
    srcs = []
    for s in d.pop("sources"):
      if isinstance(s, str):
        srcs.append(Source(s))
      elif isinstance(s, Source):
        srcs.append(s)
      else:
        srcs.append(Source(**dict(s)))
    for key in ("crop_scale", "kv_layers"):
      if d.get(key) is not None:
        d[key] = tuple(d[key])
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
      raise ValueError(f"unknown data config fields {sorted(unknown)}")
    return cls(sources=tuple(srcs), **d)


# ---------------------------------------------------------------------------------------------- resizing

def _resize(img: np.ndarray, out_hw: tuple[int, int], nearest: bool) -> np.ndarray:
  h, w = img.shape[:2]
  out_h, out_w = out_hw
  if nearest:
    interp = cv2.INTER_NEAREST
  else:
    interp = cv2.INTER_AREA if out_h * out_w < h * w else cv2.INTER_CUBIC
  if img.dtype == np.int32:  # cv2 does not resize int32 with every method: via float32 (exact below 2^24)
    out = cv2.resize(img.astype(np.float32), (out_w, out_h), interpolation=cv2.INTER_NEAREST)
    return out.astype(np.int32)
  return cv2.resize(img, (out_w, out_h), interpolation=interp)


# ---------------------------------------------------------------------------------------------- augmentation

def _jitter_params(cfg: DataConfig, rng: np.random.Generator) -> dict | None:
  if rng.random() >= cfg.p_jitter:
    return None
  return {"b": 1 + rng.uniform(-cfg.brightness, cfg.brightness),
          "c": 1 + rng.uniform(-cfg.contrast, cfg.contrast),
          "s": 1 + rng.uniform(-cfg.saturation, cfg.saturation), "h": rng.uniform(-cfg.hue, cfg.hue),
          "gray": rng.random() < cfg.p_grayscale, "order": rng.permutation(4)}


_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], np.float32)
_YIQ_INV = np.linalg.inv(_YIQ).astype(np.float32)
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


def _apply_jitter(img: np.ndarray, p: dict | None) -> np.ndarray:
  """Colour jitter of a uint8 [H, W, 3] frame (brightness, contrast, saturation, hue rotation, grayscale)."""
  if p is None:
    return img
  x = img.astype(np.float32) / 255.0
  for op in p["order"]:
    if op == 0:
      x = x * p["b"]
    elif op == 1:
      x = (x - float((x @ _LUMA).mean())) * p["c"] + float((x @ _LUMA).mean())
    elif op == 2:
      g = (x @ _LUMA)[..., None]
      x = g + (x - g) * p["s"]
    else:
      yiq = x @ _YIQ.T
      a = 2 * math.pi * p["h"]
      c, s = math.cos(a), math.sin(a)
      i, q = yiq[..., 1].copy(), yiq[..., 2].copy()
      yiq[..., 1], yiq[..., 2] = c * i - s * q, s * i + c * q
      x = yiq @ _YIQ_INV.T
    x = np.clip(x, 0.0, 1.0)
  if p["gray"]:
    x = np.repeat((x @ _LUMA)[..., None], 3, axis=-1)
  return np.round(x * 255.0).astype(np.uint8)


# ---------------------------------------------------------------------------------------------- one sample

def prepare(sample: Sample, cfg: DataConfig, rng: np.random.Generator, train: bool,
            kv: SampleKV | None = None) -> dict[str, np.ndarray]:
  """One sample -> the per-example arrays of the batch (module docstring), without the batch axis."""
  sid = sample.sample_id
  S, T = cfg.max_frames, cfg.max_frames + 1
  augment = train and cfg.augment
  if sample.num_observed > S:
    if cfg.extra_frames == "error":
      raise SampleError(sid, "images", f"{sample.num_observed} observed frames, but the loader has "
                                       f"max_frames = {S} (extra_frames='subsample' drops context frames)")
    sample, kv = _subsample_frames(sample, kv, S, rng if augment else None)
  n_obs = sample.num_observed
  h, w = sample.frame_size
  out_h, out_w = resize_rule(h, w, cfg.image_width, cfg.patch_size, cfg.max_height)
  zoom = float(rng.uniform(*cfg.crop_scale)) if augment else 1.0
  y0, x0, y1, x1 = source_window(h, w, (out_h, out_w), zoom)
  sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
  crop = np.array([y0 / h, x0 / w, y1 / h, x1 / w], np.float32)

  def view(a, nearest):
    return _resize(a[y0:y1, x0:x1], (out_h, out_w), nearest)

  f = sample.num_frames
  # Jitter at whichever resolution is smaller (it commutes with resampling up to clipping).
  jitter_first = (y1 - y0) * (x1 - x0) < out_h * out_w
  params = [None] * f
  if augment:
    shared = rng.random() < cfg.p_same_jitter
    first = _jitter_params(cfg, rng)
    params[:n_obs] = [first if shared or i == 0 else _jitter_params(cfg, rng) for i in range(n_obs)]
  frames = []
  for i in range(f):
    window = sample.images[i, y0:y1, x0:x1]
    if jitter_first:
      frames.append(_resize(_apply_jitter(window, params[i]), (out_h, out_w), False))
    else:
      frames.append(_apply_jitter(_resize(window, (out_h, out_w), False), params[i]))
  k_win = np.asarray(sample.intrinsics, np.float64).copy()  # intrinsics of the window, in stored pixels
  k_win[:, 0, 2] -= x0
  k_win[:, 1, 2] -= y0
  k = k_win.copy()
  k[:, 0, :] *= np.array([sx, 1.0, sx])
  k[:, 1, :] *= np.array([1.0, sy, sy])
  ext = geometry.relative_extrinsics(geometry.cam_to_world_to_extrinsics(sample.cam_to_world), ref_index=0)
  scale = 1.0
  if cfg.normalize_scale and sample.depth is not None:
    scale = _scene_scale(sample.depth[:n_obs, y0:y1, x0:x1], ext[:n_obs], k_win[:n_obs])
  ext[..., 3] /= scale
  depth = None
  if sample.depth is not None:
    depth = np.stack([view(sample.depth[i], True) for i in range(f)]).astype(np.float32) / np.float32(scale)
  pose_enc = geometry.extri_intri_to_pose_encoding(ext, k, (out_h, out_w))
  if not np.all(np.isfinite(pose_enc)):
    raise SampleError(sid, "cam_to_world", "pose encoding is not finite after normalisation")

  # Fixed slots: observed 0..n_obs-1, padding up to S, the target at S.
  slots = list(range(n_obs)) + [f - 1]
  where = list(range(n_obs)) + [S]
  ex = {}
  images = np.zeros((S, out_h, out_w, 3), np.uint8)
  images[:n_obs] = np.stack(frames[:n_obs])
  ex["images"] = images if cfg.image_dtype == "uint8" else images.astype(np.float32) / 255.0
  ex["frame_mask"] = np.arange(S) < n_obs
  ex["num_observed"] = np.int32(n_obs)
  ex["target_image"] = frames[-1] if cfg.image_dtype == "uint8" else frames[-1].astype(np.float32) / 255.0
  e_all = np.tile(np.eye(4)[:3], (T, 1, 1))
  e_all[where] = ext[slots]
  k_all = np.tile(k[0], (T, 1, 1))
  k_all[where] = k[slots]
  p_all = np.zeros((T, 9))
  p_all[where] = pose_enc[slots]
  ex["extrinsics"], ex["intrinsics"] = e_all.astype(np.float32), k_all.astype(np.float32)
  ex["pose_enc"] = p_all.astype(np.float32)
  ex["pose_mask"] = np.zeros(T, bool)
  ex["pose_mask"][where] = True
  d_all = np.zeros((T, out_h, out_w), np.float32)
  if depth is not None:
    d_all[where] = depth[slots]
  ex["depth"] = d_all
  ex["depth_mask"] = d_all > 0
  if cfg.world_points:
    ex["world_points"] = (geometry.unproject_depth(d_all.astype(np.float64), e_all, k_all)
                          * ex["depth_mask"][..., None]).astype(np.float32)
  m_all = np.zeros((T, out_h, out_w), bool)
  has_mask = sample.instance is not None and sample.target_object_id is not None
  if has_mask:
    m = np.stack([view(sample.instance[i], True) for i in slots]) == sample.target_object_id
    m_all[where] = m
  ex["target_mask"] = m_all
  ex["target_visible"] = m_all.any(axis=(1, 2))
  pts = np.zeros((T, 2), np.float32)
  for t in np.nonzero(ex["target_visible"])[0]:
    ii, jj = np.nonzero(m_all[t])
    n = int(np.argmin((ii - ii.mean()) ** 2 + (jj - jj.mean()) ** 2))
    pts[t] = [(jj[n] + 0.5) / out_w, (ii[n] + 0.5) / out_h]
  ex["target_point"] = pts
  ex["has_target_mask"] = np.bool_(has_mask)
  point = sample.instruction.get("point")
  ip, has_ip = np.zeros(2, np.float32), False
  if point is not None:
    px, py = (point[0] - x0) / (x1 - x0), (point[1] - y0) / (y1 - y0)
    if 0 <= px <= 1 and 0 <= py <= 1:  # a zoom crop may cut it out
      ip[:], has_ip = (px, py), True
  ex["instruction_point"], ex["has_instruction_point"] = ip, np.bool_(has_ip)
  ex["scale"] = np.float32(scale)
  ex["crop_box"] = np.tile(crop, (S, 1))
  ex["sample_id"] = np.str_(sid)
  ex["instruction"] = np.str_(sample.instruction_json())
  if cfg.load_kv:
    ex.update(_pad_kv(sid, kv, n_obs, cfg))
  if cfg.sample_inputs is not None:
    ex.update(cfg.sample_inputs(sample, cfg))
  return ex


def kept_observed(num_observed: int, max_observed: int, rng: np.random.Generator | None) -> np.ndarray:
  """int [<= max_observed]: the observed frames `_subsample_frames` keeps, the start frame and
  max_observed - 1 of the context frames in order (random ones with an rng, evenly spaced without).
  Inference with the Flax VLM picks the same frames' KV out of the VLM's output over all observed frames."""
  n_ctx = num_observed - 1
  keep = max_observed - 1
  if rng is not None:
    ctx = np.sort(rng.choice(n_ctx, size=keep, replace=False)) + 1
  else:
    ctx = np.unique(np.round(np.linspace(1, n_ctx, keep)).astype(int)) if keep else np.zeros(0, int)
  return np.concatenate([[0], ctx]).astype(int)


def _subsample_frames(sample: Sample, kv: SampleKV | None, max_observed: int, rng: np.random.Generator | None
                      ) -> tuple[Sample, SampleKV | None]:
  """Keeps the start frame, max_observed - 1 of the context frames (in order) and the target."""
  obs = kept_observed(sample.num_observed, max_observed, rng)
  frames = np.concatenate([obs, [sample.num_frames - 1]])
  pick = lambda a: None if a is None else a[frames]  # noqa: E731
  sample = dataclasses.replace(sample, images=sample.images[frames], cam_to_world=sample.cam_to_world[frames],
                               intrinsics=sample.intrinsics[frames], depth=pick(sample.depth),
                               semantic=pick(sample.semantic), instance=pick(sample.instance))
  if kv is not None and kv.num_frames > len(obs):
    kv = SampleKV(layers=kv.layers, image_k=kv.image_k[:, obs], image_v=kv.image_v[:, obs],
                  image_grid=kv.image_grid[obs], text_k=kv.text_k, text_v=kv.text_v)
  return sample, kv


def _scene_scale(depth: np.ndarray, ext: np.ndarray, k: np.ndarray, max_points: int = 40000) -> float:
  """Mean distance from the start camera of the valid points of depth maps [N, h, w] (at most
  ~max_points per frame, on a regular pixel grid), clamped to [1e-6, 1e6]; 1 without valid points."""
  h, w = depth.shape[1:]
  step = max(1, int(math.ceil(math.sqrt(h * w / max_points))))
  d = depth[:, step // 2::step, step // 2::step].astype(np.float64)
  # Pixel (i, j) of the subsampled grid is stored pixel (i * step + step // 2, j * step + step // 2).
  ks = k.copy()
  ks[:, :2, :2] /= step
  ks[:, :2, 2] = (k[:, :2, 2] - step // 2 - 0.5) / step + 0.5
  valid = d > 0
  if not valid.any():
    return 1.0
  pts = geometry.unproject_depth(d, ext, ks)
  total = float(np.sqrt(np.sum(pts[valid] ** 2, axis=-1)).sum())
  return float(np.clip(total / (valid.sum() + 1e-3), 1e-6, 1e6))


def _pad_kv(sid: str, kv: SampleKV, n_obs: int, cfg: DataConfig) -> dict[str, np.ndarray]:
  if kv.num_frames != n_obs:
    raise KVError(sid, f"KV holds {kv.num_frames} frames, the sample has {n_obs} observed frames")
  if cfg.kv_layers is not None and tuple(kv.layers) != tuple(cfg.kv_layers):
    raise KVError(sid, f"KV layers {kv.layers}, config kv_layers {tuple(cfg.kv_layers)}")
  if kv.num_image_tokens > cfg.max_image_tokens:
    raise KVError(sid, f"{kv.num_image_tokens} image tokens per frame > max_image_tokens "
                       f"{cfg.max_image_tokens}")
  if kv.num_text_tokens > cfg.max_text_tokens:
    raise KVError(sid, f"{kv.num_text_tokens} instruction tokens > max_text_tokens {cfg.max_text_tokens}")
  n_l, ti, heads, dim = len(kv.layers), kv.num_image_tokens, kv.kv_heads, kv.head_dim
  S, Ti, Tt = cfg.max_frames, cfg.max_image_tokens, cfg.max_text_tokens
  out = {}
  for name in ("k", "v"):
    img = np.zeros((n_l, S, Ti, heads, dim), BF16)
    img[:, :n_obs, :ti] = getattr(kv, f"image_{name}")
    txt = np.zeros((n_l, Tt, heads, dim), BF16)
    txt[:, :kv.num_text_tokens] = getattr(kv, f"text_{name}")
    out[f"kv_image_{name}"], out[f"kv_text_{name}"] = img, txt
  out["kv_image_mask"] = (np.arange(S)[:, None] < n_obs) & (np.arange(Ti)[None, :] < ti)
  grid = np.zeros((S, 2), np.int32)
  grid[:n_obs] = kv.image_grid
  out["kv_image_grid"] = grid
  out["kv_text_mask"] = np.arange(Tt) < kv.num_text_tokens
  return out


# ---------------------------------------------------------------------------------------------- batching

class _BatchMaker:
  """Picklable: element positions -> one batch (runs in the worker processes)."""

  def __init__(self, cfg: DataConfig, split: str, seed: int, host_index: int, train: bool,
               stream_len: int | None):
    self.cfg, self.split, self.seed, self.host, self.train = cfg, split, seed, host_index, train
    self.sources = [records.open_split(s.path, split) for s in cfg.sources]
    self.kv = [KVStore(s.kv) for s in cfg.sources] if cfg.load_kv else None
    self.stream_len = stream_len

  def load(self, k: int, i: int, rng: np.random.Generator) -> dict:
    src = self.sources[k]
    sample = records.decode(src[i], sample_id_hint=src.sample_id(i))
    kv = self.kv[k].get(sample.sample_id) if self.kv is not None else None
    ex = prepare(sample, self.cfg, rng, self.train, kv)
    ex["source"], ex["index"] = np.int32(k), np.int32(i)
    return ex

  def __call__(self, batch_index: int, elements: Sequence) -> dict[str, np.ndarray]:
    out = []
    B = self.cfg.batch_size
    for slot, (k, i, valid) in enumerate(elements):
      position = batch_index * B + slot
      skipped = 0
      while True:
        rng = np.random.default_rng([self.seed, self.host, position, skipped])
        try:
          ex = self.load(int(k), int(i), rng)
          break
        except (SampleError, KVError) as e:
          if self.cfg.on_error == "raise" or skipped >= self.cfg.max_skips:
            raise
          skipped += 1
          log.warning("skipping bad sample (%d in this slot): %s", skipped, e)
          # The replacement: a deterministic other sample of the same source.
          n = len(self.sources[int(k)])
          i = (int(i) + 1 + (position * 7919 + skipped * 104729) % max(n - 1, 1)) % n
      ex["example_mask"] = np.bool_(valid)
      ex["skipped"] = np.int32(skipped)
      out.append(ex)
    return {key: np.stack([e[key] for e in out]) for key in out[0]}


def _element_stream(cfg: DataConfig, split: str, seed: int, host_index: int, host_count: int):
  """grain MapDataset of (source, index, valid) for this host, and its length (None when infinite)."""
  import grain
  sizes = [len(records.open_split(s.path, split)) for s in cfg.sources]
  for s, n in zip(cfg.sources, sizes):
    if n == 0:
      raise ValueError(f"{s.path}: split {split!r} is empty")
  if cfg.repeat:
    parts = []
    for k, n in enumerate(sizes):
      ds = grain.MapDataset.range(n)
      if cfg.shuffle:
        ds = ds.shuffle(seed=seed * 1000 + k)
      parts.append(ds.repeat().map(lambda i, k=k: (k, int(i), True)))
    ds = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, [s.weight for s in cfg.sources])
    return ds[host_index::host_count], None
  # One pass: every sample once across hosts; pad this host's share to whole batches, equal across hosts.
  flat = [(k, i) for k, n in enumerate(sizes) for i in range(n)]
  if cfg.shuffle:
    flat = [flat[j] for j in np.random.default_rng(seed).permutation(len(flat))]
  mine = flat[host_index::host_count]
  per_host = -(-len(flat) // host_count)
  n_batches = -(-per_host // cfg.batch_size)
  total = n_batches * cfg.batch_size
  elements = [(k, i, True) for k, i in mine] + [(*(mine or flat)[-1], False)] * (total - len(mine))
  return grain.MapDataset.source(elements), total


class Loader:
  """Iterator of batches with `get_state()` / `set_state()`; see the module docstring."""

  def __init__(self, cfg: DataConfig, split: str, host_index: int, host_count: int, seed: int):
    import grain
    if not 0 <= host_index < host_count:
      raise ValueError(f"host_index {host_index} not in [0, {host_count})")
    self.cfg, self.split = cfg, split
    self._check_frame_sizes()
    elements, n = _element_stream(cfg, split, seed, host_index, host_count)
    maker = _BatchMaker(cfg, split, seed, host_index, train=cfg.augment, stream_len=n)
    self.num_batches = None if n is None else n // cfg.batch_size
    ds = elements.batch(cfg.batch_size, drop_remainder=True, batch_fn=list).map_with_index(maker)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=1, prefetch_buffer_size=1))
    if cfg.num_workers > 0:
      it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=cfg.num_workers,
                                                       per_worker_buffer_size=cfg.worker_buffer_size))
    self._dataset = it
    self._iter = iter(it)

  def _check_frame_sizes(self) -> None:
    heights = {}
    for s in self.cfg.sources:
      for fh, fw in records.read_manifest(s.path)["splits"].get(self.split, {}).get("frame_sizes", []):
        hw = resize_rule(fh, fw, self.cfg.image_width, self.cfg.patch_size, self.cfg.max_height)
        heights.setdefault(hw, (s.path, fh, fw))
    if len(heights) > 1:
      raise ValueError("frames resize to different shapes, so they cannot share batches: "
                       + "; ".join(f"{p} {fh}x{fw} -> {hw[0]}x{hw[1]}" for hw, (p, fh, fw) in heights.items())
                       + " (set max_height to crop them to one height)")
    self.image_hw = next(iter(heights)) if heights else None

  def __iter__(self) -> "Loader":
    return self

  def __next__(self) -> dict[str, np.ndarray]:
    batch = next(self._iter)
    if self.cfg.num_workers > 0:
      # Workers hand arrays over in shared memory; plain copies release it now rather than at exit.
      batch = {k: np.array(v, copy=True) for k, v in batch.items()}
    return batch

  def get_state(self) -> dict:
    return self._iter.get_state()

  def set_state(self, state: dict) -> None:
    self._iter.set_state(state)

  def close(self) -> None:
    """Stops the worker processes (also done when the loader is garbage collected)."""
    close = getattr(self._iter, "close", None)
    if close is not None:
      close()
    # Drop the iterators now: collected at interpreter exit, grain's finalisers print errors.
    self._iter = self._dataset = None

  def __enter__(self) -> "Loader":
    return self

  def __exit__(self, *_):
    self.close()


def make_loader(config, split: str, host_index: int = 0, host_count: int = 1, seed: int = 0) -> Loader:
  """The loader of `split` for this host (module docstring); `config`: DataConfig or a mapping."""
  return Loader(DataConfig.from_any(config), split, host_index, host_count, seed)


def device_batch(batch: Mapping[str, Any]) -> dict[str, np.ndarray]:
  """The batch without its host-only string keys (what goes to jax.device_put)."""
  return {k: v for k, v in batch.items() if k not in HOST_KEYS}
