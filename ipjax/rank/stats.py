"""What a set of listwise rankings says (paper section 6 and appendix E): mean rank, pairwise winning
rates, rank distributions, agreement.

A ranking is {method key: rank} over every compared method, 1 the best, no ties. Several rankings of
one case (the judge's shuffled runs, or several raters) are first averaged per method, as the paper
does; the dataset-level figures are then means over cases with 95% percentile bootstrap intervals
(`ipjax.metrics.bootstrap_ci`, 10,000 resamples):

- mean rank of each method (lower is better);
- winning rate of A over B: the share of cases where A's averaged rank is better than B's (a tie counts
  one half), so win[A][B] + win[B][A] = 1;
- rank counts: how often each method got rank 1, 2, ... over the individual rankings;
- agreement between two judges (two raters, or a rater and the VLM judge): Kendall's tau-b between
  their rankings of the same case, averaged over the cases both ranked.

`write_summary` writes `summary.json`, `summary.md` and `ranks.png` (the rank distributions and the
winning-rate heat map) into a folder; `write_table` lays the evaluator's metrics and both mean ranks out
as the paper's Table 3 (OUT/table.md).
"""

from __future__ import annotations

import collections
import json
import os

import numpy as np

from ipjax import metrics


def per_case(rankings: list[dict]) -> "collections.OrderedDict[str, dict[str, float]]":
  """{sample id: {method: mean rank}} over each case's rankings ({"sample_id", "ranks"} dicts)."""
  grouped: collections.OrderedDict[str, list[dict]] = collections.OrderedDict()
  for r in rankings:
    grouped.setdefault(r["sample_id"], []).append(r["ranks"])
  return collections.OrderedDict(
      (sid, {m: float(np.mean([rk[m] for rk in rks])) for m in rks[0]}) for sid, rks in grouped.items())


def summarize(rankings: list[dict], methods: list, missing: int = 0) -> dict:
  """Mean ranks, winning rates and rank counts of `rankings` over `methods` (cases.Method list)."""
  keys = [m.key for m in methods]
  cases = per_case(rankings)
  out = {"methods": [{"key": m.key, "label": m.label} for m in methods], "n_cases": len(cases),
         "n_rankings": len(rankings), "n_missing": missing, "mean_rank": {}, "win_rate": {},
         "rank_counts": {}}
  for k in keys:
    out["mean_rank"][k] = metrics.bootstrap_ci([c[k] for c in cases.values()])
    counts = np.zeros(len(keys), int)
    for r in rankings:
      counts[int(r["ranks"][k]) - 1] += 1
    out["rank_counts"][k] = counts.tolist()
  for a in keys:
    out["win_rate"][a] = {}
    for b in keys:
      if a != b:
        wins = [1.0 if c[a] < c[b] else 0.5 if c[a] == c[b] else 0.0 for c in cases.values()]
        out["win_rate"][a][b] = metrics.bootstrap_ci(wins)
  return out


def kendall_tau(x: dict[str, float], y: dict[str, float]) -> float:
  """Kendall's tau-b between two rankings of the same methods (1 same order, -1 reversed)."""
  from scipy.stats import kendalltau
  keys = sorted(x)
  tau = kendalltau([x[k] for k in keys], [y[k] for k in keys]).statistic
  return float(tau)


def agreement(a: list[dict], b: list[dict]) -> dict:
  """Mean Kendall's tau (with its bootstrap interval) between two judges over the cases both ranked."""
  ca, cb = per_case(a), per_case(b)
  taus = [kendall_tau(ca[s], cb[s]) for s in ca if s in cb]
  return metrics.bootstrap_ci(taus)


def format_summary(summary: dict, title: str) -> str:
  """Markdown: the mean-rank table and the winning-rate matrix."""
  labels = {m["key"]: m["label"] for m in summary["methods"]}
  keys = [m["key"] for m in summary["methods"]]
  lines = [f"# {title}", "", f"{summary['n_cases']} cases, {summary['n_rankings']} rankings"
           + (f", {summary['n_missing']} missing" if summary.get("n_missing") else "") + ".", "",
           "| Method | Mean rank ↓ | " + " | ".join(f"#{i + 1}" for i in range(len(keys))) + " |",
           "|" + "---|" * (len(keys) + 2)]
  for k in sorted(keys, key=lambda k: summary["mean_rank"][k]["mean"]):
    c = summary["mean_rank"][k]
    lines.append(f"| {labels[k]} | {c['mean']:.2f} ± {c['half_width']:.2f} | "
                 + " | ".join(str(n) for n in summary["rank_counts"][k]) + " |")
  lines += ["", "Winning rate of the row's method over the column's (share of cases with a better mean rank, "
            "ties one half; 95% bootstrap interval):", "",
            "| | " + " | ".join(labels[k] for k in keys) + " |", "|" + "---|" * (len(keys) + 1)]
  for a in keys:
    cells = ["—" if a == b else "{mean:.2f} [{lo:.2f}, {hi:.2f}]".format(**summary["win_rate"][a][b])
             for b in keys]
    lines.append(f"| {labels[a]} | " + " | ".join(cells) + " |")
  agree = summary.get("agreement")
  if agree:
    lines += ["", "Agreement (Kendall's tau-b per case, mean [95% bootstrap interval], cases both ranked):",
              "",
              "| between | tau | cases |", "|---|---|---|"]
    for name, c in agree.items():
      lines.append(f"| {name} | {c['mean']:+.2f} [{c['lo']:+.2f}, {c['hi']:+.2f}] | {c['n']} |")
  return "\n".join(lines) + "\n"


