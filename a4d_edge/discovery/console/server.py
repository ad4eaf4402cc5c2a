"""Serve the console from the peer: uvicorn in its own thread with its own event loop.

Why a thread and not the peer's loop: the peer has no event loop, and the console must
never delay it — a slow browser stalls one connection on the console's loop, a hundred
tabs queue for the console's few store threads, and neither holds anything the peer's
intake, labeler or publisher wait for (the store's lock is held for one short
transaction at a time). The socket is bound in :class:`ConsoleServer`'s constructor, so a
port in use, a bad address or a non-loopback bind without TLS fails before the peer starts.

Slow clients: uvicorn has no timeout on a request head, so a socket that sends half a
request line and stops would be held (and counted) for ever. :func:`timed_protocol` closes a
connection whose request head has not arrived ``header_timeout_s`` after it opened (or after
its last response), or whose body has not arrived ``body_timeout_s`` later; the limit on
requests in progress is counted by the app (``guard.InFlight``) over requests whose head
arrived, so such sockets never take a real request's place.

Large bodies: uvicorn gathers whatever the socket holds into one body message, so a
chunked body was refused only after 120 KiB. The protocol reads 8 KiB at a time and stops
reading while the app has body bytes it has not taken, so the app's limit
(``guard.BodyLimit``, 56 KiB) is crossed by at most one read: a refused body costs at most
64 KiB read.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from pathlib import Path
from typing import Any

from a4d_edge.errors import ConfigError, UserInputError

from .config import ConsoleCfg, is_loopback, parse_bind

log = logging.getLogger("a4d_edge.discovery.console")


READ_SIZE = 8 << 10  # one socket read; the body limit is enforced at most this far past its figure

SLOW_CLOSED: dict[str, int] = {"header": 0, "body": 0}  # connections closed for a slow head / body (this process)


def timed_protocol(header_timeout_s: float, body_timeout_s: float) -> type:
    """uvicorn's h11 protocol with a deadline on each request's head and body (see the module doc)."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class TimedH11Protocol(H11Protocol):
        _deadline: Any = None

        def _arm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
            self._deadline = self.loop.call_later(header_timeout_s, self._check, "header")

        def _check(self, what: str) -> None:
            self._deadline = None
            if self.transport.is_closing():
                return
            state = self.conn.their_state
            if what == "header" and state is h11.SEND_BODY:  # the head came in time: now the body's turn
                self._deadline = self.loop.call_later(body_timeout_s, self._check, "body")
                return
            if state in (h11.IDLE, h11.SEND_BODY):  # still not sent what it had to: dropped
                SLOW_CLOSED[what] += 1
                if self.cycle is not None and not self.cycle.response_complete:
                    self.cycle.disconnected = True
                    self.cycle.message_event.set()
                self.transport.close()

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            if hasattr(transport, "max_size"):  # asyncio's selector transport: read a socket 8 KiB at a time
                transport.max_size = READ_SIZE
            self._arm()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            cycle = self.cycle
            if cycle is not None and cycle.body and not cycle.response_complete:
                # body bytes the app has not taken yet: read no more until it has, so that the
                # app's body limit (guard.BodyLimit) sees each read, not 120 KiB gathered at once
                self.flow.pause_reading()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm()  # the next request on this connection gets its own deadline

        def connection_lost(self, exc: Exception | None) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None
            super().connection_lost(exc)

    return TimedH11Protocol


def announce(url: str, host: str) -> bool:
    """Say at start where the console listens: INFO on loopback, a WARNING on any other address.

    Its own function so that the warning can be tested without binding a non-loopback
    address (tests stay on 127.0.0.1). Returns whether the address is loopback.
    """
    if is_loopback(host):
        log.info("console on %s (loopback only: reachable from this machine)", url)
        return True
    log.warning("console on %s: bound to %s, NOT loopback — anyone who can reach this address can try "
                "to log in (failed logins are budgeted; docs/console.md)", url, host)
    return False


class ConsoleServer:
    """The console of one peer. ``start()`` serves in a daemon thread, ``stop()`` ends it (idempotent)."""

    def __init__(self, peer: Any, cfg: ConsoleCfg):
        from ...extras import require

        for module in ("uvicorn", "starlette", "jinja2", "multipart", "itsdangerous"):
            require(module, "the discovery console", extra="console")  # fail here, with the fix
        from .app import ConsoleApp
        if not cfg.enabled:
            raise ConfigError("console.bind is empty: no console to serve")
        self.cfg = cfg
        self.host, port = parse_bind(cfg.bind)
        cfg.check_exposure(self.host)  # ConfigError: not loopback and no TLS
        for what, path in (("tls_cert", cfg.tls_cert), ("tls_key", cfg.tls_key)):
            if path and not Path(path).is_file():
                raise ConfigError(f"console.{what}: {path} does not exist")
        secret = cfg.secret()  # ConfigError when missing: never a default
        self.app = ConsoleApp(peer, cfg, secret)
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind((self.host, port))
        except OSError as e:
            self._sock.close()
            raise UserInputError(f"console: cannot listen on {cfg.bind} ({e.strerror or e})") from None
        self._sock.listen(128)
        self._sock.setblocking(False)
        self.port = int(self._sock.getsockname()[1])
        self._server: Any = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{'https' if self.cfg.tls else 'http'}://{host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> None:
        import uvicorn

        # no limit_concurrency: uvicorn would count half-open sockets; guard.InFlight counts requests instead
        config = uvicorn.Config(self.app.asgi, log_level="warning", access_log=False, lifespan="off",
                                ws="none", timeout_keep_alive=5, timeout_graceful_shutdown=2, server_header=False,
                                http=timed_protocol(self.cfg.header_timeout_s, self.cfg.body_timeout_s),
                                ssl_certfile=self.cfg.tls_cert or None, ssl_keyfile=self.cfg.tls_key or None)
        self._server = uvicorn.Server(config)
        self.app.live.start()
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [self._sock]},
                                        name="a4d-console", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise UserInputError(f"console: the web server did not start on {self.url}")
            time.sleep(0.02)
        announce(self.url, self.host)

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.warning("console: the web server did not stop within 5 s")
            self._thread = None
        self.app.live.close()
        with contextlib.suppress(OSError):
            self._sock.close()
