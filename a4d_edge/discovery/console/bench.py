"""``a4d-edge bench console``: do open console tabs delay the peer's intake and pushes?

The console promises that a slow browser or a hundred open tabs never delay storing crops
or pushing bundles. This bench measures it on this machine, in one run, side by side:

1. *quiet*: a real :class:`DiscoveryPeer` with its console on loopback (Zenoh on
   ``tcp/127.0.0.1``, multicast off; the console on ``127.0.0.1:0``) and no browser.
   A robot session sends ``--crops`` uncertain crops over Zenoh as fast as it can, then
   the bundle is pushed ``--pushes`` times by the peer and ``--pushes`` times from the
   console (``POST /bundles/push``), one at a time, each timed until the robot's subscriber
   has it (after one uncounted warm-up push of each kind).
2. *loaded*: the same with ``--tabs`` simulated open tabs: plain HTTP clients in a separate
   process (as browsers are), each logged in with its own session, each requesting what
   the real page requests at the page's own interval (``static/console.js``): a fleet tab
   ``GET /bundles/fleet`` every 1 s, a Live tab ``GET /api/live`` every 1 s (and the frame
   when a new one is announced), a label tab ``GET /api/queue`` every 3 s (the page's retry
   interval: a tab showing a crop asks for nothing until the person answers, so this is
   the upper bound). Tabs are opened round-robin over the three pages, each after loading
   its page and script, with start times spread over the first interval. Every request
   opens a new connection (urllib), which costs the server more than a browser's
   keep-alive.

It prints one table: crops stored/s, store delay (send → committed in SQLite) p50/p99,
push → robot p50/p99 for both kinds of push, HTTP requests served with their p50/p99
latency, and loaded/quiet ratios. Bounded in count (``--crops`` ≤ 5000, ``--tabs`` ≤ 500,
``--pushes`` ≤ 100) and in time (every wait has a deadline; ``--budget-s`` caps the phases).
Figures are printed, never asserted (``docs/console.md`` has ones measured here).
"""

from __future__ import annotations

import argparse
import contextlib
import http.cookiejar
import json
import logging
import os
import queue
import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

log = logging.getLogger("a4d_edge.discovery.console.bench")

TOKEN_ENV = "A4D_BENCH_CONSOLE_TOKEN"  # the tabs' login secret reaches their process by environment, not argv
PAGES = (("fleet", "/bundles", 1.0), ("live", "/live", 1.0), ("label", "/label", 3.0))  # page, its URL, poll s
MAX_CROPS, MAX_TABS, MAX_PUSHES = 5000, 500, 100
PUSH_GAP_S = 0.25
DIM = 16
ENCODER = "b" * 64  # no robot model runs here: the peer only checks that crops name its encoder


# ---------------------------------------------------------------- CLI

def register_bench(bench_sub: Any) -> None:
    """``bench console`` (the bench's imports happen in its handler, so ``--help`` stays fast)."""
    p = bench_sub.add_parser(
        "console", help="the discovery console under N open tabs: peer intake, store delay and push delay "
                        "with and without the tabs, HTTP latency, one table",
        description="Starts a discovery peer with its console on loopback; sends uncertain crops over Zenoh and "
                    "pushes the bundle, first with no browser, then with --tabs simulated logged-in tabs polling "
                    "what the real pages poll at their own interval. Prints one table with loaded/quiet ratios. "
                    "Bounded in count and time.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--tabs", type=int, default=100, help=f"simulated open tabs in the loaded phase (≤ {MAX_TABS})")
    p.add_argument("--crops", type=int, default=300, help=f"uncertain crops sent per phase (≤ {MAX_CROPS})")
    p.add_argument("--pushes", type=int, default=10, help=f"bundle pushes of each kind per phase (≤ {MAX_PUSHES})")
    p.add_argument("--warmup-s", type=float, default=3.0, help="tabs polling before the loaded phase is measured")
    p.add_argument("--budget-s", type=float, default=300.0, help="upper bound on the whole bench")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.set_defaults(func=_bench_console)


