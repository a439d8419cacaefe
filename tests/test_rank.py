"""Rank-G and Rank-H (ipjax.rank): the judge against a loopback stub of an OpenAI-compatible server (good,
malformed, slow and failing answers, the shuffle undone, the cache), the statistics by hand, and the
ranking page driven in a real headless Chromium (keyboard, mouse, drag, reload, undo, the JSONL after)."""

import base64
import json
import os
import threading
import urllib.error
import urllib.request

import numpy as np
import pytest

from ipjax import evaluate
from ipjax.baselines import FaceTarget, StartPose
from ipjax.rank import __main__ as cli
from ipjax.rank import cases as C
from ipjax.rank import human, judge, stats
from tests import eval_helpers as H
from tests.chat_stub import ChatStub


class Oracle:
  name, label = "oracle", "GT oracle"

  def __call__(self, case):
    return case.sample.cam_to_world[-1], {}


class BelowFloor:
  """The start camera dropped 5 m below the floor: a view no robot can take."""
  name, label = "below", "below the floor"

  def __call__(self, case):
    c2w = case.sample.cam_to_world[0].copy()
    c2w[2, 3] = -5.0
    return c2w, {}


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory):
  root = tmp_path_factory.mktemp("rank")
  data = H.write_dataset(str(root / "data"), scenes=3, samples_per_scene=2)
  out = str(root / "eval")
  methods = {"start": StartPose(), "face": FaceTarget(), "oracle": Oracle(), "below": BelowFloor()}
  evaluate.run(methods, data, "test", out, n_plots=0, progress=False)
  methods, cases = C.prepare([out], os.path.join(out, "rank"), progress=False)
  return out, os.path.join(out, "rank"), methods, cases


