"""A loopback OpenAI-compatible chat-completions server (127.0.0.1 only) for the VLM clients' tests
(tests/test_rank.py: the Rank-G judge; tests/test_vlm_writer.py: the instruction writer)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


class ChatStub:
  """`answer(body, behaviour) -> str` writes the assistant's content for a request body. `script` maps
  the request number (from 1, in arrival order) to a behaviour; requests beyond it get `default`.
  Server behaviours: 'slow' (answers as `default` after `slow_s` seconds), 'drop' (closes the connection
  without a reply), '500' / '400' / '408' / '429' (that HTTP status, no body). `requests` holds
  (path, body) per request, `headers` their headers."""

  def __init__(self, answer: Callable[[dict, str], str], default: str = "good", slow_s: float = 1.5):
    self.answer, self.default, self.slow_s = answer, default, slow_s
    self.script: dict[int, str] = {}
    self.requests: list[tuple[str, dict]] = []
    self.headers: list[dict[str, str]] = []
    self.lock = threading.Lock()
    stub = self

    class Handler(BaseHTTPRequestHandler):
      def log_message(self, *args):
        pass

      def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        with stub.lock:
          stub.requests.append((self.path, body))
          stub.headers.append(dict(self.headers))
          behaviour = stub.script.get(len(stub.requests), stub.default)
        if behaviour == "drop":
          self.close_connection = True
          return
        if behaviour.isdigit():
          self.send_response(int(behaviour))
          self.send_header("Content-Length", "0")
          self.end_headers()
          return
        if behaviour == "slow":
          time.sleep(stub.slow_s)
          behaviour = stub.default
        content = stub.answer(body, behaviour)
        data = json.dumps({"choices": [{"message": {"role": "assistant", "content": content}}]}).encode()
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        try:
          self.wfile.write(data)
        except BrokenPipeError:  # the client gave up (the slow case)
          pass

    self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    # A short poll interval: shutdown() waits for one, and every test closes its stub.
    self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02},
                                   daemon=True)
    self.thread.start()
    self.url = f"http://127.0.0.1:{self.server.server_port}/v1"

  def close(self) -> None:
    self.server.shutdown()
    self.server.server_close()
