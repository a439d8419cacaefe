"""Instructions written by a VLM behind an OpenAI-compatible endpoint (paper section 5.1 steps c-d,
appendix A.4), and the instruction -> first-person video description prompt of the world-model data
(appendix A.5).

The paper names its prompt files (P-DATA-INST: "generates short active-perception instructions",
P-DATA-VIDEO: "translates instructions into first-person video descriptions") but does not print them.
`INSTRUCTION_PROMPT` and `VIDEO_PROMPT` state the constraints it gives: the VLM is conditioned on the
target view and the semantic information there is (ScanNet: the category label; CA-1M: the caption and
the 2D box; HSSD: the template's objective and the start/target renders); it writes a short,
action-oriented command that says where to look or move the camera, not an analytical goal; no
ego-centric references ("turn left"), because one instruction is paired with different start frames;
and it says whether the words are ambiguous (then the pipeline adds a 2D point in the start image).

Every answer is validated strictly (`parse_instruction`): one JSON object with exactly the keys
"instruction" (a non-empty, one-line string of at most `max_words` words, not ego-centric by
`ipjax.data.instructions.is_egocentric`, without coordinates: the pipeline adds the point) and
"ambiguous" (a JSON boolean). An answer that fails, an HTTP 5xx / 408 / 429, a dropped or refused
connection or a timeout is retried by the shared client's policy (`ipjax.chat`); a request that still
has no valid answer gets the template with source "template-fallback" and every attempt's reason, so no
sample is lost. Valid answers are cached by the SHA-256 of the request body (images included); requests
run on `workers` threads and come back in the order given.

The sample is ambiguous when the pipeline says so (it knows the scene's other objects, which the VLM
does not see) or the VLM says its own words are (a vague region, a second object in view): a 2D point
where none was needed costs little, a missing one makes the sample unresolvable.
"""

from __future__ import annotations

import collections
import hashlib
import os
import re
from collections.abc import Sequence

import numpy as np

from ipjax import chat
from ipjax.data.ingest.phrasing import InstructionRequest, WrittenInstruction
from ipjax.data.instructions import is_egocentric

MAX_WORDS = 20  # an instruction; the templates' longest are about 12
MAX_VIDEO_WORDS = 80  # a video description: a prompt for the video model, a few sentences

SYSTEM_PROMPT = ("You write the instructions of a dataset for language-conditioned active perception: a "
                 "robot reads an instruction and moves its camera to the view that fulfils it.")

# P-DATA-INST (appendix A.4). {box}, {ambiguity} are whole lines or empty.
INSTRUCTION_PROMPT = """The TARGET image below is the view a robot's camera should end up at. Write the \
instruction that sends the camera to this view.

Target object: {label}
{box}Intent of the view: {intent}
Templated instruction for this view (for reference; use your own words): "{template}"
{ambiguity}
Rules for the instruction:
- One short, action-oriented command of at most {max_words} words that says what to observe and where to \
look or move the camera, e.g. "look into the oven from the front", "get a close view of the book titles on \
the shelf", "look down at the table from above". Not a question, not an explanation, not a goal to analyse.
- About the target named above, seen as the intent asks. Add a colour, material or nearby object only if \
the TARGET image shows it.
- No ego-centric references: the same instruction is given to robots starting from different places, so \
never "turn left", "go forward", "ahead", "behind you", "on your right". Sides are the object's own \
("its left side") or the room's.
- No coordinates and no pixel positions.

Also say whether the instruction is ambiguous: "ambiguous" is true when its words could also fit another \
object or region of the scene (for example a second object of the same kind is in view, or the words name \
a vague area), false when they pick out this one target.

Answer with JSON only, exactly in this form:
{{"instruction": "...", "ambiguous": false}}"""

BOX_LINE = ("Its box in the TARGET image: [x0, y0, x1, y1] = {box} in thousandths of the image width and "
            "height (0-1000, from the top-left corner).\n")
AMBIGUITY_LINE = ("Another object in this scene has the same name, so the robot also gets a 2D point on the "
                  "target; the words need not single it out.\n")
START_TEXT = ("START view (where a robot may begin; for context only: the instruction must not depend on "
              "where the camera starts):")

VIDEO_SYSTEM_PROMPT = ("You write prompts for a video generation model that films static indoor scenes "
                       "with a moving camera.")

