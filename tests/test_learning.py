"""The fused model learns to use the instruction on a toy task where only the words decide the target
(ipjax/learning_toy.py): two squares, a red and a blue one; the instruction names one; the target camera
turns to it. Trained from scratch through a random VLM's keys and values, the model must end clearly below
the error of ignoring the words (looking between the squares), and the same training with words that do
not say which square is meant (the control) must not."""

import pytest

from ipjax.learning_toy import ToyConfig, train_and_measure

# :tiny's observed_read_text, and target_grounding rather than target_aim, which would aim the camera itself
SWITCHES = dict(observed_read_text=True, target_grounding=True)


@pytest.mark.slow
def test_the_words_decide_the_pose():
  got = train_and_measure(ToyConfig(), **SWITCHES)
  floor = got["ignore_words_error_deg"]
  assert floor > 10.0  # the two squares are far enough apart for the test to mean something
  assert got["rotation_error_deg"] < 0.6 * floor, got


@pytest.mark.slow
def test_without_informative_words_the_floor_holds():
  got = train_and_measure(ToyConfig(), shuffle_words=True, **SWITCHES)
  assert got["rotation_error_deg"] > 0.8 * got["ignore_words_error_deg"], got
