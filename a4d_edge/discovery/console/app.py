"""The console's web app (Starlette): four server-rendered pages, a small JSON API, login and CSRF.

Why each safety choice (``docs/console.md``):

- every page and API call but ``/login`` and ``/static`` needs a login (crops are camera
  images of someone's workplace); the secret is compared in constant time and a wrong
  one costs the caller half a second, not the server;
- the session cookie is an opaque random id (SameSite=Strict, HttpOnly, Secure behind TLS);
  who is logged in and the CSRF token stay on the server (``guard.ServerSessions``), so a
  restart logs everyone out and the browser holds nothing readable;
- wrong secrets spend a per-client and an overall failure budget (``guard.LoginGuard``:
  back-off, then 429 with Retry-After); bodies are limited by the bytes read, chunked too;
- every POST carries the session's CSRF token (form field ``csrf`` or header
  ``X-CSRF-Token``) and, when the browser sends one, an ``Origin`` naming this host;
- the event loop never touches the store: each store call runs in a small bounded
  thread pool (``console.store_threads``), and reads that many tabs ask for at once are
  shared for a second (one store query, many answers).
"""

from __future__ import annotations

import asyncio
import collections
import functools
import hmac
import logging
import re
import secrets
import statistics
import time
from collections.abc import Awaitable, Callable
from hashlib import sha256
from typing import Any
from urllib.parse import quote, urlsplit

import anyio
import anyio.to_thread
from jinja2 import Environment, PackageLoader, select_autoescape
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from a4d_edge.errors import BundleRejected, UserInputError
from a4d_edge.schema import SEQ_MAX

from ..human import check_who
from ..store import UnknownCrop
from .backend import Conflict, ConsoleBackend, NotFound, NotInVocabulary, PushFailed
from .config import ConsoleCfg
from .guard import MAX_BODY, BodyLimit, BodyTooLarge, InFlight, LoginGuard, ServerSessions, client_key
from .live import LiveMonitor

log = logging.getLogger("a4d_edge.discovery.console")

COOKIE = "a4d_console"
LOGIN_FAIL_DELAY_S = 0.5
PAGES = (("label", "/label", "Label queue"), ("vocabulary", "/vocabulary", "Vocabulary"),
         ("bundles", "/bundles", "Bundles & fleet"), ("live", "/live", "Live"))

# Error types → HTTP status (subclasses first); never decided by message text.
_STATUS: tuple[tuple[type[BaseException], int, str], ...] = (
    (UnknownCrop, 404, "unknown_crop"), (NotFound, 404, "not_found"), (NotInVocabulary, 422, "not_in_vocabulary"),
    (Conflict, 409, "conflict"), (PushFailed, 503, "push_failed"), (BundleRejected, 409, "bundle_rejected"),
    (UserInputError, 400, "bad_request"),
)


class HTTPProblem(Exception):
    def __init__(self, status: int, kind: str, detail: str):
        super().__init__(detail)
        self.status, self.kind, self.detail = status, kind, detail


class _Shared:
    """Reads shared by concurrent requests for ``ttl`` seconds: one store query however many tabs ask."""

    def __init__(self) -> None:
        self._vals: dict[str, tuple[float, Any]] = {}
        self._locks: dict[str, asyncio.Lock] = {}

    async def get(self, key: str, ttl: float, compute: Callable[[], Awaitable[Any]]) -> Any:
        v = self._vals.get(key)
        if v is not None and time.monotonic() - v[0] < ttl:
            return v[1]
        lock = self._locks.setdefault(key, asyncio.Lock())
        async with lock:
            v = self._vals.get(key)
            if v is not None and time.monotonic() - v[0] < ttl:
                return v[1]
            val = await compute()
            self._vals[key] = (time.monotonic(), val)
            return val

    def invalidate(self, *keys: str) -> None:
        for k in keys:
            self._vals.pop(k, None)


