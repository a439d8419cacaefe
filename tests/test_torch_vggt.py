"""Tests of the PyTorch reference of VGGT (convert/torch_vggt.py).

Full-size key/shape/parameter-count checks run on the meta device (no memory). The tricky numerics (RoPE,
pos-embed interpolation, UV embedding, residual units, camera modulation order) are checked against
independent formulations written here. `test_matches_upstream_vggt` compares against the released VGGT
code when VGGT_SRC points at a checkout of it (a folder holding the `vggt` package); it is skipped otherwise.
"""

from __future__ import annotations

import math
import os
import sys
from functools import partial

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from convert.torch_vggt import (
    ResidualConvUnit, VGGTReference, activate_pose, apply_rope_2d, first_frame_slot, interpolate_pos_embed,
    load_state_dict_file, load_strict, perturb_, perturbed_state_dict, rope_2d_tables, save_state_dict,
    token_positions, uv_pos_embed,
)
from ipjax.model.config import GeometryConfig

TINY = GeometryConfig.tiny()
OUTPUT_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf")


@pytest.fixture(scope="module")
def tiny_model() -> VGGTReference:
  model = VGGTReference(TINY)
  model.load_state_dict(perturbed_state_dict(TINY, seed=0))
  return model.eval()


def rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
  return ((a - b).norm() / b.norm()).item()


# ----------------------------------------------------------------------------------------------------------
# Full-size layout (VGGT-1B's released state_dict), on the meta device.


def _block_shapes(prefix: str, d: int, hidden: int, qk_head_dim: int | None) -> dict[str, tuple]:
  s = {
      "norm1.weight": (d,), "norm1.bias": (d,), "attn.qkv.weight": (3 * d, d), "attn.qkv.bias": (3 * d,),
      "attn.proj.weight": (d, d), "attn.proj.bias": (d,), "ls1.gamma": (d,), "norm2.weight": (d,),
      "norm2.bias": (d,), "mlp.fc1.weight": (hidden, d), "mlp.fc1.bias": (hidden,),
      "mlp.fc2.weight": (d, hidden), "mlp.fc2.bias": (d,), "ls2.gamma": (d,),
  }
  if qk_head_dim:
    s.update({f"attn.{n}_norm.{p}": (qk_head_dim,) for n in "qk" for p in ("weight", "bias")})
  return {prefix + k: v for k, v in s.items()}


def _dpt_shapes(prefix: str, out_dim: int) -> dict[str, tuple]:
  s = {"norm.weight": (2048,), "norm.bias": (2048,)}
  for k, c in enumerate((256, 512, 1024, 1024)):
    s[f"projects.{k}.weight"], s[f"projects.{k}.bias"] = (c, 2048, 1, 1), (c,)
  s.update({"resize_layers.0.weight": (256, 256, 4, 4), "resize_layers.0.bias": (256,),
            "resize_layers.1.weight": (512, 512, 2, 2), "resize_layers.1.bias": (512,),
            "resize_layers.3.weight": (1024, 1024, 3, 3), "resize_layers.3.bias": (1024,)})
  for k, c in enumerate((256, 512, 1024, 1024)):
    s[f"scratch.layer{k + 1}_rn.weight"] = (256, c, 3, 3)
  for r in (1, 2, 3, 4):
    units = ("resConfUnit2",) if r == 4 else ("resConfUnit1", "resConfUnit2")
    for u in units:
      for conv in ("conv1", "conv2"):
        s[f"scratch.refinenet{r}.{u}.{conv}.weight"] = (256, 256, 3, 3)
        s[f"scratch.refinenet{r}.{u}.{conv}.bias"] = (256,)
    s[f"scratch.refinenet{r}.out_conv.weight"] = (256, 256, 1, 1)
    s[f"scratch.refinenet{r}.out_conv.bias"] = (256,)
  s.update({"scratch.output_conv1.weight": (128, 256, 3, 3), "scratch.output_conv1.bias": (128,),
            "scratch.output_conv2.0.weight": (32, 128, 3, 3), "scratch.output_conv2.0.bias": (32,),
            "scratch.output_conv2.2.weight": (out_dim, 32, 1, 1), "scratch.output_conv2.2.bias": (out_dim,)})
  return {prefix + k: v for k, v in s.items()}


