"""The generation pipeline on ingested scans (ipjax.data.ingest.fuse / generate / __main__) and the evaluator
on its output, checked against a synthetic capture whose ground truth is known (tests/ingest_fixtures.py)."""

import json
import os

import numpy as np
import pytest
from ingest_fixtures import synthetic_capture, write_scannet
from scipy.ndimage import maximum_filter

from ipjax import geometry, metrics
from ipjax.data import records
from ipjax.data.ingest import fuse, generate
from ipjax.data.ingest.__main__ import main as ingest_main
from ipjax.data.ingest.phrasing import WrittenInstruction
from ipjax.data.ingest.scan import Frame, Scan, ScanError, ScanObject

HW = (96, 128)
N_FRAMES = 64
SAMPLES = 8


def capture_scan(cap, masks: bool = True, boxes: bool = False, broken: int | None = None) -> Scan:
  """The capture as an adapter would hand it over: colour, depth (same camera), masks, poses, objects."""
  def load(i):
    if i == broken:
      raise ScanError("cap", "depth PNG is truncated", cap.frame_ids[i])
    return Frame(cap.frame_ids[i], np.array(cap.rgb[i]), cap.c2w[i], cap.k, depth=np.array(cap.depth[i]),
                 depth_intrinsics=cap.k, instance=np.array(cap.instance[i]) if masks else None,
                 semantic=np.array(cap.semantic[i]) if masks else None)
  objects = [ScanObject(o.object_id, o.label, o.box if boxes else None, o.semantic_id) for o in cap.objects]
  return Scan("cap", "capture", list(cap.frame_ids), np.array(cap.c2w), load, objects=objects)


@pytest.fixture(scope="module")
def cap():
  return synthetic_capture(0, N_FRAMES, HW)


@pytest.fixture(scope="module")
def fused(cap):
  scan = capture_scan(cap)
  scene, report = fuse.fuse(scan)
  return scan, scene, report


@pytest.fixture(scope="module")
def generated(fused):
  scan, scene, report = fused
  cfg = generate.GenConfig(width=HW[1], samples_per_scene=SAMPLES, p_hidden=0.5)
  samples, out = generate.generate(scan, scene, report, cfg, seed=3)
  return samples, out, cfg


def world_index(occ, idx):
  """Voxel indices [N, 3] of a grid as indices of the world lattice (both grids are aligned to it)."""
  return idx + np.round(occ.origin / occ.voxel).astype(np.int64)


def near(a: np.ndarray, b: np.ndarray, k: int = 1) -> np.ndarray:
  """For each voxel of a [N, 3]: whether some voxel of b [M, 3] is within L-inf distance k."""
  lo = np.minimum(a.min(0), b.min(0)) - k
  hi = np.maximum(a.max(0), b.max(0)) + k + 1
  g = np.zeros(tuple(hi - lo), bool)
  g[tuple((b - lo).T)] = True
  return maximum_filter(g, size=2 * k + 1)[tuple((a - lo).T)]


def test_fused_grid_matches_the_scene_surface(cap, fused):
  _, scene, report = fused
  assert scene.occupancy.voxel == metrics.SceneGrid(cap.scene.occupancy()).occ.voxel == fuse.VOXEL
  truth = cap.scene.occupancy(fuse.VOXEL)
  t_grid = metrics.SceneGrid(truth)
  f_grid = metrics.SceneGrid(scene.occupancy)
  hits = world_index(scene.occupancy, np.argwhere(scene.instance > 0))
  surface = world_index(truth, t_grid.surface_index)
  # Every fused hit lies on the true surface (within a voxel): measured 100%.
  assert near(hits, surface).mean() >= 0.98
  # The true surface the capture saw is covered by the fused grid's surface (within a voxel): measured 99.9%.
  seen = np.unique(np.concatenate([t_grid.visible(c, cap.k, cap.hw) for c in cap.c2w[::4]]), axis=0)
  seen = world_index(truth, seen)
  assert near(seen, world_index(scene.occupancy, f_grid.surface_index)).mean() >= 0.95
  # Unknown space counts as occupied: the room's outside and the objects' interiors are never free.
  centres = scene.occupancy.voxel_centres()[~scene.occupancy.grid]
  centres = centres[np.random.default_rng(0).choice(len(centres), 4000, replace=False)]
  assert np.all(cap.scene.distance(centres) > -fuse.VOXEL)
  # The majority instance id of a hit voxel is the object the true grid has there.
  for o in cap.scene.furniture()[:4]:
    mine = world_index(scene.occupancy, scene.object_voxels(o.instance_id))
    truth_o = world_index(truth, np.argwhere(cap.scene.instance_voxels(o.instance_id, truth)))
    if len(mine):
      assert near(mine, truth_o).mean() >= 0.95
  assert report.counts["frames_fused"] == N_FRAMES


