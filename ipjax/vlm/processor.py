"""Qwen3-VL's processor for frames and one prompt, without torch or transformers (the Flax VLM's host side).

    proc = Processor.from_folder("data/vlm_standin_tiny")     # tokenizer.json, preprocessor_config.json
    policy = prompt.policy_for(proc, max_tokens=16, min_tokens=4)
    inputs = proc.prepare_inputs([(frames, instruction_json)], policy)
    # input_ids, attention_mask int64 [B, S]; pixel_values float32 [N, C*T*P*P]; image_grid_thw int64 [I, 3]

It gives what `hf_kv.prepare_inputs` gets from transformers' `Qwen3VLProcessor` (tests/test_vlm_backend.py:
token ids equal, pixel values equal to float32 rounding), for the prompt of `prompt.build_prompt`:

- Text (`Tokenizer`): the folder's tokenizer.json through the `tokenizers` library, the Rust tokenizer
  that transformers' Qwen2Tokenizer wraps, so the same normaliser, pre-tokeniser, BPE and added tokens.
  Each <|image_pad|> of the prompt is first expanded to its frame's h * w tokens, as the HF processor
  does; a batch is padded on the right with the pad token, attention mask 0 there.
- Images (`ImageProcessor`, per frame uint8 [H, W, 3]): resized with PIL (bicubic, the config's
  `resample`) to the image policy's size (Qwen's smart resize, `image_policy.VLMImagePolicy`), rescaled
  as float64 x `rescale_factor` then float32, normalised (x - mean) / std in float32, and cut into
  P x P patches in Qwen's order: 2 x 2 merge blocks row-major, the 4 patches of a block row-major, each
  patch flattened as (channel, temporal, row, column) with the still frame repeated over the
  `temporal_patch_size` (2) temporal slots. transformers' PIL image processor does exactly these steps
  (PIL for the resize, numpy for the rest), which is why the values agree to the bit here.

The special-token rules (`prompt.check_instruction`) read `Tokenizer.all_special_tokens`: the named
tokens of tokenizer_config.json (bos, eos, unk, pad) and its additional/extra special tokens, as
transformers lists them.
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence

import numpy as np

from ipjax.grids import VLMImagePolicy
from ipjax.vlm.prompt import VLMError, build_prompt

TOKENIZER_FILE = "tokenizer.json"
TOKENIZER_CONFIG = "tokenizer_config.json"
PREPROCESSOR_CONFIG = "preprocessor_config.json"
# What a folder needs for `Processor.from_folder` (convert.qwen3vl copies these into a converted folder).
PROCESSOR_FILES = (TOKENIZER_FILE, TOKENIZER_CONFIG, PREPROCESSOR_CONFIG)


def _read_json(path: str) -> dict:
  try:
    with open(path) as f:
      return json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise VLMError(f"{path}: cannot read it ({e})") from None


def _token_text(value) -> str | None:
  """A special token as tokenizer_config.json writes it: a string or {"content": ...}."""
  if isinstance(value, dict):
    return value.get("content")
  return value if isinstance(value, str) else None


class Tokenizer:
  """The folder's tokenizer.json (the `tokenizers` library), with the small part of transformers'
  tokenizer interface that the prompt code reads (`__call__`, `convert_tokens_to_ids`, `pad_token_id`,
  `unk_token_id`, `all_special_tokens`)."""

  def __init__(self, folder: str):
    from tokenizers import Tokenizer as RustTokenizer

    file = os.path.join(folder, TOKENIZER_FILE)
    if not os.path.isfile(file):
      raise VLMError(f"{folder}: {TOKENIZER_FILE} is missing")
    try:
      self._tok = RustTokenizer.from_file(file)
    except Exception as e:  # noqa: BLE001 -- the Rust side raises a bare Exception for a bad file
      raise VLMError(f"{file}: cannot load it ({e})") from None
    cfg_file = os.path.join(folder, TOKENIZER_CONFIG)
    cfg = _read_json(cfg_file) if os.path.isfile(cfg_file) else {}
    named = {k: _token_text(cfg.get(k)) for k in ("bos_token", "eos_token", "unk_token", "pad_token")}
    extra = cfg.get("additional_special_tokens") or cfg.get("extra_special_tokens") or []
    if isinstance(extra, dict):  # extra_special_tokens may be a {name: token} mapping
      extra = list(extra.values())
    tokens = [t for t in named.values() if t] + [_token_text(t) for t in extra]
    self.all_special_tokens = list(dict.fromkeys(t for t in tokens if t))  # in order, without repeats
    self.unk_token_id = self._tok.token_to_id(named["unk_token"]) if named["unk_token"] else None
    self.pad_token_id = self._tok.token_to_id(named["pad_token"]) if named["pad_token"] else None

  def __call__(self, text: str, add_special_tokens: bool = True) -> dict[str, list[int]]:
    return {"input_ids": self._tok.encode(text, add_special_tokens=add_special_tokens).ids}

  def convert_tokens_to_ids(self, token: str) -> int | None:
    """The id of a vocabulary or added token; `unk_token_id` for one the tokenizer does not have."""
    i = self._tok.token_to_id(token)
    return self.unk_token_id if i is None else int(i)


@dataclasses.dataclass(frozen=True)
class ImageProcessor:
  """Qwen2-VL-style image preprocessing in numpy (module docstring); fields from preprocessor_config.json."""

  patch_size: int = 16
  merge_size: int = 2
  temporal_patch_size: int = 2
  image_mean: tuple[float, ...] = (0.5, 0.5, 0.5)
  image_std: tuple[float, ...] = (0.5, 0.5, 0.5)
  rescale_factor: float = 1 / 255
  resample: int = 3  # PIL's BICUBIC
  do_resize: bool = True
  do_rescale: bool = True
  do_normalize: bool = True

  @classmethod
  def from_folder(cls, folder: str) -> ImageProcessor:
    file = os.path.join(folder, PREPROCESSOR_CONFIG)
    if not os.path.isfile(file):
      raise VLMError(f"{folder}: {PREPROCESSOR_CONFIG} is missing")
    d = _read_json(file)
    kw = {f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d}
    for name in ("image_mean", "image_std"):
      if name in kw:
        kw[name] = tuple(float(v) for v in (kw[name] if isinstance(kw[name], list) else [kw[name]] * 3))
    return cls(**kw)

  def patches(self, image: np.ndarray, policy: VLMImagePolicy) -> tuple[np.ndarray, tuple[int, int, int]]:
    """One RGB frame uint8 [H, W, 3] -> (patches float32 [gh * gw, 3 * T * P * P], grid (1, gh, gw)) with
    gh, gw in ViT patches (twice the policy's token grid)."""
    from PIL import Image

    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
      raise VLMError(f"frames must be uint8 [H, W, 3] RGB, got {image.dtype} {list(image.shape)}")
    h, w = image.shape[:2]
    if self.do_resize:
      rh, rw = policy.resized_size(h, w)
      # PIL's resize on the uint8 image, exactly as transformers' PIL image processor does.
      pil = Image.fromarray(np.ascontiguousarray(image))
      image = np.asarray(pil.resize((rw, rh), resample=self.resample))
    x = image
    if self.do_rescale:
      x = (x.astype(np.float64) * self.rescale_factor).astype(np.float32)  # transformers' upcast, then down
    x = x.astype(np.float32)
    if self.do_normalize:
      x = (x - np.asarray(self.image_mean, np.float32)) / np.asarray(self.image_std, np.float32)
    p, m, t = self.patch_size, self.merge_size, self.temporal_patch_size
    rh, rw = x.shape[:2]
    gh, gw = rh // p, rw // p
    if gh * p != rh or gw * p != rw or gh % m or gw % m:
      raise VLMError(f"a {rw}x{rh} image is not a whole number of {m}x{m} blocks of {p} px patches")
    c = x.shape[2]
    blocks = x.transpose(2, 0, 1).reshape(c, gh // m, m, p, gw // m, m, p)
    blocks = blocks.transpose(1, 4, 2, 5, 0, 3, 6)  # [gh/m, gw/m, m, m, C, P, P]
    # The still frame fills every temporal slot of the Conv3d patch (a video would give T frames).
    blocks = np.broadcast_to(blocks[:, :, :, :, :, None], blocks.shape[:5] + (t,) + blocks.shape[5:])
    return np.ascontiguousarray(blocks.reshape(gh * gw, c * t * p * p), np.float32), (1, gh, gw)


class Processor:
  """Tokenizer + image processor of a Qwen3-VL folder, with Qwen3VLProcessor's token attributes."""

  image_token = "<|image_pad|>"
  vision_start_token = "<|vision_start|>"
  vision_end_token = "<|vision_end|>"

  def __init__(self, tokenizer: Tokenizer, image_processor: ImageProcessor, folder: str = ""):
    self.tokenizer, self.image_processor, self.folder = tokenizer, image_processor, folder
    ids = {}
    for name in ("image_token", "vision_start_token", "vision_end_token"):
      i = tokenizer._tok.token_to_id(getattr(self, name))
      if i is None:
        raise VLMError(f"{folder}: the tokenizer has no {getattr(self, name)} token; is this a Qwen3-VL "
                       "folder?")
      ids[name + "_id"] = int(i)
    self.image_token_id = ids["image_token_id"]
    self.vision_start_token_id = ids["vision_start_token_id"]
    self.vision_end_token_id = ids["vision_end_token_id"]

  @classmethod
  def from_folder(cls, folder: str) -> Processor:
    if not os.path.isdir(folder):
      raise VLMError(f"{folder}: not a folder")
    return cls(Tokenizer(folder), ImageProcessor.from_folder(folder), folder)

  def prepare_inputs(self, items: Sequence[tuple[np.ndarray, str]], policy: VLMImagePolicy,
                     order: str = "frames_first") -> dict[str, np.ndarray]:
    """`hf_kv.prepare_inputs` without torch: for (frames uint8 [F, H, W, 3], instruction) pairs, the
    prompt of `build_prompt`, right-padded ids and mask int64 [B, S], the frames' patch rows float32
    [sum of gh * gw, C*T*P*P] (images in order over the batch) and image_grid_thw int64 [I, 3]."""
    unit = self.image_processor.merge_size ** 2
    rows, grids, seqs = [], [], []
    for frames, instruction in items:
      pieces = build_prompt(self, len(frames), instruction, order).split(self.image_token)
      text = pieces[0]
      for frame, piece in zip(frames, pieces[1:]):
        patches, grid = self.image_processor.patches(np.asarray(frame), policy)
        rows.append(patches)
        grids.append(grid)
        text += self.image_token * (grid[0] * grid[1] * grid[2] // unit) + piece
      seqs.append(self.tokenizer(text)["input_ids"])
    longest = max(len(s) for s in seqs)
    pad = self.tokenizer.pad_token_id or 0
    ids = np.full((len(seqs), longest), pad, np.int64)
    mask = np.zeros((len(seqs), longest), np.int64)
    for b, s in enumerate(seqs):
      ids[b, :len(s)], mask[b, :len(s)] = s, 1
    return {"input_ids": ids, "attention_mask": mask, "pixel_values": np.concatenate(rows, axis=0),
            "image_grid_thw": np.asarray(grids, np.int64).reshape(-1, 3)}
