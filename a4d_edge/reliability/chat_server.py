"""An OpenAI chat-completions HTTP server on 127.0.0.1, for exercising the VLM oracle without the remote service.

Speaks ``POST /v1/chat/completions``. Each request is answered from a script of
:class:`Reply` values (first in, first out), then from ``route(request_body)`` if set, then
from ``default`` (HTTP 418 when there is none), and recorded with its path, arrival time,
headers and JSON body. :meth:`ChatServer.close` stops listening and :meth:`ChatServer.listen`
listens again on the same port, as a restarted server would. Standard library only.

The fault campaign's flapping VLM (:class:`a4d_edge.reliability.peer_phases.FlappingVLM`) and
the discovery tests (``tests/helpers/chat.py``) use it.
"""

from __future__ import annotations

import collections
import contextlib
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

MAX_BODY = 16 << 20  # request bytes read at most; a larger body is cut there
DRIP_BYTES = 10


@dataclass
class Reply:
    """One answer: ``body`` (a dict or list → JSON; str or bytes sent as they are), status, extra headers.

    ``delay`` waits before answering (``hold``: until that event is set, at most ``delay`` seconds);
    ``drip_s`` > 0 sends the body :data:`DRIP_BYTES` bytes at a
    time with that pause between pieces (every read succeeds, the whole takes long).
    """

    body: object = None
    status: int = 200
    headers: dict[str, str] = field(default_factory=dict)
    delay: float = 0.0
    drip_s: float = 0.0
    hold: threading.Event | None = None

    def data(self) -> bytes:
        b = self.body
        return b if isinstance(b, bytes) else b.encode() if isinstance(b, str) else json.dumps(b).encode()


def completion(content: object, finish: str = "stop", tokens: tuple[int, int] = (12, 7),
               model: str = "test-vlm") -> dict[str, Any]:
    """A chat.completion document whose message is ``content`` (a str as it is, anything else as JSON)."""
    text = content if isinstance(content, str) else json.dumps(content)
    return {"id": "cmpl-1", "object": "chat.completion", "model": model,
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish}],
            "usage": {"prompt_tokens": tokens[0], "completion_tokens": tokens[1],
                      "total_tokens": tokens[0] + tokens[1]}}


class ChatServer:
    """Replies from a script (then ``route``, then ``default``); records each request.

    ``port`` 0 takes a free one; ``start=False`` leaves the port closed until :meth:`listen`.
    """

    def __init__(self, port: int = 0, *, start: bool = True) -> None:
        self.requests: list[dict[str, Any]] = []
        self.script: collections.deque[Reply] = collections.deque()
        self.default: Reply | None = None
        self.route: Callable[[dict[str, Any]], Reply] | None = None
        self.lock = threading.Lock()
        self.in_flight = 0
        self.max_in_flight = 0
        self.port = port
        self._httpd: ThreadingHTTPServer | None = None
        if start:
            self.listen()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    @property
    def listening(self) -> bool:
        return self._httpd is not None

    def reply(self, *replies: Reply) -> None:
        self.script.extend(replies)

    def _next_reply(self, path: str, headers: dict[str, str], body: dict[str, Any]) -> Reply:
        with self.lock:
            self.in_flight += 1
            self.max_in_flight = max(self.max_in_flight, self.in_flight)
            self.requests.append({"path": path, "t": time.monotonic(), "headers": headers, "body": body})
            reply = (self.script.popleft() if self.script
                     else self.route(body) if self.route is not None else self.default)
        return reply if reply is not None else Reply({"error": "no scripted reply"}, status=418)

    def _done(self) -> None:
        with self.lock:
            self.in_flight -= 1

    def listen(self) -> None:
        """Listen (again) on :attr:`port`; a no-op while listening."""
        if self._httpd is not None:
            return
        chat = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                raw = self.rfile.read(min(int(self.headers.get("Content-Length", "0") or 0), MAX_BODY))
                try:
                    body = json.loads(raw)
                except ValueError:
                    body = {}
                reply = chat._next_reply(self.path, {k.lower(): v for k, v in self.headers.items()},
                                         body if isinstance(body, dict) else {})
                try:
                    if reply.hold is not None:
                        reply.hold.wait(reply.delay)
                    else:
                        time.sleep(reply.delay)
                    data = reply.data()
                finally:
                    chat._done()  # before the reply leaves: the client cannot see it before this count drops
                with contextlib.suppress(OSError):  # the client timed out and hung up
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.send_header("Connection", "close")
                    for k, v in reply.headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    if reply.drip_s <= 0:
                        self.wfile.write(data)
                        return
                    for i in range(0, len(data), DRIP_BYTES):
                        self.wfile.write(data[i:i + DRIP_BYTES])
                        self.wfile.flush()
                        time.sleep(reply.drip_s)

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True  # the same port again right after close()

            def handle_error(self, request: Any, client_address: Any) -> None:
                pass

        httpd = Server(("127.0.0.1", self.port), Handler)
        self.port = int(httpd.server_address[1])
        threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True,
                         name="chat-server").start()
        self._httpd = httpd

    def close(self) -> None:
        """Stop listening (connections are refused; the port is kept for :meth:`listen`)."""
        httpd, self._httpd = self._httpd, None
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()
