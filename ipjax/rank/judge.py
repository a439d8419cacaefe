"""Rank-G: a VLM judge ranks the methods' views of every case (paper section 6, appendix E).

Per case and run, the judge gets the instruction, the start view and every method's rendered view as
candidates A, B, ... in a shuffled order (`cases.shuffled`, seeded by `--seed`, the run and the sample
id, recorded), and must answer with a complete ranking as JSON. The paper aggregates three shuffled
runs per case (`--runs 3`); ranks are averaged per case, then over cases (`ipjax.rank.stats`).

The endpoint is any OpenAI-compatible chat-completions server (vLLM, Ollama, SGLang, a hosted API),
reached through the shared client `ipjax.chat`: `--endpoint http://127.0.0.1:8000/v1` posts to
`.../v1/chat/completions`; images go inline as PNG data URLs. The answer is parsed strictly: one JSON
object `{"ranking": [...]}` (a Markdown code fence around it is allowed) whose list is a permutation
of exactly the candidate labels. A malformed answer, an HTTP error, a refused connection or a timeout
is retried (`--retries` more times, with a doubling pause); an HTTP 4xx other than 408/429 is not (the
request itself is wrong). A case's run that still fails is
recorded as missing with the reason, never guessed. Valid answers are cached under
OUT/judge/cache/<sha256 of the request body>.json, so a rerun (or a run interrupted and restarted)
sends only what is not answered yet; the body holds the images, so re-rendered views are asked again.

Writes OUT/judge/answers.jsonl (one line per case and run: the order, the raw answer, the ranking by
label and by method, the ranks, or the reason it is missing) and the summary (`stats.write_summary`).
"""

from __future__ import annotations

import dataclasses
import json
import os

from ipjax import chat
from ipjax.chat import Unanswered  # the judge's parse errors are the shared client's
from ipjax.rank import cases as C
from ipjax.rank import stats

JUDGE_DIR = "judge"

SYSTEM_PROMPT = ("You are an expert evaluator of active perception for robots. You compare camera views "
                 "and judge how well each fulfils a task instruction.")

JUDGE_PROMPT = """A robot's camera starts at the START view below. It was given this instruction:

"{instruction}"

Each candidate ({labels}) is the view a different method moved the camera to. Rank ALL {n} candidates from \
best to worst by how well the view fulfils the instruction: the object or region the instruction is about \
is clearly visible, framed and seen from the side or angle the instruction asks for, from a physically \
plausible viewpoint that gives a useful observation of it. A view that misses the target, is blocked, or \
shows nothing useful (an all-black view observes nothing) ranks low. Judge the views, not their order. \
No ties.

Answer with JSON only, exactly in this form, best first, each label once:
{{"ranking": [{example}]}}"""


@dataclasses.dataclass(frozen=True)
class JudgeConfig:
  endpoint: str
  model: str
  api_key: str | None = None
  runs: int = 3
  seed: int = 0
  retries: int = 2
  timeout_s: float = 120.0
  backoff_s: float = 2.0
  temperature: float = 0.0
  max_tokens: int = 256
  workers: int = 4