def _bench_console(args: argparse.Namespace) -> int:
    from a4d_edge.errors import UserInputError

    for name, v, hi in (("--tabs", args.tabs, MAX_TABS), ("--crops", args.crops, MAX_CROPS),
                        ("--pushes", args.pushes, MAX_PUSHES)):
        if not (1 if name != "--tabs" else 0) <= v <= hi:
            raise UserInputError(f"{name} must lie in {1 if name != '--tabs' else 0}..{hi}, got {v}")
    if args.budget_s <= 0 or args.warmup_s < 0:
        raise UserInputError("--budget-s must be > 0 and --warmup-s ≥ 0")
    res = run_bench(crops=args.crops, tabs=args.tabs, pushes=args.pushes, warmup_s=args.warmup_s,
                    budget_s=args.budget_s, quiet_logs=not args.verbose)
    print(format_table(res))
    if args.json:
        print(json.dumps(res, indent=2))
    return 0 if all(p["stored"] == res["crops"] for p in res["phases"].values()) else 1


# ---------------------------------------------------------------- figures

def pct(xs: list[float], q: float) -> float | None:
    """Nearest-rank percentile (``q`` in 0..100); None for no samples."""
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * len(s) + 0.5)) - 1))]


def format_table(res: dict) -> str:
    q, ld = res["phases"]["quiet"], res["phases"]["loaded"]
    tabs = res["tabs"]
    mix = ", ".join(f"{n} {page} every {s:g} s" for page, s, n in res["tab_mix"])
    head = (f"a4d-edge bench console: {res['crops']} crops and {res['pushes']}+{res['pushes']} pushes per phase; "
            f"loaded = {tabs} tabs logged in ({mix or 'none'}); {res['cpus']} CPUs")

    def num(v: Any, d: int = 1) -> str:
        return "—" if v is None else (f"{v:.{d}f}" if isinstance(v, float) else str(v))

    def ratio(a: Any, b: Any) -> str:
        return "—" if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or not a else f"{b / a:.2f}"

    rows: list[tuple[str, Any, Any, bool]] = [
        ("crops stored", f"{q['stored']}/{res['crops']}", f"{ld['stored']}/{res['crops']}", False),
        ("crops stored / s", q["crops_per_s"], ld["crops_per_s"], True),
        ("store delay p50 (ms)", q["store_ms_p50"], ld["store_ms_p50"], True),
        ("store delay p99 (ms)", q["store_ms_p99"], ld["store_ms_p99"], True),
        ("peer push → robot p50 (ms)", q["peer_push_ms_p50"], ld["peer_push_ms_p50"], True),
        ("peer push → robot p99 (ms)", q["peer_push_ms_p99"], ld["peer_push_ms_p99"], True),
        ("console push → robot p50 (ms)", q["console_push_ms_p50"], ld["console_push_ms_p50"], True),
        ("console push → robot p99 (ms)", q["console_push_ms_p99"], ld["console_push_ms_p99"], True),
        ("pushes received", f"{q['pushes_received']}/{2 * res['pushes']}",
         f"{ld['pushes_received']}/{2 * res['pushes']}", False),
        ("HTTP requests served (tabs)", q["http_requests"], ld["http_requests"], False),
        ("HTTP requests / s", q["http_per_s"], ld["http_per_s"], False),
        ("HTTP p50 (ms)", q["http_ms_p50"], ld["http_ms_p50"], False),
        ("HTTP p99 (ms)", q["http_ms_p99"], ld["http_ms_p99"], False),
        ("HTTP errors (not 2xx/3xx)", q["http_errors"], ld["http_errors"], False),
    ]
    w = max(len(r[0]) for r in rows) + 2
    lines = [head, f"{'':{w}}{'quiet':>12}{f'{tabs} tabs':>12}{'loaded/quiet':>14}"]
    for name, a, b, with_ratio in rows:
        lines.append(f"{name:{w}}{num(a):>12}{num(b):>12}{ratio(a, b) if with_ratio else '':>14}")
    return "\n".join(lines)


# ---------------------------------------------------------------- an HTTP client like a browser tab

