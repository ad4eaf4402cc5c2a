"""One place that turns our Zenoh settings into a ``zenoh.Config``.

Two ways in, combinable: a full Zenoh JSON5 config file (``config_file``, what Zenoh
users already have; read with ``zenoh.Config.from_file``) and the explicit keys of the
``[zenoh]`` table (mode, endpoints, scouting, TLS paths, raw ``extra`` entries). The
explicit keys the user actually set are written on top of the file; a key left unset
(``None``) leaves the file's value alone. Without a file, unset keys take the project's
defaults (:data:`DEFAULTS`): Zenoh's own default is not loopback-only (it listens on
``tcp/[::]:0`` and scouts by multicast), which is wrong for tests and surprising on a
robot. TLS file paths go straight to Zenoh's keys (``transport/link/tls/*``), so nothing
about certificates is reinvented. See ``docs/runtime.md`` (the ``[zenoh]`` keys).
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .config import path_field
from .errors import ConfigError, without_source_locations

log = logging.getLogger("a4d_edge.zenoh_config")

MODES = ("peer", "client", "router")
TLS_PATHS = ("root_ca_certificate", "listen_certificate", "listen_private_key",
             "connect_certificate", "connect_private_key")
# What an unset key means when no config file is given (listen nowhere, no multicast).
DEFAULTS: dict[str, Any] = {
    "mode": "peer",
    "listen/endpoints": [],
    "scouting/multicast/enabled": False,
    "scouting/gossip/enabled": True,
}


@dataclass
class TlsSettings:
    """Passed through to ``transport/link/tls/<key>``; empty path / ``None`` = not set."""

    root_ca_certificate: str = path_field("")
    listen_certificate: str = path_field("")
    listen_private_key: str = path_field("")
    connect_certificate: str = path_field("")
    connect_private_key: str = path_field("")
    enable_mtls: bool | None = None
    verify_name_on_connect: bool | None = None


@dataclass
class ZenohSettings:
    """The ``[zenoh]`` table. ``None`` means "not set": the file's value, else :data:`DEFAULTS`."""

    mode: str | None = None
    listen: list[str] | None = None
    connect: list[str] | None = None
    multicast_scouting: bool | None = None
    gossip: bool | None = None
    # A Zenoh JSON5/JSON/YAML config file; written in a TOML file, relative to that file's folder
    # (a path_field of a4d_edge.config), else to the working directory.
    config_file: str = path_field("")
    # Extra raw config entries, key path → JSON5 value text, for anything not covered above.
    extra: dict[str, str] = field(default_factory=dict)
    tls: TlsSettings = field(default_factory=TlsSettings)

    def __post_init__(self) -> None:
        if isinstance(self.tls, dict):
            self.tls = TlsSettings(**self.tls)
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"zenoh.mode {self.mode!r}; expected one of {MODES}")
        for name in ("listen", "connect"):
            eps = getattr(self, name)
            if eps is not None and not (isinstance(eps, list) and all(isinstance(e, str) and "/" in e for e in eps)):
                raise ConfigError(f"zenoh.{name} must be a list of endpoints like 'tcp/127.0.0.1:7447', got {eps!r}")
        if not isinstance(self.config_file, str):
            raise ConfigError(f"zenoh.config_file must be a path string, got {self.config_file!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    def explicit(self) -> dict[str, Any]:
        """Zenoh key → value for every key the user set, in the order they are applied."""
        out: dict[str, Any] = {}
        if self.mode is not None:
            out["mode"] = self.mode
        if self.listen is not None:
            out["listen/endpoints"] = list(self.listen)
        if self.connect is not None:
            out["connect/endpoints"] = list(self.connect)
        if self.multicast_scouting is not None:
            out["scouting/multicast/enabled"] = bool(self.multicast_scouting)
        if self.gossip is not None:
            out["scouting/gossip/enabled"] = bool(self.gossip)
        tls = self.tls
        for key in TLS_PATHS:
            path = getattr(tls, key)
            if path:
                out[f"transport/link/tls/{key}"] = path
        for key in ("enable_mtls", "verify_name_on_connect"):
            value = getattr(tls, key)
            if value is not None:
                out[f"transport/link/tls/{key}"] = bool(value)
        return out


def _zenoh_message(e: Exception) -> str:
    """Zenoh's error text without the Rust source locations in it (the full text is logged at DEBUG)."""
    log.debug("zenoh error, full text: %s", e)
    return without_source_locations(str(e))


def _load_file(path_text: str):
    import zenoh

    path = Path(path_text)
    if not path.is_file():
        raise ConfigError(f"zenoh.config_file {path}: no such file (working directory {Path.cwd()})")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh.config_file {path}: not a valid Zenoh config: {_zenoh_message(e)}") from None


def build_config(s: ZenohSettings):
    """``ZenohSettings`` → ``zenoh.Config`` (imports zenoh here: callers may not need it).

    File first (if any), then the project defaults for unset keys (only without a file),
    then the explicit keys, then ``extra``: later entries win.
    """
    import zenoh

    conf = _load_file(s.config_file) if s.config_file else zenoh.Config()
    entries = {} if s.config_file else dict(DEFAULTS)
    entries.update(s.explicit())
    for key, value in entries.items():
        try:
            conf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as e:
            raise ConfigError(f"zenoh: cannot set {key} = {json.dumps(value)}: {_zenoh_message(e)}") from None
    for key, raw in s.extra.items():
        try:
            conf.insert_json5(key, raw)
        except zenoh.ZError as e:
            raise ConfigError(f"zenoh.extra[{key!r}] = {raw!r}: {_zenoh_message(e)}") from None
    if s.config_file:
        log.info("zenoh config from %s with %d explicit key(s) on top: %s", s.config_file,
                 len(entries) + len(s.extra), describe(conf))
    return conf


def open_session(conf):
    """``zenoh.open`` with its start-up failures (port in use, bad endpoint) as one clear :class:`ConfigError`."""
    import zenoh

    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ConfigError(f"zenoh could not start ({describe(conf)}): {_zenoh_message(e)}") from None


# ---------------------------------------------------------------- client sessions
#
# A command that only talks to running processes (`discover status`, `bundle push`,
# `record`, `echo`, `hz`, `top`) must never listen: the peer's or runtime's own settings
# name its listen port, which is taken while it runs ("Address already in use"). And it
# must not be a peer that listens nowhere: such a peer reaches anyone but the endpoints it
# connects to only through gossip, after `zenoh.open` has returned, so a query sent at
# once finds no queryable (or never finds it when the other side's turn to connect is
# to a peer with no locator). A *client* session routes everything through the one peer or
# router it connects to, and `open` returns once that side's declarations have arrived.

_WILDCARD_HOSTS = {"0.0.0.0": "127.0.0.1", "[::]": "[::1]", "::": "[::1]"}


def _endpoint_list(raw: Any, mode: str) -> list[str]:
    """A Zenoh ``*/endpoints`` value (a list, or a per-mode table) as a list."""
    if isinstance(raw, dict):
        raw = raw.get(mode) or []
    return [str(e) for e in raw] if isinstance(raw, list) else []


def _dialable(endpoint: str) -> str | None:
    """A listen endpoint as another process on this host dials it (wildcard host → loopback); None for port 0."""
    proto, sep, rest = endpoint.partition("/")
    if not sep:
        return None
    addr, _, meta = rest.partition("#")  # Zenoh endpoint metadata/config after '?' or '#'
    addr, q, query = addr.partition("?")
    host, _, port = addr.rpartition(":")
    if port == "0":
        return None
    host = _WILDCARD_HOSTS.get(host, host)
    return f"{proto}/{host}:{port}" + (q + query if q else "") + ("#" + meta if meta else "")


def reach_endpoints(s: ZenohSettings) -> list[str]:
    """Where a process configured with ``s`` can be reached from this host: every endpoint it
    listens on (a wildcard host as loopback), then every endpoint it connects to (a router, or
    a peer, which routes for its clients). Read from the built config, so a ``config_file`` counts."""
    conf = build_config(s)
    mode = json.loads(conf.get_json("mode") or '"peer"') or "peer"
    listen = _endpoint_list(json.loads(conf.get_json("listen/endpoints") or "[]"), mode)
    connect = _endpoint_list(json.loads(conf.get_json("connect/endpoints") or "[]"), mode)
    out: list[str] = []
    for ep in [*(d for d in map(_dialable, listen) if d), *connect]:
        if ep not in out:
            out.append(ep)
    return out


def client_settings(connect: list[str], like: ZenohSettings | None = None) -> ZenohSettings:
    """A session that never listens: Zenoh client mode on ``connect`` (tried in order, the first
    that answers carries everything), multicast scouting off; ``like``'s config file, TLS paths
    and extra keys are kept (certificates, access control), its mode and endpoints are not."""
    base = like or ZenohSettings()
    extra = {k: v for k, v in base.extra.items() if not k.startswith(("listen", "connect", "mode"))}
    return ZenohSettings(mode="client", listen=[], connect=list(connect), multicast_scouting=False,
                         gossip=False, config_file=base.config_file, extra=extra, tls=base.tls)


def open_client(connect: list[str], like: ZenohSettings | None = None, what: str = "a running runtime or peer"):
    """:func:`client_settings` opened; nothing answering on ``connect`` is one clear :class:`ConfigError`."""
    import zenoh

    if not connect:
        raise ConfigError(f"no Zenoh endpoint to reach {what} at: give --connect ENDPOINT")
    conf = build_config(client_settings(connect, like))
    try:
        return zenoh.open(conf)
    except zenoh.ZError as e:
        raise ConfigError(f"could not reach {what} at {', '.join(connect)} (is it running?): "
                          f"{_zenoh_message(e)}") from None


def describe(conf) -> str:
    """The settings that decide who can reach whom, as Zenoh will use them."""
    parts = []
    for key in ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled"):
        parts.append(f"{key}={conf.get_json(key)}")
    return " ".join(parts)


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
