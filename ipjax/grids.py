"""Grid maths shared by the data, the model and the VLM: the geometric resize rule, the VLM image
policy, the one mapping between VLM image tokens and geometric patches, and patch-centre coordinates.

This module sits below every package (it imports only jax and numpy), so the loader, the model and the
VLM read one definition of each rule.

Two pathways look at the same stored frame (uint8 [H, W, 3], the `Sample.images` resolution):

- the VLM (Qwen3-VL) resizes it to (32 h) x (32 w) pixels and turns it into an h x w grid of LLM
  tokens: ViT patches are 16 px and 2 x 2 of them merge into one token, so one token covers 32 x 32
  px of the resized image. The tokens of a frame are laid out row-major: token k <-> (k // w, k % w).
- the geometric pathway (VGGT, "crop" mode) resizes it to width 518 and height
  round(H * 518 / W / 14) * 14, centre-crops the height to 518 if it is larger, and cuts 14 px
  patches: a Hp x Wp grid, row-major as well.

The policy (`VLMImagePolicy`) fixes how many VLM tokens a frame gets: Qwen's own `smart_resize` rule
with factor 32 and a pixel budget of `max_tokens` tokens (default 256 tokens = 262,144 px, 512 x 512)
and a floor of `min_tokens` (default 64 tokens = 65,536 px, the released Qwen3-VL minimum). Sides are
rounded to the nearest multiple of 32; if that exceeds the budget both sides are scaled down (floor),
if it is under the floor both are scaled up (ceil). The grid depends only on (H, W), so a dataset with
one frame size has one static token count. Examples, H x W: 392 x 518 (VGGT's 4:3) -> 12 x 16 tokens
(the VLM sees 384 x 512 px, 192 tokens); 518 x 518 -> 16 x 16; 968 x 1296 -> 13 x 18; 350 x 518 -> 11 x 16.
Within the [min, max] band this is exactly what the released Qwen3-VL processor does at native
resolution, so the VLM sees the frames as it was trained to.

The shared coordinate frame for the fusion's 2D rotary embedding is the geometric patch grid: a
position is (row, col) in units of geometric patches, with patch (i, j)'s centre at (i, j). Geometric
patch tokens (and the semantic tokens on the same grid) therefore sit at integer positions, exactly
VGGT's patch positions. A VLM token (r, c) of an h x w grid covers the normalised frame box
[r/h, (r+1)/h] x [c/w, (c+1)/w] (the VLM image is an uncropped resize of the stored frame); its
centre (y, x) = ((r + 0.5) / h, (c + 0.5) / w) is mapped through the geometric view's crop box
(y0, x0, y1, x1) (normalised stored-frame coordinates of what the geometric image shows) to

    row = (y - y0) / (y1 - y0) * Hp - 0.5,     col = (x - x0) / (x1 - x0) * Wp - 0.5.

Without a crop (landscape frames) that is row = (r + 0.5) * Hp / h - 0.5, col = (c + 0.5) * Wp / w - 0.5;
e.g. a 392 x 518 frame (Hp, Wp = 28, 37; h, w = 12, 16): row = 2.333 r + 0.667, col = 2.3125 c + 0.656.
Rotary attention only sees position differences, so a model that shifts patch positions by a constant
must shift these by the same constant: VGGT (and `ipjax.model.rope.patch_positions`) puts patch (i, j)
at (i + 1, j + 1), leaving (0, 0) to special tokens; `offset=1.0` gives that convention here.
Instruction tokens get 1D positions 0, 1, ..., T - 1 (`text_positions`). Train-time crops of the
geometric image change the crop box, not the stored KV: pass the crop actually applied.

What is what: the policy and the geometric view are pure Python on ints (host-side, static);
`geo_patch_positions`, `vlm_token_positions` and `text_positions` are jnp functions, jittable, with the
geometric grid and `t_max` static and the VLM grids / lengths allowed to be traced arrays (they come
from the stored KV with the batch).
"""

from __future__ import annotations

import dataclasses
import math
import sys

import jax.numpy as jnp

VLM_PATCH = 16  # Qwen3-VL ViT patch size (px)
VLM_MERGE = 2  # 2 x 2 ViT patches merge into one LLM token
VLM_FACTOR = VLM_PATCH * VLM_MERGE  # one LLM token covers 32 x 32 px of the VLM image
GEO_PATCH = 14  # VGGT / DINOv2 patch size (px)
GEO_WIDTH = 518  # VGGT "crop" preprocessing width (px)
MAX_ASPECT = 200  # Qwen's smart_resize refuses more extreme aspect ratios
# The paper's VLM token budget (section 5.2): 64-256 image tokens per frame, at most 64 instruction tokens.
VLM_MAX_TOKENS = 256
VLM_MIN_TOKENS = 64
MAX_TEXT_TOKENS = 64