def vggt1b_shapes() -> dict[str, tuple]:
  """The non-track state_dict of VGGT-1B, written out from the spec's key table."""
  e = {"aggregator.camera_token": (1, 2, 1, 1024), "aggregator.register_token": (1, 2, 4, 1024),
       "aggregator.patch_embed.cls_token": (1, 1, 1024),
       "aggregator.patch_embed.register_tokens": (1, 4, 1024),
       "aggregator.patch_embed.mask_token": (1, 1024), "aggregator.patch_embed.pos_embed": (1, 1370, 1024),
       "aggregator.patch_embed.patch_embed.proj.weight": (1024, 3, 14, 14),
       "aggregator.patch_embed.patch_embed.proj.bias": (1024,),
       "aggregator.patch_embed.norm.weight": (1024,), "aggregator.patch_embed.norm.bias": (1024,)}
  for i in range(24):
    e.update(_block_shapes(f"aggregator.patch_embed.blocks.{i}.", 1024, 4096, None))
    e.update(_block_shapes(f"aggregator.frame_blocks.{i}.", 1024, 4096, 64))
    e.update(_block_shapes(f"aggregator.global_blocks.{i}.", 1024, 4096, 64))
  for i in range(4):
    e.update(_block_shapes(f"camera_head.trunk.{i}.", 2048, 8192, None))
  e.update({"camera_head.token_norm.weight": (2048,), "camera_head.token_norm.bias": (2048,),
            "camera_head.trunk_norm.weight": (2048,), "camera_head.trunk_norm.bias": (2048,),
            "camera_head.empty_pose_tokens": (1, 1, 9), "camera_head.embed_pose.weight": (2048, 9),
            "camera_head.embed_pose.bias": (2048,), "camera_head.poseLN_modulation.1.weight": (6144, 2048),
            "camera_head.poseLN_modulation.1.bias": (6144,),
            "camera_head.pose_branch.fc1.weight": (1024, 2048),
            "camera_head.pose_branch.fc1.bias": (1024,), "camera_head.pose_branch.fc2.weight": (9, 1024),
            "camera_head.pose_branch.fc2.bias": (9,)})
  e.update(_dpt_shapes("depth_head.", 2))
  e.update(_dpt_shapes("point_head.", 4))
  return e


def test_full_size_state_dict_matches_vggt1b_layout():
  with torch.device("meta"):
    model = VGGTReference(GeometryConfig())
  sd = model.state_dict()
  expected = vggt1b_shapes()
  assert len(expected) == 1403 and len(sd) == 1403
  assert set(sd) == set(expected), (sorted(set(sd) - set(expected))[:5], sorted(set(expected) - set(sd))[:5])
  bad = {k: (tuple(v.shape), expected[k]) for k, v in sd.items() if tuple(v.shape) != expected[k]}
  assert not bad
  assert set(sd) == {k for k, _ in model.named_parameters()}  # no persistent buffers
  count = {p: sum(v.numel() for k, v in sd.items() if k.startswith(p + ".")) for p in
           ("aggregator", "camera_head", "depth_head", "point_head")}
  assert count == {"aggregator": 909_112_320, "camera_head": 216_174_610, "depth_head": 32_654_562,
                   "point_head": 32_654_628}
  assert sum(v.numel() for v in sd.values()) == 1_190_596_120


def test_heads_switch_off():
  cfg = GeometryConfig.tiny(camera_head=False, point_head=False)
  model = perturb_(VGGTReference(cfg), seed=1)
  assert not any(k.startswith(("camera_head.", "point_head.")) for k in model.state_dict())
  assert any(k.startswith("depth_head.") for k in model.state_dict())
  with torch.no_grad():
    out = model(torch.rand(2, 3, 28, 42))
  assert set(out) == {"intermediates", "depth", "depth_conf"}


# ----------------------------------------------------------------------------------------------------------
# Tricky pieces against independent formulations.


