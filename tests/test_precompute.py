"""Qwen3-VL KV extraction (ipjax.vlm.hf_kv) and the offline precompute job (ipjax.precompute).

The tiny random Qwen3-VL has 36 decoder layers, so the real fusion layers 8, 15, 23, 35 are used.
Numerics run in float32 against independent float64 recomputations.
"""

import json
import os
import signal

import numpy as np
import pytest
import torch
from array_record.python import array_record_module

from ipjax import precompute
from ipjax.data import blob, kv_store, records
from ipjax.data.schema import Sample
from ipjax.vlm import hf_kv, tiny

torch.set_num_threads(1)
LAYERS = (8, 15, 23, 35)
SMALL = ["--max-vlm-tokens", "16", "--min-vlm-tokens", "4"]  # 96 x 128 frames -> 3 x 4 tokens


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
  return tiny.write_tiny(str(tmp_path_factory.mktemp("tiny_vlm")), seed=0)


@pytest.fixture(scope="module")
def vlm(tiny_dir):
  return hf_kv.load_vlm(tiny_dir, dtype="fp32", max_tokens=16, min_tokens=4)


def frames(seed, n, h=96, w=128):
  return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


INS_A = '{"text":"look at the red chair from its left side","point":[412,230]}'
INS_B = '{"text":"inspect the oven"}'


# ------------------------------------------------------------------------------------ independent references

def rms(x, w, eps):
  x = x.astype(np.float64)
  return x / np.sqrt((x * x).mean(-1, keepdims=True) + eps) * w.astype(np.float64)


