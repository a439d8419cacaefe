"""The format adapters against known truth: a synthetic room exported in each format and read back.

Every test writes its fixture with `tests/ingest_fixtures.py` (the dataset's conventions applied in
reverse) and checks what the adapter returns against the renderer's ground truth: poses to 1e-6,
intrinsics exactly, depth to the format's quantisation, masks pixel for pixel, boxes, and geometry
(frame A's depth back-projected and seen from frame B lands on B's depth; a frame's points lie on the
scene's surfaces). Deliberately wrong conventions are shown to fail the same checks by ~180 degrees.
"""

from __future__ import annotations

import json
import os
import tarfile

import cv2
import numpy as np
import pytest

import ingest_fixtures as fx
from ipjax import geometry
from ipjax.data.ingest import ca1m, formats, habitat, nerfstudio, scannet
from ipjax.data.ingest.scan import Frame, Scan, ScanError

POSE_TOL = 1e-6
MM = 0.5e-3 + 1e-6  # half a millimetre: uint16 mm quantisation


@pytest.fixture(scope="module")
def cap() -> fx.Capture:
  return fx.synthetic_capture()


@pytest.fixture(scope="module")
def portrait() -> fx.Capture:
  return fx.synthetic_capture(tmp_seed=1, hw=(128, 96))


# ------------------------------------------------------------------------------------------- helpers

def world_points(frame: Frame) -> np.ndarray:
  """[M, 3] world points of a frame's valid depth pixels (through its depth intrinsics)."""
  ext = geometry.cam_to_world_to_extrinsics(frame.cam_to_world)
  pts = geometry.unproject_depth(frame.depth, ext, frame.depth_intrinsics)
  return pts[frame.depth > 0]


def reprojection(a: Frame, b: Frame) -> tuple[float, int]:
  """(share of the depth points of A inside B that land within 3 cm of B's depth there, their number).

  Occlusion and the depth grid keep a right pose at 0.6-0.85 on the fixture; a 180 degree error gives
  < 0.05.
  """
  pts = world_points(a)
  cam = (pts - b.cam_to_world[:3, 3]) @ b.cam_to_world[:3, :3]  # world -> B's camera: R^T (p - t)
  k = b.depth_intrinsics
  front = cam[:, 2] > 0.05
  cam = cam[front]
  u = k[0, 0] * cam[:, 0] / cam[:, 2] + k[0, 2]
  v = k[1, 1] * cam[:, 1] / cam[:, 2] + k[1, 2]
  h, w = b.depth.shape
  inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
  if inside.sum() == 0:
    return 0.0, 0
  zb = b.depth[v[inside].astype(int), u[inside].astype(int)]
  ok = np.abs(zb - cam[inside, 2]) < 0.03
  return float(ok.mean()), int(inside.sum())


def surface_distance(cap: fx.Capture, points: np.ndarray, world: np.ndarray = np.eye(4)) -> float:
  """Median distance (m) of points given in `world` @ (the scene's frame) to the scene's surfaces."""
  inv = np.linalg.inv(world)
  p = points @ inv[:3, :3].T + inv[:3, 3]
  return float(np.median(np.abs(cap.scene.distance(p))))


def rot_err_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
  return np.asarray(geometry.rotation_angle_deg(a[..., :3, :3], b[..., :3, :3]))


def assert_boxes_equal(got: np.ndarray, want: np.ndarray) -> None:
  np.testing.assert_allclose(got[:6], want[:6], atol=1e-6)
  assert float(geometry.quat_angle(got[6:], want[6:])) < 1e-6


def load_all(scan: Scan) -> list[Frame]:
  return [scan.load(i) for i in range(len(scan))]


# --------------------------------------------------------------------------------------------- ScanNet