def test_rope_matches_per_channel_formula():
  rng = np.random.default_rng(0)
  B, heads, N, D, base = 2, 3, 7, 16, 100.0
  x = rng.standard_normal((B, heads, N, D))
  pos = rng.integers(0, 40, size=(N, 2))
  cos, sin = rope_2d_tables(torch.from_numpy(pos), D, base)
  got = apply_rope_2d(torch.from_numpy(x).float(), cos, sin).double().numpy()
  half, quarter = D // 2, D // 4
  want = np.empty_like(x)
  for c in range(D):
    axis, i = divmod(c, half)  # axis 0: rotated by y (first half), 1: by x
    j = i % quarter
    theta = base ** (-2.0 * j / half)
    ang = pos[:, axis] * theta  # [N]
    partner = c + quarter if i < quarter else c - quarter
    sign = -1.0 if i < quarter else 1.0
    want[..., c] = x[..., c] * np.cos(ang) + sign * x[..., partner] * np.sin(ang)
  np.testing.assert_allclose(got, want, rtol=0, atol=2e-5)
  # Position (0, 0) (the special tokens) is the identity rotation.
  c0, s0 = rope_2d_tables(torch.zeros(1, 2, dtype=torch.long), D, base)
  xt = torch.from_numpy(x[:, :, :1]).float()
  assert torch.equal(apply_rope_2d(xt, c0, s0), xt)


def test_token_positions_and_first_frame_slot():
  pos = token_positions(2, 3, num_special=5)
  assert pos.dtype == torch.long
  assert pos[:5].eq(0).all()
  assert pos[5:].tolist() == [[1, 1], [1, 2], [1, 3], [2, 1], [2, 2], [2, 3]]
  tok = torch.arange(2 * 4 * 3, dtype=torch.float32).reshape(1, 2, 4, 3)
  out = first_frame_slot(tok, B=2, S=3).reshape(2, 3, 4, 3)
  for b in range(2):
    assert torch.equal(out[b, 0], tok[0, 0])
    assert torch.equal(out[b, 1], tok[0, 1]) and torch.equal(out[b, 2], tok[0, 1])


def _cubic_aa(x: np.ndarray, a: float = -0.5) -> np.ndarray:
  x = np.abs(x)
  inner = ((a + 2) * x - (a + 3)) * x * x + 1  # |x| < 1
  outer = (((x - 5) * x + 8) * x - 4) * a  # 1 <= |x| < 2
  return np.where(x < 1, inner, np.where(x < 2, outer, 0.0))


