"""Qwen3-VL in Flax NNX, run up to the last decoder layer the fusion reads, returning its keys and values.

The same computation as transformers' `Qwen3VLModel` (transformers 5.27), with
module and parameter names following the HF checkpoint (`visual.blocks.attn.qkv`,
`language_model.layers.self_attn.k_norm`, ...; `ipjax/vlm/hf_checkpoint.py` is a table of renames):

- vision tower: the Conv3d patch embedding (kernel = stride = (2, 16, 16), applied as one matmul over
  the processor's flattened patches), plus a learned 48 x 48 position grid bilinearly resampled
  (align-corners) to each image; `depth` pre-norm ViT blocks (LayerNorm 1e-6, tanh-GELU MLP) with a
  2D rotary embedding (first half of the rotated dims by patch row, second by column, base 10000);
  attention stays inside each image. A patch merger (LayerNorm, then 2 x 2 patches concatenated ->
  fc, exact GELU, fc) makes one LLM token per 2 x 2 patches; the outputs of blocks
  `deepstack_visual_indexes` go through their own mergers (LayerNorm *after* the 2 x 2 concat).
- text decoder: token embedding with image tokens replaced by the merged vision tokens; per layer
  RMSNorm -> GQA attention (q/k per-head RMSNorm, then interleaved M-RoPE, causal) -> residual ->
  RMSNorm -> SwiGLU -> residual; after decoder layers 0, 1, 2 the deepstack features are added at the
  image tokens. M-RoPE: 64 frequency slots (4B) assigned T, H, W, T, H, W, ... (H and W for the
  first 3 * section slots each), positions from `mrope_position_ids` (text sequential; an image at
  position p gets (p, p + row, p + col) and the next token p + max(h, w)).

What comes out (`Qwen3VL.__call__`): for the decoder layers `kv_layers` (default 8, 15, 23, 35), keys
after `k_norm` and before M-RoPE, and values after `v_proj`, `[L, B, S, kv_heads, head_dim]` without
the GQA repeat: exactly what `ipjax.vlm.hf_kv` captures from transformers. The forward stops after
the last chosen layer's V projection (that layer's q, o and MLP never run), unless the final hidden
states are asked for (`return_hidden=True`: every layer plus the final norm, for parity tests).
The model's inputs and outputs around it live in `ipjax.vlm.qwen3vl_inputs`: `prepare_batch` turns the
processor's arrays (`pixel_values`, `image_grid_thw`, `input_ids`, `attention_mask`), on the host, into
the static-shaped arrays the jitted model takes, and `gather_kv` / `sample_kv` slice the per-frame and
instruction KV out of the sequence in the stored layout.

Over ~500 lines on purpose: one file per model, as the checkpoint it loads is one model (config,
rotary maths, vision tower, text decoder). Parameters are float32; `dtype` is the compute dtype (norm statistics, softmax and
rotary tables stay float32, as in HF). LoRA (`ipjax.vlm.lora`) is built into the chosen attention
projections when a `LoRAConfig` is given.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ipjax.model.attention import dot_product_attention
from ipjax.model.layers import gelu, layer_norm, remat_policy, scan
from ipjax.model.rope import rotate_half
from ipjax.model.config import FUSED_VLM_LAYERS
from ipjax.vlm import lora as lora_lib
from ipjax.vlm.lora import LoRAConfig

Array = jax.Array

# --------------------------------------------------------------------------------------------------
# Configuration


@dataclasses.dataclass(frozen=True)
class VisionConfig:
  depth: int
  hidden_size: int
  intermediate_size: int
  num_heads: int
  out_hidden_size: int
  num_position_embeddings: int
  deepstack_visual_indexes: tuple[int, ...]
  patch_size: int = 16
  temporal_patch_size: int = 2
  spatial_merge_size: int = 2
  in_channels: int = 3
  hidden_act: str = "gelu_pytorch_tanh"
  rope_theta: float = 10000.0

  @property
  def head_dim(self) -> int:
    return self.hidden_size // self.num_heads

  @property
  def patch_dim(self) -> int:
    """Values per processor patch row: channels x temporal x patch x patch (1536 for Qwen3-VL)."""
    return self.in_channels * self.temporal_patch_size * self.patch_size ** 2

  @property
  def merge_unit(self) -> int:
    return self.spatial_merge_size ** 2


@dataclasses.dataclass(frozen=True)
class TextConfig:
  vocab_size: int
  hidden_size: int
  intermediate_size: int
  num_hidden_layers: int
  num_attention_heads: int
  num_key_value_heads: int
  head_dim: int
  rope_theta: float
  mrope_section: tuple[int, int, int]
  rms_norm_eps: float = 1e-6
  hidden_act: str = "silu"
  attention_bias: bool = False


@dataclasses.dataclass(frozen=True)
class Qwen3VLConfig:
  """The architecture, as in an HF Qwen3-VL `config.json` (`from_hf` / `from_pretrained`)."""

  text: TextConfig
  vision: VisionConfig
  image_token_id: int = 151655
  video_token_id: int = 151656
  vision_start_token_id: int = 151652
  vision_end_token_id: int = 151653
  tie_word_embeddings: bool = False

  def __post_init__(self):
    t, v = self.text, self.vision
    problems = []
    if t.head_dim != 2 * sum(t.mrope_section):
      problems.append(f"text head_dim {t.head_dim} != 2 * sum(mrope_section {list(t.mrope_section)})")
    if 3 * max(t.mrope_section[1:]) > t.head_dim // 2:
      problems.append(f"mrope_section {list(t.mrope_section)} does not interleave into {t.head_dim // 2} "
                      f"slots")
    if t.num_attention_heads % t.num_key_value_heads:
      problems.append(f"{t.num_attention_heads} heads are not a multiple of {t.num_key_value_heads} kv heads")
    if v.hidden_size % v.num_heads or v.head_dim % 4:
      problems.append(f"vision head_dim {v.hidden_size}/{v.num_heads} must be an integer divisible by 4")
    if v.out_hidden_size != t.hidden_size:
      problems.append(f"vision out_hidden_size {v.out_hidden_size} != text hidden_size {t.hidden_size}")
    if int(round(v.num_position_embeddings ** 0.5)) ** 2 != v.num_position_embeddings:
      problems.append(f"num_position_embeddings {v.num_position_embeddings} is not a square grid")
    if any(not 0 <= i < v.depth for i in v.deepstack_visual_indexes):
      problems.append(f"deepstack_visual_indexes {list(v.deepstack_visual_indexes)} outside depth {v.depth}")
    if len(v.deepstack_visual_indexes) > t.num_hidden_layers:
      problems.append("more deepstack levels than decoder layers")
    for name, act in (("text", t.hidden_act), ("vision", v.hidden_act)):
      if act not in ACTIVATIONS:
        problems.append(f"{name} hidden_act {act!r} unsupported (known: {sorted(ACTIVATIONS)})")
    if problems:
      raise ValueError("unsupported Qwen3-VL config: " + "; ".join(problems))

  @classmethod
  def from_hf(cls, d: Mapping) -> "Qwen3VLConfig":
    """From an HF config.json dict. Missing optional keys take transformers 5.27's class defaults;
    both `rope_parameters` and the older `rope_scaling` + `rope_theta` spellings are read."""
    if d.get("model_type") != "qwen3_vl":
      raise ValueError(f"model_type {d.get('model_type')!r}, expected 'qwen3_vl'")
    t, v = dict(d.get("text_config") or {}), dict(d.get("vision_config") or {})
    need = {"text_config": ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                            "num_attention_heads"),
            "vision_config": ("depth", "hidden_size", "intermediate_size", "num_heads", "out_hidden_size")}
    for section, keys in need.items():
      missing = [k for k in keys if k not in (t if section == "text_config" else v)]
      if missing:
        raise ValueError(f"config.json {section} lacks {missing}")
    rope = dict(t.get("rope_parameters") or t.get("rope_scaling") or {})
    theta = rope.get("rope_theta", t.get("rope_theta", 500000.0))
    if rope.get("rope_type", "default") != "default":
      raise ValueError(f"text rope_type {rope['rope_type']!r}: only 'default' (plain M-RoPE) is implemented")
    vrope = dict(v.get("rope_parameters") or {})
    text = TextConfig(
      vocab_size=int(t["vocab_size"]), hidden_size=int(t["hidden_size"]),
      intermediate_size=int(t["intermediate_size"]), num_hidden_layers=int(t["num_hidden_layers"]),
      num_attention_heads=int(t["num_attention_heads"]),
      num_key_value_heads=int(t.get("num_key_value_heads") or t["num_attention_heads"]),
      head_dim=int(t.get("head_dim") or 128), rope_theta=float(theta),
      mrope_section=tuple(int(x) for x in rope.get("mrope_section", (24, 20, 20))),
      rms_norm_eps=float(t.get("rms_norm_eps", 1e-6)), hidden_act=str(t.get("hidden_act", "silu")),
      attention_bias=bool(t.get("attention_bias", False)))
    vision = VisionConfig(
      depth=int(v["depth"]), hidden_size=int(v["hidden_size"]), intermediate_size=int(v["intermediate_size"]),
      num_heads=int(v["num_heads"]), out_hidden_size=int(v["out_hidden_size"]),
      num_position_embeddings=int(v.get("num_position_embeddings", 2304)),
      deepstack_visual_indexes=tuple(int(i) for i in v.get("deepstack_visual_indexes", (8, 16, 24))),
      patch_size=int(v.get("patch_size", 16)), temporal_patch_size=int(v.get("temporal_patch_size", 2)),
      spatial_merge_size=int(v.get("spatial_merge_size", 2)), in_channels=int(v.get("in_channels", 3)),
      hidden_act=str(v.get("hidden_act", "gelu_pytorch_tanh")),
      rope_theta=float(vrope.get("rope_theta", 10000.0)))
    return cls(text=text, vision=vision, image_token_id=int(d.get("image_token_id", 151655)),
               video_token_id=int(d.get("video_token_id", 151656)),
               vision_start_token_id=int(d.get("vision_start_token_id", 151652)),
               vision_end_token_id=int(d.get("vision_end_token_id", 151653)),
               tie_word_embeddings=bool(d.get("tie_word_embeddings", False)))

  @classmethod
  def from_pretrained(cls, path: str) -> "Qwen3VLConfig":
    """From a local HF folder (or a config.json path)."""
    file = os.path.join(path, "config.json") if os.path.isdir(path) else path
    with open(file) as f:
      return cls.from_hf(json.load(f))


# --------------------------------------------------------------------------------------------------
# Building blocks

ACTIVATIONS = {
  "silu": jax.nn.silu,
  "gelu_pytorch_tanh": functools.partial(jax.nn.gelu, approximate=True),
  "gelu": functools.partial(jax.nn.gelu, approximate=False),
}


def apply_rotary(x: Array, cos: Array, sin: Array) -> Array:
  """x `[B, T, H, D]`, cos/sin `[B, T, D]` (rotate-half form)."""
  cos, sin = cos[:, :, None, :].astype(x.dtype), sin[:, :, None, :].astype(x.dtype)
  return x * cos + rotate_half(x) * sin


def inverse_frequencies(dim: int, theta: float) -> np.ndarray:
  """float32 [dim / 2]: theta^(-2j / dim), computed in float32 like transformers."""
  exponent = np.arange(0, dim, 2, dtype=np.float32) / np.float32(dim)
  return (np.float32(1.0) / np.power(np.float32(theta), exponent, dtype=np.float32)).astype(np.float32)


def mrope_slots(head_dim: int, sections: Sequence[int]) -> np.ndarray:
  """int [head_dim / 2]: which position axis (0 T, 1 H, 2 W) drives each frequency slot (interleaved)."""
  slots = np.zeros(head_dim // 2, np.int32)
  for axis, offset in ((1, 1), (2, 2)):
    slots[offset:sections[axis] * 3:3] = axis
  return slots


def mrope_tables(position_ids: Array, head_dim: int, theta: float,
                 sections: Sequence[int]) -> tuple[Array, Array]:
  """position_ids int `[3, B, S]` -> cos, sin float32 `[B, S, head_dim]` (interleaved M-RoPE)."""
  inv = jnp.asarray(inverse_frequencies(head_dim, theta))
  freqs = position_ids[..., None].astype(jnp.float32) * inv  # [3, B, S, D/2]
  slots = jnp.asarray(mrope_slots(head_dim, sections))
  f = jnp.where(slots == 0, freqs[0], jnp.where(slots == 1, freqs[1], freqs[2]))
  emb = jnp.concatenate([f, f], axis=-1)
  return jnp.cos(emb), jnp.sin(emb)


def vision_rope_tables(pos: Array, head_dim: int, theta: float) -> tuple[Array, Array]:
  """pos int `[I, P, 2]` (row, col) -> cos, sin `[I, P, head_dim]`: [row freqs, col freqs] twice."""
  inv = jnp.asarray(inverse_frequencies(head_dim // 2, theta))  # [head_dim / 4]
  freqs = pos[..., None].astype(jnp.float32) * inv  # [I, P, 2, head_dim / 4]
  f = freqs.reshape(*pos.shape[:-1], -1)
  emb = jnp.concatenate([f, f], axis=-1)
  return jnp.cos(emb), jnp.sin(emb)


class RMSNorm(nnx.Module):
  """`weight * x / sqrt(mean(x^2) + eps)`, statistics in float32 (HF `Qwen3VLTextRMSNorm`)."""

  def __init__(self, dim: int, eps: float):
    self.weight = nnx.Param(jnp.ones((dim,), jnp.float32))
    self.eps = eps

  def __call__(self, x: Array) -> Array:
    h = x.astype(jnp.float32)
    h = h * jax.lax.rsqrt(jnp.mean(h * h, axis=-1, keepdims=True) + self.eps)
    return self.weight[...].astype(x.dtype) * h.astype(x.dtype)


class Conv3dPatch(nnx.Module):
  """Conv3d with kernel = stride (non-overlapping patches), as one matmul.

  kernel `[T, P, P, C, O]` (the DHWIO conv layout), bias `[O]`. Input rows are the processor's
  flattened patches in (C, T, P, P) order, `[..., C*T*P*P]` -> `[..., O]`.
  """

  def __init__(self, in_channels: int, out_features: int, kernel: tuple[int, int, int], *, dtype,
               rngs: nnx.Rngs):
    t, p, q = kernel
    fan_in = in_channels * t * p * q
    self.kernel = nnx.Param(nnx.initializers.lecun_normal(in_axis=(0, 1, 2, 3), out_axis=4)(
      rngs.params(), (t, p, q, in_channels, out_features)))
    self.bias = nnx.Param(jnp.zeros((out_features,), jnp.float32))
    self.fan_in, self.out_features, self.dtype = fan_in, out_features, dtype

  def __call__(self, x: Array) -> Array:
    w = jnp.transpose(self.kernel[...], (3, 0, 1, 2, 4)).reshape(self.fan_in, self.out_features)
    return x.astype(self.dtype) @ w.astype(self.dtype) + self.bias[...].astype(self.dtype)


def _linear(i: int, o: int, *, bias: bool, dtype, rngs: nnx.Rngs) -> nnx.Linear:
  return nnx.Linear(i, o, use_bias=bias, dtype=dtype, rngs=rngs)


def _stacked(depth: int, rngs: nnx.Rngs, make):
  """`depth` copies of `make(rngs)` with parameters stacked on a leading layer axis (for `scan`)."""

  @nnx.split_rngs(splits=depth)
  @nnx.vmap(in_axes=(0,), out_axes=0)
  def build(r: nnx.Rngs):
    return make(r)

  return build(rngs)


def _layer_at(state, i):
  """Layer i of a stacked state (a dynamic slice, so no copy of the stack)."""
  return jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i, 0, keepdims=False), state)


# --------------------------------------------------------------------------------------------------
# Vision tower


class PatchEmbed(nnx.Module):
  def __init__(self, cfg: VisionConfig, *, dtype, rngs: nnx.Rngs):
    self.proj = Conv3dPatch(cfg.in_channels, cfg.hidden_size, (cfg.temporal_patch_size, cfg.patch_size,
                                                               cfg.patch_size), dtype=dtype, rngs=rngs)

  def __call__(self, x: Array) -> Array:
    return self.proj(x)


class VisionAttention(nnx.Module):
  def __init__(self, cfg: VisionConfig, *, dtype, attention_impl: str, rngs: nnx.Rngs):
    self.num_heads, self.head_dim = cfg.num_heads, cfg.head_dim
    self.attention_impl = attention_impl
    self.qkv = _linear(cfg.hidden_size, 3 * cfg.hidden_size, bias=True, dtype=dtype, rngs=rngs)
    self.proj = _linear(cfg.hidden_size, cfg.hidden_size, bias=True, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array, cos: Array, sin: Array, key_mask: Array) -> Array:
    """x `[I, P, C]` (one image per row), cos/sin `[I, P, head_dim]`, key_mask `[I, P]`."""
    i, p, c = x.shape
    qkv = self.qkv(x).reshape(i, p, 3, self.num_heads, self.head_dim)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    # HF rotates in float32 and casts back.
    q = apply_rotary(q.astype(jnp.float32), cos, sin).astype(x.dtype)
    k = apply_rotary(k.astype(jnp.float32), cos, sin).astype(x.dtype)
    out = dot_product_attention(q, k, v, key_mask=key_mask, implementation=self.attention_impl)
    return self.proj(out.reshape(i, p, c))


class VisionMLP(nnx.Module):
  def __init__(self, cfg: VisionConfig, *, dtype, rngs: nnx.Rngs):
    self.linear_fc1 = _linear(cfg.hidden_size, cfg.intermediate_size, bias=True, dtype=dtype, rngs=rngs)
    self.linear_fc2 = _linear(cfg.intermediate_size, cfg.hidden_size, bias=True, dtype=dtype, rngs=rngs)
    self.act = cfg.hidden_act

  def __call__(self, x: Array) -> Array:
    return self.linear_fc2(ACTIVATIONS[self.act](self.linear_fc1(x)))


class VisionBlock(nnx.Module):
  def __init__(self, cfg: VisionConfig, *, dtype, attention_impl: str, rngs: nnx.Rngs):
    self.norm1 = layer_norm(cfg.hidden_size, 1e-6, rngs)
    self.norm2 = layer_norm(cfg.hidden_size, 1e-6, rngs)
    self.attn = VisionAttention(cfg, dtype=dtype, attention_impl=attention_impl, rngs=rngs)
    self.mlp = VisionMLP(cfg, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array, cos: Array, sin: Array, key_mask: Array) -> Array:
    x = x + self.attn(self.norm1(x).astype(x.dtype), cos, sin, key_mask)
    return x + self.mlp(self.norm2(x).astype(x.dtype))


class PatchMerger(nnx.Module):
  """2 x 2 neighbouring patches -> one LLM token: norm, concat (or concat, norm), fc, exact GELU, fc."""

  def __init__(self, cfg: VisionConfig, *, postshuffle_norm: bool, dtype, rngs: nnx.Rngs):
    merged = cfg.hidden_size * cfg.merge_unit
    self.merged, self.unit, self.postshuffle_norm = merged, cfg.merge_unit, postshuffle_norm
    self.norm = layer_norm(merged if postshuffle_norm else cfg.hidden_size, 1e-6, rngs)
    self.linear_fc1 = _linear(merged, merged, bias=True, dtype=dtype, rngs=rngs)
    self.linear_fc2 = _linear(merged, cfg.out_hidden_size, bias=True, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array) -> Array:
    """x `[I, P, C]` with each 4 consecutive patches one 2 x 2 block -> `[I, P / 4, out]`."""
    i, p, _ = x.shape
    if self.postshuffle_norm:
      x = self.norm(x.reshape(i, p // self.unit, self.merged)).astype(x.dtype)
    else:
      x = self.norm(x).astype(x.dtype).reshape(i, -1, self.merged)
    return self.linear_fc2(gelu(self.linear_fc1(x)))


class VisionModel(nnx.Module):
  """Processor patches -> merged image tokens `[N_tok, out]` and deepstack features `[n_ds, N_tok, out]`."""

  def __init__(self, cfg: VisionConfig, *, dtype, attention_impl: str, remat: str, rngs: nnx.Rngs):
    self.cfg, self.dtype, self.remat = cfg, dtype, remat
    self.patch_embed = PatchEmbed(cfg, dtype=dtype, rngs=rngs)
    self.pos_embed = nnx.Embed(cfg.num_position_embeddings, cfg.hidden_size, rngs=rngs)
    self.blocks = _stacked(cfg.depth, rngs,
                           lambda r: VisionBlock(cfg, dtype=dtype, attention_impl=attention_impl, rngs=r))
    self.merger = PatchMerger(cfg, postshuffle_norm=False, dtype=dtype, rngs=rngs)
    self.deepstack_merger_list = nnx.List([PatchMerger(cfg, postshuffle_norm=True, dtype=dtype, rngs=rngs)
                                           for _ in cfg.deepstack_visual_indexes])

  def __call__(self, pixel_values: Array, batch: Mapping[str, Array]) -> tuple[Array, Array | None]:
    cfg = self.cfg
    x = jnp.take(pixel_values, batch["patch_index"], axis=0)  # [I, P, patch_dim]
    x = self.patch_embed(x)
    table = self.pos_embed.embedding[...]
    pos = (jnp.take(table, batch["interp_index"], axis=0) * batch["interp_weight"][..., None]).sum(-2)
    x = x + pos.astype(x.dtype)
    cos, sin = vision_rope_tables(batch["rope_pos"], cfg.head_dim, cfg.rope_theta)
    mask = batch["patch_mask"]

    n_ds = len(cfg.deepstack_visual_indexes)
    slots = np.full((cfg.depth,), n_ds, np.int32)
    slots[list(cfg.deepstack_visual_indexes)] = np.arange(n_ds)
    buf = jnp.zeros((n_ds + 1,) + x.shape, x.dtype)
    graphdef, state = nnx.split(self.blocks)

    def body(carry, xs):
      h, b = carry
      block_state, slot = xs
      h = nnx.merge(graphdef, block_state)(h, cos, sin, mask)
      return (h, jax.lax.dynamic_update_index_in_dim(b, h, slot, 0)), None

    if self.remat != "none":
      body = jax.checkpoint(body, policy=remat_policy(self.remat))
    (x, buf), _ = scan(body, (x, buf), (state, jnp.asarray(slots)))
    idx = batch["token_index"]

    def tokens(merger, h):
      out = merger(h)
      return jnp.take(out.reshape(-1, out.shape[-1]), idx, axis=0)

    merged = tokens(self.merger, x)
    deep = jnp.stack([tokens(m, buf[k]) for k, m in enumerate(self.deepstack_merger_list)]) if n_ds else None
    return merged, deep


# --------------------------------------------------------------------------------------------------
# Text decoder


def causal_attention(q: Array, k: Array, v: Array, key_mask: Array, implementation: str = "auto") -> Array:
  """Causal GQA attention. q `[B, S, H, D]`, k/v `[B, S, KV, D]` (query head h reads kv head h // (H / KV),
  as HF's `repeat_kv`), key_mask `[B, S]` (True = real token) -> `[B, S, H, D]`."""
  if implementation == "auto":
    platform = jax.devices()[0].platform
    if platform == "gpu" and q.dtype in (jnp.bfloat16, jnp.float16):
      implementation = "cudnn"
    else:
      implementation = "head_major" if platform == "cpu" else "xla"
  scale = 1.0 / float(q.shape[-1]) ** 0.5
  if implementation == "cudnn":  # padding is on the right, so lengths describe the mask
    lengths = key_mask.sum(-1).astype(jnp.int32)
    return jax.nn.dot_product_attention(q, k, v, scale=scale, is_causal=True, query_seq_lengths=lengths,
                                        key_value_seq_lengths=lengths, implementation="cudnn")
  if implementation == "xla":
    return jax.nn.dot_product_attention(q, k, v, scale=scale, is_causal=True, mask=key_mask[:, None, None, :],
                                        implementation="xla")
  if implementation != "head_major":
    raise ValueError(f"unknown attention implementation {implementation!r}; "
                     f"choose auto, xla, cudnn or head_major")
  b, s, h, d = q.shape
  kv = k.shape[2]
  # Head-major operands: with [B, S, heads, D] operands XLA:CPU picks a layout for the probs @ v
  # product that is ~10x slower than this explicit transpose.
  qh = jnp.transpose(q.reshape(b, s, kv, h // kv, d), (0, 2, 3, 1, 4))  # [B, KV, G, S, D]
  kh, vh = jnp.swapaxes(k, 1, 2), jnp.swapaxes(v, 1, 2)  # [B, KV, S, D]
  scores = jnp.einsum("bkgqd,bksd->bkgqs", qh * jnp.asarray(scale, q.dtype), kh,
                      preferred_element_type=jnp.float32)
  allowed = jnp.tril(jnp.ones((s, s), bool))[None] & key_mask[:, None, :]  # [B, Sq, Sk]
  scores = jnp.where(allowed[:, None, None], scores, jnp.finfo(jnp.float32).min)
  probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
  out = jnp.einsum("bkgqs,bksd->bkgqd", probs, vh)
  return jnp.transpose(out, (0, 3, 1, 2, 4)).reshape(b, s, h, d)


def _subkey(key: Array | None, i: int) -> Array | None:
  return None if key is None else jax.random.fold_in(key, i)


class TextAttention(nnx.Module):
  def __init__(self, cfg: TextConfig, *, lora: LoRAConfig | None, dtype, attention_impl: str, rngs: nnx.Rngs):
    self.cfg, self.attention_impl = cfg, attention_impl
    hd, h, kv, d = cfg.head_dim, cfg.num_attention_heads, cfg.num_key_value_heads, cfg.hidden_size
    proj = functools.partial(lora_lib.projection, lora=lora, use_bias=cfg.attention_bias, dtype=dtype,
                             rngs=rngs)
    self.q_proj = proj("q_proj", d, h * hd)
    self.k_proj = proj("k_proj", d, kv * hd)
    self.v_proj = proj("v_proj", d, kv * hd)
    self.o_proj = proj("o_proj", h * hd, d)
    self.q_norm = RMSNorm(hd, cfg.rms_norm_eps)
    self.k_norm = RMSNorm(hd, cfg.rms_norm_eps)

  def kv(self, x: Array, key: Array | None = None) -> tuple[Array, Array]:
    """Pre-rotary keys (after k_norm) and values `[B, S, kv_heads, head_dim]`."""
    b, s, _ = x.shape
    k = self.k_norm(lora_lib.apply(self.k_proj, x, _subkey(key, 1)).reshape(b, s, -1, self.cfg.head_dim))
    v = lora_lib.apply(self.v_proj, x, _subkey(key, 2)).reshape(b, s, -1, self.cfg.head_dim)
    return k, v

  def __call__(self, x: Array, cos: Array, sin: Array, key_mask: Array, key: Array | None = None):
    b, s, _ = x.shape
    q = self.q_norm(lora_lib.apply(self.q_proj, x, _subkey(key, 0)).reshape(b, s, -1, self.cfg.head_dim))
    k, v = self.kv(x, key)
    q, k_rot = apply_rotary(q, cos, sin), apply_rotary(k, cos, sin)
    out = causal_attention(q, k_rot, v, key_mask, self.attention_impl)
    return lora_lib.apply(self.o_proj, out.reshape(b, s, -1), _subkey(key, 3)), k, v


class TextMLP(nnx.Module):
  def __init__(self, cfg: TextConfig, *, dtype, rngs: nnx.Rngs):
    d, f = cfg.hidden_size, cfg.intermediate_size
    self.gate_proj = _linear(d, f, bias=False, dtype=dtype, rngs=rngs)
    self.up_proj = _linear(d, f, bias=False, dtype=dtype, rngs=rngs)
    self.down_proj = _linear(f, d, bias=False, dtype=dtype, rngs=rngs)
    self.act = cfg.hidden_act

  def __call__(self, x: Array) -> Array:
    return self.down_proj(ACTIVATIONS[self.act](self.gate_proj(x)) * self.up_proj(x))


class DecoderLayer(nnx.Module):
  def __init__(self, cfg: TextConfig, *, lora: LoRAConfig | None, dtype, attention_impl: str, rngs: nnx.Rngs):
    self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
    self.self_attn = TextAttention(cfg, lora=lora, dtype=dtype, attention_impl=attention_impl, rngs=rngs)
    self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
    self.mlp = TextMLP(cfg, dtype=dtype, rngs=rngs)

  def __call__(self, x: Array, cos: Array, sin: Array, key_mask: Array, key: Array | None = None):
    """x `[B, S, D]` -> (x, pre-rotary k, v `[B, S, kv_heads, head_dim]`)."""
    attn, k, v = self.self_attn(self.input_layernorm(x), cos, sin, key_mask, key)
    x = x + attn
    return x + self.mlp(self.post_attention_layernorm(x)), k, v

  def kv(self, x: Array, key: Array | None = None) -> tuple[Array, Array]:
    """Only what the layer's K and V need (the last fused layer stops here)."""
    return self.self_attn.kv(self.input_layernorm(x), key)


class TextModel(nnx.Module):
  def __init__(self, cfg: TextConfig, *, lora: LoRAConfig | None, dtype, attention_impl: str, remat: str,
               rngs: nnx.Rngs):
    self.cfg, self.dtype, self.remat = cfg, dtype, remat
    self.embed_tokens = nnx.Embed(cfg.vocab_size, cfg.hidden_size, rngs=rngs)
    self.layers = _stacked(cfg.num_hidden_layers, rngs, lambda r: DecoderLayer(
      cfg, lora=lora, dtype=dtype, attention_impl=attention_impl, rngs=r))
    self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

  def __call__(self, embeds: Array, position_ids: Array, attention_mask: Array, deepstack: Array | None,
               kv_layers: Sequence[int], return_hidden: bool, dropout_key: Array | None = None) -> dict:
    """embeds `[B, S, D]`, position_ids `[3, B, S]`, attention_mask `[B, S]`, deepstack `[n_ds, B, S, D]`
    (zero outside image tokens) -> {"k", "v": `[L, B, S, kv_heads, head_dim]`, "hidden": `[B, S, D]`}."""
    cfg = self.cfg
    kv_layers = tuple(kv_layers)
    last = kv_layers[-1]
    n_full = cfg.num_hidden_layers if return_hidden else last  # layers run in full
    key_mask = attention_mask.astype(bool)
    cos, sin = mrope_tables(position_ids, cfg.head_dim, cfg.rope_theta, cfg.mrope_section)
    b, s, _ = embeds.shape
    n = len(kv_layers)
    slots = np.full((cfg.num_hidden_layers,), n, np.int32)  # layers not captured write a dummy slot
    slots[list(kv_layers)] = np.arange(n)
    kv_shape = (n + 1, b, s, cfg.num_key_value_heads, cfg.head_dim)
    x = embeds.astype(self.dtype)
    kbuf, vbuf = jnp.zeros(kv_shape, x.dtype), jnp.zeros(kv_shape, x.dtype)
    graphdef, state = nnx.split(self.layers)
    n_ds = 0 if deepstack is None else deepstack.shape[0]
    slot_of = jnp.asarray(slots)

    def body(carry, i):
      x, kb, vb = carry
      layer = nnx.merge(graphdef, _layer_at(state, i))
      x, k, v = layer(x, cos, sin, key_mask, _subkey(dropout_key, i))
      kb = jax.lax.dynamic_update_index_in_dim(kb, k, slot_of[i], 0)
      vb = jax.lax.dynamic_update_index_in_dim(vb, v, slot_of[i], 0)
      if n_ds:  # HF `_deepstack_process` after layers 0 .. n_ds - 1 (exactly +0 elsewhere)
        add = jax.lax.dynamic_index_in_dim(deepstack, jnp.minimum(i, n_ds - 1), 0, keepdims=False)
        x = x + jnp.where(i < n_ds, add, jnp.zeros_like(add)).astype(x.dtype)
      return (x, kb, vb), None

    if self.remat != "none":
      body = jax.checkpoint(body, policy=remat_policy(self.remat))
    if n_full:
      (x, kbuf, vbuf), _ = scan(body, (x, kbuf, vbuf), jnp.arange(n_full))
    if not return_hidden:  # the last fused layer: input norm, k/v projections and k_norm only
      layer = nnx.merge(graphdef, _layer_at(state, last))
      k, v = layer.kv(x, _subkey(dropout_key, last))
      kbuf, vbuf = kbuf.at[n - 1].set(k), vbuf.at[n - 1].set(v)
    out = {"k": kbuf[:n], "v": vbuf[:n]}
    if return_hidden:
      out["hidden"] = self.norm(x)
    return out


# --------------------------------------------------------------------------------------------------
# The model


class Qwen3VL(nnx.Module):
  """Qwen3-VL (base model, no LM head) returning pre-rotary K and V of `kv_layers` (module docstring).

  `model(batch)` with `batch = prepare_batch(...)` (host arrays, or their device copies under jit):
  returns {"k", "v": `[L, B, S, kv_heads, head_dim]`} plus "hidden" `[B, S, D]` with return_hidden.
  """

  def __init__(self, cfg: Qwen3VLConfig, *, kv_layers: Sequence[int] = FUSED_VLM_LAYERS, dtype=jnp.float32,
               attention_impl: str = "auto", remat: str = "none", lora: LoRAConfig | None = None,
               rngs: nnx.Rngs):
    kv_layers = tuple(sorted(set(int(l) for l in kv_layers)))
    if not kv_layers or kv_layers[0] < 0 or kv_layers[-1] >= cfg.text.num_hidden_layers:
      raise ValueError(f"kv_layers {list(kv_layers)}: need indices in [0, {cfg.text.num_hidden_layers - 1}]")
    remat_policy(remat)  # validates the name
    self.cfg, self.kv_layers, self.dtype = cfg, kv_layers, dtype
    self.visual = VisionModel(cfg.vision, dtype=dtype, attention_impl=attention_impl, remat=remat, rngs=rngs)
    self.language_model = TextModel(cfg.text, lora=lora, dtype=dtype, attention_impl=attention_impl,
                                    remat=remat, rngs=rngs)

  def __call__(self, batch: Mapping[str, Array], *, return_hidden: bool = False,
               dropout_key: Array | None = None) -> dict:
    ids = jnp.asarray(batch["input_ids"])
    embeds = self.language_model.embed_tokens(ids).astype(self.dtype)  # [B, S, D]
    deepstack = None
    if batch.get("pixel_values") is not None:
      tokens, deep = self.visual(jnp.asarray(batch["pixel_values"]), batch)
      is_image = ids == self.cfg.image_token_id
      # HF masked_scatter: the n-th image token (row-major over [B, S]) takes the n-th vision token.
      order = jnp.maximum(jnp.cumsum(is_image.reshape(-1)) - 1, 0).reshape(ids.shape)
      embeds = jnp.where(is_image[..., None], jnp.take(tokens, order, axis=0).astype(embeds.dtype), embeds)
      if deep is not None:
        deep = jnp.take(deep, order, axis=1)
        deepstack = jnp.where(is_image[None, ..., None], deep, 0.0).astype(embeds.dtype)
    positions, mask = jnp.asarray(batch["position_ids"]), jnp.asarray(batch["attention_mask"])
    return self.language_model(embeds, positions, mask, deepstack, self.kv_layers, return_hidden, dropout_key)