def test_scannet_truth(cap, tmp_path):
  fx.write_scannet(cap, str(tmp_path))
  assert scannet.list_scans(str(tmp_path)) == ["scene0000_00"]
  scan = scannet.open_scan(str(tmp_path), "scene0000_00")
  assert scan.dataset == "scannet" and scan.skipped == [] and scan.frame_ids == cap.frame_ids
  np.testing.assert_allclose(scan.poses, cap.c2w, atol=POSE_TOL)  # axisAlignment applied
  np.testing.assert_allclose(scan.up, [0, 0, 1])
  kd, hwd = fx.scannet_depth_camera(cap)
  for i in (0, 5, 11):
    f = scan.load(i)
    np.testing.assert_allclose(f.intrinsics, cap.k, atol=1e-12)
    np.testing.assert_allclose(f.depth_intrinsics, kd, atol=1e-12)
    assert f.depth.shape == hwd and f.depth.dtype == np.float32
    np.testing.assert_allclose(f.depth, cap.render(i, kd, hwd).depth, atol=MM)  # millimetres -> metres
    np.testing.assert_array_equal(f.instance, cap.instance[i])  # objectId + 1 == our ids
    np.testing.assert_array_equal(f.semantic, cap.semantic[i])
    assert np.abs(f.image.astype(int) - cap.rgb[i]).mean() < 3  # JPEG
  assert {(o.object_id, o.label) for o in scan.objects} == {(o.object_id, o.label) for o in cap.objects}


def test_scannet_geometry_and_alignment(cap, tmp_path):
  """Depth of frame 3 lands on frame 4's surfaces; in the aligned world the points lie on the room's
  surfaces, and with align=False they lie in the raw scan frame (inv(axisAlignment) of the truth)."""
  fx.write_scannet(cap, str(tmp_path))
  scan = scannet.open_scan(str(tmp_path), "scene0000_00")
  a, b = scan.load(3), scan.load(4)
  share, seen = reprojection(a, b)
  assert seen > 200 and share > 0.5
  assert surface_distance(cap, world_points(a)) < 0.01
  raw = scannet.open_scan(str(tmp_path), "scene0000_00", align=False)
  np.testing.assert_allclose(raw.poses, np.linalg.inv(fx.SCANNET_ALIGN) @ cap.c2w, atol=POSE_TOL)
  raw_a = raw.load(3)
  assert surface_distance(cap, world_points(raw_a), np.linalg.inv(fx.SCANNET_ALIGN)) < 0.01
  assert surface_distance(cap, world_points(raw_a)) > 0.1  # the raw frame is not the room's


def test_scannet_resized_export_and_masks(cap, tmp_path):
  """Masks at twice the colour size are nearest-resized back exactly; colour exported at half size
  (SensReader's image_size) gets the colour intrinsics scaled per axis."""
  d = fx.write_scannet(cap, str(tmp_path), mask_scale=2)
  f = scannet.open_scan(str(tmp_path), "scene0000_00").load(2)
  np.testing.assert_array_equal(f.instance, cap.instance[2])
  small = cv2.resize(cap.rgb[2], (64, 48), interpolation=cv2.INTER_AREA)
  cv2.imwrite(os.path.join(d, "color", "2.jpg"), small[..., ::-1])
  f = scannet.open_scan(str(tmp_path), "scene0000_00").load(2)
  assert f.image.shape == (48, 64, 3)
  np.testing.assert_allclose(f.intrinsics, fx.scaled_k(cap.k, 0.5), atol=1e-12)
  # 192x256 -> 48x64: output pixel i takes mask row 4i + 2 (its centre), i.e. the capture's row 2i + 1.
  np.testing.assert_array_equal(f.instance, cap.instance[2][1::2, 1::2])


