"""VGGT's DPT head (depth and point maps), NHWC.

Per level k: tokens of layer `dpt_layers[k]` (patches only) -> LayerNorm -> 1x1 conv to
`out_channels[k]` -> + UV sin-cos embedding -> resize (ConvT x4, ConvT x2, identity, 3x3 stride-2
conv) -> RefineNet fusion from coarse to fine with align-corners bilinear upsampling -> output_conv1
-> bilinear to (H, W) -> + UV embedding -> output_conv2 -> activation.

Parity traps of VGGT's DPT head handled here: bilinear resizes use align_corners=True (a
custom matrix resize; jax.image.resize uses half-pixel centres); the stride-2 conv pads (1, 1)
explicitly; the residual conv unit's skip is relu(x) because PyTorch's ReLU there is in-place; the
UV embedding uses float64 frequencies (computed in numpy at trace time, it depends only on shapes).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ipjax.model.config import GeometryConfig
from ipjax.model.layers import layer_norm

Array = jax.Array


def conv(cin: int, cout: int, k: int, rngs: nnx.Rngs, stride: int = 1, bias: bool = True) -> nnx.Conv:
  pad = (k - 1) // 2
  return nnx.Conv(cin, cout, (k, k), strides=(stride, stride), padding=((pad, pad), (pad, pad)),
                  use_bias=bias, rngs=rngs)


class Identity(nnx.Module):
  def __call__(self, x: Array) -> Array:
    return x


class StridedConvTranspose(nnx.Module):
  """ConvTranspose2d with kernel == stride (no overlap): a matmul and a depth-to-space.

  `kernel [k, k, Cin, Cout]`; out[i*k + a, j*k + b] = x[i, j] @ kernel[a, b] + bias.
  """

  def __init__(self, channels: int, k: int, *, rngs: nnx.Rngs):
    self.k = k
    init = nnx.initializers.lecun_normal()
    self.kernel = nnx.Param(init(rngs.params(), (k, k, channels, channels), jnp.float32))
    self.bias = nnx.Param(jnp.zeros((channels,), jnp.float32))

  def __call__(self, x: Array) -> Array:
    n, h, w, _ = x.shape
    y = jnp.einsum("nijc,abco->niajbo", x, self.kernel[...])
    return y.reshape(n, h * self.k, w * self.k, -1) + self.bias[...]


@functools.lru_cache(maxsize=64)
def _align_corners_matrix(n_in: int, n_out: int) -> np.ndarray:
  """`[n_out, n_in]` linear-interpolation weights with align_corners=True."""
  m = np.zeros((n_out, n_in), np.float64)
  if n_out == 1 or n_in == 1:
    m[:, 0] = 1.0
    return m.astype(np.float32)
  src = np.arange(n_out, dtype=np.float64) * (n_in - 1) / (n_out - 1)
  lo = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
  hi = np.minimum(lo + 1, n_in - 1)
  frac = src - lo
  m[np.arange(n_out), lo] += 1.0 - frac
  m[np.arange(n_out), hi] += frac
  return m.astype(np.float32)


def resize_bilinear_align_corners(x: Array, size: tuple[int, int]) -> Array:
  """`[N, H, W, C]` -> `[N, h, w, C]`, torch `interpolate(mode="bilinear", align_corners=True)`."""
  my = jnp.asarray(_align_corners_matrix(x.shape[1], size[0]))
  mx = jnp.asarray(_align_corners_matrix(x.shape[2], size[1]))
  x = jnp.einsum("yh,nhwc->nywc", my, x)
  return jnp.einsum("xw,nywc->nyxc", mx, x)


@functools.lru_cache(maxsize=64)
def uv_embedding(channels: int, h: int, w: int, aspect: float, ratio: float = 0.1) -> np.ndarray:
  """VGGT's sin-cos embedding of a UV grid spanning the image diagonal, `[h, w, channels] * ratio`.

  First C/2 channels encode x, last C/2 encode y; each half is [sin(p*omega), cos(p*omega)] with
  omega_k = 100^(-k / (C/4)).
  """
  diag = (aspect ** 2 + 1.0) ** 0.5
  span_x, span_y = aspect / diag, 1.0 / diag
  xs = np.linspace(-span_x * (w - 1) / w, span_x * (w - 1) / w, w, dtype=np.float32).astype(np.float64)
  ys = np.linspace(-span_y * (h - 1) / h, span_y * (h - 1) / h, h, dtype=np.float32).astype(np.float64)
  quarter = channels // 4
  omega = 1.0 / 100.0 ** (np.arange(quarter, dtype=np.float64) / quarter)

  def sincos(p: np.ndarray) -> np.ndarray:
    ang = p[:, None] * omega[None, :]
    return np.concatenate([np.sin(ang), np.cos(ang)], axis=-1).astype(np.float32)

  ex = sincos(np.tile(xs, h))  # row-major over (y, x)
  ey = sincos(np.repeat(ys, w))
  return (np.concatenate([ex, ey], axis=-1).reshape(h, w, channels) * np.float32(ratio)).astype(np.float32)


def add_uv_embedding(x: Array, aspect: float) -> Array:
  _, h, w, c = x.shape
  return x + jnp.asarray(uv_embedding(c, h, w, float(aspect)))


class ResidualConvUnit(nnx.Module):
  def __init__(self, features: int, *, rngs: nnx.Rngs):
    self.conv1 = conv(features, features, 3, rngs)
    self.conv2 = conv(features, features, 3, rngs)

  def __call__(self, x: Array) -> Array:
    x = jax.nn.relu(x)  # in-place in PyTorch: the skip below adds the rectified input
    return self.conv2(jax.nn.relu(self.conv1(x))) + x


class FeatureFusionBlock(nnx.Module):
  def __init__(self, features: int, *, has_residual: bool, rngs: nnx.Rngs):
    self.resConfUnit1 = ResidualConvUnit(features, rngs=rngs) if has_residual else None
    self.resConfUnit2 = ResidualConvUnit(features, rngs=rngs)
    self.out_conv = conv(features, features, 1, rngs)

  def __call__(self, x: Array, skip: Array | None, size: tuple[int, int]) -> Array:
    if self.resConfUnit1 is not None:
      x = x + self.resConfUnit1(skip)
    x = self.resConfUnit2(x)
    return self.out_conv(resize_bilinear_align_corners(x, size))


class Scratch(nnx.Module):
  def __init__(self, features: int, out_channels: tuple[int, ...], output_dim: int, *, rngs: nnx.Rngs):
    self.layer1_rn = conv(out_channels[0], features, 3, rngs, bias=False)
    self.layer2_rn = conv(out_channels[1], features, 3, rngs, bias=False)
    self.layer3_rn = conv(out_channels[2], features, 3, rngs, bias=False)
    self.layer4_rn = conv(out_channels[3], features, 3, rngs, bias=False)
    self.refinenet1 = FeatureFusionBlock(features, has_residual=True, rngs=rngs)
    self.refinenet2 = FeatureFusionBlock(features, has_residual=True, rngs=rngs)
    self.refinenet3 = FeatureFusionBlock(features, has_residual=True, rngs=rngs)
    self.refinenet4 = FeatureFusionBlock(features, has_residual=False, rngs=rngs)
    self.output_conv1 = conv(features, features // 2, 3, rngs)
    # output_conv2 = Sequential(conv3x3 -> 32, ReLU, conv1x1 -> output_dim); indices 0 and 2 hold weights.
    self.output_conv2 = nnx.Dict({"0": conv(features // 2, 32, 3, rngs), "2": conv(32, output_dim, 1, rngs)})


class DPTHead(nnx.Module):
  """layers {idx: `[B, S, P, 2C]`} -> (values `[B, S, H, W, D-1]`, confidence `[B, S, H, W]`).

  `activation` is "exp" (depth) or "inv_log" (points); confidence is 1 + exp(c).
  """

  def __init__(self, cfg: GeometryConfig, output_dim: int, activation: str, *, rngs: nnx.Rngs):
    dim_in = 2 * cfg.embed_dim
    oc = cfg.dpt_out_channels
    self.cfg = cfg
    self.activation = activation
    self.norm = layer_norm(dim_in, 1e-5, rngs)
    self.projects = nnx.List([conv(dim_in, c, 1, rngs) for c in oc])
    self.resize_layers = nnx.List([
        StridedConvTranspose(oc[0], 4, rngs=rngs), StridedConvTranspose(oc[1], 2, rngs=rngs), Identity(),
        conv(oc[3], oc[3], 3, rngs, stride=2)])
    self.scratch = Scratch(cfg.dpt_features, oc, output_dim, rngs=rngs)

  def __call__(self, layers: dict[int, Array], image_hw: tuple[int, int],
               patch_start: int | None = None) -> tuple[Array, Array]:
    """`patch_start`: index of the first patch token in a frame (default: after camera + registers)."""
    cfg = self.cfg
    patch_start = cfg.patch_start_idx if patch_start is None else patch_start
    hh, ww = image_hw
    h, w = hh // cfg.patch_size, ww // cfg.patch_size
    aspect = ww / hh
    feats = []
    for k, idx in enumerate(cfg.dpt_layers):
      x = layers[idx][:, :, patch_start:].astype(jnp.float32)
      b, s = x.shape[:2]
      x = self.norm(x).reshape(b * s, h, w, -1)
      x = add_uv_embedding(self.projects[k](x), aspect)
      feats.append(self.resize_layers[k](x))
    sc = self.scratch
    l1, l2, l3, l4 = sc.layer1_rn(feats[0]), sc.layer2_rn(feats[1]), sc.layer3_rn(feats[2]), sc.layer4_rn(feats[3])
    out = sc.refinenet4(l4, None, l3.shape[1:3])
    out = sc.refinenet3(out, l3, l2.shape[1:3])
    out = sc.refinenet2(out, l2, l1.shape[1:3])
    out = sc.refinenet1(out, l1, (2 * l1.shape[1], 2 * l1.shape[2]))
    out = sc.output_conv1(out)
    out = add_uv_embedding(resize_bilinear_align_corners(out, (hh, ww)), aspect)
    out = sc.output_conv2["2"](jax.nn.relu(sc.output_conv2["0"](out)))
    out = out.reshape(b, s, hh, ww, -1)
    values, conf = out[..., :-1], out[..., -1]
    if self.activation == "exp":
      values = jnp.exp(values)
    elif self.activation == "inv_log":
      values = jnp.sign(values) * jnp.expm1(jnp.abs(values))
    else:
      raise ValueError(f"unknown DPT activation {self.activation!r}")
    return values, 1.0 + jnp.exp(conf)
