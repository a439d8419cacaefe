"""The semantics stand-in (ipjax/vlm/grounding.py): its LM loss against transformers', training, the HF export,
precompute on the export, and the answer format."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from transformers import Qwen3VLForConditionalGeneration

from configs.vlm_standin import get_config
from ipjax import precompute
from ipjax.data import records
from ipjax.data.schema import Sample
from ipjax.vlm import grounding as g
from ipjax.vlm import hf_kv
from tests.qwen3vl_helpers import frames, write_perturbed_tiny

torch.set_num_threads(1)
H, W = 96, 128
INSTRUCTIONS = ('{"text":"look at the red chair"}', '{"text":"get a clear view of the blue box","point":[412,230]}')


def small_cfg(**kw):
  cfg = get_config("smoke")
  cfg.update(kw)
  return cfg


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
  return write_perturbed_tiny(str(tmp_path_factory.mktemp("tiny_vlm")), seed=3)


def answers():
  a = [g.FrameGrounding(1, (412, 230), (380, 190, 450, 275)), g.FrameGrounding(3, (5, 999), (0, 900, 20, 1000)),
       g.FrameGrounding(2, (0, 1000), None)]
  return [g.format_answer(a[:1]), g.format_answer([]), g.format_answer(a[:2]), g.format_answer([a[0], a[2]])]


def make_batch(tiny, order):
  """Two samples (2 and 3 frames) with answers, stacked, and the same texts as transformers' inputs."""
  layout = g.make_layout(tiny, small_cfg(max_answer_tokens=160, max_text_tokens=80,  # byte-level tokenizer
                                         prompt_order=order))
  items = [(frames(0, 2, H, W), INSTRUCTIONS[0], answers()[0]), (frames(1, 3, H, W), INSTRUCTIONS[1], answers()[2])]
  ex = g.stack([g.example(f, i, a, layout) for f, i, a in items])
  vlm = hf_kv.load_vlm(tiny, dtype="fp32", max_tokens=16, min_tokens=4)
  texts = [hf_kv.build_prompt(vlm.processor, len(f), i, order) + g.ANSWER_OPEN + a + g.ANSWER_CLOSE
           for f, i, a in items]
  hf = vlm.processor(text=texts, images=[np.ascontiguousarray(x) for f, _, _ in items for x in f], padding=True,
                     padding_side="right", return_tensors="pt", size=vlm.policy.processor_size(),
                     input_data_format="channels_last")
  return ex, hf, layout


@pytest.fixture(scope="module")
def batch(tiny):
  return make_batch(tiny, "frames_first")


def hf_model(path):
  return Qwen3VLForConditionalGeneration.from_pretrained(path, dtype=torch.float32, local_files_only=True).eval()


def flax_model(path):
  module, params, _ = g.init_params(path)
  return module, {k: jnp.asarray(v) for k, v in params.items()}


@pytest.mark.parametrize("order", ["frames_first", "instruction_first"])
def test_flax_lm_loss_equals_transformers_loss(tiny, batch, order):
  ex, hf, _ = batch if order == "frames_first" else make_batch(tiny, order)
  n = hf["input_ids"].shape[1]
  # The same tokens: the prompt of hf_kv.build_prompt, then the assistant turn.
  for r in range(2):
    m = hf["attention_mask"][r].bool().numpy()
    np.testing.assert_array_equal(ex["vlm_input_ids"][r][ex["vlm_attention_mask"][r].astype(bool)],
                                  hf["input_ids"][r].numpy()[m])
  labels = torch.full_like(hf["input_ids"], -100)
  scored = torch.as_tensor(ex["loss_mask"][:, :n - 1])  # logits at t score token t + 1
  labels[:, 1:][scored] = hf["input_ids"][:, 1:][scored]
  assert int((labels != -100).sum()) == int(ex["loss_mask"].sum()) > 40
  with torch.no_grad():
    out = hf_model(tiny)(**hf, labels=labels)
  module, params = flax_model(tiny)
  loss, count = jax.jit(lambda p, b: g.lm_loss(module.merge(p), b))(params, ex)
  assert int(count) == int(ex["loss_mask"].sum())
  np.testing.assert_allclose(float(loss), float(out.loss), rtol=2e-5)
  logits = np.asarray(jax.jit(lambda p, b: g.lm_logits(module.merge(p), b))(params, ex))
  for r in range(2):
    m = hf["attention_mask"][r].bool().numpy()
    np.testing.assert_allclose(logits[r, :m.sum()], out.logits[r].numpy()[m], atol=2e-4, rtol=1e-4)


