"""Who writes a sample's instruction (paper appendix A.4): the contract between the generation pipeline
and an instruction writer (the offline templates, or a VLM behind an OpenAI-compatible endpoint).

The pipeline builds one `InstructionRequest` per sample it is about to write, with the templated
instruction already composed; a writer answers with one `WrittenInstruction` per request, in order.
A writer never drops a request: when it cannot do better (no answer, a malformed one), it returns the
template with `source="template-fallback"` and the reason, so no sample is lost.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, Sequence

import numpy as np


@dataclasses.dataclass
class InstructionRequest:
  """What a writer may use. Images are uint8 [H, W, 3] RGB; boxes [x0, y0, x1, y1] in that image's pixels."""

  request_id: str  # the sample id: stable, so answers can be cached and reports name the sample
  dataset: str  # "scannet", "ca1m", "habitat", "nerfstudio", ...
  label: str  # the target's category or caption
  intent: str  # the view template's objective, e.g. "look into it from the front"
  template_text: str  # the offline instruction, e.g. "look into the oven from the front"
  ambiguous: bool  # the pipeline's judgement: another object in the scene answers to the same words
  target_image: np.ndarray
  target_box_2d: np.ndarray | None = None
  start_image: np.ndarray | None = None


@dataclasses.dataclass
class WrittenInstruction:
  """The instruction text, whether the words alone are ambiguous (then the pipeline adds the 2D point),
  and where it came from: "template", "vlm" or "template-fallback" (with `reason`)."""

  text: str
  ambiguous: bool
  source: str
  reason: str | None = None


class InstructionWriter(Protocol):
  def write(self, requests: Sequence[InstructionRequest]) -> list[WrittenInstruction]: ...


class TemplateWriter:
  """The offline default: the pipeline's templated instruction and its own ambiguity judgement."""

  def write(self, requests: Sequence[InstructionRequest]) -> list[WrittenInstruction]:
    return [WrittenInstruction(r.template_text, r.ambiguous, "template") for r in requests]
