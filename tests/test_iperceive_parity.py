"""The Flax I-Perceive model and its losses against the PyTorch reference (convert/torch_iperceive.py,
convert/torch_losses.py): float32, highest matmul precision, perturbed weights with non-zero fusion gates.

Cases: 1 observed frame; 3 observed frames in a batch whose second sample has a padded frame; GQA with
pooled semantic tokens on a grid the pool does not divide; the linear-fusion ablation. Every case has
padded KV tokens (image tokens past the VLM grid, instruction tokens past the text length), and the
VLM grids differ between frames, so the 2D positions of the image keys are exercised too. Two more cases
run the switches beyond the paper (observed frames read the instruction, the grounding cue on the target
camera token) at two input sizes, and the losses run with their two switches. The K = 2 target-hypotheses case
(`target_hypotheses`, with the :tiny recipe's aim about each hypothesis's own centre) runs the model, its
best-of-K loss and that loss's gradients through the camera head.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from convert import torch_losses as TL
from ipjax.weights.iperceive import key_maps
from ipjax.weights.mapping import flax_to_torch, torch_to_flax
from convert import torch_iperceive as TI
from convert.torch_iperceive import IPerceiveReference, perturbed_state_dict
from ipjax import losses as L
from ipjax.model.config import IPerceiveConfig
from ipjax.model.init import from_params
from ipjax.model import iperceive as I
from ipjax.model.iperceive import IPerceive
from tests.parity_utils import random_images, rel_l2

TOL = 1e-5
GRAD_TOL = 1e-4
FORWARD = jax.jit(lambda m, x, f, kv: m(x, f, kv))


@dataclasses.dataclass(frozen=True)
class Case:
  name: str
  cfg: IPerceiveConfig
  hw: tuple[int, int]
  frames: tuple[tuple[bool, ...], ...]  # [B][S] real frames
  grids: tuple[tuple[tuple[int, int], ...], ...]  # [B][S] VLM token grid (0, 0) = no image tokens
  text_lens: tuple[int, ...]  # [B]
  t_img: int = 14
  t_txt: int = 7


TINY = IPerceiveConfig.tiny()
GQA = IPerceiveConfig.tiny(fusion_query_heads=4, semantic_pool=2)
LINEAR = IPerceiveConfig.tiny(fusion="linear")
SWITCHES = IPerceiveConfig.tiny(observed_read_text=True, target_grounding=True, target_aim=True,
                                target_stand="start", target_approach=0.3)  # every switch on
# K = 2 target hypotheses with the switches they combine with (target_stand "start" they do not).
HYPOTHESES = IPerceiveConfig.tiny(observed_read_text=True, target_grounding=True, target_aim=True,
                                  target_aim_always=True, target_hypotheses=2)
CASES = {
    "one_frame": Case("one_frame", TINY, (84, 112), ((True,),), (((3, 4),),), (5,)),
    "three_frames_padded": Case("three_frames_padded", TINY, (84, 112),
                                ((True, True, True), (True, True, False)),
                                (((3, 4), (3, 4), (2, 5)), ((3, 4), (2, 5), (0, 0))), (7, 4)),
    "gqa_pool2": Case("gqa_pool2", GQA, (70, 112), ((True, True), (True, False)),
                      (((3, 4), (2, 5)), ((3, 3), (0, 0))), (6, 3)),
    "linear": Case("linear", LINEAR, (84, 112), ((True, True), (True, False)),
                   (((3, 4), (2, 5)), ((3, 4), (0, 0))), (7, 2)),
    # The three model switches (perturbed: target_grounding_mlp.fc2 and the fusion gates are non-zero), two sizes.
    "switches_three_frames": Case("switches_three_frames", SWITCHES, (84, 112),
                                  ((True, True, True), (True, True, False)),
                                  (((3, 4), (3, 4), (2, 5)), ((3, 4), (2, 5), (0, 0))), (7, 4)),
    "switches_other_size": Case("switches_other_size", SWITCHES, (98, 70), ((True, True), (True, False)),
                                (((4, 3), (2, 5)), ((4, 2), (0, 0))), (6, 0)),
    "hypotheses": Case("hypotheses", HYPOTHESES, (84, 112), ((True, True, True), (True, True, False)),
                       (((3, 4), (3, 4), (2, 5)), ((3, 4), (2, 5), (0, 0))), (7, 4)),
}


def make_inputs(case: Case, seed: int) -> tuple[np.ndarray, np.ndarray, dict]:
  """images [B, S, H, W, 3], frame_mask [B, S], KV in the model's layout (numpy, float32)."""
  cfg = case.cfg
  b, s = len(case.frames), len(case.frames[0])
  rng = np.random.default_rng(seed)
  n_layers, kvh, hd = len(cfg.vlm_layers), cfg.vlm_kv_heads, cfg.vlm_head_dim
  grids = np.asarray(case.grids, np.int32)  # [B, S, 2]
  normal = lambda *shape: rng.normal(size=shape).astype(np.float32)
  kv = {
      "kv_image_k": normal(b, n_layers, s, case.t_img, kvh, hd),
      "kv_image_v": normal(b, n_layers, s, case.t_img, kvh, hd),
      "kv_image_mask": np.arange(case.t_img) < (grids[..., 0] * grids[..., 1])[..., None],
      "kv_image_grid": grids,
      "kv_text_k": normal(b, n_layers, case.t_txt, kvh, hd), "kv_text_v": normal(b, n_layers, case.t_txt, kvh, hd),
      "kv_text_mask": np.arange(case.t_txt) < np.asarray(case.text_lens)[:, None],
  }
  assert not kv["kv_image_mask"].all() and not kv["kv_text_mask"].all()  # padded KV tokens in every case
  return random_images(seed, b, s, *case.hw), np.asarray(case.frames, bool), kv


