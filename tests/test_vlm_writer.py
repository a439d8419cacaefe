"""The VLM instruction writer (ipjax.data.ingest.vlm_writer) and the shared chat client (ipjax.chat)
against a loopback stub of an OpenAI-compatible server: good answers used, slow / malformed / failing
ones retried and then replaced by the template with the reason, the cache, the order, and what the
requests really carry."""

import base64
import json
import os
import re
import socket

import cv2
import numpy as np
import pytest

from ipjax import chat
from ipjax.data.ingest import vlm_writer as V
from ipjax.data.ingest.phrasing import InstructionRequest
from tests.chat_stub import ChatStub

LABEL = re.compile(r"^Target object: (.*)$", re.MULTILINE)
VIDEO_LABEL = re.compile(r"^The target is the (.*?)[,.]", re.MULTILINE)


def vlm_answer(body: dict, behaviour: str) -> str:
  """The stub VLM: a good answer names the label it was given; other behaviours break one rule each."""
  prompt = body["messages"][1]["content"][0]["text"]
  if '{"description": "..."}' in prompt:  # P-DATA-VIDEO
    label = VIDEO_LABEL.search(prompt).group(1)
    if behaviour == "prose":
      return f"The camera moves to the {label}."
    description = f"The camera moves slowly toward the {label}  until it fills the frame."
    return json.dumps({"description": description}, indent=1)  # any JSON layout; whitespace collapsed
  label = LABEL.search(prompt).group(1)
  good = f"look at the {label} from the front"
  doc = {"instruction": good, "ambiguous": behaviour == "vague"}
  if behaviour == "prose":
    return good.capitalize() + "."
  if behaviour == "fenced":
    return "```json\n" + json.dumps(doc) + "\n```"
  if behaviour == "keys":
    doc["why"] = "it is in view"
  elif behaviour == "empty":
    doc["instruction"] = "  "
  elif behaviour == "long":
    doc["instruction"] = good + " and" + " then look closer" * 8  # 7 + 1 + 24 = 32 words
  elif behaviour == "ego":
    doc["instruction"] = f"turn left and look at the {label}"
  elif behaviour == "string-bool":
    doc["ambiguous"] = "no"
  elif behaviour == "coords":
    doc["instruction"] = f"look at the {label} at (320, 240)"
  return json.dumps(doc)


@pytest.fixture
def stub():
  s = ChatStub(vlm_answer, default="good", slow_s=1.0)
  yield s
  s.close()


def make_writer(url: str, cache_dir, **kw) -> V.VLMWriter:
  return V.VLMWriter(url, "stub-vlm", None if cache_dir is None else str(cache_dir),
                     **{"workers": 2, "timeout_s": 5.0, "retries": 2, "backoff_s": 0.01, "progress": False,
                        **kw})


def image(seed: int, h: int = 12, w: int = 16) -> np.ndarray:
  return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def request(i: int, label: str = "oven", ambiguous: bool = False, start: bool = False) -> InstructionRequest:
  return InstructionRequest(f"s{i}", "scannet", label, "look into it from the front",
                            f"look into the {label} from the front", ambiguous, image(i),
                            np.array([2.0, 3.0, 10.0, 9.0]), image(100 + i) if start else None)


def images_of(body: dict) -> list[np.ndarray]:
  """The images a request carries, decoded from their data URLs (uint8 [H, W, 3] RGB)."""
  out = []
  for part in body["messages"][1]["content"]:
    if part["type"] == "image_url":
      head, data = part["image_url"]["url"].split(",", 1)
      assert head == "data:image/png;base64"
      bgr = cv2.imdecode(np.frombuffer(base64.b64decode(data), np.uint8), cv2.IMREAD_COLOR)
      out.append(bgr[:, :, ::-1])
  return out


