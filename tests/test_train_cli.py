"""`python -m ipjax.train` as a user runs it: the smoke variant end to end, and bad input."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_train(*args, timeout=1200):
  return subprocess.run([sys.executable, "-m", "ipjax.train", *args], cwd=ROOT, capture_output=True, text=True,
                        timeout=timeout)


@pytest.mark.slow
def test_smoke_run_writes_everything_a_user_looks_at(tmp_path):
  workdir = tmp_path / "smoke"
  proc = run_train("--config", "configs/pretrain.py:smoke", "--workdir", str(workdir))
  assert proc.returncode == 0, proc.stderr[-3000:]
  assert "step 6: eval" in proc.stdout and "target_r_err_deg" in proc.stdout
  assert (workdir / "config.json").exists() and (workdir / "losses.png").exists()
  info = json.loads((workdir / "run_info.json").read_text())
  assert {"jax", "flax", "optax", "orbax-checkpoint", "grain", "transformers"} <= set(info["versions"])
  assert any(name.startswith("events.out.tfevents") for name in os.listdir(workdir / "tb"))
  rows = [json.loads(l) for l in (workdir / "metrics.jsonl").read_text().splitlines()]
  train_rows = [r for r in rows if r["split"] == "train"]
  assert len(train_rows) == 6 and all(r["mfu"] > 0 and r["tokens_per_s"] > 0 for r in train_rows)
  assert sorted(int(d) for d in os.listdir(workdir / "checkpoints") if d.isdigit()) == [3, 6]
  assert (workdir / "model" / "model_config.json").exists()


def test_bad_config_is_one_clear_line(tmp_path):
  proc = run_train("--config", "configs/pretrain.py:nope", "--workdir", str(tmp_path), timeout=300)
  assert proc.returncode != 0
  assert proc.stderr.strip().splitlines()[-1].startswith("ipjax.train: error:") and "nope" in proc.stderr
  proc = run_train("--config", "configs/pretrain.py:smoke", timeout=300)
  assert proc.returncode == 2 and "--workdir is required" in proc.stderr
