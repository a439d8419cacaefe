"""Bad input to the geometric pathway gives a clear error."""

import jax.numpy as jnp
import numpy as np
import pytest

from ipjax.model.config import GeometryConfig
from ipjax.model.init import abstract
from ipjax.model.inputs import stack_frames
from ipjax.model.vggt import VGGT


@pytest.fixture(scope="module")
def model():
  return abstract(lambda r: VGGT(GeometryConfig.tiny(), rngs=r))


@pytest.mark.parametrize("shape,match", [
    ((1, 2, 100, 518, 3), "multiples of the patch size 14, got 100x518"),
    ((1, 2, 518, 518, 4), "3 \\(RGB\\) channels last, got 4"),
    ((2, 518, 518, 3), "must be \\[batch, frames, height, width, 3\\]"),
])
def test_bad_images_rejected(model, shape, match):
  with pytest.raises(ValueError, match=match):
    model(jnp.zeros(shape))


def test_mixed_frame_sizes_rejected():
  with pytest.raises(ValueError, match="same size"):
    stack_frames([np.zeros((518, 518, 3)), np.zeros((392, 518, 3))])
  assert stack_frames([np.zeros((14, 28, 3))] * 2).shape == (2, 14, 28, 3)