@pytest.mark.slow  # compiles the 36-layer training step (~1-2 min on a loaded CPU core)
def test_steps_reduce_the_loss_and_the_export_matches_in_transformers(tiny, batch, tmp_path):
  """Steps on the answer loss plus the token loss (the instruction first; a read-out of the last KV layer's
  image K and V, at log 2 when it starts at zero) reduce both; the export, without the read-out, gives
  transformers the same logits."""
  ex, hf, _ = make_batch(tiny, "instruction_first")
  ex = dict(ex, token_target=np.zeros(ex["vlm_image_mask"].shape, np.float32))
  ex["token_target"][:, 0, :3] = 1.0  # the first frame's first three tokens "show the target"
  module, params = flax_model(tiny)
  with open(os.path.join(tiny, "config.json")) as f:
    cfg_dict = json.load(f)
  ex["token_category"] = np.zeros(ex["vlm_image_mask"].shape, np.int32)
  ex["token_category"][:, :, 1::2] = 4  # every other token "shows a table", the rest "nothing"
  params = {**params, **{k: jnp.asarray(v) for k, v in g.init_probe(cfg_dict, categories=21).items()}}
  cfg = small_cfg(lr=3e-3, warmup_steps=1, steps=6)
  tx, _ = g.optimizer(cfg, cfg.steps)
  step = g.make_step(module, tx, token_weight=1.0, category_weight=0.5)
  state = tx.init(params)
  losses, lm, tok, cat = [], [], [], []
  for _ in range(cfg.steps):
    params, state, m = step(params, state, ex)
    losses.append(float(m["loss"]))
    lm.append(float(m["lm"]))
    tok.append(float(m["token"]))
    cat.append(float(m["category"]))
  np.testing.assert_allclose(tok[0], np.log(2.0), rtol=1e-5)
  np.testing.assert_allclose(cat[0], np.log(21.0), rtol=1e-5)  # zero read-out: uniform over 21 categories
  np.testing.assert_allclose(losses[0], lm[0] + tok[0] + 0.5 * cat[0], rtol=1e-5)
  assert all(b < a for a, b in zip(cat, cat[1:])), cat
  assert losses[-1] < 0.9 * losses[0] and all(b < a for a, b in zip(losses, losses[1:])), losses
  # The read-out starts at zero, so at first only it moves (the VLM's token gradient is zero): the token loss
  # falls slowly but every step.
  assert lm[-1] < 0.9 * lm[0] and all(b < a for a, b in zip(tok, tok[1:])), (lm, tok)
  params, probe = g.split_probe(params)
  assert set(probe) == {g.PROBE + k for k in ("w", "b", "cat_w", "cat_b")}
  out = str(tmp_path / "hf")
  g.export(params, cfg_dict, tiny, out)
  logits = np.asarray(jax.jit(lambda p, b: g.lm_logits(module.merge(p), b))(params, ex))
  with torch.no_grad():
    ref = hf_model(out)(**hf).logits.numpy()
  for r in range(2):
    m = hf["attention_mask"][r].bool().numpy()
    np.testing.assert_allclose(logits[r, :m.sum()], ref[r][m], atol=2e-4, rtol=1e-4)
  vlm = hf_kv.load_vlm(out, dtype="fp32", max_tokens=16, min_tokens=4)
  assert vlm.num_layers == 36


def test_answer_format_round_trips_and_rejects_malformed():
  for text in answers():
    parsed = g.parse_answer(text + g.ANSWER_CLOSE, num_frames=3 if "frame\":3" in text else 2)
    assert g.format_answer(parsed) == text
  assert g.parse_answer("[]") == []
  assert g.parse_answer(answers()[2])[1] == g.FrameGrounding(3, (5, 999), (0, 900, 20, 1000))
  assert g.parse_answer(answers()[3])[1] == g.FrameGrounding(2, (0, 1000), None)
  assert answers()[3].endswith('"point_2d":[0,1000]}]')
  good = '{"frame":1,"point_2d":[1,2],"bbox_2d":[0,0,5,5]}'
  bad = ["", "[", good, f"[{good}", f"[{good},]", f"[{good}{good}]", f"[{good},{good}]",  # frames not increasing
         '[{"frame":1,"point_2d":[1,2],"bbox_2d":[0,0,5]}]', '[{"frame":1,"point_2d":[1,2000],"bbox_2d":[0,0,5,5]}]',
         '[{"frame":1,"point_2d":[1,2],"bbox_2d":[5,0,5,5]}]', '[{"frame":0,"point_2d":[1,2],"bbox_2d":[0,0,5,5]}]',
         '[{"frame":1,"point_2d":[-1,2],"bbox_2d":[0,0,5,5]}]', "not visible"]
  for text in bad:
    with pytest.raises(g.AnswerError):
      g.parse_answer(text)
  with pytest.raises(g.AnswerError):
    g.parse_answer(answers()[2], num_frames=2)  # frame 3 of 2