def test_scannet_bad_input(cap, tmp_path):
  d = fx.write_scannet(cap, str(tmp_path))
  with open(os.path.join(d, "pose", "3.txt"), "w") as f:
    f.write("-inf -inf -inf -inf\n" * 4)  # ScanNet's invalid poses
  with open(os.path.join(d, "pose", "8.txt"), "w") as f:
    f.write("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
  os.remove(os.path.join(d, "color", "5.jpg"))
  cv2.imwrite(os.path.join(d, "depth", "7.png"), np.zeros((40, 64), np.uint16))
  scan = scannet.open_scan(str(tmp_path), "scene0000_00")
  assert [fid for fid, _ in scan.skipped] == ["3", "8"] and "non-finite" in scan.skipped[0][1]
  assert "3" not in scan.frame_ids and len(scan) == 10
  with pytest.raises(ScanError, match=r"scan 'scene0000_00' frame '5': colour: cannot read"):
    scan.load(scan.frame_ids.index("5"))
  with pytest.raises(ScanError, match=r"frame '7': depth is 64x40, expected 64x48"):
    scan.load(scan.frame_ids.index("7"))
  ok = [fid for fid in scan.frame_ids if fid not in ("5", "7")]
  for fid in ok:  # the rest of the scan still loads, at the right pose
    f = scan.load(scan.frame_ids.index(fid))
    np.testing.assert_allclose(f.cam_to_world, cap.c2w[int(fid)], atol=POSE_TOL)
  with pytest.raises(ScanError, match="no SensReader export"):
    scannet.open_scan(str(tmp_path), "scene0999_00")


# ----------------------------------------------------------------------------------------------- CA-1M

def test_ca1m_truth_portrait(portrait, tmp_path):
  cap = portrait
  path = fx.write_ca1m(cap, str(tmp_path))
  assert ca1m.list_scans(str(tmp_path)) == ["42898570"] and ca1m.list_scans(path) == ["42898570"]
  scan = ca1m.open_scan(str(tmp_path), "42898570")
  assert scan.frame_ids == fx.ca1m_timestamps(cap) and scan.skipped == []
  np.testing.assert_allclose(scan.poses, cap.c2w, atol=POSE_TOL)
  for i in (0, 6):
    f = scan.load(i)
    assert f.image.shape == (128, 96, 3)  # upright portrait, not transposed back
    np.testing.assert_array_equal(f.image, cap.rgb[i])
    np.testing.assert_allclose(f.intrinsics, cap.k, atol=1e-12)  # cx = W / 2 = 48, cy = 64
    kd = fx.scaled_k(cap.k, 0.5)
    np.testing.assert_allclose(f.depth_intrinsics, kd, atol=1e-12)
    np.testing.assert_allclose(f.depth, cap.render(i, kd, (64, 48)).depth, atol=MM)
    assert f.timestamp == pytest.approx(int(scan.frame_ids[i]) * 1e-9)
  lidar = ca1m.open_scan(path, "42898570", depth="lidar").load(2)
  np.testing.assert_allclose(lidar.depth, cap.render(2, fx.scaled_k(cap.k, 0.25), (32, 24)).depth, atol=MM)
  assert ca1m.open_scan(path, "42898570", depth="none").load(2).depth is None
  truth = {fx.ca1m_object_key(o.object_id): o for o in cap.objects}
  assert len(scan.objects) == len(cap.objects)
  for o in scan.objects:
    want = truth[scan.meta["object_keys"][o.object_id]]
    assert o.label == want.label
    assert_boxes_equal(o.box, want.box)
  for i, fid in enumerate(scan.frame_ids):  # per-frame box lists name the objects the frame sees
    seen = {scan.meta["object_keys"][oid] for oid in scan.meta["frame_objects"][fid]}
    assert seen == {fx.ca1m_object_key(int(v)) for v in np.unique(cap.instance[i]) if v}


def test_ca1m_geometry(portrait, tmp_path):
  fx.write_ca1m(portrait, str(tmp_path))
  scan = ca1m.open_scan(str(tmp_path), "42898570")
  a, b = scan.load(5), scan.load(6)
  share, seen = reprojection(a, b)
  assert seen > 200 and share > 0.5
  assert surface_distance(portrait, world_points(a)) < 0.01
  # The portrait trap: reading the upright frame with landscape intrinsics (cx, cy swapped) misplaces it.
  wrong = Frame(a.frame_id, a.image, a.cam_to_world, a.intrinsics, a.depth,
                a.depth_intrinsics[[1, 0, 2]][:, [1, 0, 2]])
  assert surface_distance(portrait, world_points(wrong)) > 5 * surface_distance(portrait, world_points(a))


def test_ca1m_truncated_and_bad(portrait, tmp_path):
  cap = portrait
  stamps = fx.ca1m_timestamps(cap)
  nan = json.dumps(np.full((4, 4), np.nan).tolist()).encode()
  bad_depth = fx._png(np.zeros((10, 10), np.uint16))
  path = fx.write_ca1m(cap, str(tmp_path), edit={(1, "gt/RT.json"): nan, (2, "wide/image.png"): None,
                                                  (3, "gt/depth.png"): bad_depth}, world=False)
  with tarfile.open(path) as tf:  # cut the file in the middle of frame 9's image
    m = next(m for m in tf.getmembers() if m.name.endswith(f"{stamps[9]}.wide/image.png"))
  with open(path, "r+b") as f:
    f.truncate(m.offset_data + m.size // 2)
  scan = ca1m.open_scan(path, "42898570")
  assert scan.meta["truncated"] and not scan.meta["world_boxes"]
  skipped = dict(scan.skipped)
  assert "non-finite" in skipped[stamps[1]]
  assert skipped[stamps[9]] == "no gt/RT.json (the tar is truncated)"  # its pose came after the cut
  assert stamps[10] not in scan.frame_ids and stamps[11] not in scan.frame_ids  # beyond the cut
  with pytest.raises(ScanError, match=rf"frame '{stamps[2]}': no wide/image member"):
    scan.load(scan.frame_ids.index(stamps[2]))
  with pytest.raises(ScanError, match=rf"frame '{stamps[3]}': gt/depth is 10x10, expected 48x64"):
    scan.load(scan.frame_ids.index(stamps[3]))
  for i in (0, 4, 5, 6, 7, 8):
    f = scan.load(scan.frame_ids.index(stamps[i]))
    np.testing.assert_allclose(f.cam_to_world, cap.c2w[i], atol=POSE_TOL)
  # Without world.gt the boxes come from the per-frame files (camera frame -> world by the frame's pose).
  truth = {fx.ca1m_object_key(o.object_id): o for o in cap.objects}
  assert scan.objects
  for o in scan.objects:
    assert_boxes_equal(o.box, truth[scan.meta["object_keys"][o.object_id]].box)
  with open(path, "wb") as f:
    f.write(b"not a tar")
  with pytest.raises(ScanError, match="not a readable tar|no frames"):
    ca1m.open_scan(path, "42898570")


# --------------------------------------------------------------------------------------------- Habitat

def test_habitat_truth_and_gl_convention(cap, tmp_path):
  fx.write_habitat(cap, str(tmp_path))
  scan = habitat.open_scan(str(tmp_path), "apartment_0")
  want = fx.Z_TO_Y_UP @ cap.c2w  # the same cameras in Habitat's Y-up world
  np.testing.assert_allclose(scan.poses, want, atol=POSE_TOL)
  np.testing.assert_allclose(scan.up, [0, 1, 0])
  np.testing.assert_allclose(fx.Z_TO_Y_UP[:3, :3] @ [0, 0, 1], scan.up)  # our room's up, in that world
  f = scan.load(4)
  np.testing.assert_allclose(f.intrinsics, cap.k, atol=1e-9)  # from hfov
  np.testing.assert_array_equal(f.image, cap.rgb[4])
  np.testing.assert_array_equal(f.depth, cap.depth[4])
  np.testing.assert_array_equal(f.instance, cap.instance[4])
  assert surface_distance(cap, world_points(f), fx.Z_TO_Y_UP) < 0.01
  share, seen = reprojection(scan.load(3), f)
  assert seen > 200 and share > 0.5
  for o in scan.objects:
    assert_boxes_equal(o.box, fx.box_in(fx.Z_TO_Y_UP, cap.object(o.object_id).box))
  # Skipping the GL -> CV flip is a 180 degree error, and its depth no longer lands on the scene.
  with open(os.path.join(tmp_path, "apartment_0", "habitat.json")) as fh:
    rows = json.load(fh)["frames"]
  gl = np.stack([np.block([[geometry.quat_to_mat(r["rotation_xyzw"]), np.array(r["position"])[:, None]],
                           [np.zeros((1, 3)), np.ones((1, 1))]]) for r in rows])
  assert np.all(rot_err_deg(gl, want) > 179.9) and np.all(rot_err_deg(scan.poses, want) < 1e-4)
  wrong = Frame(f.frame_id, f.image, gl[4], f.intrinsics, f.depth, f.depth_intrinsics)
  assert surface_distance(cap, world_points(wrong), fx.Z_TO_Y_UP) > 0.1


def test_habitat_wxyz_and_bad_input(cap, tmp_path):
  fx.write_habitat(cap, str(tmp_path), quat_order="wxyz")
  d = os.path.join(tmp_path, "apartment_0")
  spec = json.load(open(os.path.join(d, "habitat.json")))
  spec["frames"][2]["position"][1] = float("nan")
  json.dump(spec, open(os.path.join(d, "habitat.json"), "w"))
  np.save(os.path.join(d, "depth", "000004.npy"), np.zeros((10, 12), np.float32))
  os.remove(os.path.join(d, "rgb", "000006.png"))
  np.save(os.path.join(d, "semantic", "000007.npy"), np.full(cap.hw, 70000, np.uint32))
  scan = habitat.open_scan(d, "apartment_0")
  assert scan.skipped == [("000002", "pose has non-finite values")]
  np.testing.assert_allclose(scan.poses, np.delete(fx.Z_TO_Y_UP @ cap.c2w, 2, axis=0), atol=POSE_TOL)
  errors = {}
  for i, fid in enumerate(scan.frame_ids):
    try:
      scan.load(i)
    except ScanError as e:
      errors[fid] = str(e)
  assert sorted(errors) == ["000004", "000006", "000007"]
  assert "depth is 12x10, expected 128x96" in errors["000004"] and "no rgb/000006" in errors["000006"]
  assert "does not fit 16-bit" in errors["000007"]
  category = habitat.open_scan(d, "apartment_0", ids="category").load(0)
  assert category.instance is None and np.array_equal(category.semantic, cap.instance[0])


# ------------------------------------------------------------------------------------ NICE-SLAM Replica

def test_replica_truth(cap, tmp_path):
  fx.write_replica(cap, str(tmp_path))
  assert habitat.list_replica_scans(str(tmp_path)) == ["room0"]
  scan = habitat.open_replica_scan(str(tmp_path), "room0")
  np.testing.assert_allclose(scan.poses, cap.c2w, atol=POSE_TOL)  # traj.txt is OpenCV c2w already
  np.testing.assert_allclose(scan.up, [0, 0, 1])
  f = scan.load(7)
  np.testing.assert_allclose(f.intrinsics, cap.k, atol=1e-9)
  np.testing.assert_allclose(f.depth, cap.depth[7], atol=0.5 / 6553.5 + 1e-6)
  assert surface_distance(cap, world_points(f)) < 0.01
  share, _ = reprojection(scan.load(6), f)
  assert share > 0.5
  # NICE-SLAM's own loader flips y and z to OpenGL; doing that here would be the 180 degree error.
  assert np.all(rot_err_deg(cap.c2w @ np.diag([1, -1, -1, 1]), scan.poses) > 179.9)


def test_replica_defaults_and_bad_input(cap, tmp_path):
  d = fx.write_replica(cap, str(tmp_path), cam_params=False)
  scan = habitat.open_replica_scan(d, "room0")
  with pytest.raises(ScanError, match=r"frame '000000': colour is 128x96 but the camera is 1200x680"):
    scan.load(0)
  scan = habitat.open_replica_scan(d, "room0", width=128, height=96, fx=cap.k[0, 0], fy=cap.k[1, 1],
                                   cx=cap.k[0, 2] - 0.5, cy=cap.k[1, 2] - 0.5)
  np.testing.assert_allclose(scan.load(0).intrinsics, cap.k, atol=1e-9)
  # NICE-SLAM's defaults on a frame of their size: the principal point is the image centre, (600, 340).
  cv2.imwrite(os.path.join(d, "results", "frame000001.jpg"), np.zeros((680, 1200, 3), np.uint8))
  cv2.imwrite(os.path.join(d, "results", "depth000001.png"), np.full((680, 1200), 6554, np.uint16))
  f = habitat.open_replica_scan(d, "room0").load(1)
  np.testing.assert_allclose(f.intrinsics, [[600, 0, 600], [0, 600, 340], [0, 0, 1]])
  np.testing.assert_allclose(f.depth, 6554 / 6553.5, rtol=1e-6)
  lines = open(os.path.join(d, "traj.txt")).read().splitlines()
  lines[4] = " ".join(["nan"] * 16)
  open(os.path.join(d, "traj.txt"), "w").write("\n".join(lines) + "\n")
  os.remove(os.path.join(d, "results", "depth000009.png"))
  scan = habitat.open_replica_scan(d, "room0", width=128, height=96, fx=cap.k[0, 0], fy=cap.k[1, 1],
                                   cx=cap.k[0, 2] - 0.5, cy=cap.k[1, 2] - 0.5)
  assert [fid for fid, _ in scan.skipped] == ["000004"]
  with pytest.raises(ScanError, match=r"frame '000009': depth: cannot read"):
    scan.load(scan.frame_ids.index("000009"))
  f = scan.load(scan.frame_ids.index("000010"))
  np.testing.assert_allclose(f.cam_to_world, cap.c2w[10], atol=POSE_TOL)


# ------------------------------------------------------------------------------------------ Nerfstudio

@pytest.mark.parametrize("per_frame", [False, True])
def test_nerfstudio_truth(cap, tmp_path, per_frame):
  fx.write_nerfstudio(cap, str(tmp_path / "mycapture"), per_frame_intrinsics=per_frame)
  assert nerfstudio.list_scans(str(tmp_path)) == ["mycapture"]
  scan = nerfstudio.open_scan(str(tmp_path), "mycapture")
  np.testing.assert_allclose(scan.poses, cap.c2w, atol=POSE_TOL)
  assert float(scan.up @ [0, 0, 1]) > 0.99  # mean camera up of a level capture
  f = scan.load(8)
  np.testing.assert_allclose(f.intrinsics, cap.k, atol=1e-12)
  kd = fx.scaled_k(cap.k, 0.5)
  np.testing.assert_allclose(f.depth_intrinsics, kd, atol=1e-12)
  np.testing.assert_allclose(f.depth, cap.render(8, kd, (48, 64)).depth, atol=MM)
  np.testing.assert_array_equal(f.instance, cap.instance[8])
  np.testing.assert_array_equal(f.image, cap.rgb[8])
  share, seen = reprojection(scan.load(7), f)
  assert seen > 200 and share > 0.5
  assert {o.label for o in scan.objects} == {o.label for o in cap.objects}
  for o in scan.objects:
    assert_boxes_equal(o.box, cap.object(o.object_id).box)
  # The transform_matrix read as if it were OpenCV: 180 degrees off.
  rows = json.load(open(tmp_path / "mycapture" / "transforms.json"))["frames"]
  raw = np.stack([np.array(r["transform_matrix"]) for r in rows])
  assert np.all(rot_err_deg(raw, cap.c2w) > 179.9) and np.all(rot_err_deg(scan.poses, cap.c2w) < 1e-4)


def test_nerfstudio_depth_scale_and_refusals(cap, tmp_path):
  root = fx.write_nerfstudio(cap, str(tmp_path / "cap"), depth_scale=1e-4, objects=False, instances=False)
  f = nerfstudio.open_scan(root, "cap", depth_scale=1e-4).load(0)
  want = cap.render(0, fx.scaled_k(cap.k, 0.5), (48, 64)).depth
  np.testing.assert_allclose(f.depth, want, atol=0.5e-4 + 1e-6)
  assert nerfstudio.open_scan(root, "cap").load(0).depth.max() > 5 * f.depth.max()  # mm default: 10x too deep
  spec = json.load(open(os.path.join(root, "transforms.json")))
  with open(os.path.join(root, "transforms.json"), "w") as fh:
    json.dump({**spec, "k1": 0.12}, fh)
  with pytest.raises(ScanError, match=r"^scan 'cap': lens distortion \(k1=0.12\) is not supported"):
    nerfstudio.open_scan(root, "cap")
  with open(os.path.join(root, "transforms.json"), "w") as fh:
    json.dump({**spec, "camera_model": "OPENCV_FISHEYE"}, fh)
  with pytest.raises(ScanError, match="not a pinhole camera"):
    nerfstudio.open_scan(root, "cap")


def test_nerfstudio_bad_input(cap, tmp_path):
  root = fx.write_nerfstudio(cap, str(tmp_path / "cap"))
  spec = json.load(open(os.path.join(root, "transforms.json")))
  spec["frames"][1]["transform_matrix"][0][3] = float("nan")
  del spec["frames"][2]["transform_matrix"]
  json.dump(spec, open(os.path.join(root, "transforms.json"), "w"))
  os.remove(os.path.join(root, "images", "frame_00005.png"))
  cv2.imwrite(os.path.join(root, "depth", "frame_00006.png"), np.zeros((48, 48), np.uint16))
  scan = nerfstudio.open_scan(root, "cap")
  assert [fid for fid, _ in scan.skipped] == ["frame_00001", "frame_00002"]
  with pytest.raises(ScanError, match=r"frame 'frame_00005': image: cannot read"):
    scan.load(scan.frame_ids.index("frame_00005"))
  with pytest.raises(ScanError, match=r"frame 'frame_00006': depth is 48x48, not the image's 128x96 aspect"):
    scan.load(scan.frame_ids.index("frame_00006"))
  f = scan.load(scan.frame_ids.index("frame_00007"))
  np.testing.assert_allclose(f.cam_to_world, cap.c2w[7], atol=POSE_TOL)


# -------------------------------------------------------------------------------------------- registry

def test_registry(cap, tmp_path):
  assert sorted(formats.FORMATS) == ["ca1m", "habitat", "nerfstudio", "replica", "scannet"]
  fx.write_habitat(cap, str(tmp_path))
  fmt = formats.get_format("habitat")
  scan = fmt.open_scan(str(tmp_path), fmt.list_scans(str(tmp_path))[0], **fmt.parse_options(["frame_step=3"]))
  assert scan.frame_ids == ["000000", "000003", "000006", "000009"]
  assert formats.get_format("scannet").parse_options(["align=false", "frame-step=2"]) == {"align": False,
                                                                                        "frame_step": 2}
  replica = formats.get_format("replica")
  assert replica.parse_options(["cx=599.5", "width=1200"]) == {"cx": 599.5, "width": 1200}
  with pytest.raises(ValueError, match="unknown format 'kitti'"):
    formats.get_format("kitti")
  with pytest.raises(ValueError, match="bad option 'colour=1'"):
    fmt.parse_options(["colour=1"])
  with pytest.raises(ValueError, match="not a bool"):
    formats.get_format("scannet").parse_options(["align=maybe"])
  with pytest.raises(ValueError, match="unknown option"):
    fmt.open_scan(str(tmp_path), "apartment_0", colour=True)
  with pytest.raises(ValueError, match="no ScanNet scans"):
    formats.get_format("scannet").list_scans(str(tmp_path))