class _Latency:
    """Request latencies (server side, first byte in to last byte out), bounded."""

    _NUM = re.compile(r"/\d+(?=[/.]|$)")

    def __init__(self, app: Any, keep: int = 4096):
        self.app = app
        self.samples: collections.deque[tuple[str, str, float]] = collections.deque(maxlen=keep)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()

        async def timed_send(message: dict) -> None:
            await send(message)
            if message["type"] == "http.response.body" and not message.get("more_body", False):
                route = self._NUM.sub("/{n}", scope["path"])
                if route.startswith("/live/"):
                    route = "/live/{robot}/{camera}.jpg"
                self.samples.append((scope["method"], route, (time.perf_counter() - t0) * 1e3))

        await self.app(scope, receive, timed_send)

    def summary(self) -> dict:
        samples = list(self.samples)
        by: dict[str, list[float]] = collections.defaultdict(list)
        for method, route, ms in samples:
            by[f"{method} {route}"].append(ms)

        def stats(xs: list[float]) -> dict:
            xs = sorted(xs)
            return {"n": len(xs), "median_ms": round(statistics.median(xs), 3) if xs else None,
                    "p90_ms": round(xs[min(len(xs) - 1, int(0.9 * len(xs)))], 3) if xs else None}

        return {**stats([s[2] for s in samples]), "by_route": {k: stats(v) for k, v in sorted(by.items())}}


