"""Rank-H: people rank the methods' views on a local web page (paper appendix D, "Human Evaluation").

One case per screen: the instruction, the start view, the context views and the recorded target view
(a reference only, not a candidate, as in the paper's interface) on top; below, every method's view as an
anonymised candidate in a per-rater shuffled order (`cases.shuffled`, seeded by the seed, the rater and
the sample id). The rater orders them best to worst, by keyboard (the number keys pick candidates in
rank order, Backspace takes the last back, Enter submits, U undoes the previous case) or by mouse
(click a candidate, or drag it onto a rank slot or another slot). Only a complete ranking is accepted,
by the page and again by the server.

Each ranking (and each undo) is appended to OUT/human/<rater>.jsonl and flushed to disk before the page
moves on, so a closed tab or a killed server loses nothing; a rater who comes back (the same name)
continues at the first case they have not ranked. Undo appends an undo record and reopens that case:
nothing is ever rewritten. `summary` (also run when the server stops) reads the logs, keeps each
rater's latest ranking of each case and writes the same summary as the judge's plus agreement between
raters and with the judge (Kendall's tau, `ipjax.rank.stats`).

Served by Flask on 127.0.0.1 (`--host` to change); the page is one file of HTML, CSS and JavaScript
(`ipjax/rank/static/rank.html`) with nothing fetched from the internet.
"""

from __future__ import annotations

import collections
import glob
import json
import os
import re
import threading
import time

from ipjax.rank import cases as C
from ipjax.rank import judge, stats

HUMAN_DIR = "human"
RATER_NAME = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
STATIC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")


def log_path(out_dir: str, rater: str) -> str:
  return os.path.join(out_dir, HUMAN_DIR, f"{rater}.jsonl")


def replay(path: str) -> "collections.OrderedDict[str, dict]":
  """A rater's effective rankings {sample id: rank record}, in the order made, undos applied.

  A line cut short by a crash mid-write (the last one) is ignored; the rankings before it stand.
  """
  ranked: collections.OrderedDict[str, dict] = collections.OrderedDict()
  if not os.path.isfile(path):
    return ranked
  with open(path) as f:
    for line in f:
      try:
        ev = json.loads(line)
      except json.JSONDecodeError:
        continue
      if ev.get("event") == "rank":
        ranked.pop(ev["sample_id"], None)
        ranked[ev["sample_id"]] = ev
      elif ev.get("event") == "undo":
        ranked.pop(ev["sample_id"], None)
  return ranked


class Session:
  """The ranking state of every rater, read from and appended to their logs (one lock for all writes)."""

  def __init__(self, out_dir: str, methods: list[C.Method], cases: list[C.RankCase], seed: int = 0):
    self.out_dir, self.methods, self.cases, self.seed = out_dir, methods, cases, seed
    self.keys = [m.key for m in methods]
    self.by_id = {c.sample_id: c for c in cases}
    self.lock = threading.Lock()
    os.makedirs(os.path.join(out_dir, HUMAN_DIR), exist_ok=True)

  def order(self, rater: str, sample_id: str) -> dict[str, str]:
    return C.shuffled(self.keys, self.seed, "human", rater, sample_id)

  def state(self, rater: str) -> dict:
    """What the page shows next: progress and the first case the rater has not ranked."""
    ranked = replay(log_path(self.out_dir, rater))
    todo = [c for c in self.cases if c.sample_id not in ranked]
    out = {"rater": rater, "total": len(self.cases), "ranked": len(self.cases) - len(todo),
           "finished": not todo, "can_undo": bool(ranked), "case": None}
    if todo:
      c = todo[0]
      view = lambda p: "views/" + p.replace(os.sep, "/")  # noqa: E731
      out["case"] = {"index": c.index, "sample_id": c.sample_id, "instruction": c.instruction,
                     "start": view(c.start), "context": [view(p) for p in c.context],
                     "target": view(c.target),
                     "candidates": [{"label": lab, "url": view(c.candidates[key])}
                                    for lab, key in self.order(rater, c.sample_id).items()]}
    return out

  def rank(self, rater: str, sample_id: str, ranking: list) -> dict:
    """Records a complete ranking (labels, best first) of one case; the next state."""
    case = self.by_id.get(sample_id)
    if case is None:
      raise ValueError(f"no case {sample_id!r}")
    order = self.order(rater, sample_id)
    if not isinstance(ranking, list) or sorted(map(str, ranking)) != sorted(order):
      raise ValueError(f"a ranking must order every candidate {sorted(order)} exactly once, got {ranking}")
    ev = {"event": "rank", "rater": rater, "sample_id": sample_id, "case": case.index, "seed": self.seed,
          "order": order, **C.unshuffle([str(x) for x in ranking], order), "time": time.time()}
    self.append(rater, ev)
    return self.state(rater)

  def undo(self, rater: str) -> dict:
    """Takes back the rater's latest ranking (an undo record appended); that case is shown again."""
    with self.lock:
      ranked = replay(log_path(self.out_dir, rater))
      if ranked:
        last = next(reversed(ranked))
        self._write(rater, {"event": "undo", "rater": rater, "sample_id": last, "time": time.time()})
    return self.state(rater)

  def append(self, rater: str, ev: dict) -> None:
    with self.lock:
      self._write(rater, ev)

  def _write(self, rater: str, ev: dict) -> None:
    with open(log_path(self.out_dir, rater), "a") as f:
      f.write(json.dumps(ev) + "\n")
      f.flush()
      os.fsync(f.fileno())