def _aa_bicubic_matrix(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] weights of antialiased bicubic resampling to a target size (PIL's scheme: the cubic with
  a = -0.5, its support stretched by the scale when downsampling, per-row normalised)."""
  scale = n_in / n_out
  support = 2.0 * max(scale, 1.0)
  inv = 1.0 / max(scale, 1.0)
  m = np.zeros((n_out, n_in))
  for i in range(n_out):
    center = scale * (i + 0.5)
    lo, hi = max(int(center - support + 0.5), 0), min(int(center + support + 0.5), n_in)
    j = np.arange(lo, hi)
    wts = _cubic_aa((j - center + 0.5) * inv)
    m[i, lo:hi] = wts / wts.sum()
  return m


@pytest.mark.parametrize("grid,h,w,square,resized", [
    (37, 37, 37, True, False),  # 518x518: VGGT skips the resize
    (37, 28, 37, False, True),  # 392x518: down along y only (37 -> 37 is still resampled)
    (37, 18, 18, True, True),  # 252x252: square but another patch count
    (37, 50, 74, False, True),  # upsampling
    (6, 4, 9, False, True),  # same patch count (36) but not square: resized, not skipped
])
def test_pos_embed_interpolation_rule(grid, h, w, square, resized):
  rng = np.random.default_rng(1)
  C = 5
  pe = rng.standard_normal((1, 1 + grid * grid, C)).astype(np.float32)
  got = interpolate_pos_embed(torch.from_numpy(pe), grid, h, w, square_image=square).numpy()
  assert got.shape == (1, 1 + h * w, C)
  if not resized:
    assert np.array_equal(got, pe)
    return
  my, mx = _aa_bicubic_matrix(grid, h), _aa_bicubic_matrix(grid, w)
  patch = pe[0, 1:].reshape(grid, grid, C).astype(np.float64)
  want = np.einsum("iy,yxc,jx->ijc", my, patch, mx).reshape(h * w, C)
  np.testing.assert_array_equal(got[0, 0], pe[0, 0])  # cls entry untouched
  np.testing.assert_allclose(got[0, 1:], want, rtol=0, atol=2e-5)


@pytest.mark.parametrize("h,w,channels,aspect", [(28, 37, 8, 518 / 392), (37, 37, 16, 1.0), (5, 3, 12, 0.6)])
def test_uv_pos_embed_formula(h, w, channels, aspect):
  got = uv_pos_embed(h, w, channels, aspect).numpy()
  assert got.shape == (channels, h, w) and got.dtype == np.float32
  diag = math.sqrt(aspect ** 2 + 1)
  q = channels // 4
  want = np.empty((channels, h, w))
  for r in range(h):
    for c in range(w):
      px = (aspect / diag) * (2 * c - (w - 1)) / w  # linspace(-sx (w-1)/w, sx (w-1)/w, w)[c]
      py = (1 / diag) * (2 * r - (h - 1)) / h
      for k in range(q):
        om = 100.0 ** (-k / q)
        want[k, r, c], want[q + k, r, c] = math.sin(px * om), math.cos(px * om)
        want[2 * q + k, r, c], want[3 * q + k, r, c] = math.sin(py * om), math.cos(py * om)
  np.testing.assert_allclose(got, 0.1 * want, rtol=0, atol=1e-7)


def test_residual_unit_adds_rectified_input():
  torch.manual_seed(0)
  unit = ResidualConvUnit(4)
  x = torch.randn(2, 4, 5, 6)
  x_before = x.clone()
  with torch.no_grad():
    got = unit(x)
    r = x.clamp(min=0)
    inner = F.conv2d(F.conv2d(r, unit.conv1.weight, unit.conv1.bias, padding=1).clamp(min=0),
                     unit.conv2.weight, unit.conv2.bias, padding=1)
  torch.testing.assert_close(got, inner + r, rtol=0, atol=1e-6)
  assert (got - (inner + x)).abs().max() > 0.1  # a plain x skip would differ: x has negatives
  assert torch.equal(x, x_before)  # the caller's tensor is not modified


def test_dpt_grid_sizes_non_square(tiny_model):
  """392x518: 28x37 patches -> levels 112x148, 56x74, 28x37, 14x19 (stride-2 conv, padding 1, ceil)."""
  sizes = {}
  head = tiny_model.depth_head

  def record(name):
    def hook(module, inputs, output):
      sizes[name] = tuple(output.shape[-2:])  # returns None: the output is kept
    return hook

  hooks = [head.resize_layers[k].register_forward_hook(record(k)) for k in range(4)]
  hooks.append(head.scratch.output_conv1.register_forward_hook(record("fused")))
  try:
    with torch.no_grad():
      out = tiny_model(torch.rand(1, 3, 392, 518))
  finally:
    for h in hooks:
      h.remove()
  assert sizes == {0: (112, 148), 1: (56, 74), 2: (28, 37), 3: (14, 19), "fused": (224, 296)}
  assert out["depth"].shape == (1, 1, 392, 518, 1)


def test_camera_modulation_order_and_accumulation(tiny_model):
  """With the modulation weight zeroed, (shift, scale, gate) are the bias chunks: gate 0 leaves the trunk
  input = token (whatever shift and scale); gate 1, scale -1 makes it token + shift. Every iteration then
  adds the same delta, so iteration k's pre-activation is (k+1) * the first one."""
  head = tiny_model.camera_head
  D = 2 * TINY.embed_dim
  inter = tiny_model.aggregator(torch.rand(1, 2, 3, 28, 42))[TINY.depth - 1]
  lin = head.poseLN_modulation[1]
  saved = (lin.weight.detach().clone(), lin.bias.detach().clone())
  g = torch.Generator().manual_seed(3)
  try:
    with torch.no_grad():
      lin.weight.zero_()
      tok = head.token_norm(inter[:, :, 0])

      def run(shift, scale, gate):
        lin.bias.copy_(torch.cat([shift, scale, gate]))
        return head(inter)

      a = run(torch.randn(D, generator=g), torch.randn(D, generator=g), torch.zeros(D))
      b = run(torch.randn(D, generator=g), torch.randn(D, generator=g), torch.zeros(D))
      shift = torch.randn(D, generator=g)
      c = run(shift, -torch.ones(D), torch.ones(D))
      raw_a = head.pose_branch(head.trunk_norm(head.trunk(tok)))
      raw_c = head.pose_branch(head.trunk_norm(head.trunk(tok + shift)))
  finally:
    with torch.no_grad():
      lin.weight.copy_(saved[0]), lin.bias.copy_(saved[1])
  assert len(a) == TINY.camera_iters
  for k in range(TINY.camera_iters):
    torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6)
    torch.testing.assert_close(a[k], activate_pose((k + 1) * raw_a), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(c[k], activate_pose((k + 1) * raw_c), rtol=1e-5, atol=1e-5)
  assert (c[0] - a[0]).abs().max() > 1e-2


def test_pose_activation():
  raw = torch.tensor([[-1.0, 2.0, -3.0, -0.5, 0.5, -0.1, 0.9, -0.2, 0.7]])
  want = torch.tensor([[-1.0, 2.0, -3.0, -0.5, 0.5, -0.1, 0.9, 0.0, 0.7]])
  assert torch.equal(activate_pose(raw), want)


# ----------------------------------------------------------------------------------------------------------
# Whole-model behaviour.


@pytest.mark.parametrize("S", [1, 3])
@pytest.mark.parametrize("H,W", [(518, 518), (392, 518)])
def test_tiny_forward_shapes_and_ranges(tiny_model, S, H, W):
  torch.manual_seed(S + H)
  images = torch.rand(S, 3, H, W)  # no batch axis: B = 1
  with torch.no_grad():
    out = tiny_model(images)
  P = TINY.patch_start_idx + (H // 14) * (W // 14)
  assert list(out["intermediates"]) == list(TINY.kept_layers)
  for t in out["intermediates"].values():
    assert t.shape == (1, S, P, 2 * TINY.embed_dim) and t.dtype == torch.float32
  assert out["pose_enc"].shape == (1, S, 9)
  assert len(out["pose_enc_list"]) == TINY.camera_iters and out["pose_enc_list"][-1] is out["pose_enc"]
  assert out["depth"].shape == (1, S, H, W, 1) and out["depth_conf"].shape == (1, S, H, W)
  assert out["world_points"].shape == (1, S, H, W, 3) and out["world_points_conf"].shape == (1, S, H, W)
  for k in OUTPUT_KEYS:
    assert torch.isfinite(out[k]).all() and out[k].dtype == torch.float32, k
  assert (out["depth"] > 0).all()
  assert (out["depth_conf"] >= 1).all() and (out["world_points_conf"] >= 1).all()
  assert (out["pose_enc"][..., 7:] >= 0).all()
  # The batched form gives the same numbers.
  with torch.no_grad():
    out5 = tiny_model(images[None])
  for k in OUTPUT_KEYS:
    torch.testing.assert_close(out5[k], out[k], rtol=0, atol=0)


def test_batch_elements_are_independent(tiny_model):
  torch.manual_seed(5)
  images = torch.rand(2, 3, 3, 28, 42)
  with torch.no_grad():
    both = tiny_model(images)
    one = tiny_model(images[1:])
  for k in OUTPUT_KEYS:
    torch.testing.assert_close(both[k][1:], one[k], rtol=1e-5, atol=1e-5)


def test_later_frames_are_permutation_equivariant(tiny_model):
  """Frames 1..S-1 share their special tokens and global attention has no frame index, so permuting them
  permutes every output; frame 0 (its own token slot) is unchanged."""
  torch.manual_seed(6)
  images = torch.rand(1, 4, 3, 28, 42)
  perm = [0, 3, 1, 2]
  with torch.no_grad():
    a = tiny_model(images)
    b = tiny_model(images[:, perm])
  for k in OUTPUT_KEYS:
    torch.testing.assert_close(b[k], a[k][:, perm], rtol=1e-4, atol=1e-5)
  torch.testing.assert_close(b["intermediates"][3], a["intermediates"][3][:, perm], rtol=1e-4, atol=1e-5)


def test_first_frame_slot_is_used_for_frame_zero_only():
  model = perturb_(VGGTReference(TINY), seed=2)
  images = torch.rand(1, 1, 3, 28, 42)
  with torch.no_grad():
    a = model(images)
    model.aggregator.camera_token[:, 1] += 1.0
    model.aggregator.register_token[:, 1] -= 1.0
    b = model(images)  # one frame: slot 1 is unused
    c = model(torch.cat([images, images], dim=1))
  for k in OUTPUT_KEYS:
    torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)
  assert rel_l2(c["pose_enc"][:, 1], c["pose_enc"][:, 0]) > 1e-2  # same image, other slot: another pose


def test_perturbed_weights_are_deterministic_and_move_every_path():
  a, b, c = perturbed_state_dict(TINY, 7), perturbed_state_dict(TINY, 7), perturbed_state_dict(TINY, 8)
  assert a.keys() == b.keys() == c.keys()
  assert all(torch.equal(a[k], b[k]) for k in a)
  assert all(not torch.equal(a[k], c[k]) for k in a)
  gammas = torch.cat([v for k, v in a.items() if k.endswith(".gamma")])
  assert abs(gammas.mean().item() - 0.3) < 0.01 and gammas.std().item() > 0.02
  assert all(v.abs().min() > 0 or v.numel() > 50 for k, v in a.items() if k.endswith(".bias"))
  assert all(v.std() > 0.05 for k, v in a.items() if k.endswith(".bias") and v.numel() >= 8)
  assert a["aggregator.camera_token"].std() > 0.5
  # Every head responds to the input (with VGGT's init the DPT outputs barely move, spec section 8.10).
  model = VGGTReference(TINY)
  model.load_state_dict(a)
  torch.manual_seed(0)
  with torch.no_grad():
    o1, o2 = model(torch.rand(2, 3, 56, 70)), model(torch.rand(2, 3, 56, 70))
  for k in OUTPUT_KEYS:
    assert rel_l2(o1[k], o2[k]) > 0.1, k


# ----------------------------------------------------------------------------------------------------------
# Files and strict loading.


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_from_file_round_trip(tmp_path, tiny_model, suffix):
  sd = dict(tiny_model.state_dict())
  sd["track_head.feature_extractor.norm.weight"] = torch.ones(3)  # an official checkpoint's extra head
  path = tmp_path / f"weights{suffix}"
  save_state_dict(sd, path)
  loaded = VGGTReference.from_file(path, TINY)
  images = torch.rand(2, 3, 28, 42)
  with torch.no_grad():
    a, b = tiny_model(images), loaded(images)
  for k in OUTPUT_KEYS:
    assert torch.equal(a[k], b[k]), k
  assert all(p.device.type == "cpu" for p in loaded.parameters())
  assert not loaded.aggregator.patch_embed.mask_token.requires_grad


def test_from_file_drops_disabled_heads(tmp_path, tiny_model):
  path = tmp_path / "w.safetensors"
  save_state_dict(tiny_model.state_dict(), path)
  model = VGGTReference.from_file(path, GeometryConfig.tiny(point_head=False))
  assert model.point_head is None
  with torch.no_grad():
    out = model(torch.rand(1, 3, 28, 42))
  assert "world_points" not in out and out["depth"].shape == (1, 1, 28, 42, 1)


def test_strict_load_lists_missing_unexpected_and_misshaped(tmp_path):
  sd = perturbed_state_dict(TINY, 0)
  del sd["camera_head.embed_pose.bias"]
  sd["aggregator.extra"] = torch.zeros(1)
  sd["depth_head.norm.weight"] = torch.zeros(3)
  with pytest.raises(ValueError, match=r"missing: camera_head\.embed_pose\.bias; "
                                       r"unexpected: aggregator\.extra; "
                                       r"mis-shaped: depth_head\.norm\.weight: file \(3,\) vs model \(64,\)"):
    load_strict(VGGTReference(TINY), sd)
  path = tmp_path / "not_a_state_dict.pt"
  torch.save({"model": {"a": torch.zeros(1)}}, path)
  with pytest.raises(ValueError, match="does not hold a state_dict"):
    load_state_dict_file(path)


# ----------------------------------------------------------------------------------------------------------
# Bad input.


@pytest.mark.parametrize("shape,match", [
    ((1, 2, 3, 30, 42), r"multiples of the patch size 14, got 30x42"),
    ((1, 2, 3, 28, 40), r"multiples of the patch size 14, got 28x40"),
    ((1, 2, 4, 28, 42), r"3 \(RGB\) channels"),
    ((2, 1, 28, 42, 3), r"3 \(RGB\) channels"),  # channels-last by mistake
    ((3, 28, 42), r"\[B, S, 3, H, W\] or \[S, 3, H, W\]"),
])
def test_bad_input_raises_clear_error(tiny_model, shape, match):
  with pytest.raises(ValueError, match=match):
    tiny_model(torch.rand(shape))


def test_integer_images_rejected(tiny_model):
  with pytest.raises(ValueError, match="floating point"):
    tiny_model(torch.zeros(1, 3, 28, 42, dtype=torch.uint8))


# ----------------------------------------------------------------------------------------------------------
# Against the released VGGT code (optional: VGGT_SRC=/path/to/checkout holding the `vggt` package).


def _upstream_vggt(cfg: GeometryConfig, src: str):
  sys.path.insert(0, src)
  try:
    from vggt.heads.camera_head import CameraHead
    from vggt.heads.dpt_head import DPTHead
    from vggt.layers.attention import MemEffAttention
    from vggt.layers.block import NestedTensorBlock
    from vggt.layers.vision_transformer import DinoVisionTransformer
    from vggt.models.aggregator import Aggregator
    from vggt.models.vggt import VGGT
  finally:
    sys.path.remove(src)
  C = cfg.embed_dim
  agg = Aggregator(img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=C, depth=cfg.depth,
                   num_heads=cfg.num_heads, mlp_ratio=cfg.mlp_ratio,
                   num_register_tokens=cfg.num_register_tokens,
                   patch_embed="conv", rope_freq=cfg.rope_base, init_values=cfg.layerscale_init,
                   cached_layer_indices=cfg.dpt_layers)
  # VGGT hard-wires ViT-L for "dinov2_vitl14_reg"; build the same DINOv2 class at the config's size, with the
  # arguments VGGT's Aggregator passes (antialias on, offset 0, no block chunks, LayerScale init 1).
  agg.patch_embed = DinoVisionTransformer(
      img_size=cfg.img_size, patch_size=cfg.patch_size, embed_dim=C, depth=cfg.dino_depth,
      num_heads=cfg.dino_heads, mlp_ratio=cfg.dino_mlp_ratio,
      block_fn=partial(NestedTensorBlock, attn_class=MemEffAttention), num_register_tokens=cfg.dino_registers,
      interpolate_antialias=True, interpolate_offset=0.0, block_chunks=0, init_values=1.0)
  model = VGGT.__new__(VGGT)
  torch.nn.Module.__init__(model)
  model.aggregator = agg
  model.camera_head = CameraHead(dim_in=2 * C, trunk_depth=cfg.camera_trunk_depth, num_heads=cfg.camera_heads,
                                 mlp_ratio=cfg.mlp_ratio, init_values=cfg.layerscale_init)
  dpt = dict(dim_in=2 * C, patch_size=cfg.patch_size, features=cfg.dpt_features,
             out_channels=list(cfg.dpt_out_channels), intermediate_layer_idx=list(cfg.dpt_layers))
  model.point_head = DPTHead(output_dim=4, activation="inv_log", conf_activation="expp1", **dpt)
  model.depth_head = DPTHead(output_dim=2, activation="exp", conf_activation="expp1", **dpt)
  model.track_head = None
  return model.eval()


needs_upstream = pytest.mark.skipif(not os.environ.get("VGGT_SRC"),
                                    reason="set VGGT_SRC to a VGGT checkout to compare with it")


@needs_upstream
@pytest.mark.parametrize("S,H,W", [(1, 518, 518), (3, 392, 518), (9, 28, 42)])  # 9 frames: DPT chunks of 8
def test_matches_upstream_vggt(tiny_model, S, H, W):
  upstream = _upstream_vggt(TINY, os.environ["VGGT_SRC"])
  upstream.load_state_dict(tiny_model.state_dict(), strict=True)  # our export loads into VGGT, strictly
  torch.manual_seed(S)
  images = torch.rand(1, S, 3, H, W)
  with torch.no_grad():
    ours, ref = tiny_model(images), upstream(images)
    ref_inter, _ = upstream.aggregator(images)
  for k in OUTPUT_KEYS:
    torch.testing.assert_close(ours[k], ref[k], rtol=1e-6, atol=1e-6)
  for a, b in zip(ours["pose_enc_list"], ref["pose_enc_list"]):
    torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
  for i, t in ours["intermediates"].items():
    torch.testing.assert_close(t, ref_inter[i], rtol=1e-6, atol=1e-6)


@needs_upstream
def test_full_size_layout_matches_upstream_vggt(monkeypatch):
  # DINOv2's constructor calls .item() on a torch.linspace (drop-path rates), which the meta device refuses.
  linspace = torch.linspace
  monkeypatch.setattr(torch, "linspace", lambda *a, **k: linspace(*a, **{**k, "device": "cpu"}))
  sys.path.insert(0, os.environ["VGGT_SRC"])
  try:
    from vggt.models.vggt import VGGT
  finally:
    sys.path.remove(os.environ["VGGT_SRC"])
  with torch.device("meta"):
    ref = VGGT(enable_track=False).state_dict()
    ours = VGGTReference(GeometryConfig()).state_dict()
  assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in ref.items()}
