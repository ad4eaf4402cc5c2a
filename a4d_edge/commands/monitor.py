"""``a4d-edge echo KEY``, ``a4d-edge hz KEY``, ``a4d-edge top``: see what flows on the network.

The project's ``ros2 topic echo`` / ``ros2 topic hz`` and a live fleet view. Each opens a Zenoh
client session that never listens (:func:`a4d_edge.zenoh_config.open_client`), decodes the
project's messages by their key (:func:`classify`: affordance, uncertain crops with their
attachment, resolutions, acks, ROIs, frames, discovery requests, bundles; the status
queryables are queried), checks each against :mod:`a4d_edge.schema` and prints it. Lean: the
standard library, zenoh and the project's lean modules only (a robot runs these).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import re
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from a4d_edge import contract as C

from .cliutil import add_connect_args, add_parser, connect_endpoints, open_zenoh

# KEY shorthands: a kind name instead of a key expression, filled with --robot / --camera / --peer.
SHORTHANDS: dict[str, Callable[[str, str, str], str]] = {  # (robot, camera, peer) → key, from the contract module
    "affordance": lambda r, c, p: C.affordance_key(r, c),
    "uncertain": lambda r, c, p: C.uncertain_key(r, c),
    "resolution": lambda r, c, p: C.resolution_key(r, c),
    "ack": lambda r, c, p: C.ack_key(r),
    "status": lambda r, c, p: C.status_key(r),
    "image": lambda r, c, p: C.image_key(r, c),
    "rois": lambda r, c, p: C.rois_key(r, c),
    "request": lambda r, c, p: C.discovery_request_key(r, c),
    "alive": lambda r, c, p: C.alive_key(r),
    "bundle": lambda r, c, p: C.bundle_key(p, "**"),
    "peer_status": lambda r, c, p: C.peer_status_key(p),
    "peer_alive": lambda r, c, p: C.peer_alive_key(p),
}


def register(sub: Any) -> None:
    e = add_parser(sub, "echo", help="print the project's messages on a key as they arrive (like ros2 topic echo)",
                   description=_KEY_HELP)
    _key_args(e)
    e.add_argument("--full", action="store_true",
                   help="print long arrays (embeddings, probabilities) whole instead of their first 8 entries")
    e.add_argument("--period", type=float, default=1.0,
                   help="seconds between queries when KEY is a status queryable")
    _common_args(e)
    e.set_defaults(func=_echo)
    h = add_parser(sub, "hz", help="rates and latencies of the messages on a key (like ros2 topic hz)",
                   description=_KEY_HELP)
    _key_args(h)
    h.add_argument("--window", type=int, default=10000, help="messages per key the statistics are computed over")
    h.add_argument("--period", type=float, default=1.0, help="seconds between reports")
    _common_args(h)
    h.set_defaults(func=_hz)
    t = add_parser(sub, "top", help="live view of every runtime and discovery peer that answers (liveliness + status)")
    t.add_argument("--period", type=float, default=1.0, help="seconds between refreshes")
    t.add_argument("--timeout", type=float, default=1.0, help="seconds each status query waits for replies")
    _common_args(t, count="stop after this many refreshes (default 0: until Ctrl-C or --duration)")
    t.set_defaults(func=_top)


_KEY_HELP = (f"KEY is a Zenoh key expression (wildcards allowed, e.g. '{C.affordance_key('*', '*')}') or a kind: "
             + ", ".join(SHORTHANDS) + " (filled in with --robot, --camera, --peer). Status keys are queried "
             "every --period; alive keys print tokens appearing and going.")


def _key_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("key", metavar="KEY", help="a key expression or a kind (" + ", ".join(SHORTHANDS) + ")")
    p.add_argument("--robot", default="*", help="robot name for a kind KEY (* = every robot)")
    p.add_argument("--camera", default="*", help="camera name for a kind KEY (* = every camera)")
    p.add_argument("--peer", default="*", help="discovery peer name for a kind KEY (* = every peer)")


def _common_args(p: argparse.ArgumentParser, count: str | None = None) -> None:
    p.add_argument("--json", action="store_true", help="one JSON object per line, for scripts")
    p.add_argument("--count", type=int, default=0,
                   help=count or "stop after this many messages (default 0: no limit); exit 2 if --duration ends first")
    p.add_argument("--duration", type=float, default=0.0,
                   help="stop after this many seconds (default 0: until Ctrl-C or --count)")
    add_connect_args(p, "a runtime, a discovery peer")


def resolve_key(args: argparse.Namespace) -> str:
    from ..errors import UserInputError

    key = str(args.key).strip().strip("/")
    if key in SHORTHANDS:
        return SHORTHANDS[key](args.robot, args.camera, args.peer)
    if "/" not in key and key not in ("**", "*"):
        raise UserInputError(f"KEY {args.key!r} is neither a key expression (a4d/...) nor one of "
                             f"{', '.join(SHORTHANDS)}")
    return key


# ---------------------------------------------------------------- decoding

@dataclass
class Kind:
    name: str  # affordance, uncertain, ..., or "unknown"
    schema: str | None  # the a4d_edge.schema name its JSON is checked against
    json_in: str = "payload"  # where the message's JSON is: payload, attachment, bundle, none
    query: bool = False  # a queryable (status): queried, not subscribed
    liveliness: bool = False


def classify(key: str) -> Kind:
    """What a concrete key (or a key expression's shape) carries, from docs/design.md §6."""
    from .. import schema as S

    p = key.split("/")
    if len(p) >= 3 and p[0] == "a4d" and p[1] == "discovery":
        if len(p) >= 4 and p[3] == "bundle":
            return Kind("bundle", S.MANIFEST, "bundle")
        if len(p) == 4 and p[3] == "status":
            return Kind("peer_status", S.PEER_STATUS, query=True)
        if len(p) == 4 and p[3] == "alive":
            return Kind("peer_alive", None, "none", liveliness=True)
    if len(p) == 4 and p[0] == "a4d":
        if p[2] == "affordance":
            return Kind("affordance", S.AFFORDANCE)
        if p[2] == "uncertain":
            return Kind("uncertain", S.UNCERTAIN, "attachment")
        if p[2] == "resolution":
            return Kind("resolution", S.RESOLUTION)
        if p[2] == "runtime" and p[3] == "ack":
            return Kind("ack", S.ACK)
        if p[2] == "runtime" and p[3] == "status":
            return Kind("status", S.STATUS, query=True)
        if p[2] == "runtime" and p[3] == "alive":
            return Kind("alive", None, "none", liveliness=True)
    if len(p) == 5 and p[0] == "a4d" and p[2] == "camera" and p[4] in ("image", "rois"):
        return Kind("image", S.IMAGE_META, "attachment") if p[4] == "image" else Kind("rois", S.ROIS)
    if len(p) == 5 and p[0] == "a4d" and p[2:4] == ["discovery", "request"]:
        return Kind("request", S.DISCOVERY_REQUEST)
    return Kind("unknown", None)


def decode(key: str, payload: bytes, attachment: bytes | None, received_ns: int | None = None) -> dict[str, Any]:
    """One sample as a record: key, kind, schema, the decoded message, whether it is valid (and why not),
    payload size, stamp_ns and the receive time."""
    from .. import schema as S

    kind = classify(key)
    rec: dict[str, Any] = {"key": key, "kind": kind.name, "schema": kind.schema, "bytes": len(payload),
                           "received_ns": received_ns if received_ns is not None else time.time_ns(),
                           "message": None, "valid": None, "error": None}
    try:
        if kind.json_in == "payload":
            rec["message"] = json.loads(payload)
        elif kind.json_in == "attachment":
            rec["message"] = json.loads(attachment) if attachment else ({} if kind.name == "image" else None)
            rec["payload"] = _payload_info(payload)
        elif kind.json_in == "bundle":
            from .. import bundle

            files = bundle.unpack(payload)
            rec["message"] = json.loads(files[bundle.MANIFEST])
            rec["payload"] = {"files": sorted(files), "bytes": len(payload)}
    except Exception as e:  # noqa: BLE001 - a message we cannot decode is shown as such, never a crash
        rec["valid"], rec["error"] = False, f"cannot decode: {type(e).__name__}: {_short(str(e))}"
        if kind.json_in == "payload":
            rec["payload"] = _payload_info(payload)
        return rec
    if rec["message"] is None and kind.json_in == "attachment":
        rec["valid"], rec["error"] = False, "no attachment"
    elif kind.schema is not None:
        try:
            S.validate(kind.schema, rec["message"])
            rec["valid"] = True
        except S.SchemaError as e:
            rec["valid"], rec["error"] = False, str(e)
    msg = rec["message"]
    stamp = msg.get("stamp_ns") if isinstance(msg, dict) else None
    rec["stamp_ns"] = stamp if isinstance(stamp, int) and not isinstance(stamp, bool) and stamp > 0 else None
    return rec


def _payload_info(payload: bytes) -> dict[str, Any]:
    head = payload[:8]
    enc = ("jpeg" if head[:3] == b"\xff\xd8\xff" else "png" if head == b"\x89PNG\r\n\x1a\n" else "bytes")
    return {"encoding": enc, "bytes": len(payload)}


def _short(text: str, n: int = 200) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


# ---------------------------------------------------------------- YAML-like rendering (ros2 topic echo)

_PLAIN = re.compile(r"[A-Za-z0-9_./@+-][A-Za-z0-9_./@+: -]*")
_RESERVED = {"null", "true", "false", "yes", "no", "on", "off", "~", ""}


def _scalar(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else json.dumps(v)
    if isinstance(v, int):
        return str(v)
    s = str(v)
    if _PLAIN.fullmatch(s) and s.lower() not in _RESERVED and not s.endswith((" ", ":")) and ": " not in s \
            and not _looks_numeric(s):
        return s
    return json.dumps(s, ensure_ascii=False)


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def _is_scalar(v: Any) -> bool:
    return not isinstance(v, (dict, list))


def to_yaml(v: Any, full: bool = False, indent: int = 0, max_items: int = 8) -> list[str]:
    """Block YAML lines for a decoded message; lists of scalars flow style, cut to ``max_items`` unless ``full``."""
    pad = " " * indent
    lines: list[str] = []
    if isinstance(v, dict):
        if not v:
            return [pad + "{}"]
        for k, x in v.items():
            key = _scalar(str(k))
            if _is_scalar(x) or (isinstance(x, (dict, list)) and not x) or _flow_list(x):
                lines.append(f"{pad}{key}: {_inline(x, full, max_items)}")
            else:
                lines.append(f"{pad}{key}:")
                lines += to_yaml(x, full, indent + 2, max_items)
        return lines
    if isinstance(v, list):
        if _flow_list(v) or not v:
            return [pad + _inline(v, full, max_items)]
        shown = v if full or len(v) <= 64 else v[:64]
        for x in shown:
            sub = to_yaml(x, full, indent + 2, max_items)
            lines.append(pad + "- " + sub[0].lstrip())
            lines += sub[1:]
        if len(shown) < len(v):
            lines.append(f"{pad}# ... {len(v) - len(shown)} more items (--full)")
        return lines
    return [pad + _scalar(v)]


def _flow_list(v: Any) -> bool:
    return isinstance(v, list) and all(_is_scalar(x) or (isinstance(x, list) and all(map(_is_scalar, x)))
                                       for x in v)


def _inline(v: Any, full: bool, max_items: int) -> str:
    if isinstance(v, dict):
        return "{}"
    if isinstance(v, list):
        items = v if full or len(v) <= max_items else v[:max_items]
        text = ", ".join(_inline(x, full, max_items) for x in items)
        return f"[{text}, ...]  # {len(v)} items" if len(items) < len(v) else f"[{text}]"
    return _scalar(v)


def render(rec: dict[str, Any], full: bool = False) -> str:
    """A record as ``ros2 topic echo`` prints a message: a comment line, the fields, ``---``."""
    head = f"# {rec['key']}"
    if rec.get("schema"):
        head += f"  {rec['schema']}"
    head += f"  ({_size(rec['bytes'])})"
    if rec.get("valid") is False:
        head += f"  INVALID: {rec['error']}"
    lines = [head]
    if rec.get("payload"):
        p = rec["payload"]
        lines.append("# payload: " + ", ".join(f"{k} {v if k != 'bytes' else _size(v)}" for k, v in p.items()
                                               if k != "files") + (f", files {p['files']}" if "files" in p else ""))
    if rec.get("message") is not None:
        lines += to_yaml(rec["message"], full)
    lines.append("---")
    return "\n".join(lines)


def _size(n: int) -> str:
    return f"{n} B" if n < 1024 else f"{n / 1024:.1f} KiB" if n < 1 << 20 else f"{n / (1 << 20):.1f} MiB"


# ---------------------------------------------------------------- the loop every command shares

class Inbox:
    """Zenoh callbacks only append here (never block a receive thread); the command's thread reads."""

    def __init__(self) -> None:
        self.q: queue.SimpleQueue[tuple[str, bytes, bytes | None, int, str]] = queue.SimpleQueue()

    def on_sample(self, sample: Any) -> None:
        att = None if sample.attachment is None else sample.attachment.to_bytes()
        self.q.put((str(sample.key_expr), sample.payload.to_bytes(), att, time.time_ns(), str(sample.kind)))


@dataclass
class Bounds:
    count: int
    duration: float
    started: float = field(default_factory=time.monotonic)

    def left(self) -> float:
        return math.inf if self.duration <= 0 else self.duration - (time.monotonic() - self.started)

    def over(self, n: int) -> bool:
        return (self.count > 0 and n >= self.count) or self.left() <= 0


def _check_bounds(args: argparse.Namespace) -> Bounds:
    from ..errors import UserInputError

    if args.count < 0 or args.duration < 0 or getattr(args, "period", 1.0) <= 0:
        raise UserInputError("--count and --duration must be >= 0, --period > 0")
    return Bounds(args.count, args.duration)


def _short_of(args: argparse.Namespace, n: int, what: str, key: str) -> int:
    """Exit status when the bounds ended: 0, or a one-line error when --count was not reached (or
    nothing arrived at all within --duration)."""
    from ..errors import UserInputError

    if args.count > 0 and n < args.count:
        raise UserInputError(f"{n} of {args.count} {what} on {key} within {args.duration:g} s")
    if args.count == 0 and args.duration > 0 and n == 0:
        raise UserInputError(f"no {what} on {key} within {args.duration:g} s")
    return 0


def _emit(line: str) -> None:
    print(line, flush=True)


def _query_loop(session: Any, key: str, period: float, timeout: float, bounds: Bounds,
                on_reply: Callable[[str, bytes, bytes | None, int], None], counted: Callable[[], int]) -> None:
    """Query ``key`` every ``period`` until the bounds end; each reply goes to ``on_reply``."""
    while not bounds.over(counted()):
        t0 = time.monotonic()
        for r in session.get(key, timeout=max(0.05, min(timeout, bounds.left()))):
            if r.ok is not None:
                att = None if r.ok.attachment is None else r.ok.attachment.to_bytes()
                on_reply(str(r.ok.key_expr), r.ok.payload.to_bytes(), att, time.time_ns())
                if bounds.over(counted()):
                    return
        wait = min(period - (time.monotonic() - t0), bounds.left())
        if wait > 0:
            time.sleep(wait)  # the period between two queries of a status queryable


# ---------------------------------------------------------------- echo

def _echo(args: argparse.Namespace) -> int:
    key = resolve_key(args)
    bounds = _check_bounds(args)
    kind = classify(key)
    session = open_zenoh(connect_endpoints(args))
    n = 0

    def show(k: str, payload: bytes, att: bytes | None, recv: int) -> None:
        nonlocal n
        rec = decode(k, payload, att, recv)
        n += 1
        _emit(json.dumps(rec, default=str) if args.json else render(rec, args.full))

    try:
        if kind.query:
            _query_loop(session, key, args.period, max(args.period, 1.0), bounds, show, lambda: n)
        else:
            inbox = Inbox()
            if kind.liveliness:
                sub = session.liveliness().declare_subscriber(key, inbox.on_sample, history=True)
            else:
                sub = session.declare_subscriber(key, inbox.on_sample)
            while not bounds.over(n):
                try:
                    k, payload, att, recv, sk = inbox.q.get(timeout=min(0.2, max(0.01, bounds.left())))
                except queue.Empty:
                    continue
                if kind.liveliness:
                    n += 1
                    state = "gone" if "DELETE" in sk else "alive"
                    _emit(json.dumps({"key": k, "liveliness": state, "received_ns": recv}) if args.json
                          else f"# {k}\nliveliness: {state}\n---")
                else:
                    show(k, payload, att, recv)
            del sub
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()
    return _short_of(args, n, "messages", key)


# ---------------------------------------------------------------- hz

class RateStats:
    """Inter-arrival times, latencies (receipt − stamp_ns) and sizes of one key over a window."""

    def __init__(self, window: int) -> None:
        self.count = 0
        self.last_ns: int | None = None
        self.intervals: deque[float] = deque(maxlen=max(1, window))
        self.latencies: deque[float] = deque(maxlen=max(1, window))
        self.sizes: deque[int] = deque(maxlen=max(1, window))
        self.runtime_ms: deque[float] = deque(maxlen=max(1, window))
        self.new = 0

    def add(self, rec: dict[str, Any]) -> None:
        t = int(rec["received_ns"])
        if self.last_ns is not None:
            self.intervals.append((t - self.last_ns) / 1e9)
        self.last_ns = t
        self.count += 1
        self.new += 1
        self.sizes.append(int(rec["bytes"]))
        if rec.get("stamp_ns"):
            self.latencies.append((t - int(rec["stamp_ns"])) / 1e6)
        msg = rec.get("message")
        total = (msg.get("timings_ms") or {}).get("total") if isinstance(msg, dict) else None
        if isinstance(total, (int, float)) and not isinstance(total, bool):
            self.runtime_ms.append(float(total))

    def report(self, key: str) -> dict[str, Any]:
        iv = list(self.intervals)
        out: dict[str, Any] = {"key": key, "count": self.count, "window": len(iv)}
        if iv:
            mean = sum(iv) / len(iv)
            out.update(rate_hz=(1.0 / mean) if mean > 0 else None, min_s=min(iv), max_s=max(iv),
                       std_s=math.sqrt(sum((x - mean) ** 2 for x in iv) / len(iv)))
        else:
            out.update(rate_hz=None, min_s=None, max_s=None, std_s=None)
        out["latency_ms"] = _dist(self.latencies)
        out["runtime_total_ms"] = _dist(self.runtime_ms)
        out["bytes_mean"] = sum(self.sizes) / len(self.sizes) if self.sizes else None
        return out


def _dist(values: deque[float]) -> dict[str, float] | None:
    if not values:
        return None
    v = sorted(values)

    def q(p: float) -> float:
        return v[min(len(v) - 1, max(0, math.ceil(p * len(v)) - 1))]

    return {"mean": sum(v) / len(v), "min": v[0], "p50": q(0.5), "p99": q(0.99), "max": v[-1], "n": len(v)}


def format_report(r: dict[str, Any]) -> str:
    """``ros2 topic hz``'s lines for one key, plus latency (from stamp_ns) where the messages carry it."""
    lines = [f"{r['key']}:"]
    if r["rate_hz"] is None:
        lines.append(f"\t{r['count']} message(s): no rate yet (needs two)")
    else:
        lines.append(f"\taverage rate: {r['rate_hz']:.3f}")
        lines.append(f"\t\tmin: {r['min_s']:.3f}s max: {r['max_s']:.3f}s std dev: {r['std_s']:.5f}s "
                     f"window: {r['window'] + 1}")
    for name, label in (("latency_ms", "latency (receipt - stamp_ns)"), ("runtime_total_ms", "runtime total")):
        d = r.get(name)
        if d:
            lines.append(f"\t{label}: mean {d['mean']:.2f} ms, p50 {d['p50']:.2f}, p99 {d['p99']:.2f}, "
                         f"max {d['max']:.2f} ms (n {d['n']})")
    if r.get("bytes_mean") is not None:
        lines.append(f"\tsize: mean {_size(int(r['bytes_mean']))}")
    return "\n".join(lines)


def _hz(args: argparse.Namespace) -> int:
    key = resolve_key(args)
    bounds = _check_bounds(args)
    kind = classify(key)
    session = open_zenoh(connect_endpoints(args))
    stats: dict[str, RateStats] = {}
    n = 0

    def add(k: str, payload: bytes, att: bytes | None, recv: int) -> None:
        nonlocal n
        n += 1
        stats.setdefault(k, RateStats(args.window)).add(decode(k, payload, att, recv))

    def report(final: bool) -> None:
        for k in sorted(stats):
            st = stats[k]
            if not st.new and not final:
                continue
            st.new = 0
            r = st.report(k)
            if args.json:
                _emit(json.dumps({**r, "final": final}))
            else:
                _emit(format_report(r))

    try:
        if kind.query:
            _query_loop(session, key, args.period, max(args.period, 1.0), bounds, add, lambda: n)
        else:
            inbox = Inbox()
            sub = session.declare_subscriber(key, inbox.on_sample)
            next_report = time.monotonic() + args.period
            while not bounds.over(n):
                try:
                    k, payload, att, recv, _ = inbox.q.get(timeout=min(0.1, max(0.01, bounds.left())))
                    add(k, payload, att, recv)
                except queue.Empty:
                    pass
                if time.monotonic() >= next_report:
                    report(False)
                    next_report = time.monotonic() + args.period
            del sub
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
    report(True)
    if not stats and not args.json:
        print(f"no messages on {key}", file=sys.stderr)
    return _short_of(args, n, "messages", key)


# ---------------------------------------------------------------- top

def _replies(session: Any, key: str, timeout: float, liveliness: bool = False) -> list[tuple[str, bytes]]:
    getter = session.liveliness().get if liveliness else session.get
    out = []
    for r in getter(key, timeout=timeout):
        if r.ok is not None:
            out.append((str(r.ok.key_expr), b"" if liveliness else r.ok.payload.to_bytes()))
    return out


def snapshot(session: Any, timeout: float = 1.0) -> dict[str, Any]:
    """Every runtime and peer that answers: liveliness tokens and the status queryables' replies."""
    from .. import contract

    def status_of(items: list[tuple[str, bytes]], schema_name: str) -> dict[str, Any]:
        out = {}
        for k, payload in items:
            rec = decode(k, payload, None)
            out[k.split("/")[2 if schema_name == "peer" else 1]] = rec
        return out

    alive_rt = {k.split("/")[1] for k, _ in _replies(session, contract.ALL_RUNTIMES_ALIVE, timeout, True)}
    alive_peers = {k.split("/")[2] for k, _ in _replies(session, f"{contract.DISCOVERY}/*/alive", timeout, True)}
    rt = status_of(_replies(session, C.status_key("*"), timeout), "runtime")
    peers = status_of(_replies(session, f"{contract.DISCOVERY}/*/status", timeout), "peer")
    runtimes = [{"robot": r, "alive": r in alive_rt, "status": rt[r]["message"] if r in rt else None,
                 "valid": rt[r]["valid"] if r in rt else None} for r in sorted(alive_rt | set(rt))]
    peer_rows = [{"peer": p, "alive": p in alive_peers, "status": peers[p]["message"] if p in peers else None,
                  "valid": peers[p]["valid"] if p in peers else None} for p in sorted(alive_peers | set(peers))]
    return {"time_ns": time.time_ns(), "runtimes": runtimes, "peers": peer_rows}


def _num(v: Any, fmt: str = "{:.1f}") -> str:
    return "-" if v is None else fmt.format(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def format_top(snap: dict[str, Any]) -> str:
    """The snapshot as two tables: runtimes (one row per camera) and discovery peers."""
    rows: list[tuple[str, ...]] = [("ROBOT", "UP s", "BUNDLE", "CAMERA", "IN Hz", "OUT Hz", "FRAMES", "STALE",
                                    "ERR", "p50 ms", "p99 ms", "UNCERT sent/drop", "SWAPS ok/no")]
    for r in snap["runtimes"]:
        st = r["status"]
        if not isinstance(st, dict):
            rows.append((r["robot"], "-", "(no status reply)", "", "", "", "", "", "", "", "", "", ""))
            continue
        act, lat = st.get("active") or {}, st.get("latency_ms") or {}
        unc, sw = st.get("uncertain") or {}, st.get("swaps") or {}
        bundle = f"v{act.get('version')} {str(act.get('id', ''))[:10]}"
        common = (_num(lat.get("p50")), _num(lat.get("p99")), f"{unc.get('sent', '-')}/{unc.get('dropped', '-')}",
                  f"{sw.get('accepted', '-')}/{sw.get('rejected', '-')}")
        cams = st.get("cameras") or {}
        if not cams:
            rows.append((r["robot"], _num(st.get("uptime_s")), bundle, "-", "", "", "", "", "", *common))
        for i, (cam, c) in enumerate(sorted(cams.items())):
            c = c if isinstance(c, dict) else {}
            rows.append((r["robot"] if i == 0 else "", _num(st.get("uptime_s")) if i == 0 else "",
                         bundle if i == 0 else "", cam, _num(c.get("in_hz")), _num(c.get("out_hz")),
                         _num(c.get("frames_out"), "{}"), _num(c.get("stale_skipped"), "{}"),
                         _num(c.get("errors"), "{}"), *(common if i == 0 else ("", "", "", ""))))
    if not snap["runtimes"]:
        rows.append(("(none answered)", *[""] * (len(rows[0]) - 1)))
    lines = [f"{len(snap['runtimes'])} runtime(s), {len(snap['peers'])} discovery peer(s) at "
             f"{time.strftime('%H:%M:%S', time.localtime(snap['time_ns'] / 1e9))}", "", *_table(rows)]
    prow: list[tuple[str, ...]] = [("PEER", "UP s", "BUNDLE", "CROPS", "LABELLED", "LABELS", "ROBOTS", "REFUSED")]
    for p in snap["peers"]:
        st = p["status"]
        if not isinstance(st, dict):
            prow.append((p["peer"], "-", "(no status reply)", "", "", "", "", ""))
            continue
        store, cur = st.get("store") or {}, (st.get("bundles") or {}).get("current") or {}
        intake = st.get("intake") or {}
        refused = sum(v for k, v in intake.items() if k.startswith("rejected") and isinstance(v, int))
        prow.append((p["peer"], _num(st.get("uptime_s")), f"v{cur.get('version')} {str(cur.get('id', ''))[:10]}",
                     _num(store.get("crops"), "{}"), _num(store.get("labelled_crops"), "{}"),
                     _num(store.get("labels"), "{}"), str(len(st.get("fleet") or {})), str(refused)))
    if not snap["peers"]:
        prow.append(("(none answered)", *[""] * (len(prow[0]) - 1)))
    lines += ["", *_table(prow)]
    return "\n".join(lines)


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    widths = [max(len(str(r[i])) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def _top(args: argparse.Namespace) -> int:
    bounds = _check_bounds(args)
    session = open_zenoh(connect_endpoints(args))
    clear = sys.stdout.isatty() and not args.json
    n = 0
    try:
        while not bounds.over(n):
            t0 = time.monotonic()
            snap = snapshot(session, max(0.05, min(args.timeout, bounds.left())))
            n += 1
            if args.json:
                _emit(json.dumps(snap, default=str))
            else:
                _emit(("\x1b[H\x1b[2J" if clear else ("" if n == 1 else "\n")) + format_top(snap))
            wait = min(args.period - (time.monotonic() - t0), bounds.left())
            if wait > 0 and not bounds.over(n):
                time.sleep(wait)  # the refresh period
    except KeyboardInterrupt:
        return 0
    finally:
        session.close()
    return 0
