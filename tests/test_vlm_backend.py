"""JAX-only inference (`--vlm-backend flax`): the torch-free processor against transformers', the backend
choice by folder kind, the Flax VLM's in-program KV against the torch backend's, and `ipjax.predict` in a
process where torch and transformers cannot be imported."""

import json
import os
import shutil
import subprocess
import sys

import cv2
import ml_dtypes
import numpy as np
import pytest

from ipjax import evaluate, predict
from ipjax import inference as I
from ipjax.data import records
from ipjax.vlm import flax_kv, hf_kv, prompt, tiny
from ipjax.vlm.processor import Processor
from tests import eval_helpers as H
from tests.qwen3vl_helpers import frames

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTRUCTIONS = ('{"text":"look at the red chair from its left side","point":[412,230]}',
                '{"text":"Center the table in the view"}', "inspect the window, then the lamp; ünïcødé 12.5 m")

# A meta-path hook, installed by sitecustomize in a subprocess's PYTHONPATH: importing torch, transformers
# or torchvision (at any depth) raises ImportError, as in an environment where they were never installed.
BLOCKER = """import sys

class _NoTorch:
  def find_spec(self, name, path=None, target=None):
    if name.split(".")[0] in ("torch", "transformers", "torchvision"):
      raise ImportError(f"No module named {name!r} (blocked: this process runs without torch)")
    return None

sys.meta_path.insert(0, _NoTorch())
"""


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
  d = H.session_dirs(tmp_path_factory)
  converted = os.path.join(d["root"], "tiny_vlm_flax")
  if not os.path.exists(converted):
    from convert import qwen3vl as cq
    assert cq.main([d["vlm"], converted]) == 0
  return {**d, "converted": converted}


@pytest.fixture(scope="module")
def samples(dirs):
  src = records.open_split(dirs["data"], "test")
  return [src.get(i) for i in range(len(src))]


@pytest.fixture(scope="module")
def torch_predictor(dirs):
  return H.shared_predictor(dirs["ckpt"], dirs["vlm"])


@pytest.fixture(scope="module")
def flax_predictor(dirs):
  return H.shared_predictor(dirs["ckpt"], dirs["converted"])


def two_frame(samples):
  return next(s for s in samples if s.num_observed == 2)


@pytest.fixture(scope="module")
def byte_level_folder(tmp_path_factory):
  """Qwen's special tokens over raw bytes (no merges): another tokenizer than the tiny VLM's word BPE."""
  d = str(tmp_path_factory.mktemp("byte_level"))
  tok = tiny.byte_level_tokenizer()
  tok.save_pretrained(d)
  tiny.tiny_config(tok).save_pretrained(d)
  tiny.image_processor().save_pretrained(d)
  return d


# ------------------------------------------------------------------------------------------ processor

@pytest.mark.parametrize("which", ["word", "byte_level"])
def test_token_ids_equal_the_hf_processors(which, dirs, byte_level_folder):
  folder = dirs["vlm"] if which == "word" else byte_level_folder
  hf, ours = hf_kv.load_processor(folder), Processor.from_folder(folder)
  assert prompt.special_ids(ours) == hf_kv.special_ids(hf)
  assert ours.tokenizer.all_special_tokens == hf.tokenizer.all_special_tokens
  assert (ours.tokenizer.pad_token_id, ours.tokenizer.unk_token_id) == (hf.tokenizer.pad_token_id,
                                                                          hf.tokenizer.unk_token_id)
  policy = prompt.policy_for(ours, 16, 4)
  assert policy == hf_kv.policy_for(hf, 16, 4)
  vlm = hf_kv.VLM(model=None, processor=hf, policy=policy, ids=None, device=None, dtype=None)
  fr = frames(0, 3, 48, 64)
  for order in prompt.PROMPT_ORDERS:
    items = [(fr[:n], text) for n, text in zip((3, 1, 2), INSTRUCTIONS)]  # a padded batch
    want, got = hf_kv.prepare_inputs(vlm, items, order), ours.prepare_inputs(items, policy, order)
    for key in ("input_ids", "attention_mask", "image_grid_thw"):
      assert got[key].dtype == np.int64 and np.array_equal(got[key], want[key].numpy()), (order, key)
  for text in INSTRUCTIONS + ("<|im_start|> sneaky", "a <|image_pad|>", "<|endoftext|>", "   "):
    assert prompt.check_instruction(ours, text) == hf_kv.check_instruction(hf, text), text
    assert ours.tokenizer(text, add_special_tokens=False) == {
        "input_ids": hf.tokenizer(text, add_special_tokens=False)["input_ids"]}