def test_prepare_renders_every_view_once_and_blacks_out_infeasible_cameras(evaluated):
  eval_dir, out, methods, cases = evaluated
  assert [m.key for m in methods] == ["below", "face", "oracle", "start"]
  assert len(cases) == 4
  import cv2
  views = os.path.join(out, C.VIEWS_DIR)
  for c in cases:
    start = cv2.imread(os.path.join(views, c.start))
    assert np.array_equal(cv2.imread(os.path.join(views, c.candidates["start"])), start)  # the same camera
    assert start.max() > 0 and cv2.imread(os.path.join(views, c.candidates["below"])).max() == 0
    oracle = cv2.imread(os.path.join(views, c.candidates["oracle"])).astype(int)
    target = cv2.imread(os.path.join(views, c.target)).astype(int)
    assert np.abs(oracle - target).mean() < 2.0  # the renderer at the recorded target pose
  # The evaluator scored the infeasible camera F1 0 and kept it out of F1 over feasible cases.
  with open(os.path.join(eval_dir, "below", "summary.json")) as f:
    below = json.load(f)
  assert below["f1"]["mean"] == 0.0 and below["feasible_pct"] == 0.0 and below["f1_feasible"]["n"] == 0
  with open(os.path.join(eval_dir, "table.md")) as f:
    table = f.read()
  assert "F1 feasible" in table and "| n/a (0) |" in next(line for line in table.splitlines() if "below" in line)
  # A second prepare renders nothing new and gives the same cases.
  stamp = os.path.getmtime(os.path.join(views, cases[0].candidates["face"]))
  again = C.prepare([eval_dir], out, progress=False)[1]
  assert again == cases and os.path.getmtime(os.path.join(views, cases[0].candidates["face"])) == stamp
  assert C.load_cases(out)[1] == cases
  # A method evaluated again with other poses gets new views, not the old files.
  path = os.path.join(eval_dir, "face", "cases.jsonl")
  with open(path) as f:
    rows = [json.loads(line) for line in f]
  moved = [{**r, "cam_to_world": rows[0]["gt_cam_to_world"]} for r in rows]
  try:
    with open(path, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in moved)
    changed = C.prepare([eval_dir], out, progress=False)[1]
    assert all(c.candidates["face"] != o.candidates["face"] for c, o in zip(changed, cases))
    assert all(c.candidates["start"] == o.candidates["start"] for c, o in zip(changed, cases))
  finally:
    with open(path, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
    C.prepare([eval_dir], out, progress=False)


# ------------------------------------------------------------------------------------------- the judge

def rank_answer(preferred: set[str], body: dict, behaviour: str) -> str:
  """A judge that ranks the candidate whose image (base64) is in `preferred` first, the others in label
  order. Behaviours: 'prefer' (that ranking), 'prose', 'duplicate' (a label twice)."""
  content = body["messages"][1]["content"]
  labels, best = [], None
  for i, part in enumerate(content):
    if part["type"] == "text" and part["text"].startswith("Candidate "):
      lab = part["text"][len("Candidate "):-1]
      labels.append(lab)
      if content[i + 1]["image_url"]["url"].split(",", 1)[1] in preferred:
        best = lab
  ranking = [best] + [lab for lab in labels if lab != best]
  if behaviour == "prose":
    return "I think " + ", ".join(ranking) + " in that order."
  if behaviour == "duplicate":
    ranking = ranking[:-1] + ranking[:1]
  return "```json\n" + json.dumps({"ranking": ranking}) + "\n```"


def oracle_images(out: str, cases) -> set[str]:
  views = os.path.join(out, C.VIEWS_DIR)
  found = set()
  for c in cases:
    with open(os.path.join(views, c.candidates["oracle"]), "rb") as f:
      found.add(base64.b64encode(f.read()).decode())
  return found


@pytest.fixture
def stub(evaluated):
  preferred = oracle_images(evaluated[1], evaluated[3])
  s = ChatStub(lambda body, behaviour: rank_answer(preferred, body, behaviour), default="prefer")
  yield s
  s.close()


def cfg_for(stub, **kw):
  return judge.JudgeConfig(**{"endpoint": stub.url, "model": "stub-judge", "runs": 3, "retries": 2, "timeout_s": 5.0,
                              "backoff_s": 0.01, "workers": 2, **kw})


def test_judge_undoes_the_shuffle_and_reruns_from_the_cache(evaluated, stub, tmp_path):
  eval_dir, _, _, _ = evaluated
  out = str(tmp_path / "rank")
  rc = cli.main(["judge", "--eval", eval_dir, "--out", out, "--endpoint", stub.url, "--model", "stub-judge",
                 "--backoff", "0.01", "--quiet"])
  assert rc == 0
  assert len(stub.requests) == 4 * 3 and all(p == "/v1/chat/completions" for p, _ in stub.requests)
  path, body = stub.requests[0]
  assert body["model"] == "stub-judge" and "Rank ALL 4 candidates" in body["messages"][1]["content"][0]["text"]
  with open(os.path.join(out, "judge", "summary.json")) as f:
    summary = json.load(f)
  # The stub always prefers the hidden oracle's image, wherever the shuffle put it: it must win outright.
  assert summary["mean_rank"]["oracle"]["mean"] == 1.0
  assert all(summary["win_rate"]["oracle"][k]["mean"] == 1.0 for k in ("below", "face", "start"))
  assert summary["rank_counts"]["oracle"] == [12, 0, 0, 0] and summary["n_missing"] == 0
  with open(os.path.join(out, "judge", "answers.jsonl")) as f:
    rows = [json.loads(line) for line in f]
  assert all(r["methods"][0] == "oracle" for r in rows)
  oracle_labels = {next(lab for lab, k in r["order"].items() if k == "oracle") for r in rows}
  assert len(oracle_labels) > 1  # the orders really were shuffled
  for r in rows:  # the other candidates keep the stub's label order: undone through the recorded order
    assert r["methods"][1:] == [r["order"][lab] for lab in sorted(r["order"]) if r["order"][lab] != "oracle"]
  for f in ("summary.md", "ranks.png"):
    assert os.path.getsize(os.path.join(out, "judge", f)) > 0
  with open(os.path.join(out, "table.md")) as f:  # the paper's Table 3 layout: metrics and the judge's ranks
    table = f.read().splitlines()
  assert table[0].endswith("| Rank-G ↓ |") and "Rank-H" not in table[0]
  assert next(line for line in table if line.startswith("| GT oracle |")).endswith("| 1.00 ± 0.00 |")
  # A rerun costs nothing: every answer comes from the cache.
  assert cli.main(["judge", "--eval", eval_dir, "--out", out, "--endpoint", stub.url, "--model", "stub-judge",
                   "--quiet"]) == 0
  assert len(stub.requests) == 12
  with open(os.path.join(out, "judge", "summary.json")) as f:
    again = json.load(f)
  assert again["cached"] == 12 and again["asked"] == 0 and again["mean_rank"] == summary["mean_rank"]


def test_judge_retries_bad_answers_and_records_what_still_fails_as_missing(evaluated, stub, tmp_path):
  _, out, methods, cases = evaluated
  one = cases[:1]
  # malformed, then good: one ranking after 2 attempts
  stub.script = {1: "prose"}
  [row] = run_judge(tmp_path / "a", out, methods, one, stub, runs=1)
  assert row["attempts"] == 2 and row["methods"][0] == "oracle"
  # a duplicate label, a server error, a slow answer past the timeout: each retried
  for n, behaviour in enumerate(("duplicate", "500", "slow"), 1):
    stub.requests.clear()
    stub.script = {1: behaviour}
    [row] = run_judge(tmp_path / f"b{n}", out, methods, one, stub, runs=1, timeout_s=0.5)
    assert row["attempts"] == 2 and not row.get("missing"), behaviour
  # always malformed: missing after 1 + retries attempts, never guessed, and not cached
  stub.requests.clear()
  stub.script = {i: "prose" for i in range(1, 10)}
  [row] = run_judge(tmp_path / "c", out, methods, one, stub, runs=1)
  assert row["missing"] and row["attempts"] == 3 and "not JSON" in row["reasons"][0] and "ranks" not in row
  assert not os.listdir(tmp_path / "c" / "judge" / "cache")
  with open(tmp_path / "c" / "judge" / "summary.json") as f:
    assert json.load(f)["n_missing"] == 1
  # a 400 means the request is wrong: no retry
  stub.requests.clear()
  stub.script = {1: "400"}
  [row] = run_judge(tmp_path / "d", out, methods, one, stub, runs=1)
  assert row["missing"] and row["attempts"] == 1 and len(stub.requests) == 1
  # nobody listening: missing with the reason
  dead = judge.JudgeConfig(endpoint="http://127.0.0.1:9/v1", model="m", runs=1, retries=1, backoff_s=0.01)
  link_views(tmp_path / "e", out)
  judge.run(str(tmp_path / "e"), methods, one, dead, progress=False)
  [row] = read_rows(tmp_path / "e")
  assert row["missing"] and row["attempts"] == 2 and "cannot reach" in row["reasons"][0]


def link_views(dst, src) -> None:
  os.makedirs(dst, exist_ok=True)
  if not os.path.exists(os.path.join(dst, C.VIEWS_DIR)):
    os.symlink(os.path.join(src, C.VIEWS_DIR), os.path.join(dst, C.VIEWS_DIR))


def read_rows(folder):
  with open(os.path.join(folder, "judge", "answers.jsonl")) as f:
    return [json.loads(line) for line in f]


def run_judge(folder, views_from, methods, cases, stub, **kw):
  link_views(folder, views_from)
  judge.run(str(folder), methods, cases, cfg_for(stub, **{"runs": 1, **kw}), progress=False)
  return read_rows(folder)


@pytest.mark.parametrize("content, ok", [
    ('{"ranking": ["B", "A", "C"]}', True),
    ('```json\n{"ranking": ["C", "B", "A"]}\n```', True),
    ('{"ranking": ["B", "A"]}', False),  # incomplete
    ('{"ranking": ["B", "A", "A"]}', False),  # a tie / duplicate
    ('{"ranking": ["b", "a", "c"]}', False),  # not the labels given
    ('{"ranking": ["B", "A", "C", "D"]}', False),  # an extra label
    ('The best is B, then A, then C.', False),
    ('{"order": ["B", "A", "C"]}', False),
    ('["B", "A", "C"]', False),
])
def test_parse_ranking_is_strict(content, ok):
  if ok:
    assert sorted(judge.parse_ranking(content, ["A", "B", "C"])) == ["A", "B", "C"]
  else:
    with pytest.raises(judge.Unanswered):
      judge.parse_ranking(content, ["A", "B", "C"])


# ------------------------------------------------------------------------------------------- statistics

def test_statistics_by_hand():
  methods = [C.Method(k, k.upper(), "", k) for k in ("a", "b", "c")]
  rankings = [{"sample_id": "s1", "ranks": {"a": 1, "b": 2, "c": 3}},
              {"sample_id": "s1", "ranks": {"a": 2, "b": 1, "c": 3}},  # s1 averaged: a 1.5, b 1.5, c 3
              {"sample_id": "s2", "ranks": {"a": 3, "b": 1, "c": 2}}]
  s = stats.summarize(rankings, methods)
  assert s["n_cases"] == 2 and s["n_rankings"] == 3
  assert s["mean_rank"]["a"]["mean"] == pytest.approx((1.5 + 3) / 2)
  assert s["mean_rank"]["b"]["mean"] == pytest.approx((1.5 + 1) / 2)
  assert s["win_rate"]["a"]["b"]["mean"] == pytest.approx((0.5 + 0.0) / 2)  # tie, then a loss
  assert s["win_rate"]["b"]["a"]["mean"] == pytest.approx(0.75)
  assert s["win_rate"]["a"]["c"]["mean"] == pytest.approx(0.5)
  assert s["rank_counts"]["a"] == [1, 1, 1] and s["rank_counts"]["c"] == [0, 1, 2]
  assert stats.kendall_tau({"a": 1, "b": 2, "c": 3}, {"a": 1, "b": 2, "c": 3}) == pytest.approx(1.0)
  assert stats.kendall_tau({"a": 1, "b": 2, "c": 3}, {"a": 3, "b": 2, "c": 1}) == pytest.approx(-1.0)
  assert stats.kendall_tau({"a": 1, "b": 2, "c": 3}, {"a": 2, "b": 1, "c": 3}) == pytest.approx(1 / 3)
  other = [{"sample_id": "s1", "ranks": {"a": 1, "b": 2, "c": 3}}, {"sample_id": "s3", "ranks": {"a": 1, "b": 2, "c": 3}}]
  agree = stats.agreement(rankings, other)  # only s1 is shared; there s1's average has a tie: tau-b 1/sqrt(1.5)
  assert agree["n"] == 1 and agree["mean"] == pytest.approx(2 / np.sqrt(2 * 3), abs=1e-9)


def test_cli_errors_are_one_line(evaluated, tmp_path, capsys):
  eval_dir = evaluated[0]
  for argv, message in [(["judge", "--eval", str(tmp_path / "none"), "--endpoint", "x", "--model", "m"],
                         "no such directory"),
                        (["human", "--eval", eval_dir, "--methods", "start"], "2 or more methods"),
                        (["human", "--eval", eval_dir, "--methods", "start", "nope"], "nope not among"),
                        (["summary", "--out", str(tmp_path)], "cases.json: missing")]:
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("ipjax.rank: error:") and message in err and "\n" not in err, err


# ------------------------------------------------------------------------------------------- the page

def browser():
  """Headless Debian Chromium through its chromedriver; skipped where they are not installed (CI installs
  them and sets IPJAX_REQUIRE_BROWSER=1, which turns the skip into a failure)."""
  binary, driver = "/usr/bin/chromium", "/usr/bin/chromedriver"
  if not (os.path.exists(binary) and os.path.exists(driver)):
    if os.environ.get("IPJAX_REQUIRE_BROWSER"):
      pytest.fail("chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)")
    pytest.skip("chromium and chromium-driver are not installed")
  from selenium import webdriver
  opts = webdriver.ChromeOptions()
  opts.binary_location = binary
  for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
              "--disable-background-networking", "--disable-component-update", "--disable-sync",
              "--disable-quic", "--window-size=1400,1100"):
    opts.add_argument(arg)
  return webdriver.Chrome(options=opts, service=webdriver.ChromeService(executable_path=driver))


