"""Rank-G: a VLM judge ranks the methods' views of every case (paper section 6, appendix E).

Per case and run, the judge gets the instruction, the start view and every method's rendered view as
candidates A, B, ... in a shuffled order (`cases.shuffled`, seeded by `--seed`, the run and the sample
id, recorded), and must answer with a complete ranking as JSON. The paper aggregates three shuffled
runs per case (`--runs 3`); ranks are averaged per case, then over cases (`ipjax.rank.stats`).

The endpoint is any OpenAI-compatible chat-completions server (vLLM, Ollama, SGLang, a hosted API):
`--endpoint http://127.0.0.1:8000/v1` posts to `.../v1/chat/completions`; images go inline as PNG data
URLs. The answer is parsed strictly: one JSON object `{"ranking": [...]}` (a Markdown code fence around
it is allowed) whose list is a permutation of exactly the candidate labels. A malformed answer, an HTTP
error, a refused connection or a timeout is retried (`--retries` more times, with a doubling pause);
an HTTP 4xx other than 408/429 is not (the request itself is wrong). A case's run that still fails is
recorded as missing with the reason, never guessed. Valid answers are cached under
OUT/judge/cache/<sha256 of the request body>.json, so a rerun (or a run interrupted and restarted)
sends only what is not answered yet; the body holds the images, so re-rendered views are asked again.

Writes OUT/judge/answers.jsonl (one line per case and run: the order, the raw answer, the ranking by
label and by method, the ranks, or the reason it is missing) and the summary (`stats.write_summary`).
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import http.client
import json
import os
import re
import socket
import time
import urllib.error
import urllib.request
from concurrent.futures import ThreadPoolExecutor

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


class Unanswered(Exception):
  """One attempt got no usable ranking; `retry` says whether another attempt may succeed."""

  def __init__(self, reason: str, retry: bool = True):
    super().__init__(reason)
    self.reason, self.retry = reason, retry


def chat_url(endpoint: str) -> str:
  url = endpoint.rstrip("/")
  return url if url.endswith("/chat/completions") else url + "/chat/completions"


def data_url(path: str) -> str:
  with open(path, "rb") as f:
    return "data:image/png;base64," + base64.b64encode(f.read()).decode()


def request_body(case: C.RankCase, order: dict[str, str], views_dir: str, cfg: JudgeConfig) -> dict:
  """The chat-completions request of one case in one order ({label: method key})."""
  labels = list(order)
  text = JUDGE_PROMPT.format(instruction=case.instruction, labels=", ".join(labels), n=len(labels),
                             example=", ".join(f'"{lab}"' for lab in labels))
  content = [{"type": "text", "text": text}, {"type": "text", "text": "START view:"},
             {"type": "image_url", "image_url": {"url": data_url(os.path.join(views_dir, case.start))}}]
  for lab, key in order.items():
    content += [{"type": "text", "text": f"Candidate {lab}:"},
                {"type": "image_url",
                 "image_url": {"url": data_url(os.path.join(views_dir, case.candidates[key]))}}]
  return {"model": cfg.model, "temperature": cfg.temperature, "max_tokens": cfg.max_tokens,
          "messages": [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}]}


def request_key(body: dict) -> str:
  return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.S)


def parse_ranking(content: str, labels: list[str]) -> list[str]:
  """The ranking (labels, best first) in a judge's answer; raises Unanswered on anything else."""
  text = content.strip()
  m = FENCE.match(text)
  if m:
    text = m.group(1)
  try:
    doc = json.loads(text)
  except json.JSONDecodeError:
    raise Unanswered(f"answer is not JSON: {content[:80]!r}") from None
  ranking = doc.get("ranking") if isinstance(doc, dict) else None
  if not isinstance(ranking, list) or not all(isinstance(x, str) for x in ranking):
    raise Unanswered(f"answer has no list of labels under 'ranking': {content[:80]!r}")
  if sorted(ranking) != sorted(labels):
    raise Unanswered(f"ranking {ranking} is not a permutation of {labels}")
  return ranking