def test_fitted_boxes_hold_the_objects(cap, fused):
  # ScanNet gives no boxes: they are fitted to the fused voxels, upright, and lie on the true object.
  _, scene, _ = fused
  checked = 0
  for o in cap.scene.furniture():
    vox = scene.object_voxels(o.instance_id)
    if len(vox) < 30:
      continue
    box = scene.object(o.instance_id).box
    fit = geometry.quat_to_mat(box[6:10])
    assert abs(abs(fit[2, 2]) - 1) < 1e-9  # upright about the scan's up (+z)
    lo, hi = o.bounds()
    centres = scene.occupancy.origin + (vox + 0.5) * fuse.VOXEL
    assert np.all((box[:3] >= lo - fuse.VOXEL) & (box[:3] <= hi + fuse.VOXEL)), o.category
    assert box[5] <= hi[2] - lo[2] + 2 * fuse.VOXEL
    local = np.abs((centres - box[:3]) @ fit)
    assert np.all(local <= box[3:6] / 2 + 1e-9)  # it holds every voxel it was fitted to
    aligned = np.ptp(centres[:, :2], axis=0) + fuse.VOXEL  # the world-axis box of the same voxels
    assert box[3] * box[4] <= aligned.prod() + 1e-9  # the turn never makes the footprint larger
    checked += 1
  assert checked >= 5


def test_generated_samples_follow_the_heuristics(cap, fused, generated):
  scan, scene, _ = fused
  samples, out, cfg = generated
  assert len(samples) == SAMPLES, out.reasons
  grid = metrics.SceneGrid(scene.occupancy)
  t_grid = metrics.SceneGrid(cap.scene.occupancy(fuse.VOXEL))
  for s in samples:
    s.validate()
    idx = s.meta["frame_indices"]
    tid = s.target_object_id
    np.testing.assert_allclose(s.cam_to_world, cap.c2w[idx], atol=1e-12)
    start, target = idx[0], idx[-1]
    assert 0 < abs(start - target) <= cfg.window and abs(start - target) >= cfg.min_gap
    inner = idx[1:-1]  # context frames lie between start and target, in order from the start
    assert inner == sorted(inner, reverse=start > target) and all(min(start, target) < i < max(start, target) for i in inner)
    # The target really is visible, big enough and centred in the target frame (the capture's own render).
    mask = cap.instance[target] == tid
    assert mask.mean() >= cfg.min_target_frac
    ii, jj = np.nonzero(mask)
    assert abs((jj.mean() + 0.5) / HW[1] - 0.5) <= cfg.max_centre_offset + 0.01
    assert abs((ii.mean() + 0.5) / HW[0] - 0.5) <= cfg.max_centre_offset + 0.01
    np.testing.assert_array_equal(s.instance[-1], cap.instance[target])  # stored at the capture's size
    # The GT target camera is feasible on the fused grid, from the start, and sees what it sees on the truth.
    assert grid.feasible(s.cam_to_world[-1][:3, 3], reachable_from=s.cam_to_world[0][:3, 3])
    vf = grid.visible(s.cam_to_world[-1], s.intrinsics[-1], s.frame_size, reachable_from=s.cam_to_world[0][:3, 3])
    vt = t_grid.visible(s.cam_to_world[-1], s.intrinsics[-1], s.frame_size)
    assert metrics.voxel_f1(world_index(t_grid.occ, vt), world_index(grid.occ, vf))["f1"] >= 0.95
    assert s.meta["dataset"] == "capture" and s.meta["intent"] in ("object", "viewpoint", "functional")
    assert s.target_box is not None and s.instruction["text"]