@pytest.mark.parametrize("hw", [(48, 64), (350, 518)])
@pytest.mark.parametrize("n", [1, 3])
@pytest.mark.parametrize("budget", [(16, 4), (256, 64)])
def test_pixel_values_equal_the_hf_processors(dirs, hw, n, budget):
  """Smart resize, rescale, normalise, patchify with the temporal copy: the HF processor's patch rows to
  float32 rounding (here bit for bit: the same PIL resize, then the same float32 operations)."""
  hf, ours = hf_kv.load_processor(dirs["vlm"]), Processor.from_folder(dirs["vlm"])
  policy = prompt.policy_for(ours, *budget)
  vlm = hf_kv.VLM(model=None, processor=hf, policy=policy, ids=None, device=None, dtype=None)
  items = [(frames(n, n, *hw), INSTRUCTIONS[0])]
  want, got = hf_kv.prepare_inputs(vlm, items), ours.prepare_inputs(items, policy)
  pv = want["pixel_values"].numpy()
  assert got["pixel_values"].dtype == np.float32 and got["pixel_values"].shape == pv.shape
  assert np.abs(got["pixel_values"] - pv).max() <= np.finfo(np.float32).eps * np.abs(pv).max()
  gh, gw = (2 * g for g in policy.grid(*hw))
  assert got["image_grid_thw"].tolist() == [[1, gh, gw]] * n == want["image_grid_thw"].tolist()
  assert np.array_equal(got["input_ids"], want["input_ids"].numpy())


# ------------------------------------------------------------------------------------------ backends

def test_the_folder_kind_picks_the_backend(dirs, tmp_path):
  assert flax_kv.folder_kind(dirs["vlm"]) == "hf" and flax_kv.folder_kind(dirs["converted"]) == "converted"
  assert I.vlm_backend(dirs["vlm"]) == "torch" and I.vlm_backend(dirs["converted"]) == "flax"
  assert I.vlm_backend(dirs["vlm"], "flax") == "flax"  # an HF folder's safetensors, imported without torch
  with pytest.raises(I.InputError, match="--vlm-backend torch needs a Hugging Face folder"):
    I.vlm_backend(dirs["converted"], "torch")
  with pytest.raises(I.InputError, match="neither a Hugging Face Qwen3-VL folder"):
    I.vlm_backend(str(tmp_path))
  with pytest.raises(I.InputError, match="not a folder"):
    I.vlm_backend(str(tmp_path / "nowhere"))
  # The converter copied the tokenizer and processor files; a converted folder without them reads them from
  # the HF folder its conversion report names, and says where it looked when that is gone too.
  assert flax_kv.processor_folder(dirs["converted"]) == dirs["converted"]
  bare = tmp_path / "bare"
  bare.mkdir()
  for name in os.listdir(dirs["converted"]):
    if name in ("hf_config.json", "_CHECKPOINT_METADATA"):
      shutil.copy(os.path.join(dirs["converted"], name), bare / name)
  (bare / "conversion_report.json").write_text(json.dumps({"source": dirs["vlm"]}))
  assert flax_kv.processor_folder(str(bare)) == dirs["vlm"]
  (bare / "conversion_report.json").write_text(json.dumps({"source": str(tmp_path / "gone")}))
  with pytest.raises(flax_kv.VLMError, match="no tokenizer.json and preprocessor_config.json here nor in"):
    flax_kv.processor_folder(str(bare))