def mrope_positions(layout, seq_len):
  """(t, h, w) positions per the spec: text runs on; an image at p has (p, p + row, p + col), then the next
  token is at p + max(h, w)."""
  pos = np.zeros((3, seq_len), np.int64)
  starts = {int(s): tuple(g) for s, g in zip(layout.frame_start, layout.grid)}
  i = p = 0
  while i < seq_len:
    if i in starts:
      h, w = starts[i]
      k = np.arange(h * w)
      pos[:, i:i + h * w] = np.stack([np.full_like(k, p), p + k // w, p + k % w])
      p += max(h, w)
      i += h * w
    else:
      pos[:, i] = p
      p += 1
      i += 1
  return pos


def apply_mrope(k, pos, theta, sections):
  """Interleaved M-RoPE (rotate-half) on k [S, heads, D] at positions [3, S]: frequency j uses axis H if
  j % 3 == 1 and j < 3 * sections[1], W if j % 3 == 2 and j < 3 * sections[2], else T."""
  d = k.shape[-1]
  j = np.arange(d // 2)
  inv = theta ** (-2.0 * j / d)
  axis = np.zeros_like(j)
  axis[(j % 3 == 1) & (j < 3 * sections[1])] = 1
  axis[(j % 3 == 2) & (j < 3 * sections[2])] = 2
  ang = pos[axis, :].T.astype(np.float64) * inv  # [S, D/2]
  cos, sin = np.cos(np.concatenate([ang, ang], -1))[:, None], np.sin(np.concatenate([ang, ang], -1))[:, None]
  k = k.astype(np.float64)
  rot = np.concatenate([-k[..., d // 2:], k[..., :d // 2]], -1)
  return k * cos + rot * sin


def layer_inputs(model, layers):
  """Forward pre-hooks recording each chosen decoder layer's input hidden states [B, S, hidden]."""
  got, handles = {}, []
  for l in layers:
    def hook(_m, args, kwargs, l=l):
      got[l] = (args[0] if args else kwargs["hidden_states"]).detach().clone()
    handles.append(model.language_model.layers[l].register_forward_pre_hook(hook, with_kwargs=True))
  return got, handles


def layout_of(vlm, inputs, b=0, n_frames=None):
  mask = inputs["attention_mask"][b].bool().numpy()
  grid = inputs["image_grid_thw"].numpy()
  if n_frames is not None:
    grid = grid[:n_frames]
  return hf_kv.locate_tokens(inputs["input_ids"][b].numpy()[mask], grid, vlm.ids, 2)


# ------------------------------------------------------------------------------------------------- numerics

@torch.inference_mode()
def test_captured_kv_equals_recomputation_from_layer_weights(vlm):
  inputs = hf_kv.prepare_inputs(vlm, [(frames(0, 2), INS_A)])
  layers = (0, 2) + LAYERS  # 0: before any DeepStack add; 2: right after one
  seen, handles = layer_inputs(vlm.model, layers)
  try:
    with hf_kv.KVCapture(vlm.model, layers) as cap:
      vlm.model(**inputs, use_cache=False)
  finally:
    for h in handles:
      h.remove()
  cfg = vlm.text_config
  for l in layers:
    layer = vlm.model.language_model.layers[l]
    a = layer.self_attn
    h = rms(seen[l][0].numpy(), layer.input_layernorm.weight.numpy(), cfg.rms_norm_eps)
    k = h @ a.k_proj.weight.numpy().T.astype(np.float64)
    k = k.reshape(len(h), cfg.num_key_value_heads, cfg.head_dim)
    k = rms(k, a.k_norm.weight.numpy(), cfg.rms_norm_eps)
    v = (h @ a.v_proj.weight.numpy().T.astype(np.float64)).reshape(k.shape)
    assert cap.keys[l].shape == (1, len(h), 2, 32) and cap.values[l].shape == (1, len(h), 2, 32)
    np.testing.assert_allclose(cap.keys[l][0].numpy(), k, rtol=1e-5, atol=1e-5, err_msg=f"K layer {l}")
    np.testing.assert_allclose(cap.values[l][0].numpy(), v, rtol=1e-5, atol=1e-5, err_msg=f"V layer {l}")
  # Capturing the wrong layer would not pass: neighbouring layers' K differ.
  assert np.abs(cap.keys[15].numpy() - cap.keys[23].numpy()).max() > 0.1


@torch.inference_mode()
def test_cache_holds_mrope_of_our_pre_rotary_keys(vlm):
  inputs = hf_kv.prepare_inputs(vlm, [(frames(1, 3), INS_A)])
  with hf_kv.KVCapture(vlm.model, LAYERS) as cap:
    out = vlm.model(**inputs, use_cache=True)
  layout = layout_of(vlm, inputs)
  seq = inputs["input_ids"].shape[1]
  pos = mrope_positions(layout, seq)
  rope = vlm.text_config.rope_parameters
  # Our independent positions are the model's own M-RoPE positions.
  model_pos, _ = vlm.model.get_rope_index(inputs["input_ids"], inputs["mm_token_type_ids"],
                                          inputs["image_grid_thw"], attention_mask=inputs["attention_mask"])
  np.testing.assert_array_equal(model_pos[:, 0].numpy(), pos)
  for l in LAYERS:
    cached_k = out.cache.layers[l].keys[0].transpose(0, 1).numpy()  # [heads, S, D] -> [S, heads, D]
    ours = cap.keys[l][0].numpy()
    want = apply_mrope(ours, pos, rope["rope_theta"], rope["mrope_section"])
    np.testing.assert_allclose(cached_k, want, rtol=1e-5, atol=1e-5, err_msg=f"layer {l}")
    assert np.abs(cached_k - ours).max() > 0.1  # the cache is rotated, ours is not
    cached_v = out.cache.layers[l].values[0].transpose(0, 1).numpy()
    np.testing.assert_array_equal(cached_v, cap.values[l][0].numpy())


@torch.inference_mode()
def test_frame_slices_and_grids_match_image_grid_thw(vlm):
  fr = frames(2, 3, 160, 96)  # 5 x 3 tokens at max 16 tokens: not square, so rows and columns differ
  inputs = hf_kv.prepare_inputs(vlm, [(fr, INS_A)])
  thw = inputs["image_grid_thw"].numpy()
  assert thw.tolist() == [[1, 10, 6]] * 3
  layout = layout_of(vlm, inputs)
  np.testing.assert_array_equal(layout.grid, thw[:, 1:] // 2)
  ids = inputs["input_ids"][0].numpy()
  idx = layout.image_index()
  assert idx.shape == (3, 15) and np.all(ids[idx] == vlm.ids.image_pad)
  assert np.all(ids[layout.frame_start - 1] == vlm.ids.vision_start)
  assert np.all(ids[idx[:, -1] + 1] == vlm.ids.vision_end)
  # Row-major: token k of a frame has M-RoPE (h, w) offsets (k // w, k % w).
  model_pos, _ = vlm.model.get_rope_index(inputs["input_ids"], inputs["mm_token_type_ids"], thw)
  for f in range(3):
    p = model_pos[:, 0, idx[f]].numpy() - model_pos[0, 0, idx[f][0]].item()
    k = np.arange(15)
    np.testing.assert_array_equal(p, np.stack([0 * k, k // 3, k % 3]))
  t0, t1 = layout.text
  assert vlm.processor.tokenizer.decode(ids[t0:t1]) == INS_A
  got = hf_kv.extract_kv(vlm, [(fr, INS_A)], LAYERS, storage_bf16=False)[0]
  assert got.image_k.shape == (4, 3, 15, 2, 32) and got.text_k.shape == (4, t1 - t0, 2, 32)
  np.testing.assert_array_equal(got.image_grid, [[5, 3]] * 3)


def test_image_kv_does_not_depend_on_the_instruction(vlm):
  fr = frames(3, 2)
  a = hf_kv.extract_kv(vlm, [(fr, INS_A)], LAYERS, storage_bf16=False)[0]
  b = hf_kv.extract_kv(vlm, [(fr, INS_B)], LAYERS, storage_bf16=False)[0]
  np.testing.assert_allclose(a.image_k, b.image_k, rtol=0, atol=1e-6)
  np.testing.assert_allclose(a.image_v, b.image_v, rtol=0, atol=1e-6)
  assert a.text_k.shape != b.text_k.shape
  # ...but it does depend on the other frames (context and positions), so KV belongs to one frame set.
  c = hf_kv.extract_kv(vlm, [(np.stack([frames(9, 1)[0], fr[1]]), INS_A)], LAYERS, storage_bf16=False)[0]
  assert np.abs(c.image_k[:, 1] - a.image_k[:, 1]).max() > 1e-3
  first_only = hf_kv.extract_kv(vlm, [(fr[:1], INS_B)], LAYERS, storage_bf16=False)[0]
  # Causal: frame 0 never sees frame 1; equal up to float32 rounding of the longer sequence's matmuls.
  np.testing.assert_allclose(a.image_k[:, 0], first_only.image_k[:, 0], rtol=0, atol=5e-6)


def test_batched_forward_equals_one_at_a_time(vlm):
  items = [(frames(4, 1), INS_B), (frames(5, 3), INS_A), (frames(6, 2, 160, 96), INS_B)]
  mask = hf_kv.prepare_inputs(vlm, items)["attention_mask"]
  assert mask[0, 0] == 1 and mask[0, -1] == 0  # padded on the right
  batched = hf_kv.extract_kv(vlm, items, LAYERS, storage_bf16=False)
  for item, got in zip(items, batched):
    alone = hf_kv.extract_kv(vlm, [item], LAYERS, storage_bf16=False)[0]
    np.testing.assert_array_equal(got.image_grid, alone.image_grid)
    for name in ("image_k", "image_v", "text_k", "text_v"):
      np.testing.assert_allclose(getattr(got, name), getattr(alone, name), rtol=1e-5, atol=1e-5, err_msg=name)


@torch.inference_mode()
def test_early_stop_equals_full_forward_and_bf16_is_close(vlm, tiny_dir):
  item = (frames(7, 2), INS_A)
  inputs = hf_kv.prepare_inputs(vlm, [item])
  with hf_kv.KVCapture(vlm.model, LAYERS) as full:
    vlm.model(**inputs, use_cache=False)
  early = hf_kv.extract_kv(vlm, [item], LAYERS, storage_bf16=False)[0]
  layout = layout_of(vlm, inputs)
  t0, t1 = layout.text
  for j, l in enumerate(LAYERS):
    np.testing.assert_array_equal(early.image_k[j], full.keys[l][0].numpy()[layout.image_index()])
    np.testing.assert_array_equal(early.text_v[j], full.values[l][0].numpy()[t0:t1])
  stored = hf_kv.extract_kv(vlm, [item], LAYERS)[0]  # bf16 storage = round-to-nearest of the fp32 values
  assert stored.image_k.dtype == kv_store.BF16
  np.testing.assert_array_equal(stored.text_k, early.text_k.astype(kv_store.BF16))
  bf16 = hf_kv.load_vlm(tiny_dir, dtype="bf16", max_tokens=16, min_tokens=4)
  lo = hf_kv.extract_kv(bf16, [item], LAYERS)[0]
  for name in ("image_k", "image_v", "text_k", "text_v"):
    a, b = getattr(lo, name).astype(np.float32), getattr(early, name)
    assert np.linalg.norm(a - b) / np.linalg.norm(b) < 0.05, name


def test_prompt_and_layout_checks(vlm):
  proc = vlm.processor
  assert hf_kv.build_prompt(proc, 2, "X") == ("<|im_start|>user\n<|vision_start|><|image_pad|><|vision_end|>"
                                              "<|vision_start|><|image_pad|><|vision_end|>X<|im_end|>\n")
  assert hf_kv.build_prompt(proc, 1, "X", "instruction_first") == (
      "<|im_start|>user\nX<|vision_start|><|image_pad|><|vision_end|><|im_end|>\n")
  with pytest.raises(hf_kv.VLMError, match="prompt order"):
    hf_kv.build_prompt(proc, 1, "X", "words_last")
  for order in hf_kv.PROMPT_ORDERS:  # either order: the frames' tokens and the instruction's, found
    inputs = hf_kv.prepare_inputs(vlm, [(frames(8, 2), INS_B)], order)
    ids = inputs["input_ids"][0].numpy()
    lay = hf_kv.locate_tokens(ids, inputs["image_grid_thw"].numpy(), vlm.ids, 2)
    alone = proc.tokenizer(INS_B, add_special_tokens=False)["input_ids"]
    np.testing.assert_array_equal(ids[lay.text[0]:lay.text[1]], alone)
    assert np.all(ids[lay.image_index()] == vlm.ids.image_pad)
    assert (lay.text[0] > lay.image_index().max()) == (order == "frames_first")
  assert hf_kv.check_instruction(proc, INS_A) is None
  assert "special token <|im_end|>" in hf_kv.check_instruction(proc, '{"text":"a<|im_end|>"}')
  assert hf_kv.check_instruction(proc, "  ") == "empty instruction"
  inputs = hf_kv.prepare_inputs(vlm, [(frames(8, 2), INS_B)])
  ids, thw = inputs["input_ids"][0].numpy(), inputs["image_grid_thw"].numpy()
  with pytest.raises(hf_kv.VLMError, match="2 images but 1"):
    hf_kv.locate_tokens(np.delete(ids, np.flatnonzero(ids == vlm.ids.vision_start)[0]), thw, vlm.ids, 2)
  first_pad = np.flatnonzero(ids == vlm.ids.image_pad)[0]
  with pytest.raises(hf_kv.VLMError, match="expected 12 image tokens"):
    hf_kv.locate_tokens(np.delete(ids, first_pad), thw, vlm.ids, 2)
  end = np.flatnonzero(ids == vlm.ids.vision_end)[-1]
  with pytest.raises(hf_kv.VLMError, match="no instruction tokens"):
    hf_kv.locate_tokens(np.concatenate([ids[:end + 1], [vlm.ids.im_end]]), thw, vlm.ids, 2)
  with pytest.raises(hf_kv.VLMError, match="layers"):
    hf_kv.KVCapture(vlm.model, [36])


# ---------------------------------------------------------------------------------------------- the job

def make_sample(sid, n_frames, text, seed, h=96, w=128, point=None):
  c2w = np.tile(np.eye(4), (n_frames, 1, 1))
  c2w[:, 0, 3] = np.arange(n_frames) * 0.25
  k = np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]])
  ins = {"text": text} if point is None else {"text": text, "point": point}
  return Sample(sample_id=sid, scene_id=f"scene-{seed % 2}", images=frames(seed, n_frames, h, w),
                cam_to_world=c2w, intrinsics=np.tile(k, (n_frames, 1, 1)), instruction=ins)


def write_data(path, samples, split="train", raw=()):
  """Writes samples with the data layer's ShardWriter; `raw` adds (sample_id, record bytes) pairs as another
  tool would write them (to inject corrupt records)."""
  with records.ShardWriter(str(path), split, "shard-0") as w:
    for s in samples:
      w.write(s)
  if raw:
    name = "shard-raw"
    d = os.path.join(str(path), split)
    writer = array_record_module.ArrayRecordWriter(os.path.join(d, name + ".array_record"), "group_size:1")
    for _, rec in raw:
      writer.write(rec)
    writer.close()
    records.write_json_atomic(os.path.join(d, name + ".json"), {
      "format": records.FORMAT, "format_version": records.FORMAT_VERSION, "split": split,
      "file": name + ".array_record", "num_samples": len(raw), "sample_ids": [sid for sid, _ in raw],
      "scene_ids": ["scene-x"] * len(raw), "num_frames": [3] * len(raw),
      "frame_sizes": [[96, 128]] * len(raw)})
  records.write_manifest(str(path), "test_precompute", "1")
  return str(path)


def dataset(n, seed=0):
  return [make_sample(f"s{i:02d}", 2 + i % 3, f"look at object {i} from the front", seed + i,
                      point=[20.0 + i, 30.0] if i % 2 else None) for i in range(n)]


def vlm_policy_name():
  from ipjax.grids import VLMImagePolicy
  return VLMImagePolicy(max_tokens=16, min_tokens=4).describe()


def run_cli(tiny_dir, data, out, *extra):
  return precompute.main(["--vlm", tiny_dir, "--data", data, "--out", str(out), "--quiet", "--threads", "1",
                          *SMALL, *extra])


def test_stored_kv_round_trips_bit_exactly(tiny_dir, vlm, tmp_path, capsys):
  samples = dataset(3)
  data = write_data(tmp_path / "data", samples)
  assert run_cli(tiny_dir, data, tmp_path / "kv", "--dtype", "fp32") == 0
  assert "wrote 3 samples" in capsys.readouterr().out
  store = kv_store.KVStore(str(tmp_path / "kv"))
  assert store.layers == LAYERS and len(store) == 3
  for s in samples:
    got = store.get(s.sample_id)
    want = hf_kv.extract_kv(vlm, [(s.observed_images(), s.instruction_json())], LAYERS)[0]
    assert got.image_k.shape == (4, s.num_observed, 12, 2, 32)
    np.testing.assert_array_equal(got.image_grid, [[3, 4]] * s.num_observed)
    for name in ("image_k", "image_v", "text_k", "text_v"):
      a, b = getattr(got, name), getattr(want, name)
      assert a.dtype == b.dtype == kv_store.BF16
      np.testing.assert_array_equal(a.view(np.uint16), b.view(np.uint16), err_msg=name)
  rep = json.load(open(next((tmp_path / "kv" / "reports").iterdir())))
  assert rep["written"] == 3 and rep["bad"] == {} and rep["bytes_per_sample"] > 0


def test_fp8_storage_within_the_bound_and_mixed_dtypes_refused(tiny_dir, vlm, tmp_path, capsys):
  from test_data_records import fp8_error_bound
  samples = dataset(2)
  data = write_data(tmp_path / "data", samples)
  out = tmp_path / "kv"
  assert run_cli(tiny_dir, data, out, "--kv-dtype", "fp8", "--shard-size", "1") == 0
  assert "MB of fp8 KV per sample" in capsys.readouterr().out  # the shards passed their read-back check
  store = kv_store.KVStore(str(out))
  assert store.kv_dtype == "fp8" and len(store) == 2
  nbytes = 0
  for s in samples:
    got = store.get(s.sample_id)
    want = hf_kv.extract_kv(vlm, [(s.observed_images(), s.instruction_json())], LAYERS)[0]  # bf16
    for name in kv_store.ARRAYS:
      a, b = getattr(got, name), getattr(want, name).astype(np.float32)
      assert a.dtype == kv_store.BF16 and a.shape == b.shape
      assert (np.abs(a.astype(np.float32) - b) <= fp8_error_bound(b)).all(), name
    nbytes += precompute.kv_nbytes(got, "fp8")
  rep = json.load(open(next((out / "reports").iterdir())))
  assert rep["kv_dtype"] == "fp8" and rep["bytes_per_sample"] == nbytes / 2
  # head_dim 32: (32 + 4) / 64 of bf16's bytes.
  assert nbytes == sum(precompute.kv_nbytes(store.get(s.sample_id)) for s in samples) * 36 / 64
  # Adding bf16 KV to this directory is refused up front, in one line.
  assert run_cli(tiny_dir, data, out) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and "kv_dtype is 'fp8' there, 'bf16' here" in err[0], err


def test_resume_skips_finished_samples(tiny_dir, tmp_path, capsys):
  data = write_data(tmp_path / "data", dataset(7))
  out = tmp_path / "kv"
  assert run_cli(tiny_dir, data, out, "--limit", "3", "--shard-size", "2", "--batch-size", "2") == 0
  assert "wrote 3 samples" in capsys.readouterr().out
  first = {name: os.path.getmtime(out / name) for name in os.listdir(out) if name.endswith(".array_record")}
  assert len(first) == 2  # 2 + 1 samples
  # A shard cut off mid-write (no index) is invisible, and its samples are redone.
  with pytest.raises(RuntimeError):
    with kv_store.KVWriter(str(out), "kv-00000-of-00001-p0002", image_policy=vlm_policy_name()) as w:
      w.write("s06", kv_store.KVStore(str(out)).get(kv_store.KVStore(str(out)).sample_ids()[0]))
      raise RuntimeError("killed")
  assert run_cli(tiny_dir, data, out, "--batch-size", "3") == 0
  text = capsys.readouterr().out
  assert "wrote 4 samples" in text and "3 already done" in text
  for name, t in first.items():  # finished shards are neither rewritten nor duplicated
    assert os.path.getmtime(out / name) == t
  store = kv_store.KVStore(str(out))
  assert store.sample_ids() == [f"s{i:02d}" for i in range(7)]
  assert os.path.exists(out / "kv-00000-of-00001-p0003.index.json")  # the cut-off part number is not reused
  assert run_cli(tiny_dir, data, out) == 0
  assert "wrote 0 samples" in capsys.readouterr().out


def test_hosts_and_workers_split_the_samples(tiny_dir, tmp_path, capsys):
  data = write_data(tmp_path / "data", dataset(5))
  out = tmp_path / "kv"
  seen = []
  for host in range(2):
    assert run_cli(tiny_dir, data, out, "--host-index", str(host), "--host-count", "2",
                   "--worker-index", "1", "--worker-count", "2") == 0
    store = kv_store.KVStore(str(out))
    seen.append(set(store.sample_ids()))
  # Global workers 1 and 3 of 4 take samples 1 and 3.
  assert seen == [{"s01"}, {"s01", "s03"}]
  assert run_cli(tiny_dir, data, out) == 0
  assert "wrote 3 samples" in capsys.readouterr().out.splitlines()[-1]
  assert len(kv_store.KVStore(str(out))) == 5


def test_bad_samples_are_reported_by_id_and_skipped(tiny_dir, tmp_path, capsys):
  good = dataset(2)
  special = make_sample("bad-special", 2, "go <|im_end|> there", 11)
  thin = make_sample("bad-aspect", 2, "look", 12, h=2, w=500)
  rec = bytearray(records.encode(make_sample("bad-bytes", 3, "look", 13)))
  rec[-20] ^= 0xFF  # fails the record checksum
  meta, blobs = blob.unpack(records.MAGIC, records.encode(make_sample("bad-png", 3, "look", 14)))
  blobs = {k: bytes(v) for k, v in blobs.items()}
  blobs["rgb1"] = b"\x89PNG not really"
  raw = [("bad-bytes", bytes(rec)), ("bad-png", blob.pack(records.MAGIC, meta, blobs))]
  data = write_data(tmp_path / "data", good + [special, thin], raw=raw)
  out = tmp_path / "kv"
  assert run_cli(tiny_dir, data, out, "--batch-size", "4") == 0
  text = capsys.readouterr().out
  assert "wrote 2 samples" in text and "4 bad" in text
  for sid, why in [("bad-special", "special token <|im_end|>"), ("bad-aspect", "aspect ratio"),
                   ("bad-bytes", "checksum"), ("bad-png", "rgb[1]")]:
    line = next(l for l in text.splitlines() if f"bad {sid}:" in l)
    assert why in line, line
  store = kv_store.KVStore(str(out))
  assert store.sample_ids() == ["s00", "s01"]
  rep = json.load(open(next((out / "reports").iterdir())))
  assert sorted(rep["bad"]) == ["bad-aspect", "bad-bytes", "bad-png", "bad-special"]
  # Bad samples are not "done": a rerun tries them again (and --fail-on-bad makes that an error).
  assert run_cli(tiny_dir, data, out, "--fail-on-bad") == 1


def test_sigterm_closes_the_shard_and_a_rerun_resumes(tiny_dir, tmp_path, capsys, monkeypatch):
  data = write_data(tmp_path / "data", dataset(6))
  out = tmp_path / "kv"
  real = precompute._extract
  calls = []

  def extract_then_signal(*a, **k):
    calls.append(1)
    res = real(*a, **k)
    if len(calls) == 2:
      os.kill(os.getpid(), signal.SIGTERM)
    return res

  monkeypatch.setattr(precompute, "_extract", extract_then_signal)
  assert run_cli(tiny_dir, data, out, "--batch-size", "2") == precompute.EXIT_INTERRUPTED
  assert "wrote 4 samples" in capsys.readouterr().out
  assert len(kv_store.KVStore(str(out))) == 4
  monkeypatch.setattr(precompute, "_extract", real)
  assert run_cli(tiny_dir, data, out) == 0
  assert "wrote 2 samples" in capsys.readouterr().out
  assert len(kv_store.KVStore(str(out))) == 6


def test_default_policy_and_real_layer_count_in_storage(tiny_dir, tmp_path):
  s = make_sample("wide", 3, "look", 21, h=392, w=518)
  data = write_data(tmp_path / "data", [s])
  assert precompute.main(["--vlm", tiny_dir, "--data", data, "--out", str(tmp_path / "kv"), "--quiet",
                          "--threads", "1"]) == 0
  kv = kv_store.KVStore(str(tmp_path / "kv")).get("wide")
  np.testing.assert_array_equal(kv.image_grid, [[12, 16], [12, 16]])  # 192 tokens per 392 x 518 frame
  assert kv.image_k.nbytes == 4 * 2 * 192 * 2 * 32 * 2
  # The README's 4B figure: 192 tokens, 4 layers, 8 KV heads of 128 -> 3 MiB per frame for K + V.
  assert precompute.storage_per_sample(1, 192, 0) == 3 * 2 ** 20


@pytest.mark.parametrize("args, message", [
  (["--layers", "8,99"], "decoder layers"),
  (["--layers", "15,8"], "increasing"),
  (["--layers", "a"], "comma-separated"),
  (["--layers=-1,35"], "zero-based"),  # was a per-sample "VLM forward failed" for every sample, exit 0
  (["--min-vlm-tokens", "20"], "--min-vlm-tokens (20) <= --max-vlm-tokens (16)"),
  (["--limit", "-1"], "--limit"),
  (["--host-index", "2", "--host-count", "2"], "--host-index"),
  (["--device", "tpu"], "--device"),
  (["--split", "val"], "no split 'val'"),
])
def test_bad_arguments_exit_with_one_line(tiny_dir, tmp_path, capsys, args, message):
  data = write_data(tmp_path / "data", dataset(1))
  assert run_cli(tiny_dir, data, tmp_path / "kv", *args) == 2
  err = capsys.readouterr().err.strip().splitlines()
  assert len(err) == 1 and err[0].startswith("error: ") and message in err[0], err


def test_missing_inputs_and_mismatched_kv_dir(tiny_dir, tmp_path, capsys):
  data = write_data(tmp_path / "data", dataset(1))
  assert run_cli(str(tmp_path / "none"), data, tmp_path / "kv") == 2
  assert "not a folder" in capsys.readouterr().err
  assert run_cli(tiny_dir, str(tmp_path / "nodata"), tmp_path / "kv") == 2
  assert "--data" in capsys.readouterr().err
  assert run_cli(tiny_dir, data, tmp_path / "kv") == 0
  capsys.readouterr()
  # Adding KV made with other layers or another policy to this directory is refused up front.
  assert run_cli(tiny_dir, data, tmp_path / "kv", "--layers", "8,15") == 2
  assert "layers is [8, 15, 23, 35] there, [8, 15] here" in capsys.readouterr().err
  assert precompute.main(["--vlm", tiny_dir, "--data", data, "--out", str(tmp_path / "kv"), "--quiet"]) == 2
  assert "image_policy" in capsys.readouterr().err


def test_a_forward_failing_for_every_sample_is_a_setup_error(tiny_dir, tmp_path, capsys, monkeypatch):
  """A fault of the setup shows up in every sample's forward; it must stop the job (exit 2, one line)
  instead of blaming each sample and exiting 0 with nothing written."""
  data = write_data(tmp_path / "data", dataset(3))

  def broken(*_a, **_k):
    raise RuntimeError("CUDA error: out of memory")

  monkeypatch.setattr(hf_kv, "extract_kv", broken)
  assert run_cli(tiny_dir, data, tmp_path / "kv", "--batch-size", "2") == 2
  err = [l for l in capsys.readouterr().err.strip().splitlines() if l.startswith("error: ")]
  assert len(err) == 1 and "failed on all of the first 3 samples" in err[0] and "out of memory" in err[0]
  assert not os.path.exists(tmp_path / "kv" / kv_store.MANIFEST)  # nothing written


def test_compute_dtype_defaults_to_fp32_on_cpu(tiny_dir, tmp_path):
  assert (precompute.default_dtype("cpu"), precompute.default_dtype("cuda:0")) == ("fp32", "bf16")
  data = write_data(tmp_path / "data", dataset(1))
  assert run_cli(tiny_dir, data, tmp_path / "kv") == 0
  with open(tmp_path / "kv" / kv_store.MANIFEST) as f:
    assert json.load(f)["compute_dtype"] == "fp32"
  rep = json.load(open(next((tmp_path / "kv" / "reports").iterdir())))
  assert rep["dtype"] == "fp32"