class ConsoleApp:
    """The routes, bound to one peer. ``asgi`` is what uvicorn serves."""

    def __init__(self, peer: Any, cfg: ConsoleCfg, secret: str, *, live: LiveMonitor | None = None):
        self.peer = peer
        self.cfg = cfg
        self.backend = ConsoleBackend(peer)
        self.live = live or LiveMonitor(lambda: getattr(peer, "session", None), cfg)
        self._secret_digest = sha256(secret.encode()).digest()
        self._limiter = anyio.CapacityLimiter(cfg.store_threads)
        self._shared = _Shared()
        self.env = Environment(loader=PackageLoader("a4d_edge.discovery.console", "templates"),
                               autoescape=select_autoescape(["html"]), trim_blocks=True, lstrip_blocks=True)
        self.env.filters["ago"] = _ago
        self.env.filters["pct"] = _pct
        self.env.filters["pts"] = _pts
        self.env.globals["pages"] = PAGES
        self.env.globals["peer_name"] = peer.cfg.peer
        routes = [
            Route("/", self.index), Route("/login", self.login_page, methods=["GET"]),
            Route("/login", self.login, methods=["POST"]), Route("/logout", self.logout, methods=["POST"]),
            Route("/label", self.label_page), Route("/api/queue", self.api_queue),
            Route("/api/label", self.api_label, methods=["POST"]), Route("/api/undo", self.api_undo, methods=["POST"]),
            Route("/crop/{crop_id:int}.jpg", self.crop_jpeg),
            Route("/vocabulary", self.vocabulary_page), Route("/api/vocabulary", self.api_vocabulary),
            Route("/vocabulary", self.vocabulary_post, methods=["POST"]),
            Route("/bundles", self.bundles_page), Route("/bundles/fleet", self.fleet_fragment),
            Route("/api/fleet", self.api_fleet), Route("/api/bundles", self.api_bundles),
            Route("/bundles/push", self.push_post, methods=["POST"]),
            Route("/bundles/rollback", self.rollback_post, methods=["POST"]),
            Route("/live", self.live_page), Route("/api/live", self.api_live),
            Route("/live/{robot}/{camera}.jpg", self.live_jpeg),
            Route("/api/metrics", self.api_metrics),
            Mount("/static", StaticFiles(packages=[("a4d_edge.discovery.console", "static")]), name="static"),
        ]
        handlers: dict[Any, Callable] = {HTTPProblem: self._problem, UserInputError: self._problem,
                                         BodyTooLarge: self._problem}
        app = Starlette(routes=routes, exception_handlers=handlers)
        self.login_guard = LoginGuard(free=cfg.login_free_failures, backoff_max_s=cfg.login_backoff_max_s,
                                      per_minute=cfg.login_failures_per_minute)
        self.sessions = ServerSessions(app, cookie=COOKIE, max_age_s=cfg.session_max_age_s,
                                       secure=cfg.secure_cookie or cfg.tls)
        self.body_limit = BodyLimit(self.sessions, MAX_BODY)
        self.in_flight = InFlight(self.body_limit, cfg.max_connections)
        self.latency = _Latency(_SecurityHeaders(self.in_flight))
        self.asgi = self.latency

    # ------------------------------------------------------------ plumbing

    async def store(self, fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """Run a backend call in the console's bounded worker threads (never on the event loop)."""
        return await anyio.to_thread.run_sync(functools.partial(fn, *args, **kw), limiter=self._limiter)

    def _problem(self, request: Request, exc: Exception) -> Response:
        if isinstance(exc, HTTPProblem):
            status, kind, detail = exc.status, exc.kind, exc.detail
        elif isinstance(exc, BodyTooLarge):  # the socket still holds the rest: answered, then closed
            return JSONResponse({"error": "too_large", "detail": str(exc)}, status_code=413,
                                headers={"Connection": "close"})
        else:
            status, kind = next((s, k) for t, s, k in _STATUS if isinstance(exc, t))
            detail = str(exc)
        if status >= 500:
            log.warning("console %s %s: %s", request.method, request.url.path, detail)
        if _wants_json(request):
            return JSONResponse({"error": kind, "detail": detail}, status_code=status)
        return self._render(request, "error.html", {"status": status, "kind": kind, "detail": detail}, status)

    def _render(self, request: Request, name: str, ctx: dict, status: int = 200,
                headers: dict[str, str] | None = None) -> HTMLResponse:
        ctx = {"who": request.session.get("who"), "csrf": _csrf(request), "page": name.split(".")[0],
               "flash": request.session.pop("flash", None), **ctx}
        return HTMLResponse(self.env.get_template(name).render(**ctx), status_code=status, headers=headers)

    def _who(self, request: Request) -> str:
        who = request.session.get("who")
        if not who:
            raise HTTPProblem(401, "login_required", "log in first (/login)")
        return str(who)

    def _page_login(self, request: Request) -> Response | None:
        if request.session.get("who"):
            return None
        return RedirectResponse(f"/login?next={quote(request.url.path)}", status_code=303)

    async def _write(self, request: Request, *, form: bool) -> tuple[str, dict]:
        """Who is writing and the request's fields, after the login, Origin and CSRF checks (else 401/403/413)."""
        who = self._who(request)
        origin = request.headers.get("origin")
        if origin and urlsplit(origin).netloc != request.headers.get("host"):
            raise HTTPProblem(403, "bad_origin", f"cross-origin request from {origin} refused")
        if form:
            async with request.form(max_files=0, max_fields=32) as f:
                fields = {k: v for k, v in f.items() if isinstance(v, str)}
            token = fields.pop("csrf", "")
        else:
            token = request.headers.get("x-csrf-token", "")
            try:
                fields = await request.json()
            except ValueError:
                raise HTTPProblem(400, "bad_json", "the request body is not JSON") from None
            if not isinstance(fields, dict):
                raise HTTPProblem(400, "bad_json", "the request body must be a JSON object")
        expected = request.session.get("csrf", "")
        if not token or not expected or not hmac.compare_digest(str(token), str(expected)):
            raise HTTPProblem(403, "bad_csrf", "missing or wrong CSRF token: reload the page and try again")
        return who, fields

    # ------------------------------------------------------------ login

    async def index(self, request: Request) -> Response:
        return RedirectResponse("/label" if request.session.get("who") else "/login", status_code=303)

    async def login_page(self, request: Request) -> Response:
        if request.session.get("who"):
            return RedirectResponse("/label", status_code=303)
        return self._render(request, "login.html", {"next": _safe_next(request.query_params.get("next")),
                                                    "error": None, "name": ""})

    async def login(self, request: Request) -> Response:
        async with request.form(max_files=0, max_fields=8) as f:
            fields = {k: v for k, v in f.items() if isinstance(v, str)}
        nxt = _safe_next(fields.get("next"))
        expected = request.session.get("csrf", "")
        token = fields.get("csrf", "")
        if not token or not expected or not hmac.compare_digest(token, expected):
            raise HTTPProblem(403, "bad_csrf", "missing or wrong CSRF token: reload the login page")
        name = fields.get("who", "").strip()
        client = client_key(request.client.host if request.client else None)
        wait = self.login_guard.retry_after(client)
        if wait > 0:  # the budget is spent: not even checked
            self.login_guard.refused()
            retry = LoginGuard.header(wait)
            return self._render(request, "login.html", {"next": nxt, "name": name,
                                                        "error": f"too many failed logins: try again in {retry} s"},
                                429, headers={"Retry-After": retry})
        given = sha256(fields.get("secret", "").encode()).digest()
        if not hmac.compare_digest(given, self._secret_digest):  # constant time
            held = self.login_guard.failed(client)
            await asyncio.sleep(LOGIN_FAIL_DELAY_S)
            log.warning("console: failed login as %r from %s%s", name[:64], client,
                        f" (next attempt checked in {held:g} s)" if held else "")
            return self._render(request, "login.html", {"next": nxt, "error": "wrong token or password",
                                                        "name": name}, 401)
        self.login_guard.succeeded(client)
        try:
            who = check_who(name)
        except UserInputError as e:
            return self._render(request, "login.html", {"next": nxt, "error": str(e), "name": name}, 400)
        request.session.clear()
        request.session["who"] = who
        request.session["csrf"] = secrets.token_urlsafe(32)
        log.info("console: %s logged in", who)
        return RedirectResponse(nxt, status_code=303)

    async def logout(self, request: Request) -> Response:
        await self._write(request, form=True)
        request.session.clear()
        return RedirectResponse("/login", status_code=303)

    # ------------------------------------------------------------ label queue

    async def label_page(self, request: Request) -> Response:
        return self._page_login(request) or self._render(request, "label.html", {"needed": self.backend.min_labels})

    async def api_queue(self, request: Request) -> Response:
        self._who(request)
        q = request.query_params
        try:
            n = int(q.get("n", "8"))
        except ValueError:
            raise HTTPProblem(400, "bad_request", "n must be an integer") from None
        exclude = [k for k in q.get("exclude", "").split(",") if k][:500]
        return _json(await self.store(self.backend.queue, n, exclude))

    async def api_label(self, request: Request) -> Response:
        who, f = await self._write(request, form=False)
        out = await self.store(self.backend.add_label, who, f.get("crop_id"), f.get("affordance"), f.get("value"),
                               f.get("think_ms"))
        self._shared.invalidate("vocabulary")
        return _json(out)

    async def api_undo(self, request: Request) -> Response:
        who, f = await self._write(request, form=False)
        out = await self.store(self.backend.undo, who, f.get("label_id"))
        self._shared.invalidate("vocabulary")
        return _json(out)

    async def crop_jpeg(self, request: Request) -> Response:
        self._who(request)
        crop_id = request.path_params["crop_id"]
        if not 0 <= crop_id <= SEQ_MAX:  # no such row can exist (SQLite integers are 64-bit)
            raise HTTPProblem(404, "unknown_crop", "no such crop")
        data = await self.store(self.backend.crop_jpeg, crop_id)
        # a crop id is never reused (AUTOINCREMENT), so its bytes never change
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=86400"})

    # ------------------------------------------------------------ vocabulary

    async def _vocabulary(self) -> dict:
        return await self._shared.get("vocabulary", 1.0, lambda: self.store(self.backend.vocabulary))

    async def vocabulary_page(self, request: Request) -> Response:
        return self._page_login(request) or self._render(request, "vocabulary.html", await self._vocabulary())

    async def api_vocabulary(self, request: Request) -> Response:
        self._who(request)
        return _json(await self._vocabulary())

    async def vocabulary_post(self, request: Request) -> Response:
        who, f = await self._write(request, form=True)
        out = await self.store(self.backend.curate, who, f.get("action", ""), f.get("name"),
                               f.get("target") or None)
        self._shared.invalidate("vocabulary")
        if _wants_json(request):
            return _json(out)
        msg = f"{out['action']} {out['name']}" + (f" → {out['target']}" if out.get("target") else "")
        if out.get("labels_copied"):
            msg += f" ({out['labels_copied']} labels copied)"
        request.session["flash"] = msg
        return RedirectResponse("/vocabulary", status_code=303)

    # ------------------------------------------------------------ bundles and fleet

    async def _fleet(self) -> dict:
        return await self._shared.get("fleet", 0.5, lambda: self.store(self.backend.fleet))

    async def _bundles(self) -> dict:
        return await self._shared.get("bundles", 1.0, lambda: self.store(self.backend.bundles))

    async def bundles_page(self, request: Request) -> Response:
        return self._page_login(request) or self._render(
            request, "bundles.html", {**await self._bundles(), "fleet": await self._fleet()})

    async def fleet_fragment(self, request: Request) -> Response:
        self._who(request)
        return HTMLResponse(self.env.get_template("_fleet.html").render(fleet=await self._fleet()),
                            headers={"Cache-Control": "no-store"})

    async def api_fleet(self, request: Request) -> Response:
        self._who(request)
        return _json(await self._fleet())

    async def api_bundles(self, request: Request) -> Response:
        self._who(request)
        return _json(await self._bundles())

    async def push_post(self, request: Request) -> Response:
        who, f = await self._write(request, form=True)
        out = await self.store(self.backend.push, who, f.get("bundle_id"))
        self._shared.invalidate("bundles", "fleet")
        request.session["flash"] = f"pushed bundle v{out['version']} ({out['pushed']})"
        return _json(out) if _wants_json(request) else RedirectResponse("/bundles", status_code=303)

    async def rollback_post(self, request: Request) -> Response:
        who, f = await self._write(request, form=True)
        out = await self.store(self.backend.rollback, who, f.get("bundle_id"))
        self._shared.invalidate("bundles", "fleet")
        request.session["flash"] = (f"signed rollback to v{out['version']} ({out['rollback']})"
                                    + ("" if out["pushed"] else "; push failed, robots get it by query"))
        return _json(out) if _wants_json(request) else RedirectResponse("/bundles", status_code=303)

    # ------------------------------------------------------------ live

    async def live_page(self, request: Request) -> Response:
        if (r := self._page_login(request)) is not None:
            return r
        self.live.touch()
        return self._render(request, "live.html", {"live": await self.store(self.live.snapshot)})

    async def api_live(self, request: Request) -> Response:
        self._who(request)
        self.live.touch()
        return _json(await self.store(self.live.snapshot))

    async def live_jpeg(self, request: Request) -> Response:
        self._who(request)
        self.live.touch()
        data = await self.store(self.live.annotated_jpeg, request.path_params["robot"], request.path_params["camera"])
        if data is None:
            raise HTTPProblem(404, "not_found", "no message from that robot/camera yet")
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    async def api_metrics(self, request: Request) -> Response:
        self._who(request)
        return _json({"latency": self.latency.summary(), "live": dict(self.live.counters),
                      "guard": {"login": dict(self.login_guard.counts), "sessions": len(self.sessions),
                                "body_refused": self.body_limit.refused,
                                "body_max_read_at_refusal": self.body_limit.max_read_at_refusal,
                                "in_flight_refused": self.in_flight.refused}})


class _SecurityHeaders:
    """No framing, no foreign scripts, no caching of pages (crops set their own cache header)."""

    CSP = ("default-src 'self'; img-src 'self' data:; script-src 'self'; style-src 'self'; "
           "frame-ancestors 'none'; form-action 'self'; base-uri 'none'")

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        async def send_with_headers(message: dict) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                names = {k.lower() for k, _ in headers}
                extra = [(b"content-security-policy", self.CSP.encode()), (b"x-frame-options", b"DENY"),
                         (b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"same-origin")]
                if b"cache-control" not in names:
                    extra.append((b"cache-control", b"no-store"))
                message = {**message, "headers": headers + extra}
            await send(message)

        await self.app(scope, receive, send_with_headers)


# ---------------------------------------------------------------- helpers

def _csrf(request: Request) -> str:
    token = request.session.get("csrf")
    if not token:
        token = request.session["csrf"] = secrets.token_urlsafe(32)
    return str(token)


def _wants_json(request: Request) -> bool:
    return request.url.path.startswith("/api/") or "application/json" in request.headers.get("accept", "")


def _safe_next(nxt: str | None) -> str:
    """Only a path on this site (never ``//host`` or a scheme): no open redirect after login."""
    if not nxt or not nxt.startswith("/") or nxt.startswith("//") or "\\" in nxt:
        return "/label"
    return nxt


def _json(obj: Any) -> JSONResponse:
    return JSONResponse(obj, headers={"Cache-Control": "no-store"})


def _ago(ns: Any) -> str:
    if not ns:
        return "—"
    s = max(0.0, (time.time_ns() - int(ns)) / 1e9)
    if s < 90:
        return f"{s:.0f} s ago"
    if s < 5400:
        return f"{s / 60:.0f} min ago"
    if s < 129600:
        return f"{s / 3600:.1f} h ago"
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(int(ns) / 1e9))


def _pct(x: Any) -> str:
    return "n/a" if x is None else f"{100 * float(x):.1f}"


def _pts(x: Any) -> str:
    return "n/a" if x is None else f"{float(x):+.1f}"