class TabClient:
    """Cookie jar, the session's CSRF token from the pages, form posts; one connection per request."""

    CSRF = re.compile(rb'<meta name="csrf" content="([^"]+)"')

    def __init__(self, url: str, timeout: float = 10.0):
        self.url, self.timeout = url, timeout
        self.jar = http.cookiejar.CookieJar()
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.jar), _NoRedirect())
        self.csrf = ""

    def request(self, method: str, path: str, data: bytes | None = None, headers: dict | None = None
                ) -> tuple[int, bytes]:
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=headers or {})
        try:
            with self.opener.open(req, timeout=self.timeout) as r:
                return r.status, r.read()
        except urllib.error.HTTPError as e:
            with e:
                return e.code, e.read()

    def get(self, path: str, accept_json: bool = False) -> tuple[int, bytes]:
        status, body = self.request("GET", path, headers={"Accept": "application/json"} if accept_json else None)
        m = self.CSRF.search(body)
        if m:
            self.csrf = m.group(1).decode()
        return status, body

    def post_form(self, path: str, fields: dict) -> int:
        data = urlencode({**fields, "csrf": self.csrf}).encode()
        return self.request("POST", path, data, {"Content-Type": "application/x-www-form-urlencoded"})[0]

    def login(self, who: str, secret: str) -> bool:
        self.get("/login")
        if self.post_form("/login", {"who": who, "secret": secret, "next": "/label"}) != 303:
            return False
        return self.get("/label")[0] == 200  # the session's CSRF token


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *a: Any, **kw: Any) -> None:
        return None


# ---------------------------------------------------------------- the tabs' process

def tab_mix(n: int) -> list[tuple[str, float, int]]:
    """(page, poll interval, how many tabs) for ``n`` tabs opened round-robin over the pages."""
    return [(page, every, len(range(i, n, len(PAGES)))) for i, (page, _, every) in enumerate(PAGES)
            if len(range(i, n, len(PAGES)))]


def _tab(i: int, url: str, secret: str, ready: Callable[[bool], None], go: threading.Event, stop: threading.Event,
         out: list[tuple[str, int, float]], max_s: float) -> None:
    """One open tab: log in, load the page and its script, then poll what the page polls until ``stop``."""
    page, path, every = PAGES[i % len(PAGES)]
    c = TabClient(url)
    try:
        ok = c.login(f"tab{i}", secret) and c.get(path)[0] == 200 and c.get("/static/console.js")[0] == 200
    except OSError:
        ok = False
    ready(ok)
    if not ok:
        return
    t_end = time.monotonic() + max_s
    polls = {"fleet": "/bundles/fleet", "live": "/api/live", "label": "/api/queue?n=8"}[page]
    seen_frames: dict[str, int] = {}
    stop.wait(every * (i * 0.618 % 1.0))  # tabs were not all opened at the same instant
    while not stop.is_set() and time.monotonic() < t_end:
        t0 = time.monotonic()
        todo = [polls]
        while todo:
            p = todo.pop()
            t = time.perf_counter()
            try:
                status, body = c.get(p, accept_json=p.startswith("/api/"))
            except OSError:
                status, body = 0, b""
            if go.is_set():
                out.append((p.split("?")[0], status, (time.perf_counter() - t) * 1e3))
            if p == "/api/live" and status == 200:  # the page loads a camera's frame when a new one is announced
                for cam in json.loads(body).get("cameras", []):
                    key = f"{cam['robot']}/{cam['camera']}"
                    if seen_frames.get(key) != cam["received_ns"]:
                        seen_frames[key] = cam["received_ns"]
                        todo.append(cam["image"])
        stop.wait(max(0.0, t0 + every - time.monotonic()))


def tabs_main(argv: list[str] | None = None) -> int:
    """``python -m a4d_edge.discovery.console.bench URL N MAX_S``: N tabs; stdin "go", "stop"; stdout JSON lines."""
    args = sys.argv[1:] if argv is None else argv
    url, n, max_s = args[0], int(args[1]), float(args[2])
    secret = os.environ.get(TOKEN_ENV, "")
    go, stop = threading.Event(), threading.Event()
    lock = threading.Lock()
    state = {"ready": 0, "failed": 0}

    def ready(ok: bool) -> None:
        with lock:
            state["ready" if ok else "failed"] += 1
            if state["ready"] + state["failed"] == n:
                print(json.dumps({"ready": state["ready"], "failed": state["failed"]}), flush=True)

    samples: list[list[tuple[str, int, float]]] = [[] for _ in range(n)]
    threads = [threading.Thread(target=_tab, args=(i, url, secret, ready, go, stop, samples[i], max_s), daemon=True)
               for i in range(n)]
    for t in threads:
        t.start()
    t_go = time.monotonic()
    deadline = time.monotonic() + max_s
    for line in sys.stdin:  # "go" starts the measurement, "stop" (or EOF) ends it
        if line.strip() == "go":
            t_go = time.monotonic()
            go.set()
        elif line.strip() == "stop":
            break
        if time.monotonic() > deadline:
            break
    t_stop = time.monotonic()
    stop.set()
    for t in threads:
        t.join(timeout=15)
    flat = [s for per in samples for s in per]
    print(json.dumps({"samples": flat, "seconds": round(t_stop - t_go, 3) if go.is_set() else 0.0}), flush=True)
    return 0


