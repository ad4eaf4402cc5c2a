"""The console as a server that faces people: opaque sessions, bounded bodies, a login failure budget.

- :class:`ServerSessions` (ASGI): the cookie is an opaque random id (256 bits); who is logged
  in and the CSRF token live in this process only. The id changes when the person logged in
  changes (no session fixation), a logout forgets it, a restart forgets them all. Bounded:
  sessions nobody logged into (a GET of /login makes one) have their own cap, so they cannot
  push out the logged-in ones.
- :class:`BodyLimit` (ASGI): the body limit is on the bytes read, chunked bodies included:
  the request's ``receive`` raises :class:`BodyTooLarge` once more than ``max_bytes`` arrived
  (the app answers 413) and a ``Content-Length`` over it is refused before anything is read.
- :class:`InFlight` (ASGI): at most ``limit`` requests in progress; beyond it 503. Only
  requests whose headers arrived count, so sockets still dribbling their headers (slowloris)
  never take a real request's place; the server drops those after its header timeout
  (:mod:`.server`).
- :class:`LoginGuard`: failed logins per client address (IPv6 per /64) and overall. After
  ``free`` failures a client waits 1, 2, 4 … s (at most ``backoff_max_s``) between attempts,
  and an attempt inside the wait is 429 with ``Retry-After``, without the secret being
  checked; beyond ``per_minute`` failures in the last minute overall, every client that has
  failed is held the same way (a client with no failure still gets its attempt checked, so a
  flood from elsewhere does not lock the team out). A success resets the client's record.
"""

from __future__ import annotations

import collections
import ipaddress
import json
import math
import secrets
import time
from typing import Any

ASGI = Any
MAX_BODY = 56 << 10  # with server.READ_SIZE (8 KiB) past it at most: no body costs more than 64 KiB read


class BodyTooLarge(Exception):
    """The request's body grew over the limit while it was read."""

    def __init__(self, limit: int, read: int):
        super().__init__(f"request body over {limit} bytes (refused after {read} bytes)")
        self.limit, self.read = limit, read


class BodyLimit:
    def __init__(self, app: ASGI, max_bytes: int):
        self.app = app
        self.max_bytes = max_bytes
        self.refused = 0
        self.max_read_at_refusal = 0  # the most bytes any refused request had sent when it was cut off

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = -1
                if n > self.max_bytes or n < 0:
                    self.refused += 1
                    await _plain(send, 413 if n > 0 else 400, "request body too large" if n > 0
                                 else "bad Content-Length")
                    return
        read = 0

        async def bounded_receive() -> dict:
            nonlocal read
            message: dict = await receive()
            if message["type"] == "http.request":
                read += len(message.get("body", b""))
                if read > self.max_bytes:
                    self.refused += 1
                    self.max_read_at_refusal = max(self.max_read_at_refusal, read)
                    raise BodyTooLarge(self.max_bytes, read)
            return message

        await self.app(scope, bounded_receive, send)


class InFlight:
    def __init__(self, app: ASGI, limit: int):
        self.app = app
        self.limit = limit
        self.now = 0
        self.refused = 0

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.now >= self.limit:
            self.refused += 1
            await _plain(send, 503, "too many requests in progress", [(b"retry-after", b"1")])
            return
        self.now += 1
        try:
            await self.app(scope, receive, send)
        finally:
            self.now -= 1