def plot_summary(summary: dict, path: str, title: str) -> None:
  """Rank distribution per method (stacked bars) and the winning-rate heat map, side by side."""
  from ipjax import plots
  plt = plots.pyplot()
  keys = [m["key"] for m in summary["methods"]]
  labels = [m["label"] for m in summary["methods"]]
  n = len(keys)
  fig, (ax_r, ax_w) = plt.subplots(1, 2, figsize=(5 + 1.1 * n, 1.6 + 0.7 * n), layout="constrained")
  counts = np.array([summary["rank_counts"][k] for k in keys], float)
  shares = counts / np.maximum(counts.sum(1, keepdims=True), 1)
  left = np.zeros(n)
  cmap = plt.get_cmap("RdYlGn_r")
  for r in range(n):
    ax_r.barh(range(n), shares[:, r], left=left, color=cmap(r / max(n - 1, 1)), label=f"rank {r + 1}")
    left += shares[:, r]
  ax_r.set_yticks(range(n))
  ticks = [f"{lab}\n(mean {summary['mean_rank'][k]['mean']:.2f})" for k, lab in zip(keys, labels)]
  ax_r.set_yticklabels(ticks, fontsize=7)
  ax_r.invert_yaxis()
  ax_r.set_xlim(0, 1)
  ax_r.set_xlabel("share of rankings")
  ax_r.legend(fontsize=6, ncol=n, loc="lower center", bbox_to_anchor=(0.5, 1.0), frameon=False)
  win = np.full((n, n), np.nan)
  for i, a in enumerate(keys):
    for j, b in enumerate(keys):
      if a != b:
        win[i, j] = summary["win_rate"][a][b]["mean"]
  im = ax_w.imshow(win, vmin=0, vmax=1, cmap="RdBu")
  for i in range(n):
    for j in range(n):
      if i != j:
        ax_w.text(j, i, f"{win[i, j]:.2f}", ha="center", va="center", fontsize=7,
                  color="white" if abs(win[i, j] - 0.5) > 0.3 else "black")
  ax_w.set_xticks(range(n))
  ax_w.set_xticklabels(labels, rotation=30, ha="right", fontsize=7)
  ax_w.set_yticks(range(n))
  ax_w.set_yticklabels(labels, fontsize=7)
  ax_w.set_title("winning rate, row over column", fontsize=8)
  fig.colorbar(im, ax=ax_w, shrink=0.8)
  fig.suptitle(title, fontsize=9)
  plots.save(fig, path)


def write_summary(folder: str, summary: dict, title: str) -> str:
  """summary.json, summary.md and ranks.png into folder; returns the Markdown."""
  os.makedirs(folder, exist_ok=True)
  with open(os.path.join(folder, "summary.json"), "w") as f:
    json.dump(summary, f, indent=2)
  text = format_summary(summary, title)
  with open(os.path.join(folder, "summary.md"), "w") as f:
    f.write(text)
  if summary["n_cases"]:
    plot_summary(summary, os.path.join(folder, "ranks.png"), title)
  return text


def write_table(out_dir: str, methods: list) -> str:
  """OUT/table.md: each method's evaluator metrics (its summary.json) beside its Rank-G and Rank-H mean
  ranks (OUT/judge and OUT/human summaries, where they exist); returns the Markdown."""
  from ipjax import evaluate
  ranks = {}
  for name, folder in (("Rank-G ↓", "judge"), ("Rank-H ↓", "human")):
    path = os.path.join(out_dir, folder, "summary.json")
    if os.path.isfile(path):
      with open(path) as f:
        ranks[name] = json.load(f)
  cols = [(key, title, mult, digits) for key, title, mult, digits in evaluate.TABLE_METRICS]
  lines = ["| Method | " + " | ".join(t for _, t, _, _ in cols) + "".join(f" | {n}" for n in ranks) + " |",
           "|" + "---|" * (len(cols) + len(ranks) + 1)]
  for m in methods:
    with open(os.path.join(m.eval_dir, m.name, "summary.json")) as f:
      summary = json.load(f)
    cells = [evaluate.format_ci(summary.get(key, evaluate.NO_VALUE), digits) for key, _, _, digits in cols]
    cells += [evaluate.format_ci(r["mean_rank"].get(m.key, evaluate.NO_VALUE), 2) for r in ranks.values()]
    lines.append(f"| {m.label} | " + " | ".join(cells) + " |")
  notes = ["Metrics from `ipjax.evaluate` (mean ± the larger half-width of the 95% bootstrap interval); "
           "ranks: mean over cases of the per-case mean rank (1 the best)"
           + "".join(f"; {n[:6]}: {r['n_cases']} cases, {r['n_rankings']} rankings" for n, r in ranks.items())
           + "."]
  text = "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"
  with open(os.path.join(out_dir, "table.md"), "w") as f:
    f.write(text)
  return text