class _Tabs:
    """The tabs' process, driven over its stdin/stdout (every read has a deadline)."""

    def __init__(self, url: str, n: int, secret: str, max_s: float):
        self.proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.discovery.console.bench", url, str(n),
                                      str(max_s)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     env={**os.environ, TOKEN_ENV: secret})
        self._lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)

    def next_message(self, timeout: float) -> dict:
        try:
            return dict(json.loads(self._lines.get(timeout=timeout)))
        except queue.Empty:
            raise TimeoutError(f"the tabs' process said nothing for {timeout:.0f} s") from None

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)


# ---------------------------------------------------------------- the peer, its console, a robot

@dataclass
class _Rig:
    peer: Any
    console: Any
    robot: Any  # the robot's Zenoh session
    secret: str
    commits: dict[int, int] = field(default_factory=dict)  # seq → time.time_ns() when the crop was committed
    arrivals: list[float] = field(default_factory=list)  # time.monotonic() of each bundle at the robot
    cond: threading.Condition = field(default_factory=threading.Condition)


class _PeopleOnly:
    """No machine oracle: the crops wait for people on the console (the peer still asks, and is told no)."""

    name = "people"

    def propose(self, crop: Any, task: Any, known: Any) -> Any:
        from ..oracles import OracleCannotAnswer

        raise OracleCannotAnswer("people label on the console")

    def label(self, crop: Any, affordance: str) -> Any:
        from ..oracles import OracleCannotAnswer

        raise OracleCannotAnswer("people label on the console")


@contextlib.contextmanager
def _rig(tmp: Path, crops: int) -> Iterator[_Rig]:
    import secrets

    import numpy as np
    import zenoh

    from a4d_edge import bundle as B
    from a4d_edge import contract
    from a4d_edge.keys import SigningKey
    from a4d_edge.method import AxisSet, CalibrationTables
    from a4d_edge.vocabulary import BASE_AFFORDANCES
    from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port

    from ..config import DiscoveryConfig
    from ..peer import DiscoveryPeer
    from .config import ConsoleCfg
    from .server import ConsoleServer

    key = SigningKey.generate("console bench")
    key.save(tmp / "peer")
    rng = np.random.default_rng(0)
    names = list(BASE_AFFORDANCES)
    axes = AxisSet.from_text_embeddings(names, rng.normal(size=(len(names), DIM)), rng.normal(size=(len(names), DIM)))
    B.write(B.build(axes, CalibrationTables.identity(len(names)), prompts=None, encoder_fingerprint=ENCODER,
                    version=1, key=key, lineage="base"), tmp / "base.a4db")
    port = free_loopback_port()
    secret = secrets.token_urlsafe(24)
    cfg = DiscoveryConfig(peer="bench", store=str(tmp / "store.sqlite"), key=str(tmp / "peer"),
                          base_bundle=str(tmp / "base.a4db"), trusted_keys=[str(tmp / "peer.pub")],
                          zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    cfg.intake.queue = max(cfg.intake.queue, 2 * crops)  # a burst is queued, not dropped: every crop counts
    cfg.console = ConsoleCfg(bind="127.0.0.1:0", token=secret)
    peer = DiscoveryPeer(cfg, oracle=_PeopleOnly())
    console = None
    robot = None
    rig = _Rig(peer, None, None, secret)
    add_crop, add_crops = peer.store.add_crop, peer.store.add_crops

    def timed_add_crop(payload: bytes, meta: dict, emb: Any, received_ns: int) -> Any:
        out = add_crop(payload, meta, emb, received_ns)
        rig.commits.setdefault(int(meta["seq"]), time.time_ns())
        return out

    def timed_add_crops(crops: Any) -> Any:  # the intake's group commit: every crop of it committed at once
        out = add_crops(crops)
        now = time.time_ns()
        for (_, meta, _, _), res in zip(crops, out, strict=True):
            if not isinstance(res, Exception):
                rig.commits.setdefault(int(meta["seq"]), now)
        return out

    # the bench's clock on the peer's own commit; nothing else about the store changes
    setattr(peer.store, "add_crop", timed_add_crop)  # noqa: B010 - instance attributes, not the methods
    setattr(peer.store, "add_crops", timed_add_crops)  # noqa: B010
    try:
        console = ConsoleServer(peer, cfg.console)
        peer.start()
        console.start()
        robot = zenoh.open(build_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                      multicast_scouting=False)))
        rig.console, rig.robot = console, robot

        def on_bundle(sample: Any) -> None:
            with rig.cond:
                rig.arrivals.append(time.monotonic())
                rig.cond.notify_all()

        robot.declare_subscriber(contract.BUNDLE_KEYS, on_bundle)
        # a reply to the robot's query travels the link after its subscription: the peer knows it
        deadline = time.monotonic() + 20
        while not any(r.ok is not None for r in robot.get(contract.bundle_key("bench", peer.lineage), timeout=2.0)):
            if time.monotonic() > deadline:
                raise TimeoutError("the peer never answered the robot's bundle query")
        yield rig
    finally:
        if robot is not None:
            robot.close()
        if console is not None:
            console.stop()
        peer.close()