def request_body(case: C.RankCase, order: dict[str, str], views_dir: str, cfg: JudgeConfig) -> dict:
  """The chat-completions request of one case in one order ({label: method key})."""
  labels = list(order)
  text = JUDGE_PROMPT.format(instruction=case.instruction, labels=", ".join(labels), n=len(labels),
                             example=", ".join(f'"{lab}"' for lab in labels))
  start = chat.file_data_url(os.path.join(views_dir, case.start))
  content = [{"type": "text", "text": text}, {"type": "text", "text": "START view:"},
             {"type": "image_url", "image_url": {"url": start}}]
  for lab, key in order.items():
    content += [{"type": "text", "text": f"Candidate {lab}:"},
                {"type": "image_url",
                 "image_url": {"url": chat.file_data_url(os.path.join(views_dir, case.candidates[key]))}}]
  return {"model": cfg.model, "temperature": cfg.temperature, "max_tokens": cfg.max_tokens,
          "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}]}


def parse_ranking(content: str, labels: list[str]) -> list[str]:
  """The ranking (labels, best first) in a judge's answer; raises Unanswered on anything else."""
  ranking = chat.json_object(content).get("ranking")
  if not isinstance(ranking, list) or not all(isinstance(x, str) for x in ranking):
    raise Unanswered(f"answer has no list of labels under 'ranking': {content[:80]!r}")
  if sorted(ranking) != sorted(labels):
    raise Unanswered(f"ranking {ranking} is not a permutation of {labels}")
  return ranking


def client(cfg: JudgeConfig, cache_dir: str) -> chat.ChatClient:
  return chat.ChatClient(cfg.endpoint, cfg.model, cfg.api_key, cfg.timeout_s, cfg.retries, cfg.backoff_s,
                         cache_dir)


def ask(case: C.RankCase, run: int, keys: list[str], views_dir: str, judge: chat.ChatClient,
        cfg: JudgeConfig) -> dict:
  """One case in one shuffled run: from the cache, or asked (with retries); the answers.jsonl row."""
  order = C.shuffled(keys, cfg.seed, "judge", run, case.sample_id)
  labels = list(order)
  answer = judge.ask(request_body(case, order, views_dir, cfg), lambda text: parse_ranking(text, labels))
  row = {"sample_id": case.sample_id, "case": case.index, "run": run, "seed": cfg.seed, "order": order,
         "request": answer.key}
  if not answer.ok:
    return {**row, "missing": True, "reasons": answer.reasons, "attempts": answer.attempts, "cached": False}
  return {**row, **C.unshuffle(answer.value, order), "content": answer.content, "attempts": answer.attempts,
          "cached": answer.cached}


def run(out_dir: str, methods: list[C.Method], cases: list[C.RankCase], cfg: JudgeConfig,
        progress: bool = True) -> dict:
  """Every case x run asked (or read from the cache); answers.jsonl and the summary written; the summary."""
  folder = os.path.join(out_dir, JUDGE_DIR)
  cache_dir = os.path.join(folder, "cache")
  os.makedirs(cache_dir, exist_ok=True)
  views_dir = os.path.join(out_dir, C.VIEWS_DIR)
  keys = [m.key for m in methods]
  judge = client(cfg, cache_dir)
  jobs = [(c, r) for c in cases for r in range(cfg.runs)]
  rows = chat.map_ordered(lambda job: ask(*job, keys, views_dir, judge, cfg), jobs, cfg.workers, "judge",
                          "ranking", progress)
  with open(os.path.join(folder, "answers.jsonl"), "w") as f:
    for row in rows:
      f.write(json.dumps(row) + "\n")
  good = [r for r in rows if not r.get("missing")]
  summary = stats.summarize(good, methods, missing=len(rows) - len(good))
  summary.update({"endpoint": cfg.endpoint, "model": cfg.model, "runs": cfg.runs, "seed": cfg.seed,
                  "prompt": JUDGE_PROMPT,
                  "asked": sum(not r["cached"] and not r.get("missing") for r in rows),
                  "cached": sum(r["cached"] for r in rows)})
  stats.write_summary(folder, summary, f"Rank-G: {cfg.model} judging {len(cases)} cases x {cfg.runs} runs")
  stats.write_table(out_dir, methods)
  return summary


def read_answers(out_dir: str) -> list[dict]:
  """The judge's valid rankings in OUT (for agreement with raters); [] when it has not run."""
  path = os.path.join(out_dir, JUDGE_DIR, "answers.jsonl")
  if not os.path.isfile(path):
    return []
  with open(path) as f:
    rows = [json.loads(line) for line in f if line.strip()]
  return [r for r in rows if not r.get("missing")]
