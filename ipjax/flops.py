"""Model FLOPs from XLA's cost analysis.

XLA counts a while-loop body once, so the program is lowered with the block scans unrolled
(`unrolled_scans`); lowering is cheap and nothing is compiled or run.
"""

from __future__ import annotations

import jax

from ipjax.model.layers import unrolled_scans


def xla_flops(fn, *args, **kwargs) -> float:
  """FLOPs of `fn(*args, **kwargs)` as XLA's HLO cost analysis counts them (args may be abstract)."""
  with unrolled_scans():
    lowered = jax.jit(fn).lower(*args, **kwargs)
  return float(lowered.cost_analysis()["flops"])