def test_mask_grounding_point_lies_on_the_mask_and_box_bounds_it():
  m = np.zeros((H, W), bool)
  m[10:30, 64:128] = True
  m[10:12, 0:4] = True  # a far-off fragment: the point stays on the mask, the box covers both
  gr = g.mask_grounding(m, 2)
  assert gr.frame == 2 and g._on_mask(gr.point, m)
  assert gr.box == (0, 104, 1000, 313)
  assert g.mask_grounding(np.zeros((H, W), bool), 1) is None


def synthetic_sample(sid: str, scene: str, seed: int, n_frames: int, visible: Sequence[bool]) -> Sample:
  rng = np.random.default_rng(seed)
  c2w = np.tile(np.eye(4), (n_frames, 1, 1))
  c2w[:, 0, 3] = np.arange(n_frames) * 0.25
  k = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
  inst = np.zeros((n_frames, H, W), np.int32)
  for f in range(n_frames):
    if visible[f]:
      y, x = rng.integers(0, H - 20), rng.integers(0, W - 30)
      inst[f, y:y + 20, x:x + 30] = 7
  return Sample(sample_id=sid, scene_id=scene, images=frames(seed, n_frames, H, W), cam_to_world=c2w,
                intrinsics=np.tile(k, (n_frames, 1, 1)), instruction={"text": f"look at the box {seed}"},
                depth=None, instance=inst, target_object_id=7)


@pytest.mark.slow
def test_standin_builds_is_cached_and_precompute_reads_it(tmp_path, capsys):
  data = str(tmp_path / "data")
  for split, n in (("train", 4), ("val", 2), ("test", 2)):
    samples = [synthetic_sample(f"{split}{i}", f"{split}-scene{i % 2}", 10 * i + len(split), 2 + i % 3,
                                [bool((i + f) % 2) for f in range(2 + i % 3)]) for i in range(n)]
    with records.ShardWriter(data, split, "shard-0") as w:
      for s in samples:
        w.write(s)
  records.write_manifest(data, "test_vlm_grounding", "1")
  out = str(tmp_path / "standin")
  cfg = small_cfg(steps=1, answer_box=True, max_answer_tokens=72)
  assert g.ensure_vlm_standin(cfg, data, out, progress=False) == out
  for name in g.OUTPUTS + ("metrics.jsonl",):
    assert os.path.isfile(os.path.join(out, name)), name
  with open(os.path.join(out, "grounding_report.json")) as f:
    rep = json.load(f)
  assert set(rep["splits"]) == {"val", "test"} and rep["splits"]["val"]["samples"] == 2
  assert 0.0 <= rep["splits"]["test"]["point_in_box_chance_random"] <= 1.0
  assert 0.0 <= rep["splits"]["val"]["token_auc"] <= 1.0  # the smoke config's token loss is on
  mtime = os.path.getmtime(os.path.join(out, "model.safetensors"))
  g.ensure_vlm_standin(cfg, data, out, progress=False)  # cached: nothing to do
  assert os.path.getmtime(os.path.join(out, "model.safetensors")) == mtime
  assert g.done(out, small_cfg(steps=1, answer_box=True, max_answer_tokens=72, out="elsewhere"))
  assert not g.done(out, small_cfg(steps=2, answer_box=True, max_answer_tokens=72))  # another recipe: rebuilt
  kv = str(tmp_path / "kv")
  assert precompute.main(["--vlm", out, "--data", data, "--out", kv, "--quiet", "--threads", "1", "--layers", "8,35",
                          "--max-vlm-tokens", "16", "--min-vlm-tokens", "4"]) == 0
  with open(os.path.join(kv, "kv_manifest.json")) as f:
    assert json.load(f)["layers"] == [8, 35]



def test_token_targets_mark_the_tokens_over_the_target_and_auc_counts_pairs():
  """token_targets is the image oracle's marker on the frame's token grid (row-major, padded to S x Ti)."""
  masks = np.zeros((2, H, W), bool)
  masks[0, 40:60, 100:128] = True  # grid 3 x 4: rows 32-63 are token row 1, columns 96-127 token column 3
  t = g.token_targets(masks, np.array([[3, 4], [3, 4]]), max_frames=3, max_tokens=12)
  assert t.shape == (3, 12) and t[0].nonzero()[0].tolist() == [7] and not t[1:].any()
  assert g.roc_auc(np.array([0.1, 0.9, 0.4, 0.8]), np.array([0, 1, 0, 1])) == 1.0
  assert g.roc_auc(np.array([0.5, 0.5, 0.2]), np.array([0, 1, 1])) == 0.25


