"""Does the recipe learn its task? The ladder of learning checks, as one command.

    python -m benchmarks.bench_learning                          # every rung, the :tiny recipe (about 1.5 h here)
    python -m benchmarks.bench_learning --rungs oracle_image,standins --steps 300

Each rung trains `configs/pretrain.py:tiny` with one change to what the model reads or starts from, then
scores it with `ipjax.evaluate` on the held-out test split beside the start pose and the model given
another case's instruction (`--other-instruction`):

| rung | the VLM's KV | geometry starts from |
|---|---|---|
| random | the tiny random Qwen3-VL's | random |
| oracle_image | image tokens marked where the target is (`ipjax.oracle_kv`), words random | random |
| oracle_image_geometry | the same image oracle | the geometry stand-in |
| oracle_text | the instruction tokens carry the target pose (pathway test; `target_aim` off) | random |
| standin_vlm | the semantics stand-in (Qwen3-VL pre-trained on grounding) | random |
| standins | the semantics stand-in | the geometry stand-in (VGGT pre-trained) |

The :tiny recipe's own switches stay as they are in every rung but oracle_text, which turns `target_aim` (and
so `target_stand`, `target_aim_always`) off: they replace the camera head's target pose, and that rung
tests whether the camera head itself gets the instruction KV's pose (`--switches` adds overrides to all).
Per rung the table gives the last logged train losses (heatmap, visibility, coord, camera), e_r and F1 of
the model and of the start pose, and the paired differences (model - start, model - another
instruction) with their 95% bootstrap intervals: a rung learns its task when model - start is below 0
on e_r and above 0 on F1, and uses the words when model - other is above 0 on F1, each interval
excluding 0. Writes benchmarks/results/learning.json (and each rung's run and evaluation under
--workdir), with the noise guard (benchmarks/common.py: the train and eval times are a result only when
it passes).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from benchmarks.common import guard_line, machine, matmul_gflops, noise_guard, table, write_json

RUNGS = {
    "random": ["--config.standin.vlm=False", "--config.standin.geometry=False"],
    "oracle_image": ["--config.standin.vlm=False", "--config.standin.geometry=False", "--config.oracle_kv=image"],
    "oracle_image_geometry": ["--config.standin.vlm=False", "--config.standin.geometry=True",
                              "--config.oracle_kv=image"],
    "oracle_text": ["--config.standin.vlm=False", "--config.standin.geometry=False", "--config.oracle_kv=text",
                    "--config.model.iperceive.target_aim=False", "--config.model.iperceive.target_stand=camera_head",
                    "--config.model.iperceive.target_aim_always=False"],
    "standin_vlm": ["--config.standin.vlm=True", "--config.standin.geometry=False"],
    "standins": ["--config.standin.vlm=True", "--config.standin.geometry=True"],
}
LOSSES = ("heatmap", "visibility", "coord", "camera")


def last_train_losses(workdir: str, window: int = 5) -> dict:
  """Mean of the last `window` logged train lines' loss terms (metrics.jsonl)."""
  rows = []
  with open(os.path.join(workdir, "metrics.jsonl")) as f:
    for line in f:
      r = json.loads(line)
      if all(k in r for k in LOSSES):
        rows.append(r)
  rows = rows[-window:]
  return {k: sum(r[k] for r in rows) / len(rows) for k in LOSSES} if rows else {}


def _ci(d: dict) -> str:
  return f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]"


def run_rung(name: str, overrides: list[str], steps: int, workdir: str) -> dict:
  run_dir = os.path.join(workdir, name)
  t0 = time.perf_counter()
  cmd = [sys.executable, "-m", "ipjax.train", "--config", "configs/pretrain.py:tiny", "--workdir", run_dir,
         f"--config.schedule.steps={steps}", "--config.log.progress=False", *overrides]
  subprocess.run(cmd, check=True)
  train_s = time.perf_counter() - t0
  with open(os.path.join(run_dir, "config.json")) as f:
    resolved = json.load(f)
  source = resolved["data"]["sources"][0]
  eval_dir = os.path.join(run_dir, "eval")
  # With the instruction first the stored frames' KV holds each case's own words: the other-instruction
  # control then needs the VLM to re-encode (ipjax.evaluate says so); the oracles' KV is swapped as stored.
  words_in_frames = resolved["vlm"].get("prompt_order") == "instruction_first" and not resolved.get("oracle_kv")
  kv_args = ["--vlm", resolved["vlm"]["path"]] if words_in_frames else ["--kv", source["kv"]]
  t0 = time.perf_counter()
  subprocess.run([sys.executable, "-m", "ipjax.evaluate", "--checkpoint", os.path.join(run_dir, "model"),
                  *kv_args, "--data", source["path"], "--split", "test", "--baseline", "start",
                  "--other-instruction", "--out", eval_dir, "--quiet", "--plots", "0"], check=True,
                 stdout=subprocess.DEVNULL)
  eval_s = time.perf_counter() - t0
  with open(os.path.join(eval_dir, "table.json")) as f:
    summaries = json.load(f)
  with open(os.path.join(eval_dir, "model", "paired.json")) as f:
    paired = json.load(f)
  other = [k for k in paired if k != "start"][0]
  return {"rung": name, "overrides": overrides, "train_s": train_s, "eval_s": eval_s,
          "losses": last_train_losses(run_dir), "n": summaries["model"]["n"],
          "e_r": {m: summaries[m]["e_r"]["mean"] for m in summaries},
          "f1": {m: summaries[m]["f1"]["mean"] for m in summaries},
          "paired_vs_start": paired["start"], "paired_vs_other_instruction": paired[other]}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--rungs", default=",".join(RUNGS), help=f"comma-separated, from {', '.join(RUNGS)}")
  p.add_argument("--steps", type=int, default=600)
  p.add_argument("--switches", default="", help="extra --config overrides for every rung, space-separated")
  p.add_argument("--workdir", default="runs/learning")
  p.add_argument("--out", default="learning.json", help="file name under benchmarks/results/")
  a = p.parse_args(argv)
  names = [n for n in a.rungs.split(",") if n]
  unknown = [n for n in names if n not in RUNGS]
  if unknown:
    print(f"bench_learning: error: unknown rung(s) {', '.join(unknown)}; choose from {', '.join(RUNGS)}",
          file=sys.stderr)
    return 2
  extra = a.switches.split()
  guard = noise_guard({"jax": matmul_gflops("jax")})
  results = []
  for name in names:
    print(f"== rung {name}", flush=True)
    results.append(run_rung(name, RUNGS[name] + extra, a.steps, a.workdir))
  rows = []
  for r in results:
    row = {"rung": r["rung"], **{k: f"{v:.3f}" for k, v in r["losses"].items()},
           "e_r model/start": f"{r['e_r']['model']:.2f} / {r['e_r']['start']:.2f}",
           "F1 model/start": f"{r['f1']['model']:.3f} / {r['f1']['start']:.3f}",
           "dF1 vs start": _ci(r["paired_vs_start"]["f1"]), "de_r vs start": _ci(r["paired_vs_start"]["e_r"]),
           "dF1 vs other instr.": _ci(r["paired_vs_other_instruction"]["f1"]),
           "train+eval (s)": f"{r['train_s'] + r['eval_s']:.0f}"}
    rows.append(row)
  print(table(rows, list(rows[0])))
  print(guard_line(guard))
  path = write_json(a.out, {"machine": machine(), "steps": a.steps, "switches": extra, "rungs": results,
                            "noise_guard": guard})
  print(f"wrote {path}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
