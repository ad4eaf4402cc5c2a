"""A chat-completions HTTP server on 127.0.0.1 for testing the VLM oracle (the remote service cannot exist here).

Replies come from a script, then from ``route(request_body)`` if set, then ``default``;
every request is recorded with its headers and JSON body.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@dataclass
class Reply:
    body: object = None  # dict → JSON, str/bytes sent as is
    status: int = 200
    headers: dict = field(default_factory=dict)
    delay: float = 0.0


def completion(content, finish: str = "stop", tokens=(12, 7)) -> dict:
    text = content if isinstance(content, str) else json.dumps(content)
    return {"id": "cmpl-1", "object": "chat.completion", "model": "test-vlm",
            "choices": [{"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": finish}],
            "usage": {"prompt_tokens": tokens[0], "completion_tokens": tokens[1],
                      "total_tokens": tokens[0] + tokens[1]}}


class ChatServer:
    """Speaks POST /v1/chat/completions; replies from a script (then ``default``); records each request."""

    def __init__(self) -> None:
        self.requests: list[dict] = []
        self.script: collections.deque[Reply] = collections.deque()
        self.default: Reply | None = None
        self.route: Callable[[dict], Reply] | None = None
        self.lock = threading.Lock()
        self.in_flight = 0
        self.max_in_flight = 0
        chat = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:
                pass

            def do_POST(self) -> None:
                raw = self.rfile.read(int(self.headers.get("Content-Length", "0")))
                with chat.lock:
                    chat.in_flight += 1
                    chat.max_in_flight = max(chat.max_in_flight, chat.in_flight)
                    chat.requests.append({"path": self.path, "t": time.monotonic(),
                                          "headers": {k.lower(): v for k, v in self.headers.items()},
                                          "body": json.loads(raw)})
                    body_json = chat.requests[-1]["body"]
                    reply = (chat.script.popleft() if chat.script
                             else chat.route(body_json) if chat.route is not None else chat.default)
                if reply is None:
                    reply = Reply({"error": "no scripted reply"}, status=418)
                time.sleep(reply.delay)
                body = reply.body
                data = body if isinstance(body, bytes) else (body.encode() if isinstance(body, str)
                                                             else json.dumps(body).encode())
                with chat.lock:  # before the reply leaves: the client cannot see it before this count drops
                    chat.in_flight -= 1
                try:
                    self.send_response(reply.status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.send_header("Connection", "close")
                    for k, v in reply.headers.items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(data)
                except OSError:  # the client timed out and hung up
                    pass

        class Server(ThreadingHTTPServer):
            daemon_threads = True

            def handle_error(self, request, client_address) -> None:
                pass

        self.httpd = Server(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"

    def reply(self, *replies: Reply) -> None:
        self.script.extend(replies)

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


