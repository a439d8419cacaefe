"""The paper's ranking evaluations over `ipjax.evaluate` outputs (section 6, appendix E).

    python -m ipjax.rank judge --eval eval/tiny --endpoint http://127.0.0.1:8000/v1 --model Qwen3-VL
    python -m ipjax.rank human --eval eval/tiny --port 8080
    python -m ipjax.rank summary --out eval/tiny/rank

`judge` (Rank-G) asks a VLM behind an OpenAI-compatible endpoint to rank every case's candidate views
(`ipjax.rank.judge`); `human` (Rank-H) serves a local page where people rank them
(`ipjax.rank.human`); `summary` recomputes Rank-H (with agreement between raters and with the judge)
from the rankings so far. Both rank the same cases: the methods of the --eval directories, the cases
they all have, each method's predicted view rendered once into OUT/views (`ipjax.rank.cases`).
OUT is --out, by default EVAL/rank of the first --eval directory.
"""

from __future__ import annotations

import argparse
import os
import sys

from ipjax.rank import cases as C

PROG = "ipjax.rank"


def build_parser() -> argparse.ArgumentParser:
  p = argparse.ArgumentParser(prog=f"python -m {PROG}", description=__doc__.split("\n\n")[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  sub = p.add_subparsers(dest="command", required=True)

  def common(q: argparse.ArgumentParser) -> None:
    q.add_argument("--eval", nargs="+", required=True, metavar="DIR",
                   help="ipjax.evaluate output directories; their methods are the candidates")
    q.add_argument("--out", default=None, help="output directory (default: the first --eval DIR's rank/)")
    q.add_argument("--methods", nargs="+", default=None, metavar="KEY",
                   help="only these methods (folder names in DIR; DIRNAME.method with several --eval)")
    q.add_argument("--limit", type=int, default=None, help="only the first N cases")
    q.add_argument("--seed", type=int, default=0, help="seed of the anonymised orders (recorded)")
    q.add_argument("--quiet", action="store_true", help="no progress bars")

  j = sub.add_parser("judge", help="Rank-G: a VLM judge over an OpenAI-compatible chat endpoint")
  common(j)
  j.add_argument("--endpoint", required=True, help="base URL, e.g. http://127.0.0.1:8000/v1")
  j.add_argument("--model", required=True, help="the model name the endpoint serves")
  j.add_argument("--api-key", default=os.environ.get("OPENAI_API_KEY"),
                 help="bearer token (default: $OPENAI_API_KEY; none for a local server)")
  j.add_argument("--runs", type=int, default=3, help="shuffled runs per case, ranks averaged (paper: 3)")
  j.add_argument("--retries", type=int, default=2, help="further attempts after a failed or malformed answer")
  j.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for one answer")
  j.add_argument("--backoff", type=float, default=2.0, help="seconds before the first retry (doubling)")
  j.add_argument("--temperature", type=float, default=0.0)
  j.add_argument("--workers", type=int, default=4, help="requests in flight at once")

  h = sub.add_parser("human", help="Rank-H: a local web page for listwise ranking by people")
  common(h)
  h.add_argument("--host", default="127.0.0.1")
  h.add_argument("--port", type=int, default=8080)

  s = sub.add_parser("summary", help="Rank-H summary and agreement from the rankings so far")
  s.add_argument("--out", required=True, help="the rank output directory (the one judge/human wrote)")
  return p


def main(argv=None) -> int:
  a = build_parser().parse_args(argv)
  try:
    if a.command == "summary":
      from ipjax.rank import human
      result = human.summary(a.out)
      if result is None:
        raise C.RankError(f"{a.out}: no rankings yet (human/*.jsonl)")
      with open(os.path.join(a.out, human.HUMAN_DIR, "summary.md")) as f:
        print(f.read())
      return 0
    if a.limit is not None and a.limit < 1:
      raise C.RankError("--limit must be positive")
    out = a.out or os.path.join(a.eval[0], "rank")
    methods, cases = C.prepare(a.eval, out, a.methods, a.limit, progress=not a.quiet)
    if a.command == "judge":
      from ipjax.rank import judge
      if a.runs < 1 or a.retries < 0 or a.timeout <= 0:
        raise C.RankError("--runs must be positive, --retries not negative, --timeout positive")
      cfg = judge.JudgeConfig(endpoint=a.endpoint, model=a.model, api_key=a.api_key, runs=a.runs, seed=a.seed,
                              retries=a.retries, timeout_s=a.timeout, backoff_s=a.backoff,
                              temperature=a.temperature, workers=a.workers)
      summary = judge.run(out, methods, cases, cfg, progress=not a.quiet)
      with open(os.path.join(out, judge.JUDGE_DIR, "summary.md")) as f:
        print(f.read())
      print(f"{summary['asked']} asked, {summary['cached']} from the cache, {summary['n_missing']} missing "
            f"-> {os.path.join(out, judge.JUDGE_DIR)}/")
      return 0
    from ipjax.rank import human
    human.serve(human.Session(out, methods, cases, seed=a.seed), a.host, a.port)
    return 0
  except C.RankError as e:
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2
  except OSError as e:  # e.g. the port is taken
    print(f"{PROG}: error: {e}", file=sys.stderr)
    return 2


if __name__ == "__main__":
  sys.exit(main())
