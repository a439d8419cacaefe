"""Camera recovery with our VGGT (`ipjax.model.vggt.VGGT`): the estimator behind the world-model ingest,
and its command line (`ipjax.data.ingest.world_model` documents the layout, the checks and the output):

    python -m ipjax.recover_cameras SRC OUT --vggt CKPT [--frames 8] [--workers 2]

    from ipjax.recover_cameras import VGGTCameraEstimator
    est = VGGTCameraEstimator("models/vggt_orbax")        # any Orbax checkpoint `python -m convert.vggt` wrote
    cams = est(frames)                                    # frames uint8 [N, H, W, 3], frame 0 the reference

It implements `ipjax.data.ingest.world_model.CameraEstimator` (paper appendix A.5: "VGGT estimates the
camera motion from sampled video frames"). It sits above the model package because the data package
must not import the model: the ingest's `main` takes the estimator from its caller, this module.

Preprocessing is the loader's resize rule (`ipjax.grids.resize_rule`, VGGT's "crop" mode): width to
`image_width`, height to a patch multiple, frames taller than square centre-cropped. VGGT's outputs are
brought back to the frames' pixels: its pose encoding (world-to-camera, frame 0 the world, FoV over the
resized crop) decodes with `ipjax.geometry.pose_encoding_to_extri_intri`, the cameras are re-expressed
exactly relative to frame 0 (E_i E_0^-1, which keeps VGGT's unit), focal lengths are divided by the
resize factors, and frame 0's depth map is resized back into its crop window (0 outside it).

Which GeometryConfig the checkpoint has (`config`): "vggt-1b", "tiny", a GeometryConfig JSON file, or None
for what `convert.vggt` recorded in the checkpoint's `conversion_report.json` (a JSON path that moved
with its folder is looked up beside the checkpoint: the geometry stand-in's layout, OUT/orbax next to
OUT/geometry_config.json). `image_width` None: the stand-in's training width when its
`standin_config.json` sits beside the checkpoint, else VGGT's 518.
"""

from __future__ import annotations

import json
import os

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from ipjax import geometry
from ipjax.checkpoint import load_params
from ipjax.data.ingest import world_model
from ipjax.grids import resize_rule, source_window
from ipjax.model.config import GeometryConfig
from ipjax.model.init import from_params
from ipjax.model.vggt import VGGT
from ipjax.params import ModuleDef, params_of
from ipjax.weights.vggt import config_by_name

VGGT_IMAGE_WIDTH = 518
CONVERSION_REPORT = "conversion_report.json"  # written by `python -m convert.vggt` into its output
STANDIN_CONFIG = "standin_config.json"  # ipjax.geometry_standin writes it beside its orbax/ folder


def resolve_config(checkpoint: str, config: str | GeometryConfig | None = None) -> GeometryConfig:
  """The checkpoint's GeometryConfig (module docstring)."""
  if isinstance(config, GeometryConfig):
    return config
  if config is not None:
    return config_by_name(config)
  parent = os.path.dirname(os.path.abspath(checkpoint))
  report = os.path.join(checkpoint, CONVERSION_REPORT)
  if os.path.isfile(report):
    with open(report) as f:
      recorded = json.load(f).get("config", "vggt-1b")
    if not recorded.endswith(".json"):
      return config_by_name(recorded)
    for path in (recorded, os.path.join(parent, os.path.basename(recorded))):
      if os.path.isfile(path):
        return config_by_name(path)
    raise FileNotFoundError(f"{checkpoint} was converted with --config {recorded}, which is not there any "
                            f"more; pass the GeometryConfig JSON with --vggt-config")
  beside = os.path.join(parent, "geometry_config.json")
  return config_by_name(beside if os.path.isfile(beside) else "vggt-1b")


def resolve_image_width(checkpoint: str, image_width: int | None = None) -> int:
  if image_width is not None:
    return int(image_width)
  standin = os.path.join(os.path.dirname(os.path.abspath(checkpoint)), STANDIN_CONFIG)
  if os.path.isfile(standin):
    with open(standin) as f:
      return int(json.load(f)["data"]["image_width"])
  return VGGT_IMAGE_WIDTH


class VGGTCameraEstimator:
  """frames uint8 [N, H, W, 3] -> `world_model.CameraEstimate`: cameras relative to frame 0 in VGGT's unit,
  focal lengths in the frames' pixels, frame 0's depth (None when the model has no depth head). One jitted
  forward per distinct (N, H, W)."""

  def __init__(self, checkpoint: str, config: str | GeometryConfig | None = None, image_width: int | None = None):
    if not os.path.isdir(checkpoint):
      raise FileNotFoundError(f"no VGGT checkpoint at {checkpoint} (an Orbax directory from python -m convert.vggt)")
    self.cfg = resolve_config(checkpoint, config)
    if not self.cfg.camera_head:
      raise ValueError(f"{checkpoint}: the GeometryConfig has no camera head")
    self.image_width = resolve_image_width(checkpoint, image_width)
    if self.image_width % self.cfg.patch_size:
      raise ValueError(f"image width {self.image_width} is not a multiple of the patch size {self.cfg.patch_size}")
    try:  # every parameter present with its shape, else a one-line error naming the first mismatch
      model = from_params(lambda r: VGGT(self.cfg, rngs=r), load_params(checkpoint))
    except (KeyError, ValueError) as e:
      raise ValueError(f"{checkpoint} does not fit its GeometryConfig (pass --vggt-config?): "
                       f"{e.args[0] if e.args else e}") from None
    module = ModuleDef(model)
    self.params = params_of(model)
    depth_head = self.cfg.depth_head

    def forward(params, images):
      out = module.merge(params)(images)
      return out["pose_enc"], (out["depth"][..., 0] if depth_head else None)

    self._forward = jax.jit(forward)

  def __call__(self, frames: np.ndarray) -> world_model.CameraEstimate:
    _, h, w, _ = frames.shape
    out_h, out_w = resize_rule(h, w, self.image_width, self.cfg.patch_size)
    y0, x0, y1, x1 = source_window(h, w, (out_h, out_w))
    shrink = (y1 - y0) * (x1 - x0) > out_h * out_w
    resized = np.stack([cv2.resize(f[y0:y1, x0:x1], (out_w, out_h),
                                   interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC) for f in frames])
    images = jnp.asarray(resized[None], jnp.float32) / 255.0  # [1, N, out_h, out_w, 3]
    pose_enc, depth = self._forward(self.params, images)
    extrinsics, intrinsics = geometry.pose_encoding_to_extri_intri(np.asarray(pose_enc[0], np.float64),
                                                                   (out_h, out_w))
    cam_to_world = geometry.extrinsics_to_cam_to_world(geometry.relative_extrinsics(extrinsics, 0))
    sx, sy = out_w / (x1 - x0), out_h / (y1 - y0)
    focal = np.stack([intrinsics[:, 0, 0] / sx, intrinsics[:, 1, 1] / sy], axis=-1)
    depth0 = None
    if depth is not None:
      depth0 = np.zeros((h, w), np.float64)
      depth0[y0:y1, x0:x1] = cv2.resize(np.asarray(depth[0, 0], np.float32), (x1 - x0, y1 - y0),
                                        interpolation=cv2.INTER_LINEAR)
    return world_model.CameraEstimate(cam_to_world=cam_to_world, focal=focal, depth=depth0)


def main(argv=None) -> int:
  return world_model.main(argv, lambda a: VGGTCameraEstimator(a.vggt, a.vggt_config, a.image_width),
                          prog="python -m ipjax.recover_cameras")


if __name__ == "__main__":
  import sys
  sys.exit(main())