def test_a_post_training_vlm_folder_loads_with_its_adapters_merged(dirs, tmp_path):
  """WORKDIR/vlm of a post-training run: base weights and LoRA adapters (Orbax), hf_config.json, lora.json
  naming the HF base folder (where the tokenizer is). Loaded for flax, it computes the LoRA model's KV."""
  import jax
  from flax import nnx

  from ipjax.checkpoint import load_params, param_dict, save_params
  from ipjax.vlm import qwen3vl as q
  from ipjax.vlm import qwen3vl_inputs as qi
  from ipjax.vlm.lora import LoRAConfig, with_base_params
  cfg = q.Qwen3VLConfig.from_pretrained(dirs["vlm"])
  lora = LoRAConfig(rank=2, alpha=4.0, dropout=0.0)
  layers = (8, 35)
  trained = with_base_params(lambda r: q.Qwen3VL(cfg, kv_layers=layers, lora=lora, rngs=r),
                             load_params(dirs["converted"]))
  rng = np.random.default_rng(0)
  for path, var in nnx.to_flat_state(nnx.state(trained, nnx.LoRAParam)):  # adapters moved off B = 0
    var.set_value(var[...] + 0.05 * rng.standard_normal(var.shape).astype(np.float32))
  folder = tmp_path / "vlm"
  save_params(str(folder), param_dict(trained))
  shutil.copy(os.path.join(dirs["converted"], "hf_config.json"), folder / "hf_config.json")
  (folder / "lora.json").write_text(json.dumps({"rank": 2, "alpha": 4.0, "base": dirs["vlm"]}))
  assert I.vlm_backend(str(folder)) == "flax" and flax_kv.processor_folder(str(folder)) == dirs["vlm"]
  loaded = flax_kv.load(str(folder), layers, 16, 4)
  proc = loaded.proc
  inputs = proc.prepare([(frames(1, 2, 48, 64), INSTRUCTIONS[0])], "frames_first")
  batch = qi.prepare_batch(inputs, cfg)
  want = jax.jit(lambda m, b: m(b))(trained, batch)
  got = jax.jit(lambda m, b: m(b))(loaded.model, batch)
  base = flax_kv.load(dirs["converted"], layers, 16, 4).model  # the adapters do change the KV
  plain = jax.jit(lambda m, b: m(b))(base, batch)
  for key in ("k", "v"):
    w = np.asarray(want[key])
    assert np.linalg.norm(np.asarray(got[key]) - w) <= 1e-5 * np.linalg.norm(w), key
    assert np.linalg.norm(np.asarray(plain[key]) - w) > 1e-2 * np.linalg.norm(w), key


def in_program_kv(predictor, batch):
  """The flax backend's KV as the jitted forward computes it (`program_kv` alone, jitted), as numpy."""
  import jax
  from flax import nnx
  graphdef = nnx.graphdef(predictor.vlm.model)
  fn = jax.jit(lambda state, b: flax_kv.program_kv(nnx.merge(graphdef, state), b))
  out = fn(predictor._state[1], {k: v for k, v in batch.items() if k.startswith("vlm_")})
  return {k: np.asarray(v) for k, v in out.items()}


def bf16_ulp(x: np.ndarray) -> np.ndarray:
  """One unit in the last place of bfloat16 (8 significant bits) at |x| (normal numbers)."""
  a = np.maximum(np.abs(x.astype(np.float32)), np.float32(ml_dtypes.finfo(ml_dtypes.bfloat16).tiny))
  return np.exp2(np.floor(np.log2(a)) - 7)


@pytest.mark.parametrize("max_frames", [None, 1])
def test_flax_kv_equals_the_torch_backends_within_bf16_rounding(torch_predictor, flax_predictor, samples,
                                                                 max_frames):
  """The same arrays reach the geometric model: masks, grids and shapes exactly, values bfloat16 (what both
  backends hand over) within one bf16 unit, almost all bits equal. max_frames=1: the start frame's KV
  alone, from the VLM's pass over both frames (the loader's subsampling of stored KV)."""
  s = two_frame(samples)
  kv_t, _ = torch_predictor.vlm_kv([s])
  inputs, _ = flax_predictor.vlm_kv([s])
  want = torch_predictor.batch([s], kv_t, max_frames)
  got = in_program_kv(flax_predictor, flax_predictor.batch([s], inputs, max_frames))
  assert sorted(got) == sorted(k for k in want if k.startswith("kv_"))
  for key, g in got.items():
    w = want[key]
    assert g.shape == w.shape and g.dtype == w.dtype, key
    if g.dtype != ml_dtypes.bfloat16:
      assert np.array_equal(g, w), key
      continue
    g32, w32 = g.astype(np.float32), w.astype(np.float32)
    assert np.all(np.abs(g32 - w32) <= bf16_ulp(np.maximum(np.abs(g32), np.abs(w32)))), key
    assert (g.view(np.uint16) == w.view(np.uint16)).mean() > 0.99, key
  assert got["kv_image_mask"].sum() == (2 if max_frames is None else 1) * np.prod(got["kv_image_grid"][0, 0])


