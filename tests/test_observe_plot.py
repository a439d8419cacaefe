"""losses.png (ipjax.observe.plot_metrics): the loss panels and the validation pose errors of the model
beside those of not moving (the start pose)."""

import json

import cv2

from ipjax import observe


def write_metrics(path, with_eval: bool):
  rows = [{"step": s, "split": "train", "total": 3.0 - s / 100, "camera": 1.0} for s in range(0, 101, 10)]
  if with_eval:  # a resumed run redoes step 100: its last line wins
    rows += [{"step": s, "split": "eval", "total": 2.0, "target_r_err_deg": r, "start_r_err_deg": 55.0,
              "target_t_err": t, "start_t_err": 0.7} for s, r, t in ((50, 60.0, 0.9), (100, 58.0, 0.8),
                                                                     (100, 54.0, 0.6))]
  with open(path / "metrics.jsonl", "w") as f:
    f.writelines(json.dumps(r) + "\n" for r in rows)


def test_losses_png_shows_the_target_errors_against_not_moving(tmp_path):
  write_metrics(tmp_path, with_eval=True)
  last = {(r["split"], r["step"]): r for r in map(json.loads, open(tmp_path / "metrics.jsonl"))}
  rot, trans = observe.error_series(last)
  assert rot == ("target_r_err_deg", "start_r_err_deg", "rotation error (deg)", [50, 100], [60.0, 54.0],
                 [55.0, 55.0])
  assert trans[0:2] == ("target_t_err", "start_t_err") and trans[4:] == ([0.9, 0.6], [0.7, 0.7])
  with_errors = cv2.imread(observe.plot_metrics(str(tmp_path)))
  write_metrics(tmp_path, with_eval=False)
  assert observe.error_series({("train", 0): {"step": 0, "split": "train", "total": 1.0}}) == []
  without = cv2.imread(observe.plot_metrics(str(tmp_path), str(tmp_path / "plain.png")))
  # Two loss panels (total, camera) either way; the eval run adds the two error panels.
  assert with_errors.shape[1] > 1.8 * without.shape[1]
