"""The semantics stand-in: the tiny Qwen3-VL pre-trained on the built-in synthetic scenes to ground the target.

Over 500 lines on purpose: the stand-in's whole recipe (answers, training inputs, losses, training,
decoding, scoring, the KV probe and the report), one job a reader follows top to bottom.

    python -m ipjax.vlm.grounding --config configs/vlm_standin.py:tiny --data data/synthetic_tiny --out DIR

The tiny random Qwen3-VL (`ipjax.vlm.tiny`) gives the I-Perceive model keys and values that carry no
grounding, so a model trained on them ignores the instruction. This module trains that tiny VLM (same
initialisation as `write_tiny`, same tokenizer and processor) the way Qwen3-VL learns grounding: next-token
cross-entropy on an assistant answer that names, as text in 0-1000 relative coordinates, where the
referred object is. The user turn is exactly the precompute job's prompt (`hf_kv.build_prompt` through
`inloop.sample_inputs`: the observed frames, i.e. start + context and never the target, then the
instruction JSON); the answer follows as a second chat turn, so the prompt's keys and values (all the
fusion ever reads) come from the same tokens at the same positions as at precompute time:

  <|im_start|>user\\n<frames><instruction><|im_end|>\\n<|im_start|>assistant\\n{answer}<|im_end|>

Answer (Qwen3-VL's JSON grounding style, `format_answer` / `parse_answer`): one entry per observed frame
in which the target has pixels, in frame order, frames numbered from 1 (the start frame):

  [{"frame":1,"point_2d":[412,230],"bbox_2d":[380,190,450,275]}, {"frame":3, ...}]
  []                                          (not visible in any observed frame)

bbox_2d is optional (`answer_box`): without it an entry is half as many tokens, and the Flax model has no
KV cache, so decoding pays a full forward per token.

point_2d is the target-mask pixel nearest the mask centroid (so it lies on the object, as the loader's
`target_point`), bbox_2d the mask's bounding box; x right, y down, in [0, 1000] of the frame. The first
entry is "where is it" (greedy decoding emits it first); the rest are per-frame answers that give every
observed frame a supervised grounding target.

Outputs in DIR: an HF folder (config.json, model.safetensors, tokenizer and processor files) that
`transformers.Qwen3VLForConditionalGeneration` and `hf_kv.load_vlm` (hence `ipjax.precompute --vlm DIR`)
load as a real Qwen3-VL folder, `metrics.jsonl` (training loss per log step) and `grounding_report.json`
(greedy-decoding accuracy on the held-out val/test scenes against chance, and a linear probe of the
instruction tokens' stored KV). `ensure_vlm_standin` does nothing when those outputs exist.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ipjax.data.schema import POINT_SCALE

ANSWER_OPEN = "<|im_start|>assistant\n"  # the assistant turn's header: given, not predicted
ANSWER_CLOSE = "<|im_end|>"  # predicted: it ends the answer
OUTPUTS = ("config.json", "model.safetensors", "tokenizer.json", "preprocessor_config.json",
           "grounding_report.json")


# ============================================================================ answers

class AnswerError(ValueError):
  """A text that is not a well-formed grounding answer."""


@dataclasses.dataclass(frozen=True)
class FrameGrounding:
  """Where the target is in one observed frame, in [0, POINT_SCALE] relative coordinates (x right, y down)."""

  frame: int  # 1-based observed-frame number (1 = start frame)
  point: tuple[int, int]  # (x, y)
  box: tuple[int, int, int, int] | None  # (x1, y1, x2, y2); None: the answer states the point only


def format_answer(entries: Sequence[FrameGrounding]) -> str:
  """The answer text (module docstring); `[]` when the target is in no observed frame."""
  def one(g):
    box = "" if g.box is None else f',"bbox_2d":[{g.box[0]},{g.box[1]},{g.box[2]},{g.box[3]}]'
    return f'{{"frame":{g.frame},"point_2d":[{g.point[0]},{g.point[1]}]{box}}}'
  return "[" + ",".join(one(g) for g in entries) + "]"


_ENTRY = re.compile(r'\{"frame":(\d+),"point_2d":\[(\d+),(\d+)\](?:,"bbox_2d":\[(\d+),(\d+),(\d+),(\d+)\])?\}')


def parse_answer(text: str, num_frames: int | None = None) -> list[FrameGrounding]:
  """Inverse of `format_answer`; raises AnswerError for anything else (wrong syntax, coordinates outside
  [0, 1000], an empty or inverted box, frames out of order or beyond `num_frames`)."""
  text = text.strip()
  if text.endswith(ANSWER_CLOSE):
    text = text[:-len(ANSWER_CLOSE)].rstrip()
  if not (text.startswith("[") and text.endswith("]")):
    raise AnswerError(f"not a JSON list: {text[:60]!r}")
  body, out, pos = text[1:-1], [], 0
  while pos < len(body):
    if out:
      if body[pos] != ",":
        raise AnswerError(f"expected ',' at {pos + 1}: {text[:60]!r}")
      pos += 1
    m = _ENTRY.match(body, pos)
    if m is None:
      raise AnswerError(f"malformed entry at {pos + 1}: {body[pos:pos + 40]!r}")
    f, px, py = (int(v) for v in m.groups()[:3])
    box = None if m.group(4) is None else tuple(int(v) for v in m.groups()[3:])
    if any(v > POINT_SCALE for v in (px, py, *(box or ()))):
      raise AnswerError(f"coordinate beyond {POINT_SCALE}: {m.group(0)}")
    if box is not None and (box[2] <= box[0] or box[3] <= box[1]):
      raise AnswerError(f"empty or inverted box: {m.group(0)}")
    if f < 1 or (num_frames is not None and f > num_frames) or (out and f <= out[-1].frame):
      raise AnswerError(f"frame {f} out of range or order: {text[:60]!r}")
    out.append(FrameGrounding(f, (px, py), box))
    pos = m.end()
  return out


def mask_grounding(mask: np.ndarray, frame: int) -> FrameGrounding | None:
  """The grounding of a bool [H, W] target mask (None if empty): point = the mask pixel nearest the
  centroid (pixel centre), box = the pixel-edge bounding box, both scaled to [0, POINT_SCALE]."""
  ii, jj = np.nonzero(mask)
  if len(ii) == 0:
    return None
  h, w = mask.shape
  n = int(np.argmin((ii - ii.mean()) ** 2 + (jj - jj.mean()) ** 2))
  sx, sy = POINT_SCALE / w, POINT_SCALE / h
  point = (int(round((jj[n] + 0.5) * sx)), int(round((ii[n] + 0.5) * sy)))
  box = (int(math.floor(jj.min() * sx)), int(math.floor(ii.min() * sy)),
         int(math.ceil((jj.max() + 1) * sx)), int(math.ceil((ii.max() + 1) * sy)))
  return FrameGrounding(frame, point, box)


def target_masks(sample) -> np.ndarray:
  """bool [F-1, H, W]: the target's pixels in each observed frame (all False without instance masks)."""
  obs = sample.num_observed
  if sample.instance is None or sample.target_object_id is None:
    return np.zeros((obs,) + sample.frame_size, bool)
  return np.asarray(sample.instance[:obs]) == sample.target_object_id