def torch_inputs(images, mask, kv):
  return (torch.from_numpy(images).permute(0, 1, 4, 2, 3), torch.from_numpy(mask),
          {k: torch.from_numpy(np.asarray(v)) for k, v in kv.items()})


def flat_outputs(out: dict) -> dict[str, np.ndarray]:
  """Every head output by name (numpy), plus the target frame's slice of each per-frame output."""
  g = out["grounding"]
  flat = {"pose_enc": out["pose_enc"], "depth": out["depth"], "depth_conf": out["depth_conf"],
          "world_points": out["world_points"], "world_points_conf": out["world_points_conf"],
          "heatmap": g["heatmap"], "visibility": g["visibility"], "point": g["point"],
          "mask_logits": out["mask_logits"]}
  flat = {k: np.asarray(v) for k, v in flat.items()}
  # (Not for visibility and point: two numbers per sample, where a logit near 0 makes relative error
  # meaningless.)
  flat.update({f"target_{k}": v[:, -1] for k, v in list(flat.items()) if k not in ("visibility", "point")})
  flat["target_pose_enc_output"] = np.asarray(out["target_pose_enc"])
  flat.update({f"pose_iter{i}": np.asarray(p) for i, p in enumerate(out["pose_enc_list"])})
  flat.update({f"layer{i}": np.asarray(v) for i, v in out["layers"].items()})
  if "target_hypotheses" in out:  # K > 1: every hypothesis of every refinement, and the scores
    flat["target_scores"] = np.asarray(out["target_scores"])
    flat.update({f"hypotheses_iter{i}": np.asarray(h) for i, h in enumerate(out["target_hypotheses_list"])})
  return flat


_PAIRS: dict = {}


def pair(cfg: IPerceiveConfig) -> tuple[IPerceiveReference, IPerceive]:
  """The reference and the ipjax model on the same perturbed weights (built once per config)."""
  if cfg not in _PAIRS:
    sd = perturbed_state_dict(cfg, seed=0)
    ref = IPerceiveReference(cfg).eval()
    ref.load_state_dict(sd, strict=True)
    maps, abstract = key_maps(cfg)
    params = torch_to_flax(maps, lambda k: sd[k].numpy(), abstract)
    _PAIRS[cfg] = (ref, from_params(lambda r: IPerceive(cfg, rngs=r), params))
  return _PAIRS[cfg]


@pytest.fixture(scope="module")
def results() -> dict:
  """{case name: (inputs, ipjax outputs, torch outputs)}, computed on first use."""
  cache: dict = {}

  def get(name: str):
    if name not in cache:
      case = CASES[name]
      ref, model = pair(case.cfg)
      inputs = make_inputs(case, seed=len(name))
      with torch.no_grad():
        want = ref(*torch_inputs(*inputs))
      got = FORWARD(model, *inputs)
      cache[name] = (inputs, flat_outputs(got), flat_outputs({k: v for k, v in want.items()}), want)
    return cache[name]

  return get


@pytest.mark.slow  # one XLA compile of the tiny model per case (~20-30 s on a loaded 2-core CPU)
@pytest.mark.parametrize("name", list(CASES))
def test_outputs_match_reference(results, name):
  (_, mask, _), got, want, _ = results(name)
  errors = {k: rel_l2(got[k], want[k]) for k in want}
  assert max(errors.values()) <= TOL, {k: f"{v:.1e}" for k, v in errors.items() if v > TOL}
  # The check means something: the outputs vary across frames and samples, the fusion gates are on.
  assert np.std(want["target_pose_enc"]) > 1e-2 and np.std(want["mask_logits"]) > 1e-2