def create_app(session: Session):
  """The Flask app: the page, the views, and a small JSON API (state, rank, undo)."""
  import flask
  app = flask.Flask(__name__, static_folder=None)
  views_dir = os.path.abspath(os.path.join(session.out_dir, C.VIEWS_DIR))

  def rater_of(value) -> str:
    if not isinstance(value, str) or not RATER_NAME.match(value):
      flask.abort(flask.make_response(flask.jsonify(
          error="a rater name is 1-40 letters, digits, '-' or '_'"), 400))
    return value

  @app.get("/")
  def page():
    return flask.send_from_directory(STATIC, "rank.html", max_age=0)

  @app.get("/views/<path:path>")
  def view(path):
    return flask.send_from_directory(views_dir, path)

  @app.get("/api/state")
  def state():
    return flask.jsonify(session.state(rater_of(flask.request.args.get("rater"))))

  @app.post("/api/rank")
  def rank():
    body = flask.request.get_json(silent=True) or {}
    rater = rater_of(body.get("rater"))
    try:
      return flask.jsonify(session.rank(rater, body.get("sample_id"), body.get("ranking")))
    except ValueError as e:
      return flask.jsonify(error=str(e)), 400

  @app.post("/api/undo")
  def undo():
    body = flask.request.get_json(silent=True) or {}
    return flask.jsonify(session.undo(rater_of(body.get("rater"))))

  return app


def raters(out_dir: str) -> dict[str, list[dict]]:
  """{rater: their effective rankings} from OUT/human/*.jsonl."""
  out = {}
  for path in sorted(glob.glob(os.path.join(out_dir, HUMAN_DIR, "*.jsonl"))):
    rows = list(replay(path).values())
    if rows:
      out[os.path.basename(path)[:-len(".jsonl")]] = rows
  return out


def summary(out_dir: str) -> dict | None:
  """Rank-H over every rater's rankings, with agreement; written to OUT/human/. None when nobody ranked."""
  methods, _ = C.load_cases(out_dir)
  by_rater = raters(out_dir)
  if not by_rater:
    return None
  pooled = [r for rows in by_rater.values() for r in rows]
  out = stats.summarize(pooled, methods)
  out["raters"] = {name: len(rows) for name, rows in by_rater.items()}
  agree = {}
  names = sorted(by_rater)
  for i, a in enumerate(names):
    for b in names[i + 1:]:
      agree[f"{a} vs {b}"] = stats.agreement(by_rater[a], by_rater[b])
  judged = judge.read_answers(out_dir)
  if judged:
    for a in names:
      agree[f"{a} vs the VLM judge"] = stats.agreement(by_rater[a], judged)
  out["agreement"] = agree
  stats.write_summary(os.path.join(out_dir, HUMAN_DIR), out,
                      f"Rank-H: {len(names)} rater(s), {out['n_cases']} cases")
  stats.write_table(out_dir, methods)
  return out


def serve(session: Session, host: str, port: int) -> None:
  """Serves until Ctrl+C (or SIGTERM), then writes the summary."""
  import signal

  from werkzeug.serving import make_server
  server = make_server(host, port, create_app(session), threaded=True)
  signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=server.shutdown).start())
  print(f"ranking {len(session.cases)} cases of {len(session.methods)} methods: "
        f"open http://{host}:{server.port}/ "
        f"(Ctrl+C to stop; rankings go to {os.path.join(session.out_dir, HUMAN_DIR)}/)", flush=True)
  try:
    server.serve_forever()
  except KeyboardInterrupt:
    pass
  finally:
    server.server_close()
  summary(session.out_dir)