def masks_answer(masks: np.ndarray) -> list[FrameGrounding]:
  """The answer entries of per-frame masks bool [F-1, H, W] (frames numbered from 1)."""
  return [g for i, m in enumerate(masks) if (g := mask_grounding(m, i + 1)) is not None]



MIN_REFERRED_PIXELS = 30  # an object named by an extra referring example covers at least this much of a frame


def referring_examples(sample, scene, n: int, rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
  """Up to `n` (instruction JSON, masks bool [F-1, H, W]) naming other objects seen in the sample's observed
  frames, each unambiguously by its words ("look at the red chair", ipjax/data/instructions.py): the same
  frames with another object asked for, so that only reading the words tells the targets apart (a sample's
  own target alone can be found by where furniture is)."""
  from ipjax.data.instructions import TEMPLATES, ambiguous, base_words
  from ipjax.data.schema import instruction_json
  if sample.instance is None:
    return []
  obs = np.asarray(sample.instance[:sample.num_observed])
  ids, counts = np.unique(obs, return_counts=True)
  seen = {int(i) for i, c in zip(ids, counts) if c >= MIN_REFERRED_PIXELS}
  texts = next(t for t in TEMPLATES if t.name == "look_at").texts
  objs = [o for o in scene.furniture() if o.instance_id in seen and o.instance_id != sample.target_object_id
          and not ambiguous(o, scene)]
  out = []
  for k in rng.permutation(len(objs))[:n]:
    obj = objs[int(k)]
    text = texts[int(rng.integers(len(texts)))].format(obj=base_words(obj))
    out.append((instruction_json(text), obs == obj.instance_id))
  return out


# ============================================================================ training inputs

@dataclasses.dataclass(frozen=True)
class Layout:
  """Fixed sizes of one example (static shapes: the step compiles once)."""

  spec: object  # ipjax.vlm.inloop.VLMInputSpec: the prompt part (its max_seq_len = L includes the answer)
  max_answer: int  # A: answer tokens incl. the header and <|im_end|>


def make_layout(vlm_path: str, cfg) -> Layout:
  from ipjax.vlm.inloop import VLMInputSpec
  prompt = cfg.max_frames * (cfg.max_image_tokens + 2) + cfg.max_text_tokens + 16
  spec = VLMInputSpec(path=vlm_path, max_frames=cfg.max_frames, max_image_tokens=cfg.max_image_tokens,
                      max_text_tokens=cfg.max_text_tokens, max_tokens=cfg.max_tokens, min_tokens=cfg.min_tokens,
                      max_seq_len=prompt + cfg.max_answer_tokens,
                      prompt_order=cfg.get("prompt_order", "frames_first"))
  return Layout(spec, cfg.max_answer_tokens)


def example(frames: np.ndarray, instruction: str, answer: str | None, layout: Layout) -> dict[str, np.ndarray]:
  """One training / decoding example: the loader's `vlm_*` prompt inputs (`inloop.sample_inputs`, i.e. the
  precompute job's prompt and processor call) with the assistant turn appended (`with_answer`)."""
  from ipjax.vlm import inloop
  return with_answer(inloop.sample_inputs(frames, instruction, layout.spec), answer, layout)


ANSWER_KEYS = ("vlm_input_ids", "vlm_attention_mask", "vlm_position_ids", "loss_mask", "answer_start",
               "answer_limit")  # what `with_answer` writes; the rest of an example does not depend on the answer


def with_answer(x: Mapping[str, np.ndarray], answer: str | None, layout: Layout) -> dict[str, np.ndarray]:
  """`inloop.sample_inputs` output x with the assistant turn appended after the prompt, and

    loss_mask  bool [L]: position t's logits are scored against token t + 1 (the answer and <|im_end|>)
    answer_start int32: index of the first answer token (decoding writes from here)
    answer_limit int32: one past the last slot of the answer budget

  answer=None: only the header (for greedy decoding); the answer budget A must hold header + answer.
  """
  from ipjax.vlm import inloop
  x = {k: np.array(v) for k, v in x.items()}
  tok = inloop.processing(layout.spec.path, layout.spec.max_tokens, layout.spec.min_tokens).processor.tokenizer
  head = tok(ANSWER_OPEN, add_special_tokens=False)["input_ids"]
  body = [] if answer is None else tok(answer + ANSWER_CLOSE, add_special_tokens=False)["input_ids"]
  if len(head) + len(body) > layout.max_answer:
    raise ValueError(f"answer of {len(head) + len(body)} tokens > max_answer_tokens {layout.max_answer}")
  ids, mask, pos = x["vlm_input_ids"], x["vlm_attention_mask"], x["vlm_position_ids"]
  seq = int(mask.sum())
  if seq + layout.max_answer > len(ids):
    raise ValueError(f"{seq} prompt tokens leave no room for {layout.max_answer} answer tokens in {len(ids)}")
  turn = np.asarray(head + body, np.int32)
  ids[seq:seq + len(turn)] = turn
  mask[seq:seq + len(turn)] = 1
  # After the prompt's last (text) token at position p, text continues at p + 1 on all three M-RoPE axes
  # (transformers' get_rope_index); positions cover the whole answer budget so decoding can fill it in.
  pos[:, seq:seq + layout.max_answer] = pos[0, seq - 1] + 1 + np.arange(layout.max_answer)
  start = seq + len(head)
  loss = np.zeros(len(ids), bool)
  loss[start - 1:start - 1 + len(body)] = True
  x["loss_mask"] = loss
  x["answer_start"] = np.int32(start)
  x["answer_limit"] = np.int32(seq + layout.max_answer)
  return x


def stack(examples: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  return {k: np.stack([e[k] for e in examples]) for k in examples[0]}


# ============================================================================ model, loss

def lm_logits(vlm, batch: Mapping[str, jax.Array], out: Mapping[str, jax.Array] | None = None) -> jax.Array:
  """float32 [B, L, V]: next-token logits of the Flax Qwen3-VL on `vlm_*` inputs. The LM head is the tied
  token embedding (the tiny config has tie_word_embeddings=True, as the 4B), logits = final-norm hidden @ E^T.
  out: the model's output on the batch with `return_hidden=True`, when already computed."""
  from ipjax.vlm.inloop import model_batch
  if not vlm.cfg.tie_word_embeddings:
    raise ValueError("the stand-in needs tied word embeddings (the Flax model holds no separate LM head)")
  hidden = (vlm(model_batch(batch), return_hidden=True) if out is None else out)["hidden"]  # [B, L, D]
  emb = vlm.language_model.embed_tokens.embedding[...]  # [V, D]
  return jnp.einsum("bld,vd->blv", hidden.astype(jnp.float32), emb.astype(jnp.float32))


def lm_loss(vlm, batch: Mapping[str, jax.Array], logits: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
  """Mean next-token cross-entropy over `loss_mask` (as transformers' loss with labels -100 elsewhere),
  and the number of scored tokens. logits: `lm_logits(vlm, batch)` when already computed."""
  logits = (lm_logits(vlm, batch) if logits is None else logits)[:, :-1]
  target = batch["vlm_input_ids"][:, 1:]
  m = batch["loss_mask"][:, :-1].astype(jnp.float32)
  logp = jax.nn.log_softmax(logits, axis=-1)
  nll = -jnp.take_along_axis(logp, target[..., None], axis=-1)[..., 0]
  n = m.sum()
  return (nll * m).sum() / jnp.maximum(n, 1.0), n


# Token grounding (cfg.token_loss > 0): a linear read-out of the image tokens' stored K and V at the last
# KV layer learns, with the VLM, whether each token shows the instruction's target. With the instruction
# first in the prompt this teaches the frames' KV (what the fusion reads) to mark the target, as a real
# Qwen3-VL's image tokens carry what the query picked out; the read-out is not exported.
PROBE = "token_probe."


def init_probe(cfg_dict: Mapping, categories: int = 0) -> dict[str, np.ndarray]:
  """The read-outs' zero init: the target score (w [2 * kv_heads * head_dim], b) and, with `categories` > 0,
  the category classifier (cat_w [2 * kv_heads * head_dim, categories], cat_b)."""
  text = cfg_dict["text_config"]
  dim = 2 * int(text["num_key_value_heads"]) * int(text.get("head_dim") or text["hidden_size"] // text["num_attention_heads"])
  out = {PROBE + "w": np.zeros((dim,), np.float32), PROBE + "b": np.zeros((), np.float32)}
  if categories:
    out |= {PROBE + "cat_w": np.zeros((dim, categories), np.float32), PROBE + "cat_b": np.zeros((categories,), np.float32)}
  return out


def split_probe(params: Mapping[str, jax.Array]) -> tuple[dict, dict]:
  """(the VLM's params, the read-out's) of one flat dict."""
  return ({k: v for k, v in params.items() if not k.startswith(PROBE)},
          {k: v for k, v in params.items() if k.startswith(PROBE)})


def token_targets(masks: np.ndarray, grid: np.ndarray, max_frames: int, max_tokens: int) -> np.ndarray:
  """float32 [S, Ti]: 1 where VLM token (row-major on the frame's h x w grid) covers a target pixel of that
  observed frame's mask (`masks` bool [F, H, W]), as the image oracle marks tokens (ipjax/oracle_kv.py)."""
  from ipjax.oracle_kv import token_target_marker
  out = np.zeros((max_frames, max_tokens), np.float32)
  for i, m in enumerate(masks[:max_frames]):
    h, w = (int(x) for x in grid[i])
    out[i, :h * w] = token_target_marker(m[None].astype(np.int32), 1, (h, w))[0]
  return out


def _image_token_kv(out: Mapping[str, jax.Array], batch: Mapping[str, jax.Array], layer: int) -> jax.Array:
  """float32 [B, S, Ti, 2 * kv_heads * head_dim]: each image token's K and V at stored KV layer `layer`
  (`out` of the Flax Qwen3-VL: k, v `[L, B, seq, kv_heads, head_dim]`)."""
  k, v = out["k"][layer].astype(jnp.float32), out["v"][layer].astype(jnp.float32)
  b, seq = k.shape[:2]
  feats = jnp.concatenate([k.reshape(b, seq, -1), v.reshape(b, seq, -1)], axis=-1)
  idx = batch["vlm_image_index"]  # [B, S, Ti]
  g = jnp.take_along_axis(feats, idx.reshape(b, -1)[..., None], axis=1)
  return g.reshape(idx.shape + (feats.shape[-1],))


def token_categories(semantic: np.ndarray, grid: np.ndarray, max_frames: int, max_tokens: int) -> np.ndarray:
  """int32 [S, Ti]: the most common semantic id (`ipjax.data.scene.SEMANTIC_ID`) among the pixels each VLM
  token covers (`oracle_kv.pixel_tokens`, as the target marker) of `semantic` [F, H, W]."""
  from ipjax.oracle_kv import pixel_tokens
  out = np.zeros((max_frames, max_tokens), np.int32)
  for i, sem in enumerate(semantic[:max_frames]):
    h, w = (int(x) for x in grid[i])
    token = pixel_tokens(sem.shape, (h, w))
    counts = np.zeros((h * w, int(sem.max()) + 1), np.int64)
    np.add.at(counts, (token.ravel(), sem.ravel().astype(np.int64)), 1)
    out[i, :h * w] = counts.argmax(-1)
  return out


def token_logits(out: Mapping[str, jax.Array], batch: Mapping[str, jax.Array], probe: Mapping[str, jax.Array]
                 ) -> jax.Array:
  """float32 [B, S, Ti]: the read-out of each image token's K and V at the last KV layer."""
  return _image_token_kv(out, batch, -1) @ probe[PROBE + "w"] + probe[PROBE + "b"]


def category_logits(out: Mapping[str, jax.Array], batch: Mapping[str, jax.Array], probe: Mapping[str, jax.Array]
                    ) -> jax.Array:
  """float32 [B, S, Ti, C]: the category read-out of each image token's K and V at the first KV layer, early
  enough that the layers after it can compare what a token shows with what the words name."""
  return _image_token_kv(out, batch, 0) @ probe[PROBE + "cat_w"] + probe[PROBE + "cat_b"]


def category_loss(logits: jax.Array, batch: Mapping[str, jax.Array]) -> jax.Array:
  """Mean cross-entropy of each real image token's majority category (`token_category`)."""
  m = batch["vlm_image_mask"].astype(jnp.float32)
  nll = -jnp.take_along_axis(jax.nn.log_softmax(logits, -1), batch["token_category"][..., None], -1)[..., 0]
  return (nll * m).sum() / jnp.maximum(m.sum(), 1.0)


def token_loss(logits: jax.Array, batch: Mapping[str, jax.Array]) -> jax.Array:
  """Class-balanced BCE over the real image tokens: the mean over target tokens and over the others,
  averaged (a target covers few tokens)."""
  y = batch["token_target"]
  m = batch["vlm_image_mask"].astype(jnp.float32)
  pos, neg = m * y, m * (1 - y)
  bce_pos, bce_neg = -jax.nn.log_sigmoid(logits), -jax.nn.log_sigmoid(-logits)
  return 0.5 * ((bce_pos * pos).sum() / jnp.maximum(pos.sum(), 1.0) + (bce_neg * neg).sum() / jnp.maximum(neg.sum(), 1.0))


def standin_loss(params: Mapping[str, jax.Array], module, batch: Mapping[str, jax.Array], token_weight: float,
                 category_weight: float = 0.0) -> tuple[jax.Array, dict]:
  """lm_loss + token_weight * token_loss + category_weight * category_loss (one forward), and its parts."""
  from ipjax.vlm.inloop import model_batch
  vlm_p, probe = split_probe(params)
  vlm = module.merge(vlm_p)
  if not token_weight and not category_weight:
    lm, n = lm_loss(vlm, batch)
    return lm, {"lm": lm, "tokens": n}
  out = vlm(model_batch(batch), return_hidden=True)  # one forward for all losses
  lm, n = lm_loss(vlm, batch, lm_logits(vlm, batch, out))
  parts, total = {"lm": lm, "tokens": n}, lm
  if token_weight:
    parts["token"] = token_loss(token_logits(out, batch, probe), batch)
    total = total + token_weight * parts["token"]
  if category_weight:
    parts["category"] = category_loss(category_logits(out, batch, probe), batch)
    total = total + category_weight * parts["category"]
  return total, parts


# ============================================================================ data

@dataclasses.dataclass
class Split:
  examples: dict[str, np.ndarray]  # stacked `example`s with answers (teacher forcing)
  prompts: dict[str, np.ndarray]  # the same with the header only (decoding)
  answers: list[list[FrameGrounding]]
  masks: list[np.ndarray]  # bool [F-1, H, W] per sample
  scenes: list[str]
  visible_start: np.ndarray  # bool [N]
  sample: np.ndarray  # int [N]: which sample of the split each example asks about (referring ones repeat it)
  own: np.ndarray  # bool [N]: the example is its sample's own instruction (not a referring one)

  def take(self, idx: np.ndarray) -> "Split":
    """The examples `idx` (int [M]) as a Split."""
    pick = lambda xs: [xs[i] for i in idx]
    return Split({k: v[idx] for k, v in self.examples.items()}, {k: v[idx] for k, v in self.prompts.items()},
                 pick(self.answers), pick(self.masks), pick(self.scenes), self.visible_start[idx],
                 self.sample[idx], self.own[idx])


def load_split(data_dir: str, split: str, layout: Layout, max_entries: int, box: bool = True, limit: int = 0,
               referring: int = 0, seed: int = 0, progress: bool = True) -> Split:
  """Examples of one split; the answer text keeps the first `max_entries` visible frames, with their boxes
  if `box` (the full truth stays in `answers` for scoring). `referring` > 0 adds up to that many examples per
  sample naming other objects in its frames (`referring_examples`; for training)."""
  from tqdm import tqdm

  from ipjax.data.records import open_split
  from ipjax.data.synthetic import load_scene
  from ipjax.vlm import inloop
  src = open_split(data_dir, split)
  n = len(src) if not limit else min(limit, len(src))
  rng = np.random.default_rng(seed)
  scene_of: dict = {}
  ex, pr, answers, masks, scenes, which = [], [], [], [], [], []
  for i in tqdm(range(n), desc=f"inputs {split}", disable=not progress, leave=False):
    s = src.get(i)
    frames = s.observed_images()[:layout.spec.max_frames]
    semantic = np.asarray(s.semantic[:len(frames)]) if s.semantic is not None else np.zeros(frames.shape[:3], np.int32)
    categories = None  # the frames' token categories: the same for every example on these frames
    asks = [(s.instruction_json(), target_masks(s))]
    if referring:
      if s.scene_id not in scene_of:
        scene_of[s.scene_id] = load_scene(data_dir, s.scene_id)[0]
      asks += referring_examples(s, scene_of[s.scene_id], referring, rng)
    for instruction, m in asks:
      ans = [g for g in masks_answer(m) if g.frame <= len(frames)]
      said = [g if box else dataclasses.replace(g, box=None) for g in ans[:max_entries]]
      x = inloop.sample_inputs(frames, instruction, layout.spec)
      x["token_target"] = token_targets(m, x["vlm_image_grid"], layout.spec.max_frames,
                                        layout.spec.max_image_tokens)
      if categories is None:
        categories = token_categories(semantic, x["vlm_image_grid"], layout.spec.max_frames,
                                      layout.spec.max_image_tokens)
      x["token_category"] = categories
      ex.append(with_answer(x, format_answer(said), layout))
      pr.append({k: v for k, v in with_answer(x, None, layout).items() if k in ANSWER_KEYS})
      answers.append(ans)
      masks.append(m[:len(frames)])
      scenes.append(s.scene_id)
      which.append(i)
  vis = np.asarray([bool(a) and a[0].frame == 1 for a in answers])
  which = np.asarray(which)
  own = np.r_[True, which[1:] != which[:-1]] if len(which) else np.zeros(0, bool)
  examples = stack(ex)
  del ex
  # The header-only prompts share every array but the answer's with the examples (the frames' pixels are
  # most of the memory: ~1.8 MB an example at the main command's size).
  prompts = {**{k: v for k, v in examples.items() if k not in ANSWER_KEYS}, **stack(pr)}
  return Split(examples, prompts, answers, masks, scenes, vis, which, own)


# ============================================================================ training

def init_params(base: str, kv_layers: Sequence[int] = (8, 35)) -> tuple[object, dict[str, np.ndarray], dict]:
  """(ModuleDef of the Flax Qwen3-VL returning the KV of `kv_layers`, its {dotted path: float32} params
  imported from the HF folder `base`, the folder's config.json dict)."""
  # convert/ sits above ipjax; the HF <-> Flax renames live there (as for post-training's export).
  from ipjax.vlm.hf_checkpoint import import_hf

  from ipjax.params import ModuleDef, dotted
  from ipjax.vlm.qwen3vl import Qwen3VL
  params, _, cfg = import_hf(base)
  with open(os.path.join(base, "config.json")) as f:
    cfg_dict = json.load(f)
  from flax import nnx
  module = ModuleDef(nnx.eval_shape(lambda: Qwen3VL(cfg, kv_layers=tuple(kv_layers), rngs=nnx.Rngs(0))))
  return module, {dotted(k): np.asarray(v, np.float32) for k, v in params.items()}, cfg_dict


def optimizer(cfg, steps: int):
  import ml_collections

  from ipjax.optim import make_train_optimizer
  o = ml_collections.ConfigDict(dict(lr=cfg.lr, end_lr=cfg.end_lr, warmup_steps=cfg.warmup_steps,
                                     weight_decay=cfg.weight_decay, b1=0.9, b2=0.99, clip_norm=1.0,
                                     trainable=[(".*", "train")]))
  return make_train_optimizer(o, steps)


def make_step(module, tx, token_weight: float = 0.0, category_weight: float = 0.0) -> Callable:
  @jax.jit
  def step(params, opt_state, batch):
    (loss, parts), grads = jax.value_and_grad(
        lambda p: standin_loss(p, module, batch, token_weight, category_weight), has_aux=True)(params)
    updates, opt_state = tx.update(grads, opt_state, params)
    params = jax.tree.map(lambda a, u: a + u, params, updates)
    return params, opt_state, {"loss": loss, **parts, "grad_norm": _global_norm(grads)}

  return step


def _global_norm(tree) -> jax.Array:
  return jnp.sqrt(sum(jnp.sum(jnp.square(x)) for x in jax.tree.leaves(tree)))


def train(module, params: dict, data: Split, cfg, metrics_path: str | None = None, progress: bool = True
          ) -> tuple[dict, list[dict]]:
  """`cfg.steps` AdamW steps of `lm_loss` on random batches of `data.examples`. Returns (params, log rows)."""
  from tqdm import tqdm
  tx, schedule = optimizer(cfg, cfg.steps)
  params = {k: jnp.asarray(v) for k, v in params.items()}
  opt_state = tx.init(params)
  step = make_step(module, tx, float(cfg.get("token_loss", 0.0)), float(cfg.get("category_loss", 0.0)))
  rng = np.random.default_rng(cfg.seed)
  n = len(data.answers)
  rows, t0 = [], time.time()
  out = open(metrics_path, "w") if metrics_path else None
  bar = tqdm(range(cfg.steps), desc="grounding", disable=not progress)
  order, cursor = rng.permutation(n), 0
  try:
    for i in bar:
      if cursor + cfg.batch_size > n:
        order, cursor = rng.permutation(n), 0
      idx = order[cursor:cursor + cfg.batch_size]
      cursor += cfg.batch_size
      batch = {k: v[idx] for k, v in data.examples.items()}
      params, opt_state, m = step(params, opt_state, batch)
      if (i + 1) % cfg.log_every == 0 or i + 1 == cfg.steps or i == 0:
        row = {"step": i + 1, "loss": float(m["loss"]), "lm_loss": float(m["lm"]),
               **{f"{k}_loss": float(m[k]) for k in ("token", "category") if k in m}, "grad_norm": float(m["grad_norm"]),
               "lr": float(schedule(i)), "tokens": int(m["tokens"]), "time_s": round(time.time() - t0, 2)}
        rows.append(row)
        bar.set_postfix(loss=f"{row['loss']:.3f}")
        if out:
          out.write(json.dumps(row) + "\n")
          out.flush()
  finally:
    if out:
      out.close()
  return params, rows


# ============================================================================ greedy decoding

def make_decoder(module) -> Callable:
  @jax.jit
  def next_token(params, batch, cur):
    """int32 [B]: the argmax token after position cur - 1 (causal: later slots do not matter)."""
    logits = lm_logits(module.merge(params), batch)  # [B, L, V]
    at = jnp.take_along_axis(logits, (cur - 1)[:, None, None], axis=1)[:, 0]
    return jnp.argmax(at, axis=-1).astype(jnp.int32)

  return next_token


def greedy_decode(module, params, prompts: Mapping[str, np.ndarray], layout: Layout, tokenizer,
                  batch_size: int = 16, first_only: bool = True, progress: bool = True) -> list[str]:
  """Greedy answers (text up to <|im_end|>) for stacked header-only `example`s.

  The Flax model has no KV cache, so every new token costs a full forward; first_only stops a row after
  its first entry (closing the list), which is what `score` reads."""
  from tqdm import tqdm
  next_token = make_decoder(module)
  end = int(tokenizer.convert_tokens_to_ids(ANSWER_CLOSE))
  n = len(prompts["answer_start"])
  texts = []
  for s in tqdm(range(0, n, batch_size), desc="decode", disable=not progress, leave=False):
    idx = np.arange(s, s + min(batch_size, n)) % n  # a full last batch: one compiled shape
    batch = {k: np.array(v[idx]) for k, v in prompts.items()}
    cur = batch["answer_start"].astype(np.int32)
    limit = batch["answer_limit"].astype(np.int32)
    done, rows = np.zeros(len(idx), bool), np.arange(len(idx))
    # Every slot up to the answer budget is attended to: causal attention keeps the not-yet-written slots
    # out of the logits at cur - 1, and the mask then stays the same for the whole decode.
    batch["vlm_attention_mask"] = (np.arange(batch["vlm_input_ids"].shape[1])[None] < limit[:, None]).astype(
      np.int32)
    out = [[] for _ in rows]
    while not done.all():
      tokens = np.asarray(next_token(params, batch, jnp.asarray(cur)))
      for r in rows[~done]:
        if tokens[r] == end or cur[r] >= limit[r]:
          done[r] = True
          continue
        out[r].append(int(tokens[r]))
        batch["vlm_input_ids"][r, cur[r]] = tokens[r]
        cur[r] += 1
        if first_only and tokenizer.decode(out[r]).rstrip().endswith(("}", "]")):
          done[r] = True  # the first entry (or the empty list) is complete: all that is scored
    texts.extend(_close(tokenizer.decode(o)) if first_only else tokenizer.decode(o) for o in out)
  return texts[:n]


def _close(text: str) -> str:
  """A first-entry-only answer as a list: `[{...}` -> `[{...}]` (anything else unchanged)."""
  text = text.strip()
  return text + "]" if text.startswith("[") and text.endswith("}") else text


# ============================================================================ scoring

def _inside(point: tuple[int, int], box: tuple[int, int, int, int]) -> bool:
  return box[0] <= point[0] <= box[2] and box[1] <= point[1] <= box[3]


def _on_mask(point: tuple[int, int], mask: np.ndarray) -> bool:
  h, w = mask.shape
  j = min(int(point[0] / POINT_SCALE * w), w - 1)
  i = min(int(point[1] / POINT_SCALE * h), h - 1)
  return bool(mask[i, j])


def score(texts: Sequence[str], data: Split, train_visible_rate: float) -> dict:
  """Accuracy of greedy answers against the truth, and chance levels.

  visibility: the answer is non-empty iff the target is in some observed frame. frame: the first entry's
  frame is the first frame holding the target (or both empty). point_in_box / point_on_mask: over
  samples whose target is in some observed frame, the first entry names that frame and its point lies in
  the target's box / on its mask. start_visibility: "frame 1 first" iff visible in the start frame.
  Chance: the majority answer (visibility from the train split's rate), "always the start frame", and a
  uniform random point in the right frame (its expected point-in-box rate is the box's area share).
  """
  n = len(texts)
  parsed, bad = [], 0
  for t, m in zip(texts, data.masks):
    try:
      parsed.append(parse_answer(t, num_frames=len(m)))
    except AnswerError:
      parsed.append(None)
      bad += 1
  vis = np.asarray([bool(a) for a in data.answers])
  pvis = np.asarray([bool(p) for p in parsed])  # a malformed answer counts as "not visible" (and wrong)
  ok = np.asarray([p is not None for p in parsed])
  first = [a[0].frame if a else 0 for a in data.answers]
  pfirst = [p[0].frame if p else 0 for p in parsed]
  frame_ok = np.asarray([o and f == g for o, f, g in zip(ok, pfirst, first)])
  in_box, on_mask, rand_box, centre_box = [], [], [], []
  for a, p, m in zip(data.answers, parsed, data.masks):
    if not a:
      continue
    g = a[0]
    area = (g.box[2] - g.box[0]) * (g.box[3] - g.box[1]) / POINT_SCALE ** 2
    rand_box.append(area)
    centre_box.append(_inside((POINT_SCALE // 2, POINT_SCALE // 2), g.box))
    hit = bool(p) and p[0].frame == g.frame
    in_box.append(hit and _inside(p[0].point, g.box))
    on_mask.append(hit and _on_mask(p[0].point, m[g.frame - 1]))
  pstart = np.asarray([bool(p) and p[0].frame == 1 for p in parsed])
  majority_vis = train_visible_rate >= 0.5
  first_arr = np.asarray(first)
  mean = lambda x: float(np.mean(x)) if len(x) else float("nan")
  return {
    "samples": n, "malformed": bad, "visible_share": mean(vis),
    "visibility_acc": mean(pvis == vis), "visibility_chance_majority": mean(vis == majority_vis),
    "frame_acc": mean(frame_ok),
    "frame_chance_always_start": mean(first_arr == (1 if majority_vis else 0)),
    "start_visibility_acc": mean(pstart == data.visible_start),
    "start_visibility_chance_majority": mean(data.visible_start == (data.visible_start.mean() >= 0.5)),
    "point_in_box": mean(in_box), "point_on_mask": mean(on_mask),
    "point_in_box_chance_random": mean(rand_box), "point_in_box_chance_centre": mean(centre_box),
    "points_scored": len(in_box),
  }


# ============================================================================ KV probe

def instruction_kv_features(module, params, prompts: Mapping[str, np.ndarray], batch_size: int = 16
                            ) -> np.ndarray:
  """float32 [N, 2 * L * kv_heads * head_dim]: the instruction tokens' K and V at the module's kv_layers,
  as the precompute job stores them (same prompt, same tokens: `inloop.vlm_kv`, equal to the stored KV),
  averaged over the instruction tokens."""
  from ipjax.vlm.inloop import vlm_kv
  keep = {k: v for k, v in prompts.items() if k.startswith("vlm_")}
  keep["vlm_attention_mask"] = keep["vlm_attention_mask"].copy()
  # The prompt alone (drop the assistant header): causal, so the instruction's KV is the same either way.
  for r in range(len(keep["vlm_attention_mask"])):  # the prompt ends 2 tokens after its last text/image token
    t1 = max(int(keep["vlm_text_index"][r][keep["vlm_text_mask"][r]].max()),
             int(keep["vlm_image_index"][r][keep["vlm_image_mask"][r]].max())) + 1
    keep["vlm_attention_mask"][r, t1 + 2:] = 0

  @jax.jit
  def feats(p, batch):
    kv = vlm_kv(module.merge(p), batch)
    m = batch["vlm_text_mask"][:, None, :, None, None].astype(jnp.float32)  # [B, 1, Tt, 1, 1]
    pool = lambda x: (x * m).sum(2) / m.sum(2)  # [B, L, kv, hd]
    k, v = pool(kv["kv_text_k"]), pool(kv["kv_text_v"])
    return jnp.concatenate([k.reshape(k.shape[0], -1), v.reshape(v.shape[0], -1)], axis=-1)

  n, out = len(keep["vlm_input_ids"]), []
  for s in range(0, n, batch_size):
    idx = np.arange(s, s + batch_size) % n
    out.append(np.asarray(feats(params, {k: v[idx] for k, v in keep.items()})))
  return np.concatenate(out)[:n]


def probe_accuracy(x: np.ndarray, y: np.ndarray, groups: Sequence[str], folds: int = 5,
                   ridge: float = 1.0) -> float:
  """Cross-fitted (folds over groups, i.e. scenes: no scene in both fit and test) accuracy of a ridge
  linear probe on standardised features, predicting bool y."""
  groups = np.asarray(groups)
  names = np.unique(groups)
  rng = np.random.default_rng(0)
  fold_of = dict(zip(rng.permutation(names), np.arange(len(names)) % folds))
  f = np.asarray([fold_of[g] for g in groups])
  pred = np.zeros(len(y), bool)
  for k in range(folds):
    tr, te = f != k, f == k
    if not te.any() or not tr.any():
      continue
    mu, sd = x[tr].mean(0), x[tr].std(0) + 1e-6
    a = np.concatenate([(x[tr] - mu) / sd, np.ones((tr.sum(), 1))], 1)
    b = np.concatenate([(x[te] - mu) / sd, np.ones((te.sum(), 1))], 1)
    t = np.where(y[tr], 1.0, -1.0)
    w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ t)
    pred[te] = b @ w > 0
  return float(np.mean(pred == y))


# ============================================================================ the whole job

def export(params: Mapping[str, jax.Array], cfg_dict: Mapping, base: str, out: str) -> None:
  """The trained weights as an HF folder at `out` (tokenizer, processor files copied from `base`)."""
  # convert/ sits above ipjax; its exporter is the one Flax -> HF path (as post-training's `export_vlm`).
  from ipjax.vlm.hf_checkpoint import export_hf

  from ipjax.params import undotted
  export_hf({undotted(k): np.asarray(v) for k, v in params.items()}, dict(cfg_dict), out, base=base,
            dtype="float32")


def _log(msg: str) -> None:
  print(msg, flush=True)


def done(out_dir: str, cfg=None) -> bool:
  """Whether `out_dir` holds a built stand-in (and, given `cfg`, one built with that config)."""
  if not all(os.path.isfile(os.path.join(out_dir, f)) for f in OUTPUTS):
    return False
  if cfg is None:
    return True
  with open(os.path.join(out_dir, "grounding_report.json")) as f:
    built = json.load(f).get("config") or {}
  want = json.loads(json.dumps(cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg)))
  drop = lambda d: {k: v for k, v in d.items() if k != "out"}  # where it is written is not how it was made
  return drop(built) == drop(want)


def build(cfg, data_dir: str, out_dir: str, progress: bool = True, log=None) -> dict:
  """Trains, exports to `out_dir` (written in a sibling temp folder, renamed when complete) and scores.
  Returns the report (also `out_dir/grounding_report.json`)."""
  log = log or _log
  from ipjax.vlm import inloop
  from ipjax.vlm.tiny import write_tiny
  from transformers.utils import logging as hf_logging
  hf_logging.disable_progress_bar()
  parent = os.path.dirname(os.path.abspath(out_dir))
  os.makedirs(parent, exist_ok=True)
  work = tempfile.mkdtemp(prefix=".vlm_standin-", dir=parent)
  try:
    # The init: the tiny random VLM, with the config's architecture changes (configs/vlm_standin.py).
    base = write_tiny(os.path.join(work, "base"), seed=cfg.seed, text_overrides=dict(cfg.get("text_arch") or {}),
                      vision_overrides=dict(cfg.get("vision_arch") or {}))
    layout = make_layout(base, cfg)
    t0 = time.time()
    limit_of = lambda sp: cfg.limit if sp == "train" else (cfg.get("eval_limit", 0) or cfg.limit)
    splits = {sp: load_split(data_dir, sp, layout, cfg.max_entries, cfg.answer_box, limit=limit_of(sp),
                             referring=int(cfg.get("referring" if sp == "train" else "eval_referring", 0)),
                             seed=cfg.seed + (sp != "train"),
                             progress=progress)
              for sp in ("train", *cfg.eval_splits)}
    log(f"inputs: {', '.join(f'{k} {len(v.answers)}' for k, v in splits.items())} samples "
        f"({time.time() - t0:.0f} s)")
    module, init, cfg_dict = init_params(base, cfg.kv_layers)
    tmp_out = os.path.join(work, "out")
    os.makedirs(tmp_out)
    t0 = time.time()
    token_weight = float(cfg.get("token_loss", 0.0))
    from ipjax.data.scene import CATEGORIES
    categories = len(CATEGORIES) if cfg.get("category_loss", 0.0) else 0
    start = {**init, **(init_probe(cfg_dict, categories) if token_weight or categories else {})}
    params, rows = train(module, start, splits["train"], cfg, os.path.join(tmp_out, "metrics.jsonl"),
                         progress=progress)
    params, probe = split_probe(params)
    train_s = time.time() - t0
    hf = os.path.join(work, "hf")
    export(params, cfg_dict, base, hf)
    tok = inloop.processing(base, cfg.max_tokens, cfg.min_tokens).processor.tokenizer
    report = {"config": cfg.to_dict() if hasattr(cfg, "to_dict") else dict(cfg), "data": os.path.abspath(data_dir),
              "train_steps": cfg.steps, "train_time_s": round(train_s, 1),
              "step_time_s": round(train_s / max(cfg.steps, 1), 3),
              "first_loss": rows[0]["loss"], "final_loss": rows[-1]["loss"], "splits": {}}
    vis_rate = float(np.mean([bool(a) for a in splits["train"].answers]))
    # The answers and the instruction probe on the samples' own instructions; the KV read-outs also on the
    # held-out referring examples (`eval_referring`), which test whether the KV follows the words.
    own = {sp: s.take(np.flatnonzero(s.own)) for sp, s in splits.items()}
    for sp in cfg.eval_splits:
      texts = greedy_decode(module, params, own[sp].prompts, layout, tok, progress=progress)
      report["splits"][sp] = score(texts, own[sp], vis_rate)
      report["splits"][sp]["examples"] = texts[:3]
      if probe:
        report["splits"][sp].update(token_grounding(module, params, probe, splits[sp]))
    report["kv_probe"] = kv_probe(module, {"trained": params, "random_init": init}, own, cfg)
    for f in os.listdir(hf):
      shutil.move(os.path.join(hf, f), os.path.join(tmp_out, f))
    with open(os.path.join(tmp_out, "grounding_report.json"), "w") as f:
      json.dump(report, f, indent=2)
    if os.path.exists(out_dir):
      shutil.rmtree(out_dir)
    os.replace(tmp_out, out_dir)
  finally:
    shutil.rmtree(work, ignore_errors=True)
  log(format_report(report))
  return report


def token_grounding(module, params, probe, data: Split, batch_size: int = 16) -> dict:
  """How well the frames' stored KV (through the trained read-outs) marks the target's tokens on held-out
  samples. Over the samples' own instructions: ROC AUC over real image tokens (0.5 = chance) and the target
  tokens' share; with the category read-out, its accuracy on each token's majority category and the most
  common category's share (chance). With referring examples in `data`, the words' part: over pairs of
  examples on the same frames naming different objects, how often a token of the first one's target scores
  higher under the first one's words than under the second's (0.5: the KV ignores the words)."""
  from ipjax.vlm.inloop import model_batch
  read_outs = {h: f for h, key, f in (("target", PROBE + "w", token_logits),
                                      ("category", PROBE + "cat_w", category_logits)) if key in probe}

  @jax.jit
  def logits(p, q, batch):
    out = module.merge(p)(model_batch(batch))
    return {h: f(out, batch, q) for h, f in read_outs.items()}

  prompts = data.prompts
  n, scores = len(prompts["vlm_input_ids"]), []
  keep = {k: v for k, v in prompts.items() if k.startswith("vlm_")}
  for s in range(0, n, batch_size):
    idx = np.arange(s, s + batch_size) % n
    scores.append(logits(params, probe, {k: v[idx] for k, v in keep.items()}))
  z = {h: np.concatenate([np.asarray(b[h]) for b in scores])[:n] for h in read_outs}
  real = prompts["vlm_image_mask"].astype(bool)
  m = real & data.own[:, None, None]
  out = {}
  if "target" in z:
    y = prompts["token_target"] > 0.5
    out |= {"token_auc": roc_auc(z["target"][m], y[m]), "token_target_share": float(y[m].mean())}
    auc, pairs = words_auc(z["target"], y, real, data.sample)
    if pairs:
      out |= {"words_auc": auc, "words_token_pairs": pairs}
  if "category" in z:
    truth = prompts["token_category"][m]
    out |= {"category_accuracy": float(np.mean(z["category"][m].argmax(-1) == truth)),
            "category_majority_share": float(np.bincount(truth).max() / len(truth))}
  return out


def words_auc(score: np.ndarray, target: np.ndarray, real: np.ndarray, sample: np.ndarray) -> tuple[float, int]:
  """(P(score_i > score_j), number of pairs) over image tokens that show example i's target and not example
  j's, for examples i != j on the same frames (`sample` int [N] equal), ties counting half: 0.5 when the
  scores ignore the words. score float [N, S, Ti], target and real bool [N, S, Ti]."""
  wins, pairs = 0.0, 0
  for i in range(len(score)):
    for j in np.flatnonzero(sample == sample[i]):
      sel = real[i] & target[i] & ~target[j]
      d = score[i][sel] - score[j][sel]
      wins, pairs = wins + (d > 0).sum() + 0.5 * (d == 0).sum(), pairs + int(sel.sum())
  return (float(wins / pairs) if pairs else float("nan")), pairs


def roc_auc(score: np.ndarray, label: np.ndarray) -> float:
  """P(score of a random positive > that of a random negative), ties counting half (Mann-Whitney U)."""
  from scipy.stats import rankdata
  pos, n_pos = label.astype(bool), int(label.sum())
  n_neg = len(label) - n_pos
  if n_pos == 0 or n_neg == 0:
    return float("nan")
  ranks = rankdata(score)
  return float((ranks[pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def kv_probe(module, weights: Mapping[str, Mapping], splits: Mapping[str, Split], cfg) -> dict:
  """Cross-fitted (by scene) linear-probe accuracy, from the instruction tokens' KV at `cfg.kv_layers` over
  all loaded samples, of (a) target visible in the start frame, (b) among targets hidden at start, visible
  in some context frame; for each set of weights (the trained stand-in and its random init), plus the
  majority rate."""
  prompts = stack_splits([s.prompts for s in splits.values()])
  scenes = [sc for s in splits.values() for sc in s.scenes]
  start = np.concatenate([s.visible_start for s in splits.values()])
  anyvis = np.asarray([bool(a) for s in splits.values() for a in s.answers])
  hidden = ~start
  out = {"layers": list(cfg.kv_layers), "samples": int(len(start)), "hidden_at_start": int(hidden.sum()),
         "start_visible_majority": float(max(start.mean(), 1 - start.mean())),
         "context_visible_majority": float(max(anyvis[hidden].mean(), 1 - anyvis[hidden].mean()))
         if hidden.any() else float("nan")}
  for name, p in weights.items():
    x = instruction_kv_features(module, {k: jnp.asarray(v) for k, v in p.items()}, prompts)
    out[f"start_visible_{name}"] = probe_accuracy(x, start, scenes)
    if hidden.sum() >= 10:
      out[f"context_visible_{name}"] = probe_accuracy(x[hidden], anyvis[hidden], np.asarray(scenes)[hidden])
  return out


def stack_splits(parts: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
  return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def format_report(rep: dict) -> str:
  rows = [("visibility acc", "visibility_acc", "visibility_chance_majority", "majority"),
          ("start-frame visibility", "start_visibility_acc", "start_visibility_chance_majority", "majority"),
          ("frame acc", "frame_acc", "frame_chance_always_start", "always start"),
          ("point in box", "point_in_box", "point_in_box_chance_random", "random point"),
          ("point on mask", "point_on_mask", "point_in_box_chance_centre", "centre in box")]
  lines = [f"grounding stand-in: {rep['train_steps']} steps, loss {rep['first_loss']:.3f} -> "
           f"{rep['final_loss']:.3f}, {rep['step_time_s']:.2f} s/step"]
  for sp, r in rep["splits"].items():
    lines.append(f"  {sp}: {r['samples']} samples, {r['malformed']} malformed answers")
    for label, key, chance, cname in rows:
      lines.append(f"    {label:24s} {r[key]:6.3f}   chance ({cname}) {r[chance]:.3f}")
    if "token_auc" in r:
      lines.append(f"    {'target tokens (KV) AUC':24s} {r['token_auc']:6.3f}   chance 0.500 "
                   f"(target tokens {r['token_target_share']:.3f} of all)")
    if "words_auc" in r:
      lines.append(f"    {'words (KV) AUC':24s} {r['words_auc']:6.3f}   chance 0.500 (own target's tokens under its "
                   f"words vs another object's, {r['words_token_pairs']} pairs)")
    if "category_accuracy" in r:
      lines.append(f"    {'token category (KV) acc':24s} {r['category_accuracy']:6.3f}   chance (majority) "
                   f"{r['category_majority_share']:.3f}")
  p = rep["kv_probe"]
  lines.append(f"  KV probe (instruction tokens, layers {p['layers']}, {p['samples']} samples, cross-fitted by "
               f"scene): start visible {p.get('start_visible_trained', float('nan')):.3f} (random init "
               f"{p.get('start_visible_random_init', float('nan')):.3f}, majority "
               f"{p['start_visible_majority']:.3f}); hidden at start -> visible in context "
               f"{p.get('context_visible_trained', float('nan')):.3f} (random init "
               f"{p.get('context_visible_random_init', float('nan')):.3f}, majority "
               f"{p['context_visible_majority']:.3f})")
  return "\n".join(lines)


def ensure_vlm_standin(cfg, data_dir: str, out_dir: str, progress: bool = True, log=None) -> str:
  """The stand-in VLM folder `out_dir`, trained with `cfg` (configs/vlm_standin.py) on `data_dir` unless
  its outputs are already there. Returns `out_dir` (give it to `ipjax.precompute --vlm`)."""
  log = log or _log
  if done(out_dir, cfg):
    return out_dir
  if done(out_dir):
    log(f"{out_dir}: built with another config; rebuilding")
  if not os.path.isfile(os.path.join(data_dir, "manifest.json")):
    raise FileNotFoundError(f"{data_dir}: no manifest.json (generate the synthetic data first)")
  log(f"training the grounding stand-in VLM into {out_dir}")
  build(cfg, data_dir, out_dir, progress=progress, log=log)
  return out_dir


def main(argv: Sequence[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="python -m ipjax.vlm.grounding", description=__doc__.split("\n")[0])
  ap.add_argument("--config", default="configs/vlm_standin.py:tiny", help="FILE.py[:VARIANT]")
  ap.add_argument("--data", required=True, help="built-in synthetic data folder (ipjax.data.synthetic)")
  ap.add_argument("--out", required=True, help="folder to write the HF stand-in into")
  ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                  help="override a config field with a Python literal (repeatable), e.g. --set steps=400")
  ap.add_argument("--no-progress", action="store_true")
  args = ap.parse_args(argv)
  try:
    cfg = load_config(args.config)
  except (OSError, ValueError, AttributeError) as e:
    print(f"error: --config {args.config}: {e}", file=sys.stderr)
    return 2
  for item in args.set:
    key, sep, value = item.partition("=")
    try:
      if not sep or key not in cfg:
        raise ValueError("want KEY=VALUE with KEY one of the config's fields")
      cfg[key] = ast.literal_eval(value)
    except (ValueError, TypeError, SyntaxError) as e:
      print(f"error: --set {item}: {e}", file=sys.stderr)
      return 2
  if not os.path.isfile(os.path.join(args.data, "manifest.json")):
    print(f"error: --data {args.data}: no manifest.json (not a synthetic data folder)", file=sys.stderr)
    return 2
  if done(args.out, cfg):
    print(f"{args.out}: already built with this config (delete it to rebuild)")
    with open(os.path.join(args.out, "grounding_report.json")) as f:
      print(format_report(json.load(f)))
    return 0
  ensure_vlm_standin(cfg, args.data, args.out, progress=not args.no_progress)
  return 0


def load_config(spec: str):
  """`FILE.py[:VARIANT]` -> the ConfigDict of its `get_config(VARIANT)` (as ml_collections' config flags)."""
  import importlib.util
  path, _, variant = spec.partition(":")
  mod_spec = importlib.util.spec_from_file_location("_vlm_standin_config", path)
  if mod_spec is None or not os.path.isfile(path):
    raise OSError(f"no config file {path}")
  mod = importlib.util.module_from_spec(mod_spec)
  mod_spec.loader.exec_module(mod)
  return mod.get_config(variant or None)


if __name__ == "__main__":
  sys.exit(main())
