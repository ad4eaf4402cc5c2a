"""One place that turns our Zenoh settings into a ``zenoh.Config``.

Zenoh's default is not loopback-only (it listens on ``tcp/[::]:0`` and scouts by
multicast), which is wrong for tests and surprising on a robot: every setting that
matters is explicit here, and TLS file paths go straight to Zenoh's own keys
(``transport/link/tls/*``) so nothing about certificates is reinvented.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

MODES = ("peer", "client", "router")


@dataclass
class TlsSettings:
    """Paths passed through to ``transport/link/tls/<key>``; empty = not set."""

    root_ca_certificate: str = ""
    listen_certificate: str = ""
    listen_private_key: str = ""
    connect_certificate: str = ""
    connect_private_key: str = ""
    enable_mtls: bool = False
    verify_name_on_connect: bool = True


@dataclass
class ZenohSettings:
    mode: str = "peer"
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = True
    # Extra raw config entries, key path → JSON5 value text, for anything not covered above.
    extra: dict[str, str] = field(default_factory=dict)
    tls: TlsSettings = field(default_factory=TlsSettings)

    def __post_init__(self):
        if isinstance(self.tls, dict):
            self.tls = TlsSettings(**self.tls)
        if self.mode not in MODES:
            raise ValueError(f"zenoh.mode {self.mode!r}; expected one of {MODES}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if not isinstance(eps, list) or not all(isinstance(e, str) and "/" in e for e in eps):
                raise ValueError(f"zenoh.{name} must be a list of endpoints like 'tcp/127.0.0.1:7447', got {eps!r}")

    def to_dict(self) -> dict:
        return asdict(self)


def build_config(s: ZenohSettings):
    """``ZenohSettings`` → ``zenoh.Config`` (imports zenoh here: callers may not need it)."""
    import zenoh

    conf = zenoh.Config()

    def put(key: str, value) -> None:
        conf.insert_json5(key, json.dumps(value))

    put("mode", s.mode)
    # Always explicit: an empty list listens nowhere (Zenoh's own default is tcp/[::]:0).
    put("listen/endpoints", list(s.listen))
    if s.connect:
        put("connect/endpoints", s.connect)
    put("scouting/multicast/enabled", bool(s.multicast_scouting))
    put("scouting/gossip/enabled", bool(s.gossip))
    tls = s.tls
    for key in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                "connect_certificate", "connect_private_key"):
        path = getattr(tls, key)
        if path:
            put(f"transport/link/tls/{key}", path)
    if tls.enable_mtls:
        put("transport/link/tls/enable_mtls", True)
    if not tls.verify_name_on_connect:
        put("transport/link/tls/verify_name_on_connect", False)
    for key, raw in s.extra.items():
        conf.insert_json5(key, raw)
    return conf


def loopback(port: int, *, listen: bool = True, mode: str = "peer", connect_ports=()) -> ZenohSettings:
    """Settings for tests and benchmarks: 127.0.0.1 only, multicast off."""
    return ZenohSettings(
        mode=mode,
        listen=[f"tcp/127.0.0.1:{port}"] if listen else [],
        connect=[f"tcp/127.0.0.1:{p}" for p in connect_ports] if connect_ports else ([] if listen else
                                                                                       [f"tcp/127.0.0.1:{port}"]),
        multicast_scouting=False,
    )


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now (for loopback endpoints)."""
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]