def test_hidden_share_and_the_point(cap, generated):
  samples, _, cfg = generated
  hidden = [s for s in samples if not s.meta["target_visible_in_start"]]
  assert len(hidden) == round(cfg.p_hidden * SAMPLES)
  for s in samples:
    start_mask = cap.instance[s.meta["frame_indices"][0]] == s.target_object_id
    if s in hidden:
      assert not start_mask.any()
      assert "point" not in s.instruction
    else:
      assert start_mask.mean() >= cfg.min_start_frac
  pointed = [s for s in samples if "point" in s.instruction]
  assert pointed, "the capture has several chairs: some instruction must need the point"
  for s in pointed:
    assert s.meta["ambiguous"] and s.meta["disambiguation"] == "point"
    x, y = s.instruction["point"]
    assert s.instance[0][int(y), int(x)] == s.target_object_id  # on the target in the start image


def test_samples_round_trip_through_records(tmp_path, generated):
  samples, _, _ = generated
  with records.ShardWriter(str(tmp_path), "train", "s") as w:
    for s in samples:
      w.write(s)
  records.write_manifest(str(tmp_path), generate.GENERATOR, generate.GENERATOR_VERSION)
  src = records.open_split(str(tmp_path), "train")
  for i, s in enumerate(samples):
    back = src.get(i)
    np.testing.assert_array_equal(back.images, s.images)
    np.testing.assert_array_equal(back.instance, s.instance)
    np.testing.assert_allclose(back.depth, s.depth, atol=5e-4)
    np.testing.assert_array_equal(back.cam_to_world, s.cam_to_world)
    assert back.instruction == s.instruction and back.meta == s.meta


def test_generation_is_deterministic_and_uses_the_writer(fused, generated):
  scan, scene, report = fused
  samples, _, cfg = generated

  class Shouty:
    def write(self, requests):
      return [WrittenInstruction(r.template_text.upper(), r.ambiguous, "vlm") for r in requests]

  again, _ = generate.generate(scan, scene, report, cfg, writer=Shouty(), seed=3)
  assert [s.sample_id for s in again] == [s.sample_id for s in samples]
  assert [s.instruction["text"] for s in again] == [s.instruction["text"].upper() for s in samples]
  assert all(s.meta["instruction_source"] == "vlm" for s in again)
  np.testing.assert_array_equal(again[0].images, samples[0].images)
  other, _ = generate.generate(scan, scene, report, cfg, seed=4)
  assert [s.meta["frame_indices"] for s in other] != [s.meta["frame_indices"] for s in samples]


