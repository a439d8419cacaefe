"""World-model post-training data (ipjax/data/ingest/world_model.py, ipjax/recover_cameras.py).

A synthetic room (ipjax.data.scenegen) is rendered along a camera path (ipjax.data.render): the key frame
is the path's first camera, the "generated video" its frames, so every camera is known. (a) A perfect
estimator (the true relative cameras at an arbitrary scale) must give back the true final pose;
(b) a small VGGT trained on built-in-format samples of that room recovers the video's cameras within a
measured error; (c) bad items are reported by reason and skipped, and runs resume.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil

import cv2
import numpy as np
import pytest

from ipjax import geometry
from ipjax.data import records
from ipjax.data.ingest import world_model as wm
from ipjax.data.render import render
from ipjax.data.scenegen import make_scene
from ipjax.data.synthetic import intrinsics_for

HW = (48, 64)
VIDEO_LEN = 9
FRAMES = 5
UNIT = 0.37  # the perfect estimator's unit: metres / UNIT (any positive number)


# ------------------------------------------------------------------------------------------------ the room

def _path(scene, target, k_jitter: np.random.Generator | None = None, length: int = VIDEO_LEN):
  """Cameras [length, 4, 4] of a motion toward `target`: 2.4 m away at 1.5 m height to 1.4 m away at
  1.2 m, swinging 30 degrees around it, always looking at its centre (plus jitter for training paths)."""
  centre = target.center()
  room_mid = np.array(scene.size) / 2
  away = math.atan2(room_mid[1] - centre[1], room_mid[0] - centre[0])
  j = (lambda s: k_jitter.normal(0, s)) if k_jitter is not None else (lambda s: 0.0)
  cams = []
  a0, a1 = away + j(0.1), away + math.radians(30) + j(0.1)
  r0, r1, z0, z1 = 2.4 + j(0.1), 1.4 + j(0.1), 1.5 + j(0.05), 1.2 + j(0.05)
  for t in np.linspace(0, 1, length):
    a, r, z = a0 + t * (a1 - a0), r0 + t * (r1 - r0), z0 + t * (z1 - z0)
    eye = np.array([centre[0] + r * math.cos(a), centre[1] + r * math.sin(a), z])
    cams.append(geometry.look_at_cam_to_world(eye, centre + np.array([0.0, 0.0, 0.1 * (1 - t)])))
  return np.stack(cams)


def _room():
  """(scene, target object, true path) for the first seed whose path stays clear of every solid."""
  for seed in range(50):
    scene = make_scene(np.random.default_rng(seed), f"room{seed}")
    for target in scene.furniture():
      if target.category not in ("crate", "cabinet"):  # box-shaped: the box fallback is exact on them
        continue
      cams = _path(scene, target)
      if np.all(scene.distance(cams[:, :3, 3]) > 0.3):
        return scene, target, cams
  raise AssertionError("no room found")


SCENE, TARGET, CAMS = _room()
K = intrinsics_for(60.0, HW)


def _renders(cams, hw=HW):
  k = intrinsics_for(60.0, hw)
  return [render(SCENE, c, k, hw) for c in cams]


def _condition(key_c2w, **extra) -> dict:
  return {"scene_id": SCENE.scene_id, "dataset": "synthetic", "image": "key.png",
          "cam_to_world": key_c2w.tolist(), "intrinsics": K.tolist(),
          "instruction": {"text": f"look at the {TARGET.description()}"},
          "target": {"label": TARGET.description(), "box": TARGET.box().tolist(), "object_id": TARGET.instance_id},
          **extra}


def _write_png(path, rgb):
  assert cv2.imwrite(path, np.ascontiguousarray(rgb[..., ::-1]))


def _write_mp4(path, frames):
  h, w = frames[0].shape[:2]
  out = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), 8, (w, h))
  assert out.isOpened()
  for f in frames:
    out.write(np.ascontiguousarray(f[..., ::-1]))
  out.release()


def make_item(src, name, cams, *, video="frames", video_hw=HW, depth="npy", box=True, context=0,
              condition=None) -> dict:
  """Writes SRC/name: the key frame (cams[0]) and the video of `cams`; returns what is true about it."""
  d = os.path.join(src, name)
  os.makedirs(d)
  key = _renders(cams[:1])[0]
  _write_png(os.path.join(d, "key.png"), key.rgb)
  extra = {}
  if depth == "npy":
    np.save(os.path.join(d, "key_depth.npy"), key.depth)
    extra["depth"] = "key_depth.npy"
  elif depth == "png":
    assert cv2.imwrite(os.path.join(d, "key_depth.png"), np.round(key.depth * 1000).astype(np.uint16))
    extra["depth"] = "key_depth.png"
  if context:  # real frames near the key frame: the path's cameras moved back along the view axis
    ctx = []
    for i in range(context):
      c = cams[0].copy()
      c[:3, 3] -= (0.2 * (i + 1)) * c[:3, 2]
      r = _renders([c])[0]
      _write_png(os.path.join(d, f"ctx{i}.png"), r.rgb)
      np.save(os.path.join(d, f"ctx{i}_depth.npy"), r.depth)
      ctx.append({"image": f"ctx{i}.png", "cam_to_world": c.tolist(), "intrinsics": K.tolist(),
                  "depth": f"ctx{i}_depth.npy"})
    extra["context"] = ctx
  frames = [r.rgb for r in _renders(cams, video_hw)]
  if video == "frames":
    os.makedirs(os.path.join(d, "frames"))
    for i, f in enumerate(frames):
      _write_png(os.path.join(d, "frames", f"frame_{i}.png"), f)
  elif video == "mp4":
    _write_mp4(os.path.join(d, "video.mp4"), frames)
  cond = condition if condition is not None else _condition(cams[0], **extra)
  if not box:
    cond["target"].pop("box")
  with open(os.path.join(d, "condition.json"), "w") as f:
    json.dump(cond, f)
  return {"key": key, "cams": cams, "frames": frames}


class PerfectEstimator:
  """The true cameras of the frames the ingest picks, relative to the key camera, in metres / UNIT, and the
  key frame's true depth in that unit. Items are told apart by their key image."""

  def __init__(self):
    self.truth: dict[str, np.ndarray] = {}
    self.depth: dict[str, np.ndarray] = {}
    self.calls = 0

  def add(self, item: dict, frames: int = FRAMES, video_len: int = VIDEO_LEN):
    cams = item["cams"]
    picked = cams[[0, *wm.video_frame_indices(video_len, frames)]]
    rel = geometry.relative_cam_to_world(picked, 0)
    rel[:, :3, 3] /= UNIT
    h = hashlib.sha1(item["key"].rgb.tobytes()).hexdigest()
    self.truth[h], self.depth[h] = rel, item["key"].depth.astype(np.float64) / UNIT

  def __call__(self, frames):
    self.calls += 1
    h = hashlib.sha1(frames[0].tobytes()).hexdigest()
    rel = self.truth[h]
    focal = np.tile([K[0, 0], K[1, 1]], (len(rel), 1))
    return wm.CameraEstimate(cam_to_world=rel, focal=focal, depth=self.depth[h])


