"""The VLM inside the training step (post-training): fixed-size processor inputs per sample, and the
jittable path from a batch of them to the KV dict the I-Perceive model reads.

Once LoRA changes the VLM, stored KV (ipjax.precompute) no longer describes it, so post-training feeds
the VLM's *inputs* through the loader and runs the Flax Qwen3-VL (ipjax.vlm.qwen3vl) in the jitted step.
What the VLM sees is exactly what the precompute job gives it, through the same code: the observed
frames at their stored resolution (start, context; never the target; no photometric augmentation),
the prompt of `hf_kv.build_prompt`, the processor call of `hf_kv.prepare_inputs` with the image policy's
size, and the token layout of `hf_kv.locate_tokens`. So for the same weights the in-loop KV equals the
stored KV (tests/test_posttrain.py).

Host side, per sample (`sample_inputs`, run by the loader's workers), padded to sizes fixed by the config
so the step compiles once (S = max observed frames, P = 4 * Ti ViT patches per frame, Ti = max image
tokens per frame, Tt = max instruction tokens, L = max sequence length):

  vlm_input_ids        int32 [L]              prompt tokens, right-padded
  vlm_attention_mask   int32 [L]
  vlm_position_ids     int32 [3, L]           M-RoPE (T, H, W) positions, 0 on padding
  vlm_pixel_values     float32 [S * P, C*T*p*p]  the processor's patch rows, frames one after another
  vlm_patch_index      int32 [S, P]           row of each frame's patch in vlm_pixel_values
  vlm_patch_mask       bool [S, P]            real patches (padded frames: all True over zero rows, so
                                              their attention stays finite; their tokens are never used)
  vlm_rope_pos, vlm_interp_index, vlm_interp_weight   [S, P, 2], [S, P, 4], [S, P, 4]
  vlm_token_index      int32 [S * Ti]         the merged vision tokens the sequence's image tokens take,
  vlm_token_valid      bool [S * Ti]            in order, as indices into this sample's [S * Ti] merger output
  vlm_image_index      int32 [S, Ti]          sequence position of each frame's tokens (row-major h x w)
  vlm_image_mask       bool [S, Ti]
  vlm_image_grid       int32 [S, 2]           (h, w) token grid, 0 for padded frames
  vlm_text_index       int32 [Tt], vlm_text_mask bool [Tt]   the instruction tokens

Device side (`vlm_kv`, inside jit): the batch's samples become one Qwen3-VL batch (images of all samples
packed, their merged tokens compacted into the order the image tokens appear over [B, L], as HF's
masked_scatter), the model runs up to the last fused layer's V projection, and the per-frame and
instruction KV are gathered into the loader's stored-KV keys (`kv_image_k` ... `kv_text_mask`, see
ipjax/data/pipeline.py), zero where padded.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from ipjax.grids import VLM_MAX_TOKENS, VLM_MIN_TOKENS

PREFIX = "vlm_"


@dataclasses.dataclass(frozen=True)
class VLMInputSpec:
  """Where the VLM folder is and the fixed sizes of its inputs."""

  path: str  # local HF Qwen3-VL folder (processor, tokenizer, config)
  max_frames: int  # S
  max_image_tokens: int  # Ti: per frame, >= the policy's h * w
  max_text_tokens: int  # Tt
  max_tokens: int = VLM_MAX_TOKENS  # the image policy (ipjax.grids)
  min_tokens: int = VLM_MIN_TOKENS
  max_seq_len: int = 0  # L; 0: S * (Ti + 2) + Tt + 16 (frames with their vision start/end, the instruction,
                        # the chat-turn tokens)
  prompt_order: str = "frames_first"  # hf_kv.PROMPT_ORDERS (the precompute job's --prompt-order)

  @property
  def seq_len(self) -> int:
    return self.max_seq_len or self.max_frames * (self.max_image_tokens + 2) + self.max_text_tokens + 16


@dataclasses.dataclass
class _Processing:
  """What `hf_kv.prepare_inputs` reads from a loaded VLM (`processor`, `policy`), without the torch model."""

  processor: object
  policy: object
  ids: object
  cfg: object  # ipjax.vlm.qwen3vl.Qwen3VLConfig

  def prepare(self, items, order: str) -> dict:
    """Processor outputs (input_ids, attention_mask, pixel_values, image_grid_thw) for (frames, instruction)
    pairs: transformers' processor through the precompute job's `hf_kv.prepare_inputs`, or the torch-free
    `ipjax.vlm.processor.Processor` (the Flax inference path), which gives the same arrays."""
    from ipjax.vlm.processor import Processor
    if isinstance(self.processor, Processor):
      return self.processor.prepare_inputs(items, self.policy, order)
    from ipjax.vlm import hf_kv
    return hf_kv.prepare_inputs(self, items, order)


@functools.lru_cache(maxsize=4)
def processing(path: str, max_tokens: int, min_tokens: int) -> _Processing:
  """The processor, image policy, special ids and config of a VLM folder (cached per worker process)."""
  from ipjax.vlm import hf_kv
  from ipjax.vlm.qwen3vl import Qwen3VLConfig
  processor = hf_kv.load_processor(path)
  policy = hf_kv.policy_for(processor, max_tokens, min_tokens)
  return _Processing(processor, policy, hf_kv.special_ids(processor), Qwen3VLConfig.from_pretrained(path))


def check_instruction(spec: VLMInputSpec, instruction: str) -> str | None:
  from ipjax.vlm import hf_kv
  proc = processing(spec.path, spec.max_tokens, spec.min_tokens)
  return hf_kv.check_instruction(proc.processor, instruction)


def sample_inputs(frames: np.ndarray, instruction: str, spec: VLMInputSpec,
                  proc: _Processing | None = None) -> dict[str, np.ndarray]:
  """One sample's padded VLM inputs (module docstring). frames: uint8 [F, H, W, 3], F <= S.

  proc: the processing to use; None: `processing(spec.path, ...)`, transformers' processor (the Flax
  inference path passes the torch-free one, `ipjax.vlm.flax_kv`).
  Raises ValueError naming the size that does not fit (the loader turns it into a SampleError), and
  `hf_kv.PolicyMismatch` when the processor disagrees with the image policy (a setup error).
  """
  from ipjax.vlm import qwen3vl_inputs as qi
  from ipjax.vlm.prompt import PolicyMismatch
  proc = proc or processing(spec.path, spec.max_tokens, spec.min_tokens)
  vc = proc.cfg.vision
  S, Ti, Tt, L = spec.max_frames, spec.max_image_tokens, spec.max_text_tokens, spec.seq_len
  P = Ti * vc.merge_unit
  n = len(frames)
  if not 1 <= n <= S:
    raise ValueError(f"{n} observed frames for {S} VLM frame slots")
  inputs = proc.prepare([(frames, instruction)], spec.prompt_order)  # the precompute job's call
  grid_thw = qi._np(inputs["image_grid_thw"])
  batch = qi.prepare_batch(inputs, proc.cfg, max_patches=int(max(P, grid_thw.prod(-1).max())))
  layout = qi.token_layouts(batch, grid_thw, proc.ids, vc.spatial_merge_size)[0]
  want = proc.policy.grid(*frames.shape[1:3])
  if np.any(layout.grid != np.asarray(want)):
    raise PolicyMismatch(f"the processor gave token grids {layout.grid.tolist()} for {frames.shape[1]}x"
                               f"{frames.shape[2]} frames, the image policy {list(want)}")
  seq = int(batch["attention_mask"].sum())
  t_img = int(want[0] * want[1])
  t0, t1 = layout.text
  if t_img > Ti:
    raise ValueError(f"{t_img} VLM tokens per frame > max_image_tokens {Ti}")
  if t1 - t0 > Tt:
    raise ValueError(f"{t1 - t0} instruction tokens > max_text_tokens {Tt}")
  if seq > L:
    raise ValueError(f"{seq} VLM tokens in the prompt > max_seq_len {L}")

  out = {}
  pad_id = proc.processor.tokenizer.pad_token_id or 0
  out["input_ids"] = np.full((L,), pad_id, np.int32)
  out["input_ids"][:seq] = batch["input_ids"][0, :seq]
  out["attention_mask"] = (np.arange(L) < seq).astype(np.int32)
  out["position_ids"] = np.zeros((3, L), np.int32)
  out["position_ids"][:, :seq] = batch["position_ids"][:, 0, :seq]
  pixels = batch["pixel_values"]
  out["pixel_values"] = np.zeros((S * P, vc.patch_dim), np.float32)
  out["pixel_values"][:len(pixels)] = pixels
  out["patch_index"] = np.zeros((S, P), np.int32)
  out["patch_mask"] = np.ones((S, P), bool)
  out["rope_pos"] = np.zeros((S, P, 2), np.int32)
  out["interp_index"] = np.zeros((S, P, 4), np.int32)
  out["interp_weight"] = np.zeros((S, P, 4), np.float32)
  for key in ("patch_index", "patch_mask", "rope_pos", "interp_index", "interp_weight"):
    out[key][:n] = batch[key][:, :P]
  # Merged tokens: image i's k-th token is entry i * Ti + k of this sample's merger output [S * Ti].
  n_tok = n * t_img
  out["token_index"] = np.zeros((S * Ti,), np.int32)
  out["token_index"][:n_tok] = (np.arange(n)[:, None] * Ti + np.arange(t_img)[None, :]).reshape(-1)
  out["token_valid"] = np.arange(S * Ti) < n_tok
  out["image_index"] = np.zeros((S, Ti), np.int32)
  out["image_index"][:n, :t_img] = layout.image_index()
  out["image_mask"] = (np.arange(S)[:, None] < n) & (np.arange(Ti)[None, :] < t_img)
  out["image_grid"] = np.zeros((S, 2), np.int32)
  out["image_grid"][:n] = layout.grid
  out["text_index"] = np.zeros((Tt,), np.int32)
  out["text_index"][:t1 - t0] = np.arange(t0, t1)
  out["text_mask"] = np.arange(Tt) < t1 - t0
  return {PREFIX + k: v for k, v in out.items()}


@dataclasses.dataclass(frozen=True)
class LoaderInputs:
  """The loader's `DataConfig.sample_inputs` for the VLM in the loop: one sample's padded VLM inputs from its
  kept observed frames (stored resolution, unaugmented) and instruction, what the precompute job would
  feed the VLM. The VLM's settings are here; the fixed sizes (S, Ti, Tt) are the loader's own
  (`DataConfig.max_frames`, `max_image_tokens`, `max_text_tokens`). Picklable (the loader's workers build
  their own processor, `processing`)."""

  path: str  # local HF Qwen3-VL folder
  max_tokens: int = VLM_MAX_TOKENS
  min_tokens: int = VLM_MIN_TOKENS
  max_seq_len: int = 0
  prompt_order: str = "frames_first"

  def spec(self, data_cfg) -> VLMInputSpec:
    return VLMInputSpec(path=self.path, max_frames=data_cfg.max_frames, max_image_tokens=data_cfg.max_image_tokens,
                        max_text_tokens=data_cfg.max_text_tokens, max_tokens=self.max_tokens,
                        min_tokens=self.min_tokens, max_seq_len=self.max_seq_len, prompt_order=self.prompt_order)

  def __call__(self, sample, data_cfg) -> dict[str, np.ndarray]:
    from ipjax.data.schema import SampleError
    from ipjax.vlm.prompt import PolicyMismatch
    spec = self.spec(data_cfg)
    instruction = sample.instruction_json()
    why = check_instruction(spec, instruction)
    if why:
      raise SampleError(sample.sample_id, "instruction", why)
    try:
      return sample_inputs(sample.observed_images(), instruction, spec)
    except PolicyMismatch:  # a setup error, not this sample's
      raise
    except (ValueError, KeyError) as e:
      raise SampleError(sample.sample_id, "images", f"VLM inputs: {e}") from None


# ------------------------------------------------------------------------------------------ on device

def model_batch(batch: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
  """The loader's per-sample `vlm_*` arrays `[B, ...]` -> the one packed batch `Qwen3VL.__call__` reads."""
  b, s = batch["vlm_patch_index"].shape[:2]
  rows = batch["vlm_pixel_values"].shape[1]  # S * P
  ti = batch["vlm_token_index"].shape[1] // s
  flat = lambda x: x.reshape((b * s,) + x.shape[2:])
  out = dict(input_ids=batch["vlm_input_ids"], attention_mask=batch["vlm_attention_mask"],
             position_ids=jnp.moveaxis(batch["vlm_position_ids"], 1, 0),  # [3, B, L]
             pixel_values=batch["vlm_pixel_values"].reshape(b * rows, -1),
             patch_index=flat(batch["vlm_patch_index"] + (jnp.arange(b) * rows)[:, None, None]),
             patch_mask=flat(batch["vlm_patch_mask"]), rope_pos=flat(batch["vlm_rope_pos"]),
             interp_index=flat(batch["vlm_interp_index"]), interp_weight=flat(batch["vlm_interp_weight"]))
  # Sample b's merger output starts at b * S * (P / 4) = b * S * Ti in the packed [B * S * Ti] output.
  idx = (batch["vlm_token_index"] + (jnp.arange(b) * s * ti)[:, None]).reshape(-1)
  valid = batch["vlm_token_valid"].reshape(-1)
  # The n-th image token over the flattened [B, L] takes the n-th vision token: valid ones first, in order.
  out["token_index"] = idx[jnp.argsort(~valid, stable=True)]
  return out