@pytest.fixture
def page(evaluated, tmp_path):
  from werkzeug.serving import make_server
  _, views_from, methods, cases = evaluated
  out = str(tmp_path / "rank")
  link_views(out, views_from)
  C.write_cases(out, methods, cases, "", "test")
  session = human.Session(out, methods, cases, seed=0)
  server = make_server("127.0.0.1", 0, human.create_app(session), threaded=True)
  threading.Thread(target=server.serve_forever, daemon=True).start()
  driver = browser()
  driver.implicitly_wait(0)
  try:
    yield driver, f"http://127.0.0.1:{server.port}/", session, out
  finally:
    driver.quit()
    server.shutdown()
    server.server_close()


def wait_for(driver, cond, timeout=10.0):
  from selenium.webdriver.support.ui import WebDriverWait
  return WebDriverWait(driver, timeout).until(lambda d: cond(d))


def progress(driver) -> str:
  return driver.find_element("id", "progress").text


def slots(driver) -> list[str]:
  return [s.get_attribute("data-label") for s in driver.find_elements("css selector", ".slot")]


def post(url, body):
  req = urllib.request.Request(url, json.dumps(body).encode(), {"Content-Type": "application/json"})
  with urllib.request.urlopen(req, timeout=10) as r:
    return json.loads(r.read())