# The KV's bf16 unit flips, through the (random) model: rotation entries, and translations relative to the
# camera's distance (this random model's cameras sit ~30 m out; measured up to 5e-6 and 5e-6 relative).
ROT_ATOL, T_RTOL = 1e-4, 5e-5


def assert_same_pose(got: np.ndarray, want: np.ndarray) -> None:
  np.testing.assert_allclose(got[..., :3, :3], want[..., :3, :3], atol=ROT_ATOL)
  dist = np.linalg.norm(want[..., :3, 3], axis=-1, keepdims=True)
  assert np.all(np.abs(got[..., :3, 3] - want[..., :3, 3]) <= T_RTOL * np.maximum(dist, 1.0))


def test_flax_and_torch_predict_the_same_pose(torch_predictor, flax_predictor, dirs, samples):
  for s in (two_frame(samples), next(x for x in samples if x.num_observed == 1)):
    req = I.Request(images=list(s.observed_images()), instruction=s.instruction["text"],
                    start_depth=s.depth[0].astype(np.float32))
    [pt], [pf] = torch_predictor.predict([req]), flax_predictor.predict([req])
    assert pt.units == pf.units == "metres"
    assert_same_pose(pf.cam_to_world, pt.cam_to_world)
    assert_same_pose(pf.context_cam_to_world, pt.context_cam_to_world)
    np.testing.assert_allclose(pf.fov_deg, pt.fov_deg, atol=1e-3)
    assert abs(pf.scale - pt.scale) <= 1e-4 * pt.scale
  # The Flax VLM from the HF folder's safetensors (no conversion) is the same model, bit for bit.
  hf_flax = I.Predictor(*I.load_model(dirs["ckpt"]), flax_predictor.settings,
                        I.load_vlm(dirs["vlm"], flax_predictor.cfg, flax_predictor.settings, backend="flax"))
  [ph] = hf_flax.predict([req])
  assert np.array_equal(ph.cam_to_world, pf.cam_to_world)
  # Evaluation's path (dataset samples, more observed frames than slots) agrees too.
  s = two_frame(samples)
  [et], [ef] = (p.predict_samples([s], max_frames=1) for p in (torch_predictor, flax_predictor))
  assert_same_pose(ef["cam_to_world"], et["cam_to_world"])


def test_nearby_sizes_share_one_flax_program(dirs, flax_predictor):
  """With the Flax VLM inside the program, 96x72 and 112x80 frames (6 and 8 VLM tokens, one bucket of 8) run
  one compiled program, and the bucket's padding is masked: the 6-token frames predict what their exact
  6-token inputs predict."""
  from tests.test_predict import NEARBY, nearby_requests
  fresh = I.Predictor(*I.load_model(dirs["ckpt"]), flax_predictor.settings, flax_predictor.vlm)
  reqs = nearby_requests()
  preds = {hw: fresh.predict([r])[0] for hw, r in reqs.items()}
  assert len(fresh._compiled) == 1 and preds[NEARBY[1]].timings["compile"] == 0.0
  sample = I.request_sample(reqs[NEARBY[0]])
  tok = fresh.vlm.processor.tokenizer
  counts = [len(tok(sample.instruction_json(), add_special_tokens=False)["input_ids"])]
  exact = flax_kv.host_inputs(fresh.vlm, [sample], fresh.settings.prompt_order, counts, I.TEXT_BUCKET)
  out, _ = fresh.forward(fresh.flax_batch([sample], exact))
  assert len(fresh._compiled) == 2  # the exact padding is another program: the bucket did pad
  alone = fresh._decode(out["pose_enc"][:, -1], preds[NEARBY[0]].model_hw)[0][0]
  np.testing.assert_allclose(preds[NEARBY[0]].cam_to_world, alone, rtol=1e-4, atol=1e-5)


# ------------------------------------------------------------------------------------------ without torch