def vlm_kv(vlm, batch: Mapping[str, jax.Array], dropout_key: jax.Array | None = None) -> dict[str, jax.Array]:
  """Runs the Flax Qwen3-VL `vlm` on the batch's `vlm_*` inputs; returns the stored-KV keys of the loader
  (kv_image_k/v `[B, L, S, Ti, kv_heads, head_dim]`, kv_image_mask `[B, S, Ti]`, kv_image_grid `[B, S, 2]`,
  kv_text_k/v `[B, L, Tt, kv_heads, head_dim]`, kv_text_mask `[B, Tt]`), in the VLM's compute dtype."""
  from ipjax.vlm.qwen3vl_inputs import gather_kv
  out = vlm(model_batch(batch), dropout_key=dropout_key)
  image_mask, text_mask = batch["vlm_image_mask"], batch["vlm_text_mask"]
  kv = gather_kv(out, dict(image_index=batch["vlm_image_index"], frame_valid=image_mask.any(-1),
                           image_grid=batch["vlm_image_grid"], text_index=batch["vlm_text_index"],
                           text_valid=text_mask))
  m = image_mask[:, None, :, :, None, None]
  return {"kv_image_k": jnp.where(m, kv["image_k"], 0), "kv_image_v": jnp.where(m, kv["image_v"], 0),
          "kv_image_mask": image_mask, "kv_image_grid": batch["vlm_image_grid"],
          "kv_text_k": kv["text_k"], "kv_text_v": kv["text_v"], "kv_text_mask": text_mask}