def test_token_categories_take_the_most_common_id_of_each_tokens_box():
  sem = np.full((1, H, W), 2, np.int32)  # wall
  sem[0, 40:64, 96:128] = 5  # a chair over 24 of token (1, 3)'s 32 rows (grid 3 x 4: 32 x 32 pixels a token)
  sem[0, 0:10, 0:10] = 7  # a bed corner in token (0, 0): 100 of its 1024 pixels
  t = g.token_categories(sem, np.array([[3, 4]]), max_frames=2, max_tokens=12)
  assert t.dtype == np.int32 and t[0].tolist() == [2] * 7 + [5] + [2] * 4 and not t[1].any()


def test_words_auc_is_one_when_the_scores_follow_the_words_and_half_when_they_ignore_them():
  """Two examples on the same frames naming objects on different tokens, and a third on other frames."""
  target = np.zeros((3, 1, 4), bool)
  target[0, 0, 0] = target[1, 0, 2] = target[2, 0, 1] = True
  real, sample = np.ones_like(target), np.array([0, 0, 1])
  follows = target.astype(np.float32)
  assert g.words_auc(follows, target, real, sample) == (1.0, 2)  # one token each way; sample 1 has no pair
  ignores = np.broadcast_to(np.array([[[0.9, 0.1, 0.8, 0.3]]]), target.shape)  # the frames' objectness only
  assert g.words_auc(ignores, target, real, sample) == (0.5, 2)
  assert g.words_auc(1.0 - follows, target, real, sample)[0] == 0.0
  real[1, 0, 2] = False  # a padding token is not counted
  assert g.words_auc(follows, target, real, sample) == (1.0, 1)


def test_referring_examples_name_other_seen_objects_unambiguously(tiny, tmp_path):
  """Extra training examples (configs/vlm_standin.py `referring`): each names, by its own words, an object
  other than the target that covers at least MIN_REFERRED_PIXELS of the observed frames, and its masks are
  exactly that object's pixels; no object whose words fit another one in the scene."""
  from ipjax.data import synthetic
  from ipjax.data.instructions import ambiguous, base_words
  data = str(tmp_path / "synth")
  assert synthetic.main(["--out", data, "--scenes", "3", "--samples-per-scene", "3", "--workers", "1",
                         "--width", "64", "--height", "48"]) == 0
  rng, made = np.random.default_rng(0), 0
  for split in records.read_manifest(data)["splits"]:
    src = records.open_split(data, split)
    for i in range(len(src)):
      s = src.get(i)
      scene = synthetic.load_scene(data, s.scene_id)[0]
      by_id = {o.instance_id: o for o in scene.furniture()}
      obs = np.asarray(s.instance[:s.num_observed])
      for text, masks in g.referring_examples(s, scene, 3, rng):
        ids = set(np.unique(obs[masks]).tolist())
        assert len(ids) == 1 and (oid := ids.pop()) != s.target_object_id
        assert np.array_equal(masks, obs == oid) and masks.sum() >= g.MIN_REFERRED_PIXELS
        assert base_words(by_id[oid]) in json.loads(text)["text"] and not ambiguous(by_id[oid], scene)
        made += 1
  assert made >= 3
  # In a loaded split they follow their sample's own example, on the same frames (`own`, `sample`, `take`).
  layout = g.make_layout(tiny, small_cfg(max_text_tokens=160, max_answer_tokens=160))  # byte-level tokenizer
  sp = g.load_split(data, "train", layout, 1, referring=2, seed=0, progress=False)
  n = len(records.open_split(data, "train"))
  assert sp.own.sum() == n and sp.sample[sp.own].tolist() == list(range(n)) and len(sp.own) > n
  i = int(np.flatnonzero(~sp.own)[0])
  j = int(np.flatnonzero(sp.own & (sp.sample == sp.sample[i]))[0])
  assert j < i and not np.array_equal(sp.masks[i], sp.masks[j])
  np.testing.assert_array_equal(sp.prompts["vlm_pixel_values"][i], sp.prompts["vlm_pixel_values"][j])
  own = sp.take(np.flatnonzero(sp.own))
  assert len(own.answers) == n and own.own.all() and own.examples["vlm_input_ids"].shape[0] == n


def test_cli_overrides_fail_with_one_line(tmp_path, capsys):
  for bad in ("nosuch=1", "steps", "steps=[", "steps='many'"):
    assert g.main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--set", bad]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: --set {bad}:") and "\n" not in err, err