Box = tuple[float, float, float, float]
FULL_FRAME: Box = (0.0, 0.0, 1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class VLMImagePolicy:
  """How a stored frame becomes VLM tokens: an h x w token grid from the frame's (H, W).

  max_tokens / min_tokens: the pixel budget in tokens (x factor^2 px). factor: px per token side
  (patch 16 x merge 2 for Qwen3-VL; read it from the processor rather than assuming it).
  """

  max_tokens: int = VLM_MAX_TOKENS
  min_tokens: int = VLM_MIN_TOKENS
  factor: int = VLM_FACTOR

  def __post_init__(self):
    if not (isinstance(self.factor, int) and self.factor > 0):
      raise ValueError(f"factor must be a positive int, got {self.factor!r}")
    if not (isinstance(self.min_tokens, int) and isinstance(self.max_tokens, int)
            and 1 <= self.min_tokens <= self.max_tokens):
      raise ValueError(f"need 1 <= min_tokens <= max_tokens, got {self.min_tokens}, {self.max_tokens}")

  @property
  def max_pixels(self) -> int:
    return self.max_tokens * self.factor ** 2

  @property
  def min_pixels(self) -> int:
    return self.min_tokens * self.factor ** 2

  def grid(self, height: int, width: int) -> tuple[int, int]:
    """(h, w) LLM tokens for a height x width frame (the module docstring gives the rule)."""
    if height < 1 or width < 1:
      raise ValueError(f"empty frame {height}x{width}")
    if max(height, width) / min(height, width) > MAX_ASPECT:
      raise ValueError(f"frame {height}x{width}: aspect ratio above {MAX_ASPECT}, the VLM cannot take it")
    f = self.factor
    h, w = round(height / f), round(width / f)
    if h * w * f * f > self.max_pixels:
      beta = math.sqrt(height * width / self.max_pixels)
      h, w = max(1, math.floor(height / beta / f)), max(1, math.floor(width / beta / f))
    elif h * w * f * f < self.min_pixels:
      beta = math.sqrt(self.min_pixels / (height * width))
      h, w = math.ceil(height * beta / f), math.ceil(width * beta / f)
    return h, w

  def resized_size(self, height: int, width: int) -> tuple[int, int]:
    """(H', W') pixels the VLM sees: the grid times the factor."""
    h, w = self.grid(height, width)
    return h * self.factor, w * self.factor

  def tokens(self, height: int, width: int) -> int:
    h, w = self.grid(height, width)
    return h * w

  def describe(self) -> str:
    """A name for the policy, recorded with the stored KV (all writers of one KV directory must agree)."""
    return f"qwen-smart-resize:factor={self.factor},min_tokens={self.min_tokens},max_tokens={self.max_tokens}"

  def processor_size(self) -> dict[str, int]:
    """The `size` argument that makes a Qwen2-VL-style image processor apply exactly this policy."""
    return {"shortest_edge": self.min_pixels, "longest_edge": self.max_pixels}


@dataclasses.dataclass(frozen=True)
class GeoView:
  """What the geometric pathway makes of a stored frame.

  size: (H', W') px of the geometric image; grid: (Hp, Wp) patches; crop: (y0, x0, y1, x1), the part of
  the stored frame it shows, in normalised stored-frame coordinates (FULL_FRAME when nothing is cut).
  """

  size: tuple[int, int]
  grid: tuple[int, int]
  crop: Box


def resize_rule(height: int, width: int, image_width: int = GEO_WIDTH, patch_size: int = GEO_PATCH,
                max_height: int | None = None) -> tuple[int, int]:
  """(out_h, out_w) of VGGT's "crop" preprocessing: width -> image_width, height rounded to a multiple of
  patch_size (Python round, as VGGT), at most max_height (default image_width; taller frames are
  centre-cropped to it, `source_window`)."""
  if height < 1 or width < 1:
    raise ValueError(f"empty frame {height}x{width}")
  max_height = image_width if max_height is None else max_height
  new_h = max(patch_size, round(height * (image_width / width) / patch_size) * patch_size)
  return min(new_h, max_height), image_width


def source_window(height: int, width: int, out_hw: tuple[int, int], zoom: float = 1.0
                  ) -> tuple[int, int, int, int]:
  """Integer pixel window (y0, x0, y1, x1) of the stored frame that becomes the out_hw view.

  The rule scales the width to out_w; the rows kept are the centred ones that fill out_h at that
  scale (all of them unless the frame is taller than the rule allows); `zoom` < 1 keeps a centred
  fraction of that window.
  """
  out_h, out_w = out_hw
  rows = height * min(1.0, (out_h / out_w) / (height / width))  # rows that cover out_h at the width's scale
  win_w, win_h = width * zoom, rows * zoom
  x0 = int(round((width - win_w) / 2))
  y0 = int(round((height - win_h) / 2))
  x1 = width - x0 if zoom == 1.0 else x0 + max(1, int(round(win_w)))
  y1 = min(height, y0 + max(1, int(round(win_h))))
  return y0, x0, y1, x1


def geometric_view(height: int, width: int, target_width: int = GEO_WIDTH, patch: int = GEO_PATCH) -> GeoView:
  """What `resize_rule` makes of a height x width frame at the paper's size: centre-cropped to square
  when taller than wide enough to exceed `target_width` rows."""
  full_h, out_w = resize_rule(height, width, target_width, patch, max_height=sys.maxsize)  # before the crop
  out_h = min(full_h, target_width)
  grid = (out_h // patch, out_w // patch)
  if full_h <= target_width:
    return GeoView((out_h, out_w), grid, FULL_FRAME)
  top = (full_h - target_width) // 2
  return GeoView((out_h, out_w), grid, (top / full_h, 0.0, (top + target_width) / full_h, 1.0))


def patch_centres(n: int, patch: int) -> jnp.ndarray:
  """float32 [n]: pixel coordinate of the centre of each of n patches of `patch` px ((i + 0.5) * patch)."""
  return (jnp.arange(n, dtype=jnp.float32) + 0.5) * patch


def geo_patch_positions(geo_grid: tuple[int, int], offset: float = 0.0) -> jnp.ndarray:
  """float32 [Hp * Wp, 2] (row, col) of the geometric patches, row-major: patch (i, j) at (i, j) + offset."""
  hp, wp = geo_grid
  k = jnp.arange(hp * wp)
  return jnp.stack([k // wp, k % wp], axis=-1).astype(jnp.float32) + offset


def vlm_token_positions(vlm_grid, geo_grid: tuple[int, int], t_max: int, crop: Box = FULL_FRAME,
                        offset: float = 0.0) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Positions of a frame's VLM image tokens in the shared (geometric patch) frame.

  vlm_grid: int [..., 2] (h, w) token grid per frame (may be traced; 0 x 0 for padded frames).
  geo_grid: static (Hp, Wp). t_max: static token capacity (>= h * w). crop: static (y0, x0, y1, x1).
  offset: added to both coordinates (use the same offset as for the patches, `geo_patch_positions`).
  Returns (pos float32 [..., t_max, 2] as (row, col), valid bool [..., t_max]); invalid slots are 0.
  """
  grid = jnp.asarray(vlm_grid, dtype=jnp.int32)
  h = grid[..., 0:1]
  w = grid[..., 1:2]
  k = jnp.arange(t_max, dtype=jnp.int32)
  safe_w = jnp.maximum(w, 1)
  safe_h = jnp.maximum(h, 1)
  r = k // safe_w
  c = k % safe_w
  y = (r.astype(jnp.float32) + 0.5) / safe_h.astype(jnp.float32)
  x = (c.astype(jnp.float32) + 0.5) / safe_w.astype(jnp.float32)
  y0, x0, y1, x1 = crop
  hp, wp = geo_grid
  row = (y - y0) * (hp / (y1 - y0)) - 0.5
  col = (x - x0) * (wp / (x1 - x0)) - 0.5
  valid = k < h * w
  pos = jnp.stack([row, col], axis=-1) + offset
  return jnp.where(valid[..., None], pos, 0.0), valid


def text_positions(length, t_max: int) -> tuple[jnp.ndarray, jnp.ndarray]:
  """1D positions of instruction tokens: float32 [..., t_max] = 0, 1, ...; valid [..., t_max] = k < length.

  length: int [...] (may be traced). t_max: static capacity.
  """
  n = jnp.asarray(length, dtype=jnp.int32)[..., None]
  k = jnp.arange(t_max, dtype=jnp.int32)
  valid = k < n
  return jnp.where(valid, k.astype(jnp.float32), 0.0), valid
