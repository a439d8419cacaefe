"""A client for any OpenAI-compatible chat-completions endpoint (vLLM, Ollama, SGLang, a hosted API).

The transport the project's VLM callers share: the Rank-G judge (`ipjax.rank.judge`) and the data
pipeline's instruction writer (`ipjax.data.ingest.vlm_writer`). Each caller builds its own request body
and parses its own answers; this module posts the body, retries, times out and caches.

- `ChatClient.url`: `--endpoint http://127.0.0.1:8000/v1` posts to `.../v1/chat/completions`.
- Images go inline as data URLs (`file_data_url` for encoded files as they are on disk, `image_data_url`
  for uint8 RGB arrays, PNG-encoded).
- `ChatClient.ask(body, parse)`: one answer, validated by the caller's `parse` (which raises `Unanswered`
  on a malformed answer). A malformed answer, an HTTP 5xx / 408 / 429, a refused or dropped connection
  or no answer within `timeout_s` is retried `retries` more times with a doubling pause from
  `backoff_s`; any other HTTP 4xx is not (the request itself is wrong). What still fails comes back
  with every attempt's reason, never a guess.
- Valid answers are cached under `cache_dir/<sha256 of the request body>.json` (`request_key`): a rerun,
  or a run interrupted and restarted, sends only what is not answered yet. The body holds the images,
  so a changed image is asked again. A damaged cache entry is asked again.
- `json_object(content)`: the one JSON object of an answer (a Markdown code fence around it allowed),
  strictly: no prose around it, no other JSON type.
- `map_ordered`: a thread pool over requests (they wait on the network, not the CPU), results in the
  order given.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import http.client
import json
import os
import re
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Collection, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Generic, TypeVar

import cv2
import numpy as np

T = TypeVar("T")
R = TypeVar("R")


class Unanswered(Exception):
  """One attempt got no usable answer; `retry` says whether another attempt may succeed."""

  def __init__(self, reason: str, retry: bool = True):
    super().__init__(reason)
    self.reason, self.retry = reason, retry


def chat_url(endpoint: str) -> str:
  url = endpoint.rstrip("/")
  return url if url.endswith("/chat/completions") else url + "/chat/completions"


MIME = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg"}


def file_data_url(path: str) -> str:
  """An encoded image file, bytes as they are on disk (so the request, and its cache key, is exactly
  the file's), as a data URL; the type from the extension."""
  ext = os.path.splitext(path)[1].lower()
  if ext not in MIME:
    raise ValueError(f"{path}: not a PNG or JPEG file name")
  with open(path, "rb") as f:
    return f"data:{MIME[ext]};base64," + base64.b64encode(f.read()).decode()


def image_data_url(image: np.ndarray) -> str:
  """A uint8 [H, W, 3] RGB array as a PNG data URL (lossless, and the same bytes for the same pixels)."""
  image = np.asarray(image)
  if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
    raise ValueError(f"an image must be uint8 [H, W, 3] RGB, got {image.dtype} {list(image.shape)}")
  ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))  # cv2 encodes BGR
  if not ok:
    raise ValueError("PNG encoding failed")
  return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode()


def request_key(body: dict) -> str:
  """SHA-256 of the request body in canonical JSON (sorted keys, no spaces): the cache key."""
  return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


FENCE = re.compile(r"^```(?:json)?\s*(.*?)\s*```$", re.DOTALL)


def json_object(content: str, keys: Collection[str] | None = None) -> dict:
  """The JSON object an answer consists of (optionally inside one Markdown code fence); with `keys`,
  it must have exactly those keys. Raises Unanswered on anything else."""
  text = content.strip()
  m = FENCE.match(text)
  if m:
    text = m.group(1)
  try:
    doc = json.loads(text)
  except json.JSONDecodeError:
    raise Unanswered(f"answer is not JSON: {content[:80]!r}") from None
  if not isinstance(doc, dict):
    raise Unanswered(f"answer is not a JSON object: {content[:80]!r}")
  if keys is not None and set(doc) != set(keys):
    raise Unanswered(f"answer has keys {sorted(doc)}, not exactly {sorted(keys)}")
  return doc


@dataclasses.dataclass
class Answer(Generic[T]):
  """One request's outcome: the parsed value (None when it failed), the raw answer, the cache key, the
  attempts sent (0: from the cache), and each failed attempt's reason."""

  value: T | None
  content: str | None
  key: str
  attempts: int
  cached: bool
  reasons: list[str]

  @property
  def ok(self) -> bool:
    return self.content is not None


@dataclasses.dataclass(frozen=True)
class ChatClient:
  endpoint: str
  model: str
  api_key: str | None = None
  timeout_s: float = 120.0
  retries: int = 2  # attempts after the first
  backoff_s: float = 2.0  # pause before the first retry; doubles after each
  cache_dir: str | None = None  # None: nothing cached

  @property
  def url(self) -> str:
    return chat_url(self.endpoint)

  def post(self, body: dict) -> str:
    """One chat-completions call; the answer's text. Raises Unanswered."""
    url = self.url
    headers = {"Content-Type": "application/json"}
    if self.api_key:
      headers["Authorization"] = f"Bearer {self.api_key}"
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
      with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
        doc = json.loads(resp.read())
    except urllib.error.HTTPError as e:
      raise Unanswered(f"HTTP {e.code} from {url}", retry=e.code >= 500 or e.code in (408, 429)) from None
    except TimeoutError:  # socket.timeout is TimeoutError
      raise Unanswered(f"no answer from {url} within {self.timeout_s:g} s") from None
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

  def ask(self, body: dict, parse: Callable[[str], T]) -> Answer[T]:
    """One request: from the cache, or posted (with retries) until `parse` accepts the answer."""
    key = request_key(body)
    cached = os.path.join(self.cache_dir, key + ".json") if self.cache_dir else None
    if cached and os.path.isfile(cached):
      try:
        with open(cached) as f:
          content = json.load(f)["content"]
        return Answer(parse(content), content, key, 0, True, [])
      except (OSError, KeyError, TypeError, json.JSONDecodeError, Unanswered):
        pass  # a damaged cache entry (or one the caller's checks no longer accept): ask again
    reasons = []
    for attempt in range(1, self.retries + 2):
      try:
        content = self.post(body)
        value = parse(content)
      except Unanswered as e:
        reasons.append(e.reason)
        if not e.retry or attempt == self.retries + 1:
          break
        time.sleep(self.backoff_s * 2 ** (attempt - 1))
        continue
      if cached:
        os.makedirs(self.cache_dir, exist_ok=True)
        tmp = cached + f".{os.getpid()}.{threading.get_ident()}.tmp"  # two workers may write the same key
        with open(tmp, "w") as f:
          json.dump({"content": content, "model": body.get("model")}, f)
        os.replace(tmp, cached)
      return Answer(value, content, key, attempt, False, reasons)
    return Answer(None, None, key, len(reasons), False, reasons)


def map_ordered(fn: Callable[[T], R], items: Sequence[T], workers: int, desc: str, unit: str = "request",
                progress: bool = True) -> list[R]:
  """fn over items on `workers` threads, with a tqdm bar; the results in the order of `items`."""
  from tqdm import tqdm
  with ThreadPoolExecutor(max(1, workers)) as pool:
    futures = [pool.submit(fn, x) for x in items]
    return [f.result() for f in tqdm(futures, desc=desc, unit=unit, disable=not progress, dynamic_ncols=True)]