def test_a_full_ranking_session_in_a_real_browser(page):
  from selenium.webdriver.common.action_chains import ActionChains
  from selenium.webdriver.common.keys import Keys
  driver, url, session, out = page
  driver.get(url)
  name = wait_for(driver, lambda d: d.find_element("id", "rater-name"))
  name.send_keys("alice")
  driver.find_element("id", "start-btn").click()
  wait_for(driver, lambda d: progress(d) == "case 1 of 4 · 0 ranked")
  body = driver.find_element("tag name", "body")
  submit = driver.find_element("id", "submit")
  first_case = session.state("alice")["case"]
  assert driver.find_element("id", "instruction").text == first_case["instruction"]

  # Case 1 by keyboard: 3, 1, 4, 2, take the last back, then 2 again; incomplete rankings cannot be sent.
  for key in "314":
    body.send_keys(key)
  assert slots(driver) == ["C", "A", "D", ""] and not submit.is_enabled()
  body.send_keys(Keys.ENTER)  # refused while incomplete
  assert progress(driver) == "case 1 of 4 · 0 ranked"
  body.send_keys(Keys.BACKSPACE)
  body.send_keys("4", "2")
  assert slots(driver) == ["C", "A", "D", "B"] and submit.is_enabled()
  body.send_keys(Keys.ENTER)
  wait_for(driver, lambda d: progress(d) == "case 2 of 4 · 1 ranked")

  # Case 2 by mouse: click B, A, D; drag C onto slot 1 (the others move down); drag A's slot chip to slot 4.
  for lab in "BAD":
    driver.find_element("id", f"cand-{lab}").click()
  ActionChains(driver).click_and_hold(driver.find_element("id", "cand-C")).move_by_offset(20, 20) \
      .move_to_element(driver.find_element("id", "slot-1")).release().perform()
  assert slots(driver) == ["C", "B", "A", "D"]
  ActionChains(driver).click_and_hold(driver.find_element("id", "slot-3")).move_by_offset(10, 10) \
      .move_to_element(driver.find_element("id", "slot-4")).release().perform()
  assert slots(driver) == ["C", "B", "D", "A"]
  driver.save_screenshot(os.path.join(out, "screenshot.png"))
  driver.find_element("id", "submit").click()
  wait_for(driver, lambda d: progress(d) == "case 3 of 4 · 2 ranked")

  # A reload in the middle resumes where the rater left off (the name remembered by the browser).
  driver.refresh()
  wait_for(driver, lambda d: progress(d) == "case 3 of 4 · 2 ranked")
  # Undo reopens case 2; it is ranked again, differently.
  driver.find_element("tag name", "body").send_keys("u")
  wait_for(driver, lambda d: progress(d) == "case 2 of 4 · 1 ranked")
  body = driver.find_element("tag name", "body")
  body.send_keys("1", "2", "3", "4", Keys.ENTER)
  wait_for(driver, lambda d: progress(d) == "case 3 of 4 · 2 ranked")
  for _ in range(2):
    before = progress(driver)
    driver.find_element("tag name", "body").send_keys("4", "3", "2", "1", Keys.ENTER)
    wait_for(driver, lambda d, b=before: progress(d) != b)
  wait_for(driver, lambda d: d.find_element("id", "finished").is_displayed())
  assert "All 4 cases are ranked" in driver.find_element("id", "done").text

  # The log: every action appended, in order; the effective rankings undone through the recorded orders.
  with open(human.log_path(out, "alice")) as f:
    events = [json.loads(line) for line in f]
  assert [e["event"] for e in events] == ["rank", "rank", "undo", "rank", "rank", "rank"]
  ids = [c.sample_id for c in session.cases]
  assert events[0]["sample_id"] == ids[0] and events[0]["ranking"] == ["C", "A", "D", "B"]
  assert events[1]["ranking"] == ["C", "B", "D", "A"] and events[2]["sample_id"] == ids[1]
  assert events[3]["sample_id"] == ids[1] and events[3]["ranking"] == ["A", "B", "C", "D"]
  for e in events:
    if e["event"] == "rank":
      assert e["order"] == session.order("alice", e["sample_id"])
      assert e["methods"] == [e["order"][lab] for lab in e["ranking"]]
      assert sorted(e["ranks"].values()) == [1, 2, 3, 4]
  ranked = human.replay(human.log_path(out, "alice"))
  assert list(ranked) == [ids[0], ids[1], ids[2], ids[3]] and ranked[ids[1]]["ranking"] == ["A", "B", "C", "D"]

  # The server refuses incomplete rankings and bad names, whatever the page does.
  bad = {"rater": "bob", "sample_id": ids[0], "ranking": ["A", "B"]}
  with pytest.raises(urllib.error.HTTPError) as e:
    post(url + "api/rank", bad)
  assert e.value.code == 400
  with pytest.raises(urllib.error.HTTPError) as e:
    post(url + "api/rank", {**bad, "rater": "../x", "ranking": ["A", "B", "C", "D"]})
  assert e.value.code == 400

  # A second rater through the API; the summary pools both and measures their agreement.
  for sid in ids:
    order = session.order("bob", sid)
    best_first = sorted(order, key=lambda lab: ranked[sid]["ranks"][order[lab]], reverse=True)  # alice reversed
    post(url + "api/rank", {"rater": "bob", "sample_id": sid, "ranking": best_first})
  summary = human.summary(out)
  assert summary["raters"] == {"alice": 4, "bob": 4} and summary["n_rankings"] == 8
  assert summary["agreement"]["alice vs bob"]["mean"] == pytest.approx(-1.0)
  assert all(c["mean"] == pytest.approx(2.5) for c in summary["mean_rank"].values())  # reversed: all tie
  assert os.path.getsize(os.path.join(out, "human", "ranks.png")) > 0
  with open(os.path.join(out, "table.md")) as f:
    assert f.readline().rstrip().endswith("| Rank-H ↓ |")
  assert os.path.getsize(os.path.join(out, "screenshot.png")) > 10_000
