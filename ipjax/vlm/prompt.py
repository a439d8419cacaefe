"""The VLM prompt and its token layout, shared by the torch and the Flax paths (no torch, no transformers).

The prompt is Qwen3-VL's chat-template rendering of one user turn holding every observed frame in order
and then the instruction JSON (no system prompt, no generation prompt: tokens after the instruction cannot
change its KV in a causal model):
  <|im_start|>user\\n<|vision_start|><|image_pad|><|vision_end|>...(one per frame){instruction}<|im_end|>\\n
and the processor expands each <|image_pad|> into the frame's h * w tokens (row-major). Slices: frame i =
[s_i, s_i + h_i w_i) with s_i one past the i-th <|vision_start|>; instruction = one past the last
<|vision_end|> up to (not including) the next <|im_end|>. With the prompt order "instruction_first" the
instruction follows the turn header instead (`ipjax.vlm.hf_kv` explains why that is a recipe switch).

A `processor` here is anything with Qwen3VLProcessor's token attributes (`image_token`,
`vision_start_token`, `vision_end_token`, their `*_id`s), a `tokenizer` answering
`tokenizer(text, add_special_tokens=False)["input_ids"]`, `convert_tokens_to_ids`, `unk_token_id` and
`all_special_tokens`, and an `image_processor` with `patch_size` and `merge_size`: transformers' processor
(`hf_kv.load_processor`) or the torch-free one (`ipjax.vlm.processor.Processor`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ipjax.grids import VLM_MAX_TOKENS, VLM_MIN_TOKENS, VLMImagePolicy


class VLMError(ValueError):
  """A VLM folder or an input that cannot be used; the message names what and why."""


class PolicyMismatch(VLMError):
  """The processor produced a token grid other than the image policy's (a setup problem, not a sample's)."""


PROMPT_ORDERS = ("frames_first", "instruction_first")  # module docstring; frames_first is the paper's
USER_HEADER = "<|im_start|>user\n"


@dataclasses.dataclass(frozen=True)
class SpecialIds:
  image_pad: int
  vision_start: int
  vision_end: int
  im_end: int
  header_len: int = 3  # tokens of USER_HEADER (where an instruction_first instruction starts)


def special_ids(processor) -> SpecialIds:
  tok = processor.tokenizer
  ids = SpecialIds(image_pad=int(processor.image_token_id), vision_start=int(processor.vision_start_token_id),
                   vision_end=int(processor.vision_end_token_id),
                   im_end=int(tok.convert_tokens_to_ids("<|im_end|>")),
                   header_len=len(tok(USER_HEADER, add_special_tokens=False)["input_ids"]))
  if ids.im_end == tok.unk_token_id:
    raise VLMError("the tokenizer has no <|im_end|> token; is this a Qwen3-VL folder?")
  return ids


def policy_for(processor, max_tokens: int = VLM_MAX_TOKENS, min_tokens: int = VLM_MIN_TOKENS) -> VLMImagePolicy:
  """The image policy with the processor's own pixels-per-token (patch_size x merge_size)."""
  ip = processor.image_processor
  factor = int(ip.patch_size * ip.merge_size)
  return VLMImagePolicy(max_tokens=max_tokens, min_tokens=min_tokens, factor=factor)


def check_order(order: str) -> str:
  if order not in PROMPT_ORDERS:
    raise VLMError(f"prompt order {order!r}: use one of {list(PROMPT_ORDERS)}")
  return order


def build_prompt(processor, num_frames: int, instruction: str, order: str = "frames_first") -> str:
  """One user turn: every frame's image placeholder in order, then the instruction, or the instruction
  first with order="instruction_first" (module docstring)."""
  frames = (processor.vision_start_token + processor.image_token + processor.vision_end_token) * num_frames
  body = f"{instruction}{frames}" if check_order(order) == "instruction_first" else f"{frames}{instruction}"
  return f"{USER_HEADER}{body}<|im_end|>\n"


def check_instruction(processor, instruction: str) -> str | None:
  """Why an instruction string cannot go into the prompt, or None if it can."""
  if not isinstance(instruction, str) or not instruction.strip():
    return "empty instruction"
  specials = [processor.image_token, processor.vision_start_token, processor.vision_end_token, "<|im_start|>",
              "<|im_end|>", *processor.tokenizer.all_special_tokens]
  for tok in specials:
    if tok and tok in instruction:
      return f"instruction contains the special token {tok}"
  return None


@dataclasses.dataclass
class TokenLayout:
  """Where one sample's frames and instruction sit in its token sequence."""

  frame_start: np.ndarray  # int64 [F]: index of each frame's first image token
  grid: np.ndarray  # int32 [F, 2]: (h, w) LLM-token grid of each frame, row-major in the sequence
  text: tuple[int, int]  # [start, end) of the instruction tokens

  def image_index(self) -> np.ndarray:
    """int64 [F, T] token indices of each frame (all frames of a sample share one grid, so one T)."""
    t = self.grid[:, 0] * self.grid[:, 1]
    if np.any(t != t[0]):
      raise VLMError(f"frames of one sample have different token grids {self.grid.tolist()}")
    return self.frame_start[:, None] + np.arange(t[0])[None, :]


def locate_tokens(input_ids: np.ndarray, grid_thw: np.ndarray, ids: SpecialIds, merge: int) -> TokenLayout:
  """Finds the frames and the instruction in one unpadded token sequence, of either prompt order.

  input_ids: int [S]. grid_thw: int [F, 3] the processor's `image_grid_thw` rows (1, 2h, 2w) for this sample.
  Checks the layout fully (every frame is <|vision_start|>, h * w image tokens, <|vision_end|>). Nothing
  between the last <|vision_end|> and <|im_end|> means the instruction came first, after the turn header.
  """
  input_ids = np.asarray(input_ids)
  starts = np.flatnonzero(input_ids == ids.vision_start)
  ends = np.flatnonzero(input_ids == ids.vision_end)
  n = len(grid_thw)
  if len(starts) != n or len(ends) != n:
    raise VLMError(f"{n} images but {len(starts)} <|vision_start|> and {len(ends)} <|vision_end|> tokens")
  grid = np.zeros((n, 2), np.int32)
  for i in range(n):
    t, gh, gw = (int(x) for x in grid_thw[i])
    if t != 1 or gh % merge or gw % merge:
      raise VLMError(f"image {i}: unexpected image_grid_thw {[t, gh, gw]}")
    grid[i] = gh // merge, gw // merge
    s, count = starts[i] + 1, (gh // merge) * (gw // merge)
    if ends[i] != s + count or not np.all(input_ids[s:s + count] == ids.image_pad):
      raise VLMError(f"image {i}: expected {count} image tokens between vision start/end")
  text_start = int(ends[-1]) + 1
  after = np.flatnonzero(input_ids[text_start:] == ids.im_end)
  if len(after) == 0:
    raise VLMError("no <|im_end|> after the last image")
  if after[0] > 0:
    return TokenLayout(frame_start=starts + 1, grid=grid, text=(text_start, text_start + int(after[0])))
  if starts[0] <= ids.header_len:
    raise VLMError("no instruction tokens between the last image and <|im_end|>, nor before the first image")
  return TokenLayout(frame_start=starts + 1, grid=grid, text=(ids.header_len, int(starts[0])))