def post(url: str, body: dict, cfg: JudgeConfig) -> str:
  """One chat-completions call; the answer's text."""
  headers = {"Content-Type": "application/json"}
  if cfg.api_key:
    headers["Authorization"] = f"Bearer {cfg.api_key}"
  req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
  try:
    with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
      doc = json.loads(resp.read())
  except urllib.error.HTTPError as e:
    raise Unanswered(f"HTTP {e.code} from {url}", retry=e.code >= 500 or e.code in (408, 429)) from None
  except (socket.timeout, TimeoutError):
    raise Unanswered(f"no answer from {url} within {cfg.timeout_s:g} s") from None
  except urllib.error.URLError as e:
    raise Unanswered(f"cannot reach {url}: {e.reason}") from None
  except (OSError, http.client.HTTPException) as e:  # a dropped connection, a garbled reply
    raise Unanswered(f"{url}: {type(e).__name__}: {e}") from None
  except json.JSONDecodeError:
    raise Unanswered(f"{url} answered with something that is not JSON") from None
  try:
    content = doc["choices"][0]["message"]["content"]
  except (KeyError, IndexError, TypeError):
    raise Unanswered(f"{url} answered without choices[0].message.content") from None
  if not isinstance(content, str):
    raise Unanswered("the answer's content is not text")
  return content


def ask(case: C.RankCase, run: int, keys: list[str], views_dir: str, cache_dir: str,
        cfg: JudgeConfig) -> dict:
  """One case in one shuffled run: from the cache, or asked (with retries); the answers.jsonl row."""
  order = C.shuffled(keys, cfg.seed, "judge", run, case.sample_id)
  labels = list(order)
  body = request_body(case, order, views_dir, cfg)
  key = request_key(body)
  row = {"sample_id": case.sample_id, "case": case.index, "run": run, "seed": cfg.seed, "order": order,
         "request": key}
  cached = os.path.join(cache_dir, key + ".json")
  if os.path.isfile(cached):
    try:
      with open(cached) as f:
        content = json.load(f)["content"]
      return {**row, **C.unshuffle(parse_ranking(content, labels), order), "content": content, "attempts": 0,
              "cached": True}
    except (OSError, KeyError, json.JSONDecodeError, Unanswered):
      pass  # a damaged cache entry: ask again
  reasons = []
  for attempt in range(1, cfg.retries + 2):
    try:
      content = post(chat_url(cfg.endpoint), body, cfg)
      ranking = parse_ranking(content, labels)
    except Unanswered as e:
      reasons.append(e.reason)
      if not e.retry or attempt == cfg.retries + 1:
        break
      time.sleep(cfg.backoff_s * 2 ** (attempt - 1))
      continue
    tmp = cached + f".{os.getpid()}.tmp"
    with open(tmp, "w") as f:
      json.dump({"content": content, "model": cfg.model}, f)
    os.replace(tmp, cached)
    return {**row, **C.unshuffle(ranking, order), "content": content, "attempts": attempt, "cached": False}
  return {**row, "missing": True, "reasons": reasons, "attempts": len(reasons), "cached": False}


def run(out_dir: str, methods: list[C.Method], cases: list[C.RankCase], cfg: JudgeConfig,
        progress: bool = True) -> dict:
  """Every case x run asked (or read from the cache); answers.jsonl and the summary written; the summary."""
  from tqdm import tqdm
  folder = os.path.join(out_dir, JUDGE_DIR)
  cache_dir = os.path.join(folder, "cache")
  os.makedirs(cache_dir, exist_ok=True)
  views_dir = os.path.join(out_dir, C.VIEWS_DIR)
  keys = [m.key for m in methods]
  jobs = [(c, r) for c in cases for r in range(cfg.runs)]
  with ThreadPoolExecutor(max(1, cfg.workers)) as pool:
    futures = [pool.submit(ask, c, r, keys, views_dir, cache_dir, cfg) for c, r in jobs]
    rows = [f.result() for f in tqdm(futures, desc="judge", unit="ranking", disable=not progress,
                                     dynamic_ncols=True)]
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
