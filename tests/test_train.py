"""The training loop on the smoke config: resume, preemption, NaN guard, frozen parameters (sharded steps:
tests/test_train_mechanics.py)."""

import json
import os

import jax
import numpy as np
import pytest

from configs.common import FREEZE_DINO
from configs.pretrain import get_config
from ipjax import train as T
from ipjax import builtin_data

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def apply_updates(c, updates: dict):
  """Sets dotted config fields, e.g. {"data.batch_size": 4}; returns the config."""
  for key, value in updates.items():
    node = c
    *parents, leaf = key.split(".")
    for p in parents:
      node = node[p]
    node[leaf] = value
  return c


def smoke_config(**updates):
  c = get_config("smoke")
  c.synthetic.dir = os.path.join(ROOT, "data", "synthetic_smoke")
  c.vlm.path = os.path.join(ROOT, "data", "tiny_vlm")
  c.data.sources = [dict(path=c.synthetic.dir, weight=1.0, kv=c.synthetic.dir + "_kv")]
  c.eval_data.batches = 0  # no evaluation compile in these tests (tests/test_train_cli.py covers it)
  c.log.mfu = False
  return apply_updates(c, updates)


def losses_by_step(workdir):
  """Last logged train loss per step (steps redone after a crash overwrite earlier entries)."""
  out = {}
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    for line in f:
      row = json.loads(line)
      if row["split"] == "train":
        out[row["step"]] = (row["total"], row["grad_norm"])
  return out


@pytest.mark.slow
def test_preempt_crash_corruption_and_resume_give_bit_identical_losses(smoke_pretrain_run, tmp_path, capsys):
  """One uninterrupted run (shared with tests/test_posttrain.py: tests/conftest.py) against one that is
  preempted (SIGTERM), killed (no save), and then finds its newest checkpoint damaged: the per-step losses
  are the same floats."""
  straight = smoke_pretrain_run
  resumed = str(tmp_path / "resumed")
  # SIGTERM during step 2: a checkpoint at step 2, clean exit.
  T.train(smoke_config(**{"debug.sigterm_at_step": 1}), resumed)
  ckpt = os.path.join(resumed, "checkpoints")
  assert os.path.isdir(os.path.join(ckpt, "2"))
  # Resumed from step 2, then killed during step 5 (no save): the periodic checkpoint of step 3 remains.
  with pytest.raises(RuntimeError, match="debug crash"):
    T.train(smoke_config(**{"debug.crash_at_step": 4}), resumed)
  assert sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) == [2, 3]
  # The newest checkpoint loses its array data (a disk that lost files): reported, step 2 used.
  for root, _, files in os.walk(os.path.join(ckpt, "3", "state")):
    for name in files:
      if "ocdbt" in root or name.startswith("ocdbt"):
        os.remove(os.path.join(root, name))
  capsys.readouterr()
  T.train(smoke_config(), resumed)
  out = capsys.readouterr().out
  assert "checkpoint at step 3 is unusable" in out and "resumed from step 2" in out
  want, got = losses_by_step(straight), losses_by_step(resumed)
  assert sorted(got) == sorted(want) == list(range(1, 7))
  assert got == want  # bit-identical: same floats


@pytest.mark.slow
def test_nan_guard_skips_and_stops(tmp_path):
  workdir = str(tmp_path / "nan")
  with pytest.raises(T.TrainingError, match="2 non-finite steps in a row"):
    T.train(smoke_config(**{"debug.nan_at_steps": (1, 3, 4), "nan.max_consecutive": 2}), workdir)
  rows = [json.loads(l) for l in open(os.path.join(workdir, "metrics.jsonl")) if '"train"' in l]
  assert [r["finite"] for r in rows][:3] == [1.0, 0.0, 1.0]
  assert rows[2]["skipped_steps"] == 1