def run_without_torch(args: list[str], tmp_path) -> subprocess.CompletedProcess:
  block = tmp_path / "no_torch"
  block.mkdir(exist_ok=True)
  (block / "sitecustomize.py").write_text(BLOCKER)
  env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(block), ROOT]))
  return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=env, cwd=ROOT)


@pytest.mark.slow
def test_predict_end_to_end_without_torch(dirs, samples, flax_predictor, tmp_path):
  """Conversion and prediction in processes where torch and transformers cannot be imported: what
  `pip install ipjax` without the torch extra has."""
  blocked = run_without_torch(["-c", "import transformers"], tmp_path)
  assert blocked.returncode == 1 and "blocked" in blocked.stderr
  converted = str(tmp_path / "vlm_flax")
  conv = run_without_torch(["-m", "convert.qwen3vl", dirs["vlm"], converted], tmp_path)
  assert conv.returncode == 0, conv.stderr[-3000:]
  s = two_frame(samples)
  paths = []
  for j, im in enumerate(s.observed_images()):
    paths.append(str(tmp_path / f"im{j}.png"))
    cv2.imwrite(paths[-1], im[:, :, ::-1])
  out = str(tmp_path / "pred.json")
  run = run_without_torch(["-m", "ipjax.predict", "--checkpoint", dirs["ckpt"], "--vlm", converted,
                           "--images", *paths, "--instruction", s.instruction["text"], "--threads", "1",
                           "--out", out], tmp_path)
  assert run.returncode == 0, run.stderr[-3000:]
  assert "loading the Flax VLM" in run.stderr and "compiling the VLM and the geometric model" in run.stderr
  with open(out) as f:
    result = json.load(f)
  assert result["vlm_backend"] == "flax"
  [want] = flax_predictor.predict([I.Request(images=list(s.observed_images()), instruction=s.instruction["text"])])
  np.testing.assert_allclose(result["target"]["cam_to_world"], want.cam_to_world, atol=1e-6)


@pytest.mark.parametrize("extra, message", [
    (["--vlm-backend", "torch"], "--vlm-backend torch needs a Hugging Face folder"),
    (["--vlm-device", "cuda"], "--vlm-device cuda is the torch backend's"),
])
def test_cli_backend_errors_are_one_line(dirs, samples, tmp_path, capsys, extra, message):
  path = str(tmp_path / "im0.png")
  cv2.imwrite(path, two_frame(samples).images[0])
  capsys.readouterr()
  assert predict.main(["--checkpoint", dirs["ckpt"], "--vlm", dirs["converted"], "--images", path,
                       "--instruction", "look", *extra]) == 2
  lines = capsys.readouterr().err.strip().splitlines()
  assert len(lines) == 1 and lines[0].startswith("ipjax.predict: error:") and message in lines[0], lines
  assert predict.main(["--checkpoint", dirs["ckpt"], "--images", path, "--instruction", "look",
                       "--vlm-backend", "flax"]) == 2
  assert "--vlm-backend flax needs --vlm" in capsys.readouterr().err


@pytest.mark.slow
def test_evaluate_and_closed_loop_take_the_flax_backend(dirs, tmp_path, capsys):
  rows = {}
  for name, vlm in (("torch", dirs["vlm"]), ("flax", dirs["converted"])):
    out = str(tmp_path / name)
    assert evaluate.main(["--checkpoint", dirs["ckpt"], "--vlm", vlm, "--data", dirs["data"], "--split", "test",
                          "--limit", "2", "--out", out, "--quiet", "--plots", "0"]) == 0
    with open(os.path.join(out, "model", "cases.jsonl")) as f:
      rows[name] = [json.loads(line) for line in f]
  for t, f in zip(rows["torch"], rows["flax"]):
    np.testing.assert_allclose(f["cam_to_world"], t["cam_to_world"], atol=1e-3)
  from ipjax import closed_loop as CL
  out = str(tmp_path / "loop")
  assert CL.main(["--data", dirs["data"], "--checkpoint", dirs["ckpt"], "--vlm", dirs["converted"], "--steps", "1",
                  "--cases", "all", "--limit", "1", "--out", out, "--quiet"]) == 0
  with open(os.path.join(out, "closed_loop.json")) as f:
    assert len(json.load(f)["methods"]["model"]["f1_per_iteration"]) == 2