def test_depth_is_resampled_through_its_own_intrinsics(cap):
  # A depth sensor at half the size with its own focal lengths and centre, as ScanNet's.
  kd = cap.k.copy()
  kd[:2] *= 0.5
  kd[0, 0] *= 1.04
  kd[1, 1] *= 1.03
  kd[0, 2] += 0.7
  kd[1, 2] -= 0.4
  hwd = (HW[0] // 2, HW[1] // 2)
  i = 5
  frame = Frame("5", np.array(cap.rgb[i]), cap.c2w[i], cap.k, depth=cap.render(i, kd, hwd).depth, depth_intrinsics=kd)
  size = (72, 96)
  stored = generate.store_frame(i, frame, size, [])
  ks = stored.intrinsics
  np.testing.assert_allclose(ks[0], cap.k[0] * 96 / 128)
  np.testing.assert_allclose(ks[1], cap.k[1] * 72 / 96)
  truth = cap.render(i, ks, size).depth
  ok = (stored.depth > 0) & (truth > 0)
  assert ok.mean() > 0.9  # the depth camera's field is 3-4% narrower: the border has no depth (0)
  # Nearest sampling of a half-size image: most pixels agree closely, and no systematic shift.
  rel = np.abs(stored.depth[ok] - truth[ok]) / truth[ok]
  assert np.median(rel) < 0.01 and np.mean(rel < 0.05) > 0.9
  # Ignoring the depth intrinsics (plain resize of the depth image) is measurably worse.
  import cv2
  naive = cv2.resize(frame.depth, (96, 72), interpolation=cv2.INTER_NEAREST)
  assert np.median(np.abs(naive[ok] - truth[ok]) / truth[ok]) > 2 * np.median(rel)


def test_boxes_only_scan_labels_voxels_and_masks(cap):
  # CA-1M style: boxes and labels, no instance masks.
  scan = capture_scan(cap, masks=False, boxes=True)
  scene, report = fuse.fuse(scan, fuse.FuseConfig(max_frames=24))
  furniture = [o.instance_id for o in cap.scene.furniture()]
  labelled = [i for i in furniture if len(scene.object_voxels(i))]
  assert len(labelled) >= len(furniture) - 2
  samples, out = generate.generate(scan, scene, report, generate.GenConfig(width=HW[1], samples_per_scene=3), seed=0)
  assert samples, out.reasons
  for s in samples:
    mine = s.instance[-1] == s.target_object_id
    truth = cap.instance[s.meta["frame_indices"][-1]] == s.target_object_id
    recall, iou = (mine & truth).sum() / truth.sum(), (mine & truth).sum() / (mine | truth).sum()
    # A box also holds what lies in it (the floor under a table): all of the target and some more (measured
    # recall 0.97-1.0, IoU 0.53-0.97).
    assert recall >= 0.95 and iou >= 0.5


def test_a_failing_frame_is_skipped_and_reported(cap):
  read = fuse.fused_frame_indices(N_FRAMES, 16)
  assert len(read) == 16 and read[0] == 0 and read[-1] == N_FRAMES - 1
  scan = capture_scan(cap, broken=read[3])
  scene, report = fuse.fuse(scan, fuse.FuseConfig(max_frames=16))
  assert report.skipped == [(cap.frame_ids[read[3]], "depth PNG is truncated")]
  assert report.counts["frames_fused"] == 15 and read[3] not in report.fused


@pytest.fixture(scope="module")
def ingested(tmp_path_factory, cap):
  root = tmp_path_factory.mktemp("scannet")
  write_scannet(cap, str(root), "scene0000_00")
  write_scannet(cap, str(root), "scene0001_00")
  broken = root / "scene0001_00" / "depth" / "7.png"
  broken.write_bytes(broken.read_bytes()[:40])  # truncated
  # A scan that cannot be opened at all: poses but no intrinsics.
  (root / "scene0002_00" / "pose").mkdir(parents=True)
  (root / "scene0002_00" / "pose" / "0.txt").write_text(" ".join(["1", "0", "0", "0"] * 4))
  out = tmp_path_factory.mktemp("out")
  argv = ["scannet", str(root), str(out), "--samples-per-scene", "4", "--width", "128", "--split", "test",
          "--quiet", "-o", "masks=filt"]
  assert ingest_main(argv) == 0
  return root, out, argv


def test_cli_writes_records_scenes_and_summary(ingested):
  _, out, _ = ingested
  with open(out / "ingest_summary.json") as f:
    summary = json.load(f)
  assert summary["scans"] == 3 and summary["scans_done"] == 2 and summary["scans_failed"] == 1
  assert summary["failed"][0]["scan_id"] == "scene0002_00"
  assert summary["frames_skipped"] == 1 and next(iter(summary["frames_skipped_by_reason"])).startswith("fuse")
  manifest = records.read_manifest(str(out))
  assert manifest["num_samples"] == summary["samples"] == 8
  assert manifest["splits"]["test"]["scenes"] == ["scene0000_00", "scene0001_00"]
  with open(out / "ingest" / "scene0001_00.json") as f:
    status = json.load(f)
  assert status["skipped_frames"][0]["frame_id"] == "7"
  src = records.open_split(str(out), "test")
  s = src.get(0)
  assert s.meta["dataset"] == "scannet" and s.frame_size == (96, 128)
  scene, occ = fuse.load_scene(str(out), "scene0000_00")
  assert isinstance(scene, fuse.FusedScene) and occ.grid.any() and occ.voxel == fuse.VOXEL


def test_cli_resumes_without_writing_anything_new(ingested):
  root, out, argv = ingested
  before = {p: os.path.getmtime(os.path.join(d, p)) for d, _, fs in os.walk(out) for p in fs
            if "ingest" not in d and not p.startswith("manifest") and not p.startswith("ingest_summary")}
  assert ingest_main(argv) == 0
  after = {p: os.path.getmtime(os.path.join(d, p)) for d, _, fs in os.walk(out) for p in fs
           if "ingest" not in d and not p.startswith("manifest") and not p.startswith("ingest_summary")}
  assert after == before
  with open(out / "ingest_summary.json") as f:
    summary = json.load(f)
  assert summary["scans_done_before"] == 2 and summary["samples"] == 8


def test_cli_bad_input_is_one_line(tmp_path, capsys):
  assert ingest_main(["nosuch", str(tmp_path), str(tmp_path / "o")]) == 2
  assert capsys.readouterr().err.count("\n") == 1
  assert ingest_main(["scannet", str(tmp_path / "missing"), str(tmp_path / "o")]) == 2
  assert "no such file" in capsys.readouterr().err


def test_evaluate_scores_ingested_scans(ingested, tmp_path):
  from ipjax import evaluate
  _, out, _ = ingested

  class GroundTruth:
    label = "ground truth"

    def __call__(self, case):
      return case.sample.cam_to_world[-1], {}

  summaries = evaluate.run({"gt": GroundTruth()}, str(out), "test", str(tmp_path / "eval"), n_plots=1,
                           progress=False)
  rows = [json.loads(line) for line in (tmp_path / "eval" / "gt" / "cases.jsonl").read_text().splitlines()]
  assert len(rows) == 8
  assert all(r["f1"] == 1.0 and r["feasible"] and r["n_vis_gt"] > 0 for r in rows)
  # The target is visible in its own view on the fused grid (its fused voxels, not the synthetic renderer).
  assert all(r["target_fraction"] >= metrics.TARGET_VISIBLE_FRACTION for r in rows)
  assert summaries["gt"]["f1"]["mean"] == 1.0
  assert evaluate.main(["--data", str(out), "--split", "test", "--baseline", "start", "--out",
                        str(tmp_path / "eval"), "--quiet", "--plots", "0", "--limit", "4"]) == 0
  start = [json.loads(line) for line in (tmp_path / "eval" / "start" / "cases.jsonl").read_text().splitlines()]
  assert all(r["f1"] < 1.0 for r in start)


def test_cli_with_vlm_instructions_from_a_loopback_stub(tmp_path, cap):
  """`--instructions vlm`: each sample's instruction is the served VLM's answer (a stub on 127.0.0.1 that
  answers with the label it was given); a malformed answer falls back to the template; a rerun is cached."""
  from tests.chat_stub import ChatStub
  from tests.test_vlm_writer import vlm_answer
  root = tmp_path / "scans"
  write_scannet(cap, str(root), "scene0000_00")
  stub = ChatStub(vlm_answer, default="good")
  stub.script = {1: "prose", 2: "prose", 3: "prose"}  # the first request never parses: template fallback
  try:
    out = tmp_path / "out"
    argv = ["scannet", str(root), str(out), "--samples-per-scene", "3", "--width", "128", "--split", "test",
            "--quiet", "-o", "masks=filt", "--instructions", "vlm", "--vlm-url", stub.url, "--vlm-model", "stub",
            "--vlm-workers", "1", "--vlm-retries", "2"]
    assert ingest_main(argv) == 0
    samples = [records.open_split(str(out), "test").get(i) for i in range(3)]
    sent = len(stub.requests)
    assert sent == 3 + (len(samples) - 1)  # 3 attempts for the first, 1 for each other
    texts = [s.instruction["text"] for s in samples]
    answered = [t for t in texts if t.startswith("look at the ") and t.endswith(" from the front")]
    assert len(answered) == 2  # the VLM's words for two samples
    assert sum(s.meta.get("instruction_source") == "template-fallback" for s in samples) == 1
    assert (out / "vlm_cache").is_dir() and len(os.listdir(out / "vlm_cache")) == 2
  finally:
    stub.close()