@pytest.mark.slow
def test_frozen_parameters_do_not_move_and_have_no_optimizer_state(tmp_path):
  from ipjax.data.pipeline import make_loader
  config = smoke_config(**{"optim.trainable": FREEZE_DINO})
  builtin_data.ensure_builtin_data(config)
  run = T.build(config, str(tmp_path))
  dino = [k for k in run.frozen]
  assert dino and all(k.startswith("aggregator.patch_embed.") for k in dino)
  assert not any(k.startswith("aggregator.patch_embed.") for k in run.state["params"])
  opt_paths = {jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(run.state["opt"])}
  assert not any("patch_embed" in p for p in opt_paths)
  before = {k: np.asarray(v) for k, v in run.frozen.items()}
  start = {k: np.asarray(v) for k, v in run.state["params"].items()}
  state = run.state
  with make_loader(dict(config.data), "train", seed=0) as loader:
    for _ in range(2):
      state, metrics = run.train_step(state, run.frozen, T.device_batch(run, next(loader)))
  assert float(metrics["finite"]) == 1.0
  for k, v in run.frozen.items():
    np.testing.assert_array_equal(np.asarray(v), before[k])
  moved = [k for k, v in state["params"].items() if not np.array_equal(np.asarray(v), start[k])]
  assert "fusion.q_proj.kernel" in moved and "aggregator.frame_blocks.attn.qkv.kernel" in moved


def test_builtin_data_is_found_from_another_directory_by_its_paths(tmp_path, monkeypatch):
  """The built-in parts live where the config's paths say, relative to the working directory (README
  "Train"): run from elsewhere with the paths pointing at the existing data, nothing is regenerated."""
  config = smoke_config()
  builtin_data.ensure_builtin_data(config)  # made (or found) from the repository root
  moved = smoke_config()
  moved.synthetic.dir = os.path.join(ROOT, moved.synthetic.dir)
  moved.vlm.path = os.path.join(ROOT, moved.vlm.path)
  moved.data.sources = [{**s, "path": os.path.join(ROOT, s["path"]), "kv": os.path.join(ROOT, s["kv"])}
                        for s in moved.data.sources]
  monkeypatch.chdir(tmp_path)

  def fail(*_, **__):
    raise AssertionError("regenerated data that exists")

  from ipjax import precompute
  from ipjax.data import synthetic
  monkeypatch.setattr(synthetic, "generate", fail)
  monkeypatch.setattr("ipjax.vlm.tiny.write_tiny", fail)
  real_precompute = precompute.precompute_kv
  calls = []
  monkeypatch.setattr(precompute, "precompute_kv",
                      lambda vlm, data, out, **kw: calls.append(out) or real_precompute(vlm, data, out, **kw))
  monkeypatch.setattr(builtin_data, "_KV_UP_TO_DATE", {})  # as in a new process
  builtin_data.ensure_builtin_data(moved)
  assert calls == [moved.data.sources[0]["kv"]]  # it resumes the KV job, which finds everything done
  assert not os.listdir(tmp_path)  # nothing written where it runs


def test_epoch_schedule_counts_the_train_split():
  config = smoke_config()
  builtin_data.ensure_builtin_data(config)
  from ipjax.data import records
  n = len(records.open_split(config.synthetic.dir, "train"))
  assert T._split_count(config.synthetic.dir, "train") == n > 0


def test_builtin_kv_is_checked_once_per_process_until_a_file_changes(monkeypatch):
  """The second run in a process does not start the precompute job (which loads the VLM to find nothing to
  do) while nothing it reads or wrote changed; once a KV file changes it checks again."""
  from ipjax import precompute
  config = smoke_config()
  builtin_data.ensure_builtin_data(config)
  calls, real = [], precompute.precompute_kv
  monkeypatch.setattr(precompute, "precompute_kv", lambda *a, **k: calls.append(a) or real(*a, **k))
  builtin_data.ensure_builtin_data(smoke_config())
  assert calls == []
  manifest = os.path.join(config.data.sources[0]["kv"], "kv_manifest.json")
  stat = os.stat(manifest)
  os.utime(manifest, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1000))
  builtin_data.ensure_builtin_data(smoke_config())
  assert len(calls) == 1