@pytest.mark.slow
def test_reference_fusion_and_padding_behave(results):
  """On the reference alone (cheap): the fused KV moves the target pose, and removing the padded frame and
  the padded KV tokens of sample 1 changes none of its valid outputs."""
  case = CASES["three_frames_padded"]
  ref, _ = pair(case.cfg)
  (images, mask, kv), _, _, want = results(case.name)
  with torch.no_grad():
    plain = ref(*torch_inputs(images, mask, kv)[:2])
  assert rel_l2(plain["target_pose_enc"], want["target_pose_enc"]) > 1e-2
  n_img = int(kv["kv_image_mask"][1].sum(-1).max())
  n_txt = case.text_lens[1]
  trimmed = {"kv_image_k": kv["kv_image_k"][1:, :, :2, :n_img], "kv_image_v": kv["kv_image_v"][1:, :, :2, :n_img],
             "kv_image_mask": kv["kv_image_mask"][1:, :2, :n_img], "kv_image_grid": kv["kv_image_grid"][1:, :2],
             "kv_text_k": kv["kv_text_k"][1:, :, :n_txt], "kv_text_v": kv["kv_text_v"][1:, :, :n_txt],
             "kv_text_mask": kv["kv_text_mask"][1:, :n_txt]}
  with torch.no_grad():
    alone = ref(*torch_inputs(np.ascontiguousarray(images[1:, :2]), mask[1:, :2], trimmed))
  keep = [0, 1, -1]  # the two real frames and the target
  for k in ("pose_enc", "depth", "world_points_conf", "mask_logits"):
    assert rel_l2(alone[k][0], want[k][1][keep]) <= TOL, k
  for k in ("heatmap", "point"):
    assert rel_l2(alone["grounding"][k][0], want["grounding"][k][1][keep]) <= TOL, k


def without_switch(cfg_off: IPerceiveConfig) -> IPerceiveReference:
  """The reference of SWITCHES' perturbed weights under a config with a switch off (keys it lacks dropped)."""
  sd = perturbed_state_dict(SWITCHES, seed=0)
  ref = IPerceiveReference(cfg_off).eval()
  ref.load_state_dict({k: v for k, v in sd.items() if k in ref.state_dict()}, strict=True)
  return ref


@pytest.mark.slow
def test_switches_are_exercised(results):
  """The parity of the switch cases means something: on the reference, turning either switch off changes
  what it should (and, for target_grounding, only the camera outputs); the cue itself matches the Flax one."""
  name = "switches_three_frames"
  case = CASES[name]
  (images, mask, kv), _, _, want = results(name)
  inputs = torch_inputs(images, mask, kv)
  with torch.no_grad():
    no_cue = without_switch(dataclasses.replace(SWITCHES, target_grounding=False))(*inputs)
    no_text = without_switch(dataclasses.replace(SWITCHES, observed_read_text=False))(*inputs)
  assert rel_l2(no_cue["target_pose_enc"], want["target_pose_enc"]) > 1e-2
  for k in ("depth", "world_points", "mask_logits"):  # the cue feeds the camera head alone
    assert torch.equal(no_cue[k], want[k]), k
  s = len(case.frames[0])
  assert rel_l2(no_text["layers"][3][:, :s], want["layers"][3][:, :s]) > 1e-2  # observed frames read the text
  assert rel_l2(no_text["depth"][:, :s], want["depth"][:, :s]) > 1e-3
  # The cue [B, 7], JAX against torch on the reference's outputs.
  g = {k: v.numpy() for k, v in want["grounding"].items()}
  got = I.grounding_cue(g, want["world_points"].numpy(), mask, case.hw)
  cue = TI.grounding_cue(want["grounding"], want["world_points"], torch.from_numpy(mask), case.hw)
  assert cue.shape == (2, 7) and rel_l2(got, cue.numpy()) <= TOL
  assert np.std(cue.numpy()) > 1e-2 and not cue.requires_grad