async def _plain(send: Any, status: int, text: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = json.dumps({"error": f"http_{status}", "detail": text}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close"), *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class ServerSessions:
    """Starlette-compatible ``scope["session"]`` backed by server-side state under an opaque cookie."""

    def __init__(self, app: ASGI, *, cookie: str, max_age_s: int, secure: bool, max_sessions: int = 4096,
                 max_anonymous: int = 4096):
        self.app = app
        self.cookie = cookie
        self.max_age_s = max_age_s
        self.secure = secure
        self.max_sessions = max_sessions
        self.max_anonymous = max_anonymous
        # id → (expires at, session dict); logged-in and anonymous kept apart, oldest first
        self._users: collections.OrderedDict[str, tuple[float, dict]] = collections.OrderedDict()
        self._anon: collections.OrderedDict[str, tuple[float, dict]] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._users) + len(self._anon)

    def _get(self, sid: str | None) -> dict | None:
        if not sid:
            return None
        now = time.monotonic()
        for table in (self._users, self._anon):
            got = table.get(sid)
            if got is not None:
                if got[0] < now:
                    del table[sid]
                    return None
                return got[1]
        return None

    def _put(self, sid: str, data: dict) -> None:
        self._users.pop(sid, None)
        self._anon.pop(sid, None)
        table, cap = (self._users, self.max_sessions) if data.get("who") else (self._anon, self.max_anonymous)
        table[sid] = (time.monotonic() + self.max_age_s, data)
        while len(table) > cap:
            table.popitem(last=False)

    def _drop(self, sid: str) -> None:
        self._users.pop(sid, None)
        self._anon.pop(sid, None)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        sid = _cookie(scope, self.cookie)
        stored = self._get(sid)
        if stored is None:
            sid = None
        scope["session"] = dict(stored or {})
        before_who = (stored or {}).get("who")

        async def send_with_cookie(message: dict) -> None:
            nonlocal sid
            if message["type"] == "http.response.start":
                data = scope["session"]
                header = None
                if data:
                    if sid is None or data.get("who") != before_who:  # new, or a login/logout: a new id
                        if sid is not None:
                            self._drop(sid)
                        sid = secrets.token_urlsafe(32)
                        header = self._cookie_header(sid, self.max_age_s)
                    self._put(sid, dict(data))
                elif sid is not None:
                    self._drop(sid)
                    header = self._cookie_header("null", 0)
                if header is not None:
                    message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", header)]}
            await send(message)

        await self.app(scope, receive, send_with_cookie)

    def _cookie_header(self, value: str, max_age: int) -> bytes:
        parts = [f"{self.cookie}={value}", "path=/", f"Max-Age={max_age}", "httponly", "samesite=strict"]
        if max_age == 0:
            parts.append("expires=Thu, 01 Jan 1970 00:00:00 GMT")
        if self.secure:
            parts.append("secure")
        return "; ".join(parts).encode()


def _cookie(scope: dict, name: str) -> str | None:
    for k, v in scope.get("headers", ()):
        if k == b"cookie":
            for part in v.decode("latin-1").split(";"):
                key, _, val = part.strip().partition("=")
                if key == name:
                    return val
    return None


def client_key(host: str | None) -> str:
    """The address a failure budget is kept for: the IP, an IPv6 address by its /64."""
    if not host:
        return "?"
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return host
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.ip_network(f"{ip}/64", strict=False))
    return str(ip)


class LoginGuard:
    """Failed logins per client and overall (see the module doc); everything on the event loop's thread."""

    def __init__(self, free: int = 3, backoff_max_s: float = 300.0, per_minute: int = 30, max_clients: int = 4096):
        self.free = free
        self.backoff_max_s = backoff_max_s
        self.per_minute = per_minute
        self.max_clients = max_clients
        self._clients: collections.OrderedDict[str, tuple[int, float]] = collections.OrderedDict()  # failures, until
        self._recent: collections.deque[float] = collections.deque()  # monotonic times of failures, last minute
        self.counts: collections.Counter[str] = collections.Counter()

    def _trim(self, now: float) -> None:
        while self._recent and now - self._recent[0] > 60.0:
            self._recent.popleft()

    def retry_after(self, key: str, now: float | None = None) -> float:
        """Seconds this client must wait before its next attempt is checked (0: check it now)."""
        now = time.monotonic() if now is None else now
        got = self._clients.get(key)
        if got is None:
            return 0.0
        wait = max(0.0, got[1] - now)
        self._trim(now)
        if len(self._recent) >= self.per_minute:  # overall budget spent: every failing client waits for the window
            wait = max(wait, 60.0 - (now - self._recent[0]))
        return wait

    def failed(self, key: str, now: float | None = None) -> float:
        """Record a failure; returns the wait it imposes on the client's next attempt."""
        now = time.monotonic() if now is None else now
        n = self._clients.get(key, (0, 0.0))[0] + 1
        wait = 0.0 if n <= self.free else min(self.backoff_max_s, 2.0 ** (n - self.free - 1))
        self._clients[key] = (n, now + wait)
        self._clients.move_to_end(key)
        while len(self._clients) > self.max_clients:
            self._clients.popitem(last=False)
        self._recent.append(now)
        self._trim(now)
        self.counts["failed"] += 1
        return wait

    def succeeded(self, key: str) -> None:
        self._clients.pop(key, None)
        self.counts["succeeded"] += 1

    def refused(self) -> None:
        self.counts["refused_429"] += 1

    @staticmethod
    def header(wait: float) -> str:
        return str(max(1, math.ceil(wait)))


__all__ = ["BodyLimit", "BodyTooLarge", "InFlight", "ServerSessions", "LoginGuard", "client_key"]