def _crop(i: int) -> tuple[bytes, list[float]]:
    """A distinct small JPEG and a unit embedding per crop (made before the clock starts)."""
    import cv2
    import numpy as np

    rng = np.random.default_rng(10_000 + i)
    img = np.full((96, 128, 3), rng.integers(60, 200, 3), np.uint8)
    cv2.rectangle(img, (16, 16), (16 + int(rng.integers(20, 90)), 80), tuple(int(c) for c in rng.integers(0, 255, 3)),
                  -1)
    cv2.putText(img, str(i), (4, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    z = rng.normal(size=DIM)
    return cv2.imencode(".jpg", img)[1].tobytes(), [float(v) for v in z / np.linalg.norm(z)]


def _phase(rig: _Rig, seq0: int, crops: int, pushes: int, deadline: float) -> dict:
    """Send ``crops`` crops, wait until stored; then push the bundle ``pushes`` times each way, timed."""
    import zenoh

    from a4d_edge import contract, schema

    names = list(rig.peer.current.names)
    made = [_crop(seq0 + i) for i in range(crops)]
    key = contract.uncertain_key("r1", "cam0")
    sent: dict[int, int] = {}
    for i, (jpeg, emb) in enumerate(made):
        seq = seq0 + i
        sent[seq] = time.time_ns()
        meta = {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": "r1", "camera": "cam0", "seq": seq,
                "stamp_ns": sent[seq], "object_id": f"o{seq}", "detector_label": "thing", "box": [0, 0, 128, 96],
                "task": "bench", "names": names, "probs": [0.5] * len(names), "uncertain": [True] * len(names),
                "embedding": emb, "bundle": {"id": "base", "version": 1, "kind": "axis"}, "encoder": ENCODER,
                "encoding": "jpeg"}
        rig.robot.put(key, jpeg, attachment=json.dumps(meta).encode(), encoding=zenoh.Encoding.IMAGE_JPEG,
                      congestion_control=zenoh.CongestionControl.BLOCK)
    wanted = set(sent)
    t_wait = min(deadline, time.monotonic() + 60 + crops * 0.05)
    while not wanted <= rig.commits.keys() and time.monotonic() < t_wait:
        time.sleep(0.01)
    done = {s: rig.commits[s] for s in wanted if s in rig.commits}
    delays = [(done[s] - sent[s]) / 1e6 for s in done]
    span_s = (max(done.values()) - min(sent.values())) / 1e9 if done else 0.0

    client = TabClient(rig.console.url)
    if not client.login("bench", rig.secret):
        raise RuntimeError("the bench could not log in to its own console")
    bundle_id = rig.peer.current.bundle_id
    peer_ms: list[float] = []
    console_ms: list[float] = []
    for i in range(pushes + 1):  # the first round warms both paths up (first request, first put): not counted
        for kind, out in (("peer", peer_ms if i else []), ("console", console_ms if i else [])):
            with rig.cond:
                n0 = len(rig.arrivals)
            t0 = time.monotonic()
            if kind == "peer":
                rig.peer.push(rig.peer.current)
            elif client.post_form("/bundles/push", {"bundle_id": bundle_id}) != 303:
                log.warning("console push refused")
            with rig.cond:
                t_wait = t0 + max(0.1, min(10.0, deadline - t0))
                while len(rig.arrivals) <= n0 and time.monotonic() < t_wait:
                    rig.cond.wait(timeout=max(0.0, t_wait - time.monotonic()))
                if len(rig.arrivals) > n0:
                    out.append((rig.arrivals[n0] - t0) * 1e3)
            time.sleep(PUSH_GAP_S)  # one push at a time: the delay of each, not of a queue
    return {"stored": len(done), "crops_per_s": round(len(done) / span_s, 1) if span_s > 0 else None,
            "store_ms_p50": _r(pct(delays, 50)), "store_ms_p99": _r(pct(delays, 99)),
            "peer_push_ms_p50": _r(pct(peer_ms, 50)), "peer_push_ms_p99": _r(pct(peer_ms, 99)),
            "console_push_ms_p50": _r(pct(console_ms, 50)), "console_push_ms_p99": _r(pct(console_ms, 99)),
            "pushes_received": len(peer_ms) + len(console_ms)}  # of the counted ones


def _r(v: float | None) -> float | None:
    return None if v is None else round(v, 2)


def _http(samples: list, seconds: float) -> dict:
    ms = [s[2] for s in samples if 200 <= s[1] < 400]
    return {"http_requests": len(ms), "http_per_s": round(len(ms) / seconds, 1) if seconds > 0 else 0.0,
            "http_ms_p50": _r(pct(ms, 50)), "http_ms_p99": _r(pct(ms, 99)),
            "http_errors": sum(1 for s in samples if not 200 <= s[1] < 400)}


def run_bench(crops: int = 300, tabs: int = 100, pushes: int = 10, warmup_s: float = 3.0, budget_s: float = 300.0,
              quiet_logs: bool = True) -> dict:
    """Both phases on one peer; the result as a dict (``format_table`` prints it)."""
    import tempfile

    t_end = time.monotonic() + budget_s
    chatty = logging.getLogger("a4d_edge.discovery")
    level = chatty.level
    if quiet_logs:  # a hundred "logged in" lines say nothing here
        chatty.setLevel(logging.WARNING)
    try:
        with tempfile.TemporaryDirectory(prefix="a4d-console-bench-") as tmp, _rig(Path(tmp), crops) as rig:
            quiet = {**_phase(rig, 0, crops, pushes, t_end), **_http([], 0.0)}
            loaded: dict[str, Any]
            if tabs:
                t = _Tabs(rig.console.url, tabs, rig.secret, max_s=max(10.0, t_end - time.monotonic()))
                try:
                    hello = t.next_message(timeout=max(5.0, min(120.0, t_end - time.monotonic())))
                    if hello.get("failed"):
                        log.warning("%d of %d tabs could not log in", hello["failed"], tabs)
                    time.sleep(min(warmup_s, max(0.0, t_end - time.monotonic())))  # every tab polling
                    t.send("go")
                    loaded = _phase(rig, crops, crops, pushes, t_end)
                    t.send("stop")
                    res = t.next_message(timeout=60)
                finally:
                    t.close()
                loaded.update(_http(res["samples"], float(res["seconds"])))
                loaded["tabs_ready"] = hello.get("ready", 0)
            else:
                loaded = {**_phase(rig, crops, crops, pushes, t_end), **_http([], 0.0)}
    finally:
        chatty.setLevel(level)
    return {"crops": crops, "pushes": pushes, "tabs": tabs, "tab_mix": tab_mix(tabs), "cpus": os.cpu_count(),
            "phases": {"quiet": quiet, "loaded": loaded}}


if __name__ == "__main__":
    sys.exit(tabs_main())