def test_good_answers_are_used_and_the_request_carries_the_image_and_the_words(stub, tmp_path):
  reqs = [request(0, "oven", start=True), request(1, "red chair", ambiguous=True), request(2, "bookshelf")]
  stub.script = {3: "vague"}  # the VLM finds its own words for the bookshelf ambiguous
  w = make_writer(stub.url, tmp_path, workers=1, api_key="secret")
  out = w.write(reqs)
  assert [(o.text, o.ambiguous, o.source, o.reason) for o in out] == [
      ("look at the oven from the front", False, "vlm", None),
      ("look at the red chair from the front", True, "vlm", None),  # the pipeline's judgement kept
      ("look at the bookshelf from the front", True, "vlm", None)]  # the VLM's
  assert w.counts == {"vlm": 3}
  assert [p for p, _ in stub.requests] == ["/v1/chat/completions"] * 3
  assert all(h["Authorization"] == "Bearer secret" for h in stub.headers)
  body = stub.requests[0][1]
  assert body["model"] == "stub-vlm" and body["seed"] == V.sampling_seed("s0") != V.sampling_seed("s1")
  assert body["messages"][0] == {"role": "system", "content": V.SYSTEM_PROMPT}
  text = body["messages"][1]["content"][0]["text"]
  assert "Target object: oven\n" in text and "Intent of the view: look into it from the front\n" in text
  assert '"look into the oven from the front"' in text and "at most 20 words" in text
  # The box [2, 3, 10, 9] px of a 16 x 12 image in thousandths: x / 16, y / 12.
  assert "[x0, y0, x1, y1] = [125, 250, 625, 750]" in text
  assert V.AMBIGUITY_LINE not in text  # said only where the pipeline found another object of the same name
  assert V.AMBIGUITY_LINE in stub.requests[1][1]["messages"][1]["content"][0]["text"]
  target, start = images_of(body)  # the exact pixels, target first
  assert np.array_equal(target, reqs[0].target_image) and np.array_equal(start, reqs[0].start_image)
  [only] = images_of(stub.requests[1][1])
  assert np.array_equal(only, reqs[1].target_image)


def test_a_slow_answer_past_the_timeout_is_retried(stub, tmp_path):
  stub.script = {1: "slow"}  # 1.0 s, past the 0.3 s timeout
  [out] = make_writer(stub.url, tmp_path, timeout_s=0.3).write([request(0)])
  assert out.source == "vlm" and out.text == "look at the oven from the front" and len(stub.requests) == 2


@pytest.mark.parametrize("behaviour, reason", [
    ("prose", "not JSON"), ("keys", "not exactly ['ambiguous', 'instruction']"), ("empty", "is empty"),
    ("long", "has 32 words, more than 20"), ("ego", "ego-centric"), ("string-bool", "not true or false"),
    ("coords", "coordinates")])
def test_malformed_answers_are_retried_then_fall_back_to_the_template(stub, tmp_path, behaviour, reason):
  # Once malformed, then good: the second answer is used.
  stub.script = {1: behaviour}
  [out] = make_writer(stub.url, tmp_path / "once").write([request(0)])
  assert out.source == "vlm" and out.text == "look at the oven from the front" and len(stub.requests) == 2
  # Always malformed: 1 + 2 retries, then the template, the pipeline's ambiguity, every reason; none cached.
  stub.requests.clear()
  stub.default = behaviour
  [out] = make_writer(stub.url, tmp_path / "always").write([request(0, ambiguous=True)])
  assert len(stub.requests) == 3
  assert (out.text, out.ambiguous, out.source) == ("look into the oven from the front", True,
                                                   "template-fallback")
  assert out.reason.startswith("3 attempt(s) without a valid answer: ") and out.reason.count(reason) == 3, \
      out.reason
  assert not os.listdir(tmp_path / "always")


@pytest.mark.parametrize("behaviour, retried", [("500", True), ("429", True), ("drop", True), ("400", False)])
def test_server_errors_are_retried_and_a_bad_request_is_not(stub, tmp_path, behaviour, retried):
  stub.script = {1: behaviour}
  [out] = make_writer(stub.url, tmp_path / "once").write([request(0)])
  if retried:
    assert out.source == "vlm" and len(stub.requests) == 2
  else:  # the request itself is wrong: asking again cannot help
    assert out.source == "template-fallback" and len(stub.requests) == 1 and "HTTP 400" in out.reason
  stub.requests.clear()
  stub.default = behaviour
  [out] = make_writer(stub.url, tmp_path / "always").write([request(0)])
  assert out.source == "template-fallback" and len(stub.requests) == (3 if retried else 1)
  assert ("RemoteDisconnected" if behaviour == "drop" else f"HTTP {behaviour}") in out.reason


def test_nobody_listening_falls_back_with_cannot_reach(tmp_path):
  with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  reqs = [request(0), request(1, "sofa", ambiguous=True)]
  w = make_writer(f"http://127.0.0.1:{port}/v1", tmp_path, retries=1)
  out = w.write(reqs)
  assert [(o.text, o.ambiguous, o.source) for o in out] == [
      ("look into the oven from the front", False, "template-fallback"),
      ("look into the sofa from the front", True, "template-fallback")]
  assert all(o.reason.startswith("2 attempt(s)") and o.reason.count("cannot reach") == 2 for o in out)
  assert w.counts == {"template-fallback": 2}


