"""``[console]`` of the discovery peer's TOML: where the console listens and how people log in.

The login secret has no default on purpose: a console that anyone on the network could
write to would let them label crops and push bundles to robots. ``bind`` is loopback
unless configured otherwise (see ``docs/console.md``).
"""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass

from a4d_edge.config import path_field
from a4d_edge.errors import ConfigError

MIN_SECRET_LEN = 16  # the example config, docs/console.md and this check say the same


@dataclass
class ConsoleCfg:
    bind: str = ""  # HOST:PORT (or PORT: 127.0.0.1); empty = no console
    token: str = ""  # the login secret, in the config file …
    password_env: str = ""  # … or the name of an environment variable holding it (one of the two)
    session_max_age_s: int = 12 * 3600
    secure_cookie: bool = False  # set when a TLS proxy serves the console (cookie only over https)
    store_threads: int = 4  # worker threads for store reads/writes (bounded: tabs cannot pile up threads)
    live_idle_s: float = 30.0  # the Live page's subscriptions end this long after its last viewer
    live_max_cameras: int = 64  # newest message per robot/camera, at most this many cameras kept
    status_poll_s: float = 2.0  # robots' status queries while someone watches the Live page
    max_connections: int = 256  # requests in progress (headers received) before 503; see header_timeout_s
    # A connection that has not sent its whole request head within header_timeout_s, or its body within
    # body_timeout_s more, is closed (slowloris); such sockets never count against max_connections.
    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    # HTTPS served by the console itself (both PEM files), else bind loopback or run behind a TLS proxy
    # (secure_cookie = true): any other bind is refused at start.
    tls_cert: str = path_field("")
    tls_key: str = path_field("")
    # Failed logins: per client address (IPv6 by /64) the first login_free_failures are only slowed down,
    # then the client waits 1, 2, 4 … s (at most login_backoff_max_s) and is answered 429 + Retry-After
    # meanwhile; beyond login_failures_per_minute failures overall, every client that failed waits too.
    login_free_failures: int = 3
    login_backoff_max_s: float = 300.0
    login_failures_per_minute: int = 30

    def __post_init__(self) -> None:
        if self.bind:
            host, _ = parse_bind(self.bind)  # raises ConfigError
            if self.token and self.password_env:
                raise ConfigError("console: set console.token or console.password_env, not both")
            if not self.token and not self.password_env:
                raise ConfigError("console: writes need a login and there is no default: set console.token "
                                  "or console.password_env (an environment variable holding the secret)")
            if self.token and len(self.token) < MIN_SECRET_LEN:
                raise ConfigError(f"console.token must have at least {MIN_SECRET_LEN} characters")
        if self.session_max_age_s < 60 or self.store_threads < 1 or self.live_max_cameras < 1:
            raise ConfigError("console: session_max_age_s ≥ 60, store_threads ≥ 1, live_max_cameras ≥ 1")
        if self.live_idle_s <= 0 or self.status_poll_s <= 0 or self.max_connections < 8:
            raise ConfigError("console: live_idle_s, status_poll_s > 0 and max_connections ≥ 8")
        if self.header_timeout_s <= 0 or self.body_timeout_s <= 0:
            raise ConfigError("console: header_timeout_s and body_timeout_s must be positive")
        if bool(self.tls_cert) != bool(self.tls_key):
            raise ConfigError("console: set both console.tls_cert and console.tls_key (PEM files), or neither")
        if self.login_free_failures < 0 or self.login_backoff_max_s < 1 or self.login_failures_per_minute < 1:
            raise ConfigError("console: login_free_failures ≥ 0, login_backoff_max_s ≥ 1, "
                              "login_failures_per_minute ≥ 1")
        if self.bind:
            self.check_exposure(host)  # before anything starts: one line, exit 2

    @property
    def tls(self) -> bool:
        """The console serves HTTPS itself."""
        return bool(self.tls_cert and self.tls_key)

    def check_exposure(self, host: str) -> None:
        """A bind other than loopback needs TLS here (tls_cert/tls_key) or an explicit secure_cookie (a TLS proxy)."""
        if not is_loopback(host) and not self.tls and not self.secure_cookie:
            raise ConfigError(f"console.bind {self.bind}: not loopback and no TLS — the login secret and session "
                              "cookie would cross the network in clear; set console.tls_cert and console.tls_key, "
                              "or console.secure_cookie = true behind a TLS proxy, or bind 127.0.0.1")

    @property
    def enabled(self) -> bool:
        return bool(self.bind)

    def secret(self) -> str:
        """The login secret; ConfigError when the named environment variable is unset or too short."""
        if self.token:
            return self.token
        if not self.password_env:
            raise ConfigError("console: no login secret configured (console.token or console.password_env)")
        value = os.environ.get(self.password_env, "")
        if not value:
            raise ConfigError(f"console.password_env: environment variable {self.password_env} is unset or empty")
        if len(value) < MIN_SECRET_LEN:
            raise ConfigError(f"console.password_env: the secret in {self.password_env} must have at least "
                              f"{MIN_SECRET_LEN} characters")
        return value


def parse_bind(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``[v6]:PORT`` or ``PORT`` (loopback) → (host, port); port 0 picks a free one."""
    s = str(text).strip()
    host, sep, port_text = s.rpartition(":")
    if not sep:
        host, port_text = "127.0.0.1", s
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"console.bind {text!r}: expected HOST:PORT, e.g. 127.0.0.1:8080") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"console.bind {text!r}: port must lie in 0..65535")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise ConfigError(f"console.bind {text!r}: HOST must be an IP address or localhost") from None
    return host, port


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