def _samples(out):
  src = records.open_split(out, "train")
  return {src.sample_id(i): src.get(i) for i in range(len(src))}


# ------------------------------------------------------------------------------------------------ (a)

def test_perfect_estimator_gives_back_the_true_final_pose(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  est = PerfectEstimator()
  exact = make_item(src, "a_frames_npy_depth", CAMS, context=2)
  est.add(exact)
  # An mp4 at twice the key's size with millimetre PNG depth: the frames are resized to the key's size.
  shifted = CAMS.copy()
  shifted[:, 2, 3] -= 0.1
  big = make_item(src, "b_mp4_png_depth", shifted, video="mp4", video_hw=(96, 128), depth="png")
  est.add(big)
  # No depth: the target box gives the scale (exact for a box-shaped target, up to its pixel discretisation).
  lowered = CAMS.copy()
  lowered[:, 2, 3] -= 0.2
  boxed = make_item(src, "c_box_fallback", lowered, depth=None)
  est.add(boxed)

  rep = wm.run(src, out, est, frames=FRAMES, progress=False)
  assert rep["counts"]["written"] == 3, rep["failures"]
  assert rep["counts"]["scale_sources"] == {"depth": 2, "box": 1}
  got = _samples(out)

  s = got["a_frames_npy_depth"]
  # start = the real key frame, then the 2 context frames, then the target.
  assert s.num_frames == 4 and s.scene_id == SCENE.scene_id
  np.testing.assert_array_equal(s.images[0], exact["key"].rgb)
  np.testing.assert_array_equal(s.images[-1], exact["frames"][-1])  # PNG frames at the key's size: exact
  np.testing.assert_allclose(s.cam_to_world[0], CAMS[0], atol=1e-12)
  np.testing.assert_allclose(s.cam_to_world[-1], CAMS[-1], atol=1e-6)
  np.testing.assert_allclose(s.intrinsics[-1], K)
  np.testing.assert_allclose(s.meta["scale"], UNIT, rtol=1e-6)
  assert s.depth is not None and np.all(s.depth[-1] == 0)  # the generated frame's depth is unknown
  np.testing.assert_allclose(s.depth[0], exact["key"].depth, atol=1e-3)  # mm in the records
  assert s.target_object_id == TARGET.instance_id
  np.testing.assert_allclose(s.target_box, TARGET.box())
  assert s.instruction["text"] == f"look at the {TARGET.description()}"

  b = got["b_mp4_png_depth"]
  # Millimetre depth quantises the scale (measured 2e-5 relative): the pose to 1e-4 m.
  np.testing.assert_allclose(b.cam_to_world[-1], shifted[-1], atol=1e-4)
  resized = cv2.resize(big["frames"][-1], (HW[1], HW[0]), interpolation=cv2.INTER_AREA).astype(float)
  assert b.images.shape[1:3] == HW and np.abs(b.images[-1] - resized).mean() < 8  # mp4 is lossy

  c = got["c_box_fallback"]
  # The scale from the box's faces: a crate is a box, so exact up to the float32 render (measured 3e-9).
  assert c.meta["scale_source"] == "box"
  np.testing.assert_allclose(c.meta["scale"], UNIT, rtol=1e-5)
  np.testing.assert_allclose(c.cam_to_world[-1], lowered[-1], atol=1e-5)
  assert c.depth is None

  # Resume: a second run writes nothing and keeps every sample.
  rep2 = wm.run(src, out, est, frames=FRAMES, progress=False)
  assert rep2["counts"]["already_written"] == 3 and rep2["counts"]["written"] == 0
  assert records.read_manifest(out)["num_samples"] == 3


def test_box_entry_depth_is_the_rendered_depth_of_a_box():
  """The box fallback's geometry: the rays' entry depths equal the renderer's depth on the target's pixels."""
  r = _renders(CAMS[:1])[0]
  entry = wm.box_entry_depth(TARGET.box(), CAMS[0], K, HW)
  on = r.instance == TARGET.instance_id
  assert on.sum() > 20
  both = on & (entry > 0)
  assert both.sum() > 0.9 * on.sum()
  np.testing.assert_allclose(entry[both], r.depth[both], rtol=2e-2)


# ------------------------------------------------------------------------------------------------ (c)

class NaNForOne(PerfectEstimator):
  def __init__(self, bad_key: np.ndarray):
    super().__init__()
    self.bad = hashlib.sha1(bad_key.tobytes()).hexdigest()

  def __call__(self, frames):
    est = super().__call__(frames)
    if hashlib.sha1(frames[0].tobytes()).hexdigest() == self.bad:
      rel = est.cam_to_world.copy()
      rel[-1, 0, 3] = np.nan
      est = est._replace(cam_to_world=rel)
    return est


def _offset(cams, dz):
  c = cams.copy()
  c[:, 2, 3] += dz
  return c


def test_bad_items_are_reported_by_reason_and_skipped(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  good = make_item(src, "good", CAMS)
  missing = make_item(src, "missing_video", _offset(CAMS, -0.05), video=None)
  trunc = make_item(src, "truncated_mp4", _offset(CAMS, -0.1), video="mp4")
  path = os.path.join(src, "truncated_mp4", "video.mp4")
  with open(path, "rb") as f:
    data = f.read()
  with open(path, "wb") as f:
    f.write(data[: len(data) // 2])
  cond = _condition(_offset(CAMS, -0.15)[0])
  cond["cam_to_world"][1][3] = float("nan")  # json writes NaN; the reader must reject it
  make_item(src, "nan_pose", _offset(CAMS, -0.15), condition=cond)
  still = _offset(CAMS, -0.2)
  still[:] = still[0]
  degenerate = make_item(src, "degenerate_motion", still)
  nonfinite = make_item(src, "nonfinite_cameras", _offset(CAMS, -0.25))
  cond = _condition(_offset(CAMS, -0.3)[0], depth="key_depth.npy")
  cond["target"]["box"] = np.concatenate([CAMS[0][:3, 3] - 2 * CAMS[-1][:3, 2], [0.3] * 3, [0, 0, 0, 1]]).tolist()
  behind = make_item(src, "target_not_in_view", _offset(CAMS, -0.3), depth="npy", condition=cond)
  cond = _condition(_offset(CAMS, -0.35)[0], depth="no_such.npy")
  make_item(src, "missing_depth_file", _offset(CAMS, -0.35), depth=None, condition=cond)
  os.makedirs(os.path.join(src, "broken_json"))
  with open(os.path.join(src, "broken_json", "condition.json"), "w") as f:
    f.write("{not json")

  est = NaNForOne(nonfinite["key"].rgb)
  for item in (good, missing, trunc, degenerate, nonfinite, behind):
    est.add(item)
  rep = wm.run(src, out, est, frames=FRAMES, progress=False)
  by = {r: {f["id"]: f["reason"] for f in v} for r, v in rep["failures"].items()}
  assert set(by[wm.MALFORMED]) == {"missing_video", "truncated_mp4", "nan_pose", "missing_depth_file",
                                   "broken_json"}, by
  assert set(by[wm.POSE]) == {"degenerate_motion", "nonfinite_cameras"}, by
  assert set(by[wm.GEOMETRY]) == {"target_not_in_view"}, by
  assert "no video" in by[wm.MALFORMED]["missing_video"]
  assert "cannot be opened" in by[wm.MALFORMED]["truncated_mp4"] or "truncated" in by[wm.MALFORMED]["truncated_mp4"]
  assert "non-finite" in by[wm.MALFORMED]["nan_pose"] and "cam_to_world" in by[wm.MALFORMED]["nan_pose"]
  assert "degenerate motion" in by[wm.POSE]["degenerate_motion"]
  assert "non-finite" in by[wm.POSE]["nonfinite_cameras"]
  assert rep["written"] == ["good"]
  with open(os.path.join(out, wm.REPORT)) as f:
    assert json.load(f)["counts"] == rep["counts"]
  # Malformed items never reach the estimator (5 of them), the others do.
  assert est.calls == 4
  assert set(_samples(out)) == {"good"}

  # The failures are fixed: a rerun retries them and keeps what was written.
  shutil.rmtree(os.path.join(src, "missing_video"))
  fixed = make_item(src, "missing_video", _offset(CAMS, -0.05))
  est.add(fixed)
  rep = wm.run(src, out, est, frames=FRAMES, progress=False)
  assert rep["counts"]["already_written"] == 1 and rep["written"] == ["missing_video"]
  assert set(_samples(out)) == {"good", "missing_video"}


class StopAfter(PerfectEstimator):
  """Ctrl-C while estimating the n-th call."""

  def __init__(self, n):
    super().__init__()
    self.n = n

  def __call__(self, frames):
    if self.calls + 1 == self.n:
      self.calls += 1
      raise KeyboardInterrupt
    return super().__call__(frames)


def test_an_interrupted_run_keeps_its_samples_and_resumes(tmp_path):
  src, out = str(tmp_path / "src"), str(tmp_path / "out")
  items = [make_item(src, f"v{i}", _offset(CAMS, -0.05 * i)) for i in range(3)]
  est = StopAfter(3)
  for it in items:
    est.add(it)
  rep = wm.run(src, out, est, frames=FRAMES, items_per_shard=10, progress=False)
  assert rep["status"] == "interrupted" and rep["written"] == ["v0", "v1"]
  assert set(_samples(out)) == {"v0", "v1"}  # the open shard was closed, not dropped
  # A shard a killed run left without its index is incomplete: the next run deletes it.
  with open(os.path.join(out, "train", "wm-r009-00000.array_record"), "wb") as f:
    f.write(b"partial")
  est.n = -1
  rep = wm.run(src, out, est, frames=FRAMES, progress=False)
  assert rep["status"] == "complete" and rep["written"] == ["v2"]
  assert not os.path.exists(os.path.join(out, "train", "wm-r009-00000.array_record"))
  assert set(_samples(out)) == {"v0", "v1", "v2"}


def test_command_line_errors_are_one_line(tmp_path, capsys):
  from ipjax import recover_cameras
  assert recover_cameras.main([str(tmp_path / "nope"), str(tmp_path / "out"), "--vggt", "x"]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "not a directory" in err[0]
  os.makedirs(tmp_path / "src")
  assert recover_cameras.main([str(tmp_path / "src"), str(tmp_path / "out"), "--vggt", str(tmp_path / "no_ckpt")]) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "no VGGT checkpoint" in err[0]


# ------------------------------------------------------------------------------------------------ (b)

def _direction_error_deg(a, b):
  cos = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
  return np.degrees(np.arccos(np.clip(cos, -1, 1)))


@pytest.mark.slow  # one VGGT train step and one forward compile: about 50 s of CPU, 110 s on a loaded machine
def test_vggt_trained_on_builtin_data_recovers_the_video_cameras(tmp_path):
  """A small VGGT trained (60 steps, VGGT's camera loss, `ipjax.geometry_standin`'s batches and export) on
  built-in-format samples of the room, along jittered versions of the video's path (never the video's own
  frames), exported in VGGT's format and converted like any checkpoint, then loaded by
  `VGGTCameraEstimator` (its GeometryConfig found from the conversion report). On the video: measured
  rotation errors 0, 3.9, 1.8, 2.7, 2.8 deg (identity: 0, 7.7, 15.4, 23.3, 31.4) and camera-direction
  errors 5.0, 3.2, 2.8, 4.5 deg; the test allows about twice that."""
  import jax
  import ml_collections
  import optax

  from configs.geometry_standin import get_config
  from ipjax import geometry_standin as G
  from ipjax import losses
  from ipjax.data.pipeline import device_batch, make_loader
  from ipjax.data.schema import Sample
  from ipjax.model.config import GeometryConfig
  from ipjax.model.init import create
  from ipjax.model.vggt import VGGT
  from ipjax.optim import make_train_optimizer
  from ipjax.params import ModuleDef, params_of
  from ipjax.recover_cameras import VGGTCameraEstimator

  data = str(tmp_path / "data")
  rng = np.random.default_rng(0)
  with records.ShardWriter(data, "train", "room") as w:
    for i in range(24):
      cams = _path(SCENE, TARGET, rng)
      cams = cams[[0, *np.sort(rng.choice(np.arange(1, VIDEO_LEN), 3, replace=False))]]
      rs = _renders(cams)
      w.write(Sample(f"train{i}", SCENE.scene_id, np.stack([r.rgb for r in rs]), cams, np.tile(K, (4, 1, 1)),
                     {"text": "look"}, depth=np.stack([r.depth for r in rs])))
  records.write_manifest(data, "test", "1")

  section = get_config("smoke")
  section.data.update(image_width=56, max_frames=3, batch_size=4, augment=False)
  section.optim.update(warmup_steps=5)
  # Camera head only, one refinement, 2 + 2 aggregator blocks: the smallest VGGT whose train step compiles
  # in well under a minute on CPU (the depth head would double it; this test needs no scale).
  cfg = GeometryConfig.tiny(dino_depth=1, depth=2, dpt_layers=(0, 1, 1, 1), camera_trunk_depth=1, camera_iters=1,
                            depth_head=False, point_head=False)
  model = create(lambda r: VGGT(cfg, rngs=r), seed=0)
  module, params = ModuleDef(model), params_of(model)
  steps = 60
  tx, _ = make_train_optimizer(ml_collections.ConfigDict(dict(section.optim)), steps)
  loss_cfg = losses.LossConfig(camera=1.0, depth=0.0, point=0.0, heatmap=0.0, visibility=0.0, coord=0.0, mask=0.0)

  def loss_fn(p, batch):
    images, mask = G.vggt_inputs(batch)
    return losses.total_loss(module.merge(p)(images, mask), G.loss_targets(batch), loss_cfg, cfg.patch_size)[0]

  @jax.jit
  def step(p, opt, batch):
    loss, grads = jax.value_and_grad(loss_fn)(p, batch)
    updates, opt = tx.update(grads, opt, p)
    return optax.apply_updates(p, updates), opt, loss

  opt = tx.init(params)
  losses_seen = []
  with make_loader(G.loader_config(section, data, train=True), "train") as loader:
    for _ in range(steps):
      params, opt, loss = step(params, opt, device_batch(next(loader)))
      losses_seen.append(float(loss))
  assert losses_seen[-1] < 0.5 * losses_seen[0], losses_seen
  out = str(tmp_path / "standin")
  os.makedirs(out)
  G.write_vggt_checkpoint(params, cfg, out)
  est = VGGTCameraEstimator(G.convert_to_orbax(out, cfg), image_width=56)
  assert est.cfg == cfg

  picked = [0, *wm.video_frame_indices(VIDEO_LEN, FRAMES)]
  frames = np.stack([r.rgb for r in _renders(CAMS[picked])])
  got = wm.CameraEstimate(*est(frames))
  assert got.depth is None  # no depth head: the ingest would take its scale from the target box
  true = geometry.relative_cam_to_world(CAMS[picked], 0)
  rot = np.degrees(geometry.rotation_angle(got.cam_to_world[:, :3, :3], true[:, :3, :3]))
  identity = np.degrees(geometry.rotation_angle(np.eye(3), true[:, :3, :3]))
  direction = _direction_error_deg(got.cam_to_world[1:, :3, 3], true[1:, :3, 3])
  assert rot[0] < 1e-6 and rot.max() < 8.0 and rot.mean() < 0.3 * identity.mean(), (rot, identity)
  assert direction.max() < 10.0, direction
  # fx from the learned horizontal FoV (measured within 1.5 %). This tiny model's vertical FoV output is a
  # dead ReLU (0, so fy = inf): the ingest's finiteness check would reject its estimates (pose_recovery).
  np.testing.assert_allclose(got.focal[:, 0], K[0, 0], rtol=0.05)