def test_the_cache_makes_a_rerun_send_nothing(stub, tmp_path):
  reqs = [request(i, label) for i, label in enumerate(("oven", "sofa", "lamp"))]
  first = make_writer(stub.url, tmp_path).write(reqs)
  assert len(stub.requests) == 3 and len(os.listdir(tmp_path)) == 3
  w = make_writer(stub.url, tmp_path)
  assert w.write(reqs) == first and len(stub.requests) == 3 and w.counts == {"cached": 3}
  # A damaged entry is asked again; so is a request whose image changed; the rest still come from the cache.
  with open(tmp_path / (chat.request_key(w.request_body(reqs[0])) + ".json"), "w") as f:
    f.write("{not json")
  reqs[2].target_image = image(7)
  assert w.write(reqs) == first and len(stub.requests) == 5 and w.counts == {"cached": 1, "vlm": 2}


def test_order_is_preserved_with_several_workers(stub, tmp_path):
  labels = ["oven", "sofa", "lamp", "sink", "desk", "bed", "tv", "plant"]
  stub.slow_s = 0.4
  stub.script = {1: "slow", 2: "slow"}  # the first two to arrive finish last
  out = make_writer(stub.url, tmp_path, workers=4).write([request(i, lab) for i, lab in enumerate(labels)])
  assert [o.text for o in out] == [f"look at the {lab} from the front" for lab in labels]
  assert all(o.source == "vlm" for o in out) and len(stub.requests) == 8


def test_video_description(stub, tmp_path):
  client = make_writer(stub.url, tmp_path).client
  frame = image(5, 24, 32)
  box = np.array([8.0, 6.0, 24.0, 18.0])  # the centre half of a 32 x 24 frame
  text = V.video_description(client, "look into the oven from the front", frame, "oven", box, request_id="v0")
  assert text == "The camera moves slowly toward the oven until it fills the frame."
  body = stub.requests[0][1]
  prompt = body["messages"][1]["content"][0]["text"]
  assert '"look into the oven from the front"' in prompt
  assert "The target is the oven, in the box [x0, y0, x1, y1] = [250, 250, 750, 750]" in prompt
  assert body["messages"][0]["content"] == V.VIDEO_SYSTEM_PROMPT and body["seed"] == V.sampling_seed("v0")
  [sent] = images_of(body)
  assert np.array_equal(sent, frame)
  # From the cache the second time; a malformed answer retried; always malformed: an error with reasons.
  again = V.video_description(client, "look into the oven from the front", frame, "oven", box,
                              request_id="v0")
  assert again == text
  assert len(stub.requests) == 1
  stub.script = {2: "prose"}
  assert "sofa" in V.video_description(client, "look at the sofa", frame, "sofa") and len(stub.requests) == 3
  stub.default = "prose"
  with pytest.raises(chat.Unanswered) as e:
    V.video_description(client, "look at the lamp", frame, "lamp")
  assert len(stub.requests) == 6 and e.value.reason.count("not JSON") == 3 and not e.value.retry


TWENTY = " ".join(["look"] * 20)


@pytest.mark.parametrize("content, expected", [
    ('{"instruction": "look into the oven from the front", "ambiguous": false}',
     ("look into the oven from the front", False)),
    ('```json\n{"instruction": " view the sofa from its left side ", "ambiguous": true}\n```',
     ("view the sofa from its left side", True)),
    ('{"instruction": "' + TWENTY + '", "ambiguous": false}', (TWENTY, False)),  # the limit itself
    ('{"instruction": "' + TWENTY + ' more", "ambiguous": false}', None),
    ('{"instruction": "look at the lamp"}', None),  # a key missing
    ('{"instruction": "look at the lamp", "ambiguous": false, "point": [3, 4]}', None),  # a key too many
    ('{"instruction": "look at the lamp", "ambiguous": 0}', None),  # not a JSON boolean
    ('{"instruction": ["look at the lamp"], "ambiguous": false}', None),
    ('{"instruction": "", "ambiguous": false}', None),
    ('{"instruction": "look at the lamp\\nthen the sofa", "ambiguous": false}', None),  # two lines
    ('{"instruction": "Go forward to the lamp", "ambiguous": false}', None),
    ('{"instruction": "look at the lamp on your right", "ambiguous": false}', None),
    ('{"instruction": "look at the lamp at [120, 40]", "ambiguous": false}', None),
    ('[{"instruction": "look at the lamp", "ambiguous": false}]', None),
    ('Sure! {"instruction": "look at the lamp", "ambiguous": false}', None),
])
def test_parse_instruction_is_strict(content, expected):
  if expected is not None:
    assert V.parse_instruction(content) == expected
  else:
    with pytest.raises(chat.Unanswered):
      V.parse_instruction(content)