# P-DATA-VIDEO (appendix A.5). {target} is a whole line or empty.
VIDEO_PROMPT = """The image below is the first frame of a video filmed by a moving camera in a static \
indoor scene. The robot holding the camera was given this active-perception instruction:

"{instruction}"
{target}
Describe the video in which the camera carries out the instruction, starting from this first frame, as a \
prompt for a video generation model: in the first person, the camera's motion in the order it happens \
(moving closer or back, sideways, up or down, panning or tilting) and what comes into view, ending on the \
view the instruction asks for, e.g. "The camera moves slowly toward the oven, lowers and tilts down until \
the open oven door fills the frame."

Rules:
- The scene is static: only the camera moves. No people, no moving objects, no cuts, no change of light.
- One smooth, steady, slow camera motion; at most {max_words} words.
- Only the motion and what is seen: no coordinates, no explanation.

Answer with JSON only, exactly in this form:
{{"description": "..."}}"""

TARGET_LINE = "The target is the {label}{box}.\n"
VIDEO_BOX = ", in the box [x0, y0, x1, y1] = {box} (thousandths of the image width and height)"

COORDINATES = re.compile(r"\(\s*-?\d+(?:\.\d+)?\s*,\s*-?\d+(?:\.\d+)?\s*\)|\[\s*-?\d+(?:\.\d+)?\s*,")


def _text(doc: dict, key: str, max_words: int) -> str:
  """The string under `key`, checked: a non-empty string of at most `max_words` words, no coordinates."""
  text = doc[key]
  if not isinstance(text, str):
    raise chat.Unanswered(f"{key!r} is not a string: {text!r}"[:120])
  text = text.strip()
  if not text:
    raise chat.Unanswered(f"{key!r} is empty")
  n = len(text.split())
  if n > max_words:
    raise chat.Unanswered(f"{key!r} has {n} words, more than {max_words}: {text[:60]!r}")
  if COORDINATES.search(text):
    raise chat.Unanswered(f"{key!r} has coordinates: {text[:80]!r}")
  return text


def parse_instruction(content: str, max_words: int = MAX_WORDS) -> tuple[str, bool]:
  """(instruction, ambiguous) from a P-DATA-INST answer; raises chat.Unanswered on anything else."""
  doc = chat.json_object(content, keys=("instruction", "ambiguous"))
  text = _text(doc, "instruction", max_words)
  if "\n" in text:
    raise chat.Unanswered(f"'instruction' is more than one line: {text[:80]!r}")
  if is_egocentric(text):
    raise chat.Unanswered(f"'instruction' is ego-centric: {text[:80]!r}")
  if not isinstance(doc["ambiguous"], bool):
    raise chat.Unanswered(f"'ambiguous' is not true or false: {doc['ambiguous']!r}"[:120])
  return text, doc["ambiguous"]


def parse_description(content: str, max_words: int = MAX_VIDEO_WORDS) -> str:
  """The video description of a P-DATA-VIDEO answer (whitespace collapsed); raises chat.Unanswered."""
  return " ".join(_text(chat.json_object(content, keys=("description",)), "description", max_words).split())


def permille_box(box_2d: np.ndarray, image: np.ndarray) -> str:
  """A pixel box [x0, y0, x1, y1] of `image` [H, W, 3] as integer thousandths of its width and height,
  the coordinates Qwen3-VL grounds in, clipped to the image: "[x0, y0, x1, y1]"."""
  box = np.asarray(box_2d, np.float64).reshape(4)
  if not np.isfinite(box).all():
    raise ValueError(f"a 2D box must be finite, got {box.tolist()}")
  h, w = image.shape[:2]
  rel = np.clip(box / np.array([w, h, w, h]) * 1000.0, 0, 1000)
  return "[" + ", ".join(str(round(v)) for v in rel) + "]"


def sampling_seed(request_id: str) -> int:
  """A per-sample seed sent with the request: a sampled answer is the same for a sample wherever it is
  asked (servers that honour `seed`), and differs between samples."""
  return int(hashlib.sha256(request_id.encode()).hexdigest()[:8], 16) % 2**31


def image_part(image: np.ndarray) -> dict:
  return {"type": "image_url", "image_url": {"url": chat.image_data_url(image)}}


