"""benchmarks/gpu_iperceive.py --smoke: the GPU run's code path (every section in its own process, the time
budget, the frames search, the JSON) on the CPU with tiny configs, so the script is known to run before a GPU
is lent."""

import json
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def number(x) -> bool:
  return isinstance(x, (int, float)) and not isinstance(x, bool) and x == x and x >= 0


@pytest.mark.slow
def test_smoke_run_writes_every_section(tmp_path):
  out = tmp_path / "gpu_smoke.json"
  env = {**os.environ, "JAX_PLATFORMS": "cpu"}
  proc = subprocess.run([sys.executable, "-m", "benchmarks.gpu_iperceive", "--smoke", "--json", str(out)],
                        cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
  assert proc.returncode == 0, proc.stderr[-3000:]
  res = json.loads(out.read_text())
  assert res["smoke"] and not res["skipped"]
  for name in ("inference", "torch_step", "train_step", "frames_per_device"):
    assert "error" not in res[name], (name, res[name].get("error"))

  rows = res["inference"]["rows"]
  assert [r["frames"] for r in rows] == list(res["sizes"]["frames"])
  for r in rows:
    for part in ("vlm", "geometry"):  # the VLM's KV and the geometric model apart, each with its memory plan
      assert number(r[part]["median_s"]) and r[part]["total_gib"] > 0
    assert number(r["total"]["median_s"])  # included: the two chained
  # Both models' weights are in the run; the VLM's in bf16 (2 bytes per parameter).
  assert res["inference"]["vlm_weights_gib"] > 0 and res["inference"]["geometry_weights_gib"] > 0

  train, torch_step = res["train_step"], res["torch_step"]
  assert train["aggregator_trained"] and train["remat"] == "full"
  assert number(train["median_s"]) and train["model_flops"] > 0 and 0 < train["mfu"]
  assert train["memory_plan"]["total_gib"] > 0
  assert number(torch_step["median_s"]) and torch_step["frames"] == train["frames"]
  assert res["jax_over_torch"] == pytest.approx(train["median_s"] / torch_step["median_s"])

  fpd = res["frames_per_device"]
  assert train["frames"] <= fpd["max_frames"] <= fpd["cap"]
  # Probed, or stopped by the time budget with a note (a loaded CPU compiles the step slowly).
  assert fpd["probes"] or any("time budget" in n for n in fpd["notes"])
  assert all(number(p["plan_gib"]) for p in fpd["probes"] if "error" not in p)
  # The plan grows with the frames: a larger count never fits where a smaller one does not.
  fits = {p["frames"]: p["fits"] for p in fpd["probes"] if "fits" in p}
  assert all(fits[n] or not fits.get(m, False) for n in fits for m in fits if m > n)

  guard = res["noise_guard"]
  assert number(guard["matmul_gflops"]["jax"]) and number(guard["matmul_gflops"]["torch"])
  assert set(res["goals"]) >= {"latency_met", "memory_met", "mfu_met", "frames_per_device_met"}


def test_budget_spent_skips_sections_with_a_note(tmp_path):
  """A budget too short for any section: each is skipped with a note, and the JSON is still written."""
  out = tmp_path / "gpu_skip.json"
  proc = subprocess.run([sys.executable, "-m", "benchmarks.gpu_iperceive", "--smoke", "--budget-s", "1",
                         "--json", str(out)], cwd=ROOT, env={**os.environ, "JAX_PLATFORMS": "cpu"},
                        capture_output=True, text=True, timeout=60)
  assert proc.returncode == 0, proc.stderr[-3000:]
  res = json.loads(out.read_text())
  assert [s.split(":")[0] for s in res["skipped"]] == ["inference", "torch", "train"]
  assert res["noise_guard"] is None and res["jax_over_torch"] is None