def test_grounding_cue_is_gradient_stopped_and_padding_free():
  """Both cues carry no gradient to the heads, and a padded frame (frame_mask False) does not enter them."""
  rng = np.random.default_rng(0)
  b, s, h, w, p = 2, 3, 3, 4, 14
  g = {"heatmap": rng.normal(size=(b, s + 1, h, w)).astype(np.float32),
       "visibility": rng.normal(size=(b, s + 1)).astype(np.float32),
       "point": rng.uniform(0, 50, size=(b, s + 1, 2)).astype(np.float32)}
  pts = rng.normal(scale=4.0, size=(b, s + 1, h * p, w * p, 3)).astype(np.float32)
  mask = np.array([[True, True, True], [True, True, False]])
  grads = jax.grad(lambda g, x: I.grounding_cue(g, x, mask, (h * p, w * p)).sum(), argnums=(0, 1))(g, pts)
  assert all(not np.any(v) for v in jax.tree.leaves(grads))
  t_g = {k: torch.from_numpy(v).requires_grad_(True) for k, v in g.items()}
  t_pts = torch.from_numpy(pts).requires_grad_(True)
  cue = TI.grounding_cue(t_g, t_pts, torch.from_numpy(mask), (h * p, w * p))
  assert not cue.requires_grad
  assert rel_l2(I.grounding_cue(g, pts, mask, (h * p, w * p)), cue.numpy()) <= TOL
  junk = {k: v.copy() for k, v in g.items()}
  junk_pts = pts.copy()
  for frame in ((1, 2), (slice(None), s)):  # sample 1's padded frame, and the target frame of both samples
    junk["heatmap"][frame] += 5.0
    junk["visibility"][frame] += 5.0
    junk["point"][frame] += 7.0
    junk_pts[frame] *= -3.0
  again = TI.grounding_cue({k: torch.from_numpy(v) for k, v in junk.items()}, torch.from_numpy(junk_pts),
                           torch.from_numpy(mask), (h * p, w * p))
  assert torch.allclose(again, cue, rtol=0, atol=1e-6)
  assert np.allclose(I.grounding_cue(junk, junk_pts, mask, (h * p, w * p)), cue.numpy(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("approach,stand,always", [(0.0, "camera_head", False), (0.3, "start", False),
                                                   (0.0, "start", True), (0.0, "camera_head", True)])
def test_target_aim_matches_reference_and_looks_at_the_point(approach, stand, always):
  """`target_aim` (JAX and torch, written apart): only the target's camera turns to put a frame's grounded
  point on its optical axis, only where that frame sees the target (everywhere with `target_aim_always`): the
  start frame's, about the camera's own centre; with `target_stand="start"` (or `always`), the start frame's if
  it sees the target else the most visible frame's, and with "start" from a centre `approach` of the way from
  the start camera to the point. Values and the gradient to the pose encodings agree, and none reaches the
  points or the visibility."""
  rng = np.random.default_rng(3)
  b, s = 7, 3
  rot = rng.normal(size=(b, s + 1, 4))
  pose = np.concatenate([rng.normal(size=(b, s + 1, 3)), rot, rng.uniform(0.5, 1.2, (b, s + 1, 2))], -1)
  pose = pose.astype(np.float32)
  point = rng.normal(scale=2.0, size=(b, s, 3)).astype(np.float32)
  vis = np.array([[0.9, 0.1, 0.8], [0.2, 0.1, 0.3], [0.7, 0.9, 0.0], [0.51, 0.0, 0.0], [0.3, 0.6, 0.95],
                  [0.99, 0.0, 0.0], [0.1, 0.8, 0.2]], np.float32)
  got = np.asarray(I.aim_target(jnp.asarray(pose), jnp.asarray(point), jnp.asarray(vis), approach, stand, always))
  t_pose = torch.from_numpy(pose).requires_grad_(True)
  t_point, t_vis = torch.from_numpy(point).requires_grad_(True), torch.from_numpy(vis).requires_grad_(True)
  ref = TI.aim_target(t_pose, t_point, t_vis, approach, stand, always)
  assert rel_l2(got, ref.detach().numpy()) <= TOL
  best = stand == "start" or always
  frame = np.where(vis[:, 0] > I.AIM_VISIBILITY, 0, vis.argmax(1)) if best else np.zeros(b, int)
  chosen = point[np.arange(b), frame]
  on = np.ones(b, bool) if always else vis[np.arange(b), frame] > I.AIM_VISIBILITY
  assert on.sum() >= 3 and (always or (~on).sum() >= 1) and (not best or (frame[on] > 0).sum() >= 2)
  assert np.array_equal(got[~on], pose[~on]) and np.array_equal(got[:, :-1], pose[:, :-1])
  from ipjax import geometry
  w2c, _ = geometry.pose_encoding_to_extri_intri(got[:, -1].astype(np.float64), (48, 64))
  old, _ = geometry.pose_encoding_to_extri_intri(pose[:, -1].astype(np.float64), (48, 64))
  in_cam = geometry.transform_points(w2c, chosen[:, None].astype(np.float64))[:, 0]  # [B, 3] camera frame
  assert np.allclose(in_cam[on, :2], 0, atol=1e-4) and np.all(in_cam[on, 2] > 0)
  centre = approach * chosen if stand == "start" else geometry.camera_centers(old)
  assert np.allclose(geometry.camera_centers(w2c)[on], centre[on], atol=1e-4)
  weights = rng.normal(size=got.shape).astype(np.float32)
  aim = lambda p_, x_, v_: (I.aim_target(p_, x_, v_, approach, stand, always) * weights).sum()
  g = jax.grad(aim, argnums=(0, 1, 2))(jnp.asarray(pose), jnp.asarray(point), jnp.asarray(vis))
  (ref * torch.from_numpy(weights)).sum().backward()
  assert rel_l2(np.asarray(g[0]), t_pose.grad.numpy()) <= GRAD_TOL
  assert not np.any(np.asarray(g[1])) and not np.any(np.asarray(g[2]))
  assert t_point.grad is None or not t_point.grad.any()


# ----------------------------------------------------------------------------------------------- losses


def loss_batch(outputs: dict, seed: int, patch: int) -> dict[str, np.ndarray]:
  """Targets for every loss term over T = S + 1 frames: partial depth (one frame without), a target
  mask for sample 0 only, visibility mixed, a padded frame in the pose mask."""
  b, t, h, w = outputs["mask_logits"].shape
  rng = np.random.default_rng(seed)
  pose_mask = outputs["frame_mask"].numpy().copy()
  depth_mask = rng.random((b, t, h, w)) < 0.8
  depth_mask[0, 1] = False  # a frame without depth
  pose = outputs["pose_enc"].numpy()
  return {
      "pose_enc": (pose + 0.3 * rng.normal(size=pose.shape)).astype(np.float32), "pose_mask": pose_mask,
      "depth": (outputs["depth"].numpy()[..., 0] * rng.uniform(0.5, 1.5, (b, t, h, w))).astype(np.float32),
      "depth_mask": depth_mask,
      "world_points": (outputs["world_points"].numpy() + rng.normal(size=(b, t, h, w, 3))).astype(np.float32),
      "target_mask": rng.random((b, t, h, w)) < 0.3,
      "target_visible": rng.random((b, t)) < 0.7,
      "target_point": rng.random((b, t, 2)).astype(np.float32),
      "has_target_mask": np.array([True, False])[:b],
  }


TERMS = ("camera", "camera_T", "camera_R", "camera_FL", "depth", "depth_conf", "depth_reg", "depth_grad",
         "point", "point_conf", "point_reg", "point_grad", "heatmap", "visibility", "coord", "mask",
         "mask_bce", "mask_dice", "total")


def loss_outputs(want: dict) -> dict:
  keys = ("pose_enc_list", "depth", "depth_conf", "world_points", "world_points_conf", "grounding",
          "mask_logits")
  return {k: want[k] for k in keys}


LOSS_SWITCHES = L.LossConfig(target_centre=True, rotation_sign_invariant=True)


def flip_quaternions(pose_enc: np.ndarray, seed: int) -> np.ndarray:
  """Ground truth with about half its quaternions negated (the same rotations), so that a sign-invariant R
  term takes the flipped branch there and the plain one elsewhere."""
  flip = np.random.default_rng(seed).random(pose_enc.shape[:-1]) < 0.5
  out = pose_enc.copy()
  out[..., 3:7] = np.where(flip[..., None], -out[..., 3:7], out[..., 3:7])
  return out


@pytest.mark.slow
@pytest.mark.parametrize("sparse_depth,cfg", [(False, L.LossConfig()), (True, L.LossConfig()),
                                               (False, LOSS_SWITCHES)])
def test_loss_terms_match_reference(results, sparse_depth, cfg):
  """Each loss term, JAX against torch, on the same outputs (the reference's) and targets. With sparse
  depth fewer than 1000 pixels are valid, so the quantile filter's other branch runs; with the camera
  loss's switches on, half the ground-truth quaternions are negated."""
  _, _, _, want = results("three_frames_padded")
  patch = TINY.geometry.patch_size
  batch = loss_batch(want, seed=7, patch=patch)
  if sparse_depth:
    batch["depth_mask"] &= np.random.default_rng(8).random(batch["depth_mask"].shape) < 0.01
  if cfg.rotation_sign_invariant:
    batch["pose_enc"] = flip_quaternions(batch["pose_enc"], seed=9)
  outputs = loss_outputs(want)
  t_total, t_metrics = TL.total_loss(outputs, {k: torch.from_numpy(v) for k, v in batch.items()}, cfg, patch)
  j_outputs = jax.tree.map(lambda v: jnp.asarray(v.numpy()), outputs)
  jax_loss = jax.jit(functools.partial(L.total_loss, cfg=cfg, patch=patch))
  _, j_metrics = jax_loss(j_outputs, batch)
  assert set(j_metrics) == set(t_metrics) == set(TERMS)
  errors = {k: rel_l2(j_metrics[k], t_metrics[k].numpy()) for k in t_metrics}
  assert max(errors.values()) <= TOL, {k: f"{v:.1e}" for k, v in errors.items() if v > TOL}
  assert all(float(v) != 0.0 for k, v in t_metrics.items()), t_metrics  # every term is supervised here
  # Missing supervision contributes nothing: no target mask at all makes the mask and grounding terms 0.
  none = dict(batch, has_target_mask=np.zeros_like(batch["has_target_mask"]))
  _, t_none = TL.total_loss(outputs, {k: torch.from_numpy(v) for k, v in none.items()}, cfg, patch)
  _, j_none = jax_loss(j_outputs, none)
  for k in ("mask", "mask_bce", "heatmap", "visibility", "coord"):
    assert float(t_none[k]) == 0.0 and float(j_none[k]) == 0.0, k
  assert rel_l2(j_none["total"], t_none["total"].numpy()) <= TOL


@pytest.mark.parametrize("target_centre", [False, True])
@pytest.mark.parametrize("sign_invariant", [False, True])
def test_camera_loss_switches_match_reference(target_centre, sign_invariant):
  """camera_loss with each combination of its two switches, JAX against torch (cheap: random encodings),
  and each switch changes the term it names (and no other)."""
  rng = np.random.default_rng(11)
  b, t, n = 3, 4, 4
  gt = rng.normal(size=(b, t, 9)).astype(np.float32)
  gt[..., :3] *= 3.0
  preds = [(gt + rng.normal(scale=0.5, size=gt.shape)).astype(np.float32) for _ in range(n)]
  gt = flip_quaternions(gt, seed=12)
  mask = np.array([[True] * t, [True, True, False, True], [True, False, False, True]])
  cfg = L.LossConfig(target_centre=target_centre, rotation_sign_invariant=sign_invariant)
  got = jax.jit(functools.partial(L.camera_loss, cfg=cfg))(preds, gt, mask)
  t_preds, t_gt, t_mask = [torch.from_numpy(p) for p in preds], torch.from_numpy(gt), torch.from_numpy(mask)
  want = TL.camera_loss(t_preds, t_gt, t_mask, cfg)
  assert set(got) == set(want) == {"camera", "camera_T", "camera_R", "camera_FL"}
  errors = {k: rel_l2(got[k], want[k].numpy()) for k in want}
  assert max(errors.values()) <= TOL, errors
  plain = TL.camera_loss(t_preds, t_gt, t_mask, L.LossConfig())
  for key, on in (("camera_T", target_centre), ("camera_R", sign_invariant)):
    assert (abs(float(want[key] - plain[key])) > 1e-3) == on, key
  assert torch.equal(want["camera_FL"], plain["camera_FL"])


def test_camera_centre_matches_the_rotation_matrix():
  """The torch centre (conjugate-quaternion rotation) is -R^T t with R from ipjax.geometry.quat_to_mat,
  for unnormalised quaternions of either sign."""
  from ipjax import geometry
  rng = np.random.default_rng(13)
  enc = rng.normal(size=(5, 9)).astype(np.float32)
  rot = np.asarray(geometry.quat_to_mat(enc[:, 3:7]), np.float64)
  want = -np.einsum("nji,nj->ni", rot, enc[:, :3].astype(np.float64))
  got = TL.camera_centre(torch.from_numpy(enc)).numpy()
  assert rel_l2(got, want) <= TOL
  assert np.allclose(TL.camera_centre(torch.from_numpy(np.concatenate(
      [enc[:, :3], -enc[:, 3:7], enc[:, 7:]], axis=1))).numpy(), got, atol=1e-5)


# ----------------------------------------------------------------------------------------------- gradients

# Gradients that are zero in exact arithmetic (the heatmap is a softmax, so a constant shift of its logits,
# which is all these biases can do, changes nothing); both sides hold rounding noise there.
ZERO_GRADIENTS = ("grounding_head.heatmap.bias", "grounding_head.norm.bias")


def torch_grads(module: torch.nn.Module) -> dict[str, np.ndarray]:
  return {k: (p.grad.numpy().copy() if p.grad is not None else np.zeros(tuple(p.shape), np.float32))
          for k, p in module.named_parameters()}


def check_gradients(got: dict, want: dict, min_fraction: float) -> None:
  scale = np.sqrt(sum(float(np.sum(np.square(v, dtype=np.float64))) for v in want.values()))
  for k in ZERO_GRADIENTS:
    if k in want:
      assert np.linalg.norm(got[k]) < 1e-5 * scale and np.linalg.norm(want[k]) < 1e-5 * scale, k
  errors = {k: rel_l2(got[k], want[k]) for k in want if k not in ZERO_GRADIENTS and np.any(want[k])}
  assert len(errors) >= min_fraction * len(want)
  # Backpropagation through the perturbed (large-LayerScale) network amplifies float32 rounding: the
  # earliest blocks' gradients differ by up to ~3e-5 where the outputs differ by ~1e-6.
  assert max(errors.values()) <= GRAD_TOL, {k: f"{v:.1e}" for k, v in errors.items() if v > GRAD_TOL}
  assert all(not np.any(got[k]) for k in want if not np.any(want[k]))  # e.g. DINOv2's unused mask_token


@pytest.mark.slow
def test_gradients_match_reference_without_camera_loss():
  """Every parameter's gradient of the training loss (camera term off, see the next test), one frame."""
  from flax import nnx

  case = CASES["one_frame"]
  ref, model = pair(case.cfg)
  images, mask, kv = make_inputs(case, seed=3)
  patch = case.cfg.geometry.patch_size
  with torch.no_grad():
    batch = loss_batch(ref(*torch_inputs(images, mask, kv)), seed=4, patch=patch)
  cfg = L.LossConfig(camera=0.0)
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  def loss(params):
    return L.total_loss(nnx.merge(graphdef, params, rest)(images, mask, kv), batch, cfg, patch)[0]

  grads = jax.jit(jax.grad(loss))(params)
  flat = {tuple(str(p) for p in path): np.asarray(v) for path, v in nnx.to_flat_state(grads)}
  ref.zero_grad(set_to_none=True)
  t_batch = {k: torch.from_numpy(v) for k, v in batch.items()}
  total, _ = TL.total_loss(ref(*torch_inputs(images, mask, kv)), t_batch, cfg, patch)
  total.backward()
  key_map, _ = key_maps(case.cfg)
  # (min_fraction: the camera head gets no gradient without the camera term.)
  check_gradients(flax_to_torch(key_map, flat), torch_grads(ref), min_fraction=0.8)


def test_camera_head_gradients_match_vggt():
  """The camera loss's gradient through the camera head alone (cheap: the head on random tokens)."""
  from flax import nnx
  case = CASES["one_frame"]
  ref, model = pair(case.cfg)
  rng = np.random.default_rng(5)
  c2 = 2 * case.cfg.geometry.embed_dim
  tokens = rng.normal(size=(2, 3, 4, c2)).astype(np.float32)  # only token 0 (the camera token) is read
  gt = rng.normal(size=(2, 3, 9)).astype(np.float32)
  frames = np.array([[True, True, True], [True, False, True]])
  cfg = L.LossConfig()
  graphdef, params, rest = nnx.split(model.camera_head, nnx.Param, ...)

  def loss(params, tokens):
    poses = nnx.merge(graphdef, params, rest)(tokens, frames)
    return L.camera_loss(poses, gt, frames, cfg)["camera"]

  g_params, g_tokens = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, tokens)
  head = ref.camera_head
  head.zero_grad(set_to_none=True)
  t_tokens = torch.from_numpy(tokens).requires_grad_(True)
  TL.camera_loss(head(t_tokens, torch.from_numpy(frames)), torch.from_numpy(gt), torch.from_numpy(frames),
                 cfg)["camera"].backward()
  assert rel_l2(g_tokens, t_tokens.grad.numpy()) <= GRAD_TOL
  head_maps = [m for m in key_maps(case.cfg)[0] if m.torch_key.startswith("camera_head.")]
  flat = {("camera_head",) + tuple(str(p) for p in path): np.asarray(v)
          for path, v in nnx.to_flat_state(g_params)}
  got = {k.removeprefix("camera_head."): v for k, v in flax_to_torch(head_maps, flat).items()}
  check_gradients(got, torch_grads(head), min_fraction=0.95)


# ----------------------------------------------------------------------------------------------- hypotheses

HYPOTHESIS_TERMS = tuple(t for t in TERMS if t != "total") + ("hypothesis_score", "total")


@pytest.mark.slow
@pytest.mark.parametrize("cfg", [L.LossConfig(), L.LossConfig(target_centre=True, rotation_sign_invariant=True,
                                                                hypothesis_relax=0.0)])
def test_hypotheses_loss_matches_reference(results, cfg):
  """The best-of-K loss, JAX against torch, on the K = 2 case's reference outputs; its two hypotheses differ
  and the case's ground truth makes each of them the winner somewhere, so the choice is exercised."""
  _, _, _, want = results("hypotheses")
  hyps = want["target_hypotheses"].numpy()
  assert rel_l2(hyps[:, 0], hyps[:, 1]) > 1e-2
  patch = HYPOTHESES.geometry.patch_size
  batch = loss_batch(want, seed=7, patch=patch)
  batch["pose_enc"][:, -1] = hyps[np.arange(len(hyps)), [0, 1]]  # sample 0's winner is hypothesis 0, 1's is 1
  if cfg.rotation_sign_invariant:
    batch["pose_enc"] = flip_quaternions(batch["pose_enc"], seed=9)
  outputs = {**loss_outputs(want), **{k: want[k] for k in ("target_hypotheses_list", "target_scores")}}
  _, t_metrics = TL.total_loss(outputs, {k: torch.from_numpy(v) for k, v in batch.items()}, cfg, patch)
  j_outputs = jax.tree.map(lambda v: jnp.asarray(v.numpy()), outputs)
  _, j_metrics = jax.jit(functools.partial(L.total_loss, cfg=cfg, patch=patch))(j_outputs, batch)
  assert set(j_metrics) == set(t_metrics) == set(HYPOTHESIS_TERMS)
  errors = {k: rel_l2(j_metrics[k], t_metrics[k].numpy()) for k in t_metrics}
  assert max(errors.values()) <= TOL, {k: f"{v:.1e}" for k, v in errors.items() if v > TOL}
  scores = want["target_scores"].numpy().astype(np.float64)
  log_p = scores - np.log(np.exp(scores).sum(1, keepdims=True))
  assert np.isclose(float(t_metrics["hypothesis_score"]), -(log_p[0, 0] + log_p[1, 1]) / 2, rtol=1e-5)


def test_hypotheses_gradients_match_reference():
  """The best-of-K camera and score loss's gradients through the camera head, the hypothesis tokens and the
  score layer, JAX against torch (cheap: the head on random tokens, K = 2, no aim)."""
  from flax import nnx
  cfg = IPerceiveConfig.tiny(target_hypotheses=2)
  ref, model = pair(cfg)
  rng = np.random.default_rng(6)
  c2 = 2 * cfg.geometry.embed_dim
  tokens = rng.normal(size=(3, 3, 4, c2)).astype(np.float32)  # [B, S+1, P, 2C]; token 0 is read
  frames = np.array([[True, True], [True, False], [True, True]])
  full = np.concatenate([frames, np.ones((3, 1), bool)], 1)
  gt = rng.normal(size=(3, 3, 9)).astype(np.float32)
  loss_cfg = L.LossConfig(hypothesis_score=1.0)
  parts = ("camera_head", "hypothesis_token", "hypothesis_score")
  graphdef, params, rest = nnx.split(model, nnx.Param, ...)

  def loss(params, tokens):
    out = nnx.merge(graphdef, params, rest)._hypotheses({}, tokens, frames, full)
    m = L.hypotheses_camera_loss(out["pose_enc_list"], out["target_hypotheses_list"], out["target_scores"], gt,
                                 full, loss_cfg)
    return m["camera"] + m["hypothesis_score"]

  g_params, g_tokens = jax.jit(jax.grad(loss, argnums=(0, 1)))(params, tokens)
  ref.zero_grad(set_to_none=True)
  t_tokens = torch.from_numpy(tokens).requires_grad_(True)
  out = ref._hypotheses({}, t_tokens, torch.from_numpy(frames))
  m = TL.hypotheses_camera_loss(out["pose_enc_list"], out["target_hypotheses_list"], out["target_scores"],
                                torch.from_numpy(gt), torch.from_numpy(full), loss_cfg)
  (m["camera"] + m["hypothesis_score"]).backward()
  assert rel_l2(g_tokens, t_tokens.grad.numpy()) <= GRAD_TOL
  maps = [m for m in key_maps(cfg)[0] if m.torch_key.startswith(parts)]
  flat = {tuple(str(p) for p in path): np.asarray(v) for path, v in nnx.to_flat_state(g_params)
          if str(path[0]) in parts}
  want = {k: v for k, v in torch_grads(ref).items() if k.startswith(parts)}
  got = flax_to_torch(maps, flat)
  assert np.any(want["hypothesis_token"]) and np.any(want["hypothesis_score.weight"])
  check_gradients(got, want, min_fraction=0.95)