class VLMWriter:
  """An `InstructionWriter` (ipjax.data.ingest.phrasing) asking a VLM at an OpenAI-compatible endpoint
  (`url`, e.g. http://127.0.0.1:8000/v1) with P-DATA-INST, one request per sample."""

  def __init__(self, url: str, model: str, cache_dir: str | None, workers: int = 4,
               api_key: str | None = None, timeout_s: float = 120.0, retries: int = 2, backoff_s: float = 2.0,
               temperature: float = 0.7, max_tokens: int = 160, max_words: int = MAX_WORDS,
               progress: bool = True):
    if workers < 1 or retries < 0 or timeout_s <= 0 or max_words < 1:
      raise ValueError("workers and max_words must be positive, retries not negative, timeout_s positive")
    if cache_dir:
      os.makedirs(cache_dir, exist_ok=True)  # a path that cannot be a folder fails here, before any request
    self.client = chat.ChatClient(url, model, api_key, timeout_s, retries, backoff_s, cache_dir)
    self.workers, self.temperature, self.max_tokens = workers, temperature, max_tokens
    self.max_words, self.progress = max_words, progress
    # The last write's answers by where they came from: "vlm" (asked), "cached", "template-fallback".
    self.counts: collections.Counter = collections.Counter()

  def request_body(self, r: InstructionRequest) -> dict:
    """The chat-completions request of one sample: the prompt, the target image, the start image if any."""
    box = ""
    if r.target_box_2d is not None:
      box = BOX_LINE.format(box=permille_box(r.target_box_2d, r.target_image))
    text = INSTRUCTION_PROMPT.format(label=r.label, box=box, intent=r.intent, template=r.template_text,
                                     ambiguity=AMBIGUITY_LINE if r.ambiguous else "",
                                     max_words=self.max_words)
    content = [{"type": "text", "text": text}, {"type": "text", "text": "TARGET view:"},
               image_part(r.target_image)]
    if r.start_image is not None:
      content += [{"type": "text", "text": START_TEXT}, image_part(r.start_image)]
    return {"model": self.client.model, "temperature": self.temperature, "max_tokens": self.max_tokens,
            "seed": sampling_seed(r.request_id),
            "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}]}

  def ask(self, r: InstructionRequest) -> chat.Answer[tuple[str, bool]]:
    try:
      body = self.request_body(r)
    except ValueError as e:  # the pipeline's bug, not the VLM's: name the sample
      raise ValueError(f"instruction request {r.request_id!r}: {e}") from None
    return self.client.ask(body, lambda content: parse_instruction(content, self.max_words))

  def write(self, requests: Sequence[InstructionRequest]) -> list[WrittenInstruction]:
    answers = chat.map_ordered(self.ask, list(requests), self.workers, "instructions", "instruction",
                               self.progress)
    out = []
    for r, a in zip(requests, answers):
      if a.ok:
        text, ambiguous = a.value
        out.append(WrittenInstruction(text, ambiguous or r.ambiguous, "vlm"))
      else:
        reason = f"{a.attempts} attempt(s) without a valid answer: " + "; ".join(a.reasons)
        out.append(WrittenInstruction(r.template_text, r.ambiguous, "template-fallback", reason))
    self.counts = collections.Counter("cached" if a.cached else "vlm" if a.ok else "template-fallback"
                                      for a in answers)
    return out


def video_description(client: chat.ChatClient, instruction: str, image: np.ndarray, label: str | None = None,
                      box_2d: np.ndarray | None = None, request_id: str | None = None,
                      max_words: int = MAX_VIDEO_WORDS, temperature: float = 0.7,
                      max_tokens: int = 256) -> str:
  """P-DATA-VIDEO (appendix A.5): the first-person video description for the world model, of the camera
  carrying out `instruction` from the conditioning frame `image` (uint8 [H, W, 3] RGB; the target's
  `label` and pixel `box_2d` in it when known). Asked through `client` (a `VLMWriter`'s `.client`: the
  same endpoint, retries and cache), validated by `parse_description`. There is no template to fall
  back to: raises chat.Unanswered with every attempt's reason, and the caller sets the sample aside under
  that reason (the paper separates invalid samples by failure reason)."""
  target = ""
  if label:
    box = VIDEO_BOX.format(box=permille_box(box_2d, image)) if box_2d is not None else ""
    target = TARGET_LINE.format(label=label, box=box)
  text = VIDEO_PROMPT.format(instruction=instruction, target=target, max_words=max_words)
  body = {"model": client.model, "temperature": temperature, "max_tokens": max_tokens,
          "seed": sampling_seed(request_id if request_id is not None else instruction),
          "messages": [{"role": "system", "content": VIDEO_SYSTEM_PROMPT},
                       {"role": "user", "content": [{"type": "text", "text": text}, image_part(image)]}]}
  answer = client.ask(body, lambda content: parse_description(content, max_words))
  if not answer.ok:
    raise chat.Unanswered(f"no video description after {answer.attempts} attempt(s): "
                          + "; ".join(answer.reasons), retry=False)
  return answer.value
