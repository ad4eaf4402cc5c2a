"""``a4d-edge bench fleet``: one discovery peer behind a Zenoh router, N simulated robots.

What it starts, all on loopback (``tcp/127.0.0.1``, multicast scouting off):

- a **router**: a router-mode Zenoh session in its own process (so it can be killed and
  restarted on the same port, ``--router-restart-at``);
- the **peer**: ``a4d-edge discover`` in its own process, with a generated config, a fresh
  signing key and a base bundle signed with it (as ``tests/discovery/test_peer.py`` sets up),
  its Zenoh session connected to the router, and its console on loopback, through which the
  bench asks the peer to push its bundle (``POST /bundles/push``: the peer's own publisher);
- **N robots** in this process, one Zenoh session each (``--robot-mode client`` by default),
  speaking the documented protocol (``docs/protocol.md``): each offers uncertain crops
  (a distinct JPEG, an ``a4d.uncertain/v1`` attachment with its embedding) on
  ``contract.uncertain_key`` at ``--rate`` Hz, queries the bundle at start, and answers
  every bundle it receives with an ``a4d.ack/v1`` on ``contract.ack_key``.

When a crop was stored is read from the peer's SQLite store itself (a read-only connection
polled every 20 ms sees committed rows only), so *send → store* is send → committed.
*Push → receipt* runs from the console request to each robot's subscriber. A crop sent from
0.25 s before the router was killed (it may be in the router's buffers) until that robot's
first crop after the restart is stored again is counted as sent during the outage, apart
from the others. The peer's RSS (``/proc``, sampled, plus its
kernel high-water mark) and CPU (utime + stime over the offering phase) are read from
outside. Everything is bounded: ``--seconds`` of offering, then at most ``--drain-s`` for
the last crops; every wait has a deadline. Figures are printed, never asserted.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import logging
import os
import queue
import secrets
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from a4d_edge.procs import query_status, wait_until

log = logging.getLogger("a4d_edge.discovery.fleet_bench")

MAX_ROBOTS, MAX_RATE, MAX_SECONDS = 500, 50.0, 3600.0
ENCODER = "f" * 64  # no model runs: the peer only checks that crops name its encoder
PEER = "fleet"
CAMERA = "cam0"
IN_FLIGHT_NS = 250_000_000  # a crop sent this shortly before the router is killed counts as sent during the outage
NAMES = ("graspable", "movable")
RETRY = json.dumps({"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0})
# The router's own settings for a fleet (docs/discovery.md): room for 16 batches (1 MiB) per link and
# priority instead of Zenoh's 2, so a peer that stalls for a moment does not make the router drop crops.
ROUTER_EXTRA = {"transport/link/tx/queue/size/data": "16"}
ROUTER_MAIN = r"""
import json, sys
from a4d_edge.zenoh_config import ZenohSettings, build_config, open_session
s = open_session(build_config(ZenohSettings(mode="router", listen=[sys.argv[1]], multicast_scouting=False,
                                            extra=json.loads(sys.argv[2]))))
print("ready", flush=True)
sys.stdin.read()
s.close()
"""


# ---------------------------------------------------------------- CLI

def register_bench(bench_sub: Any) -> None:
    p = bench_sub.add_parser(
        "fleet", help="N simulated robots through a Zenoh router to one discovery peer: stored rate, drops by "
                      "cause, send→store and push→receipt latency, acks per push, the peer's RSS and CPU",
        description="Starts a router-mode Zenoh session, an a4d-edge discover process and N simulated robots on "
                    "loopback; the robots offer uncertain crops at --rate Hz for --seconds, the peer pushes its "
                    "bundle every --push-every s; optionally the router is restarted and some robots disconnect "
                    "and come back. Prints one table. Bounded in time.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--robots", type=int, default=20, help=f"simulated robots (≤ {MAX_ROBOTS})")
    p.add_argument("--rate", type=float, default=4.0, help=f"uncertain crops per second per robot (≤ {MAX_RATE})")
    p.add_argument("--seconds", type=float, default=30.0, help="how long the robots offer crops")
    p.add_argument("--dim", type=int, default=256, help="embedding dimension (the shipped default model's: 256)")
    p.add_argument("--crop-px", type=int, default=96, help="side of each crop's JPEG")
    p.add_argument("--push-every", type=float, default=5.0, help="seconds between the peer's pushes (0: none)")
    p.add_argument("--router-restart-at", type=float, default=0.0,
                   help="seconds into the run at which the router is killed and restarted (0: never)")
    p.add_argument("--router-down-s", type=float, default=2.0, help="how long the router stays down")
    p.add_argument("--disconnect", type=int, default=0, help="robots that close their session mid-run and return")
    p.add_argument("--disconnect-at", type=float, default=0.0, help="when they leave (0: at a third of the run)")
    p.add_argument("--disconnect-s", type=float, default=3.0, help="how long they stay away")
    p.add_argument("--robot-mode", choices=("client", "peer"), default="client", help="the robots' Zenoh mode")
    p.add_argument("--router-defaults", action="store_true",
                   help="run the router with Zenoh's default queues instead of the fleet settings (docs/discovery.md)")
    p.add_argument("--drain-s", type=float, default=20.0, help="at most this long for the last crops to be stored")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a peer config override (TOML value), e.g. --set intake.queue=512 (repeatable)")
    p.add_argument("--keep", default="", help="keep the peer's folder (config, store, log) here instead of a temp dir")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.set_defaults(func=_bench_fleet)


def _bench_fleet(args: argparse.Namespace) -> int:
    from a4d_edge.errors import UserInputError

    if not 1 <= args.robots <= MAX_ROBOTS or not 0 < args.rate <= MAX_RATE or not 0 < args.seconds <= MAX_SECONDS:
        raise UserInputError(f"--robots in 1..{MAX_ROBOTS}, --rate in (0, {MAX_RATE}], --seconds in "
                             f"(0, {MAX_SECONDS}]")
    if not 0 <= args.disconnect <= args.robots or args.dim < 1 or not 16 <= args.crop_px <= 1024:
        raise UserInputError("--disconnect in 0..--robots, --dim ≥ 1, --crop-px in 16..1024")
    opts = BenchOptions(robots=args.robots, rate=args.rate, seconds=args.seconds, dim=args.dim, crop_px=args.crop_px,
                        push_every=args.push_every, router_restart_at=args.router_restart_at,
                        router_down_s=args.router_down_s, disconnect=args.disconnect,
                        disconnect_at=args.disconnect_at, disconnect_s=args.disconnect_s,
                        robot_mode=args.robot_mode, router_queue=not args.router_defaults, drain_s=args.drain_s,
                        overrides=list(args.set))
    if args.keep:
        Path(args.keep).mkdir(parents=True, exist_ok=True)
        res = run_bench(opts, Path(args.keep))
    else:
        with tempfile.TemporaryDirectory(prefix="a4d-fleet-") as tmp:
            res = run_bench(opts, Path(tmp))
    print(format_table(res))
    if args.json:
        print(json.dumps(res, indent=2))
    return 0 if res["lost_outside_outage"] == 0 else 1


@dataclass
class BenchOptions:
    robots: int = 20
    rate: float = 4.0
    seconds: float = 30.0
    dim: int = 256
    crop_px: int = 96
    push_every: float = 5.0
    router_restart_at: float = 0.0
    router_down_s: float = 2.0
    disconnect: int = 0
    disconnect_at: float = 0.0
    disconnect_s: float = 3.0
    robot_mode: str = "client"
    router_queue: bool = True  # the fleet router settings (ROUTER_EXTRA); False: Zenoh's defaults
    drain_s: float = 20.0
    overrides: list[str] = field(default_factory=list)
    start_timeout_s: float = 90.0


# ---------------------------------------------------------------- figures

def pct(xs: list[float], q: float) -> float | None:
    """Nearest-rank percentile (``q`` in 0..100); None for no samples."""
    if not xs:
        return None
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, int(round(q / 100 * len(s) + 0.5)) - 1))]


def _r(v: float | None, d: int = 1) -> float | None:
    return None if v is None else round(float(v), d)


def format_table(res: dict) -> str:
    def num(v: Any) -> str:
        return "—" if v is None else str(v)

    o = res["options"]
    rows = [
        ("robots × rate", f"{o['robots']} × {o['rate']:g} Hz ({o['robot_mode']} mode) for {o['seconds']:g} s; "
                          f"router {'fleet settings' if o.get('router_queue', True) else 'Zenoh defaults'}"),
        ("load average at start / end", f"{res['loadavg_start']} / {res['loadavg_end']} ({res['cpus']} CPUs)"),
        ("crops offered", f"{res['offered']} ({res['offered_rate']}/s); {res['sent_in_outage']} during an outage"),
        ("crops stored", f"{res['stored']} ({res['stored_rate']}/s while offered, "
                         f"{res['stored_pct']} % of those offered outside an outage)"),
        ("lost outside an outage", num(res["lost_outside_outage"])),
        ("lost during an outage", num(res["lost_in_outage"])),
        ("peer drops by cause", ", ".join(f"{k} {v}" for k, v in sorted(res["drops"].items())) or "none"),
        ("send → store p50 / p99 (ms)", f"{num(res['store_ms_p50'])} / {num(res['store_ms_p99'])}"),
        ("send → store max (ms)", num(res["store_ms_max"])),
        ("backlog cleared after the last send (s)", num(res["drain_s"])),
        ("pushes", f"{res['pushes']} (received by {res['receipts_min']}–{res['receipts_max']} of "
                   f"{res['robots_connected_at_push_min']}+ robots each)"),
        ("push → receipt p50 / p99 (ms)", f"{num(res['push_ms_p50'])} / {num(res['push_ms_p99'])}"),
        ("acks stored per push", f"{res['acks_per_push']} (robots acked {res['acks_sent']}, the peer stored "
                                 f"{res['acks_stored']})"),
        ("peer RSS idle / peak (MB)", f"{num(res['rss_idle_mb'])} / {num(res['rss_peak_mb'])} "
                                      f"(sampled max {num(res['rss_sampled_max_mb'])})"),
        ("peer CPU while offered (cores)", num(res["peer_cpu_cores"])),
    ]
    if res.get("router_restart"):
        rr = res["router_restart"]
        rows.append(("router restart", f"down {rr['down_s']} s; first crop stored {num(rr['first_stored_after_s'])} s "
                                       f"after it was back; each robot's first crop stored again within "
                                       f"{num(rr['robots_back_p99_s'])} s (p99)"))
    if res.get("reconnect"):
        rc = res["reconnect"]
        rows.append(("robots that reconnected", f"{rc['robots']}: {rc['got_newest']} got the newest bundle by their "
                                                f"start-up query"))
    w = max(len(r[0]) for r in rows) + 2
    return "\n".join(["a4d-edge bench fleet", *(f"  {k:{w}}{v}" for k, v in rows)])


# ---------------------------------------------------------------- processes

class _Router:
    """A router-mode Zenoh session in its own process, restartable on the same endpoint."""

    def __init__(self, endpoint: str, log_path: Path, extra: dict[str, str]):
        self.endpoint, self.log_path, self.extra = endpoint, log_path, extra
        self.proc: subprocess.Popen | None = None

    def start(self, timeout: float = 30.0) -> None:
        with open(self.log_path, "a") as err:
            self.proc = subprocess.Popen([sys.executable, "-c", ROUTER_MAIN, self.endpoint, json.dumps(self.extra)],
                                         stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=err, text=True)
        ready: queue.Queue[str] = queue.Queue()
        threading.Thread(target=lambda: ready.put(self.proc.stdout.readline() if self.proc and self.proc.stdout
                                                  else ""), daemon=True).start()
        try:
            line = ready.get(timeout=timeout)
        except queue.Empty:
            line = ""
        if line.strip() != "ready":
            self.kill()
            raise RuntimeError(f"the Zenoh router did not start on {self.endpoint}; see {self.log_path}")

    def kill(self) -> None:
        """An outage: the router dies at once (``SIGKILL``)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
        self.proc = None

    def stop(self) -> None:
        """The end of the run: the router closes its session (and its shared memory), else it is killed."""
        if self.proc is not None and self.proc.poll() is None and self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(10)
        self.kill()


def _proc_mem_kb(pid: int) -> dict[str, int]:
    out = {}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0])
    return out


def _proc_cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _RssSampler(threading.Thread):
    def __init__(self, pid: int, every_s: float = 0.2):
        super().__init__(name="fleet-rss", daemon=True)
        self.pid, self.every_s = pid, every_s
        self.samples: list[tuple[float, int]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.wait(self.every_s):
            kb = _proc_mem_kb(self.pid).get("VmRSS")
            if kb is not None:
                self.samples.append((time.monotonic(), kb))


def _write_peer(tmp: Path, opts: BenchOptions, router_ep: str, console_port: int, secret: str) -> tuple[Path, str]:
    """Key, base bundle and the peer's TOML in ``tmp``; returns (toml, the base bundle's id)."""
    import numpy as np
    import tomli_w

    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey
    from a4d_edge.method import AxisSet, CalibrationTables

    key = SigningKey.generate("fleet bench peer")
    key.save(tmp / "peer")
    rng = np.random.default_rng(0)
    axes = AxisSet.from_text_embeddings(list(NAMES), rng.normal(size=(len(NAMES), opts.dim)),
                                        rng.normal(size=(len(NAMES), opts.dim)))
    base = B.build(axes, CalibrationTables.identity(len(NAMES)), prompts=None, encoder_fingerprint=ENCODER,
                   version=1, key=key, lineage="base")
    B.write(base, tmp / "base.a4db")
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": PEER, "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"], "status_interval_s": 0.5,
        "console": {"bind": f"127.0.0.1:{console_port}", "token": secret},
        "zenoh": {"mode": "peer", "listen": [], "connect": [router_ep], "multicast_scouting": False,
                  "extra": {"connect/retry": RETRY}},
    }))
    return toml, base.bundle_id


# ---------------------------------------------------------------- robots

@dataclass
class _Receipt:
    t: float
    bundle_id: str
    version: int


class _Robot:
    """One simulated robot: its session, uncertain publisher, bundle subscriber and acks."""

    def __init__(self, bench: _Bench, name: str):
        self.bench, self.name = bench, name
        self.session: Any = None
        self.pub: Any = None
        self.receipts: list[_Receipt] = []
        self.seq = 0
        self.online = False
        self.lock = threading.Lock()  # pub / online (the offering thread against a disconnect)
        self.rlock = threading.Lock()  # receipts (Zenoh's callback threads)

    def open(self) -> None:
        import zenoh

        from a4d_edge import contract
        from a4d_edge.zenoh_config import ZenohSettings, build_config, open_session

        b = self.bench
        s = open_session(build_config(ZenohSettings(mode=b.opts.robot_mode, listen=[], connect=[b.router_ep],
                                                    multicast_scouting=False, gossip=b.opts.robot_mode == "peer",
                                                    extra={"connect/retry": RETRY})))
        pub = s.declare_publisher(contract.uncertain_key(self.name, CAMERA), encoding=zenoh.Encoding.IMAGE_JPEG)
        s.declare_subscriber(contract.BUNDLE_KEYS, self._on_bundle)
        with self.lock:
            self.session, self.pub, self.online = s, pub, True

    def startup_query(self, timeout: float = 5.0) -> tuple[str, int] | None:
        """The newest bundle the peer serves, as a runtime asks at start (bundle id, version)."""
        from a4d_edge import bundle as B
        from a4d_edge import contract

        best = None
        for r in self.session.get(contract.BUNDLE_KEYS, timeout=timeout):
            if r.ok is None:
                continue
            with contextlib.suppress(Exception):
                b = B.verify(r.ok.payload.to_bytes(), self.bench.trusted)
                if best is None or b.version > best[1]:
                    best = (b.bundle_id, b.version)
        return best

    def close(self) -> None:
        with self.lock:
            self.online = False
            s, self.session, self.pub = self.session, None, None
        if s is not None:
            with contextlib.suppress(Exception):
                s.close()

    def _on_bundle(self, sample: Any) -> None:
        """The receipt's time and bytes only: verifying and acking happen on the ack thread, so 100 robots'
        signature checks in this one process do not queue up inside the measured latency."""
        self.bench.acks.put((self, time.monotonic(), sample.payload.to_bytes()))

    def received(self, t: float, data: bytes) -> tuple[str, int, str] | None:
        from a4d_edge import bundle as B

        try:
            b = B.verify(data, self.bench.trusted)
        except Exception:  # noqa: BLE001 - a bundle the robot cannot verify is not a receipt
            return None
        with self.rlock:
            self.receipts.append(_Receipt(t, b.bundle_id, b.version))
        return b.bundle_id, b.version, b.kind

    def ack(self, bundle_id: str, version: int, kind: str) -> bool:
        """The runtime's ack for a bundle it already runs (a re-push): refused as ``not_newer``."""
        from a4d_edge import contract, schema

        s = self.session
        if s is None:
            return False
        msg = {"schema": schema.ACK, "robot": self.name, "accepted": False, "bundle_id": bundle_id,
               "version": version, "kind": kind, "reason": "not_newer", "detail": f"v{version} is not newer",
               "active": {"id": self.bench.base_id, "version": 1, "kind": "axis"}, "stamp_ns": time.time_ns()}
        with contextlib.suppress(Exception):
            s.put(contract.ack_key(self.name), json.dumps(schema.validate(schema.ACK, msg)).encode())
            return True
        return False

    def routed(self) -> bool:
        p = self.pub
        try:
            return bool(p is not None and p.matching_status.matching)
        except Exception:  # noqa: BLE001 - a closed session
            return False


@dataclass
class _Sent:
    t_ns: int
    outage: bool


class _Bench:
    def __init__(self, opts: BenchOptions, tmp: Path):
        self.opts, self.tmp = opts, tmp
        self.router_ep = ""
        self.base_id = ""
        self.trusted: Any = None
        self.acks: queue.Queue[Any] = queue.Queue()
        self.acks_sent = 0
        self.sent: dict[tuple[str, int], _Sent] = {}
        self.stored: dict[tuple[str, int], int] = {}  # (robot, seq) → first seen committed (ns)
        self.outage = threading.Event()  # set while the router is down or robots are not routed again
        self.stop = threading.Event()

    # the ack thread: a callback only records the receipt; the put happens here
    def ack_loop(self) -> None:
        while not self.stop.is_set():
            try:
                robot, t, data = self.acks.get(timeout=0.2)
            except queue.Empty:
                continue
            got = robot.received(t, data)
            if got is not None and robot.ack(*got):
                self.acks_sent += 1

    def store_poller(self, path: Path) -> None:
        """Crops as they are committed: a read-only connection sees committed rows only."""
        last = 0
        conn = None
        while not self.stop.wait(0.02):
            try:
                if conn is None:
                    if not path.exists():
                        continue
                    conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
                now = time.time_ns()
                rows = conn.execute("SELECT id, robot, seq FROM crops WHERE id > ? ORDER BY id", (last,)).fetchall()
            except sqlite3.Error:
                continue
            for cid, robot, seq in rows:
                self.stored.setdefault((robot, int(seq)), now)
                last = max(last, int(cid))
        if conn is not None:
            conn.close()


def _jpeg(rng: Any, px: int, seq: int) -> bytes:
    import cv2
    import numpy as np

    img = rng.integers(0, 256, (px // 8, px // 8, 3), dtype=np.uint8)
    img = cv2.resize(img, (px, px), interpolation=cv2.INTER_LINEAR)
    img[0, :8] = np.frombuffer(seq.to_bytes(24, "little"), np.uint8).reshape(8, 3)  # distinct bytes per crop
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def _offer(bench: _Bench, robots: list[_Robot], t0: float, t_end: float) -> None:
    """Every robot's crops at its rate, in time order, from one thread (phases spread over the period)."""
    import numpy as np

    from a4d_edge import schema

    opts = bench.opts
    rng = np.random.default_rng(1)
    period = 1.0 / opts.rate
    heap = [(t0 + period * i / len(robots), i) for i in range(len(robots))]
    heapq.heapify(heap)
    while heap and not bench.stop.is_set():
        t, i = heapq.heappop(heap)
        if t >= t_end:
            continue
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        heapq.heappush(heap, (t + period, i))
        r = robots[i]
        with r.lock:
            pub = r.pub if r.online else None
        if pub is None:
            continue  # disconnected: a robot that is away offers nothing
        seq = r.seq
        r.seq += 1
        emb = rng.normal(size=opts.dim)
        emb /= np.linalg.norm(emb)
        now_ns = time.time_ns()
        meta = {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": r.name, "camera": CAMERA, "seq": seq,
                "stamp_ns": now_ns, "object_id": f"{r.name}-o{seq}", "detector_label": "thing",
                "box": [0, 0, opts.crop_px, opts.crop_px], "task": "fleet bench", "names": list(NAMES),
                "probs": [0.5] * len(NAMES), "uncertain": [True] * len(NAMES),
                "embedding": [round(float(v), 7) for v in emb], "bundle": {"id": bench.base_id, "version": 1,
                                                                            "kind": "axis"},
                "encoder": ENCODER, "encoding": "jpeg"}
        jpeg = _jpeg(rng, opts.crop_px, (i << 32) | seq)
        att = json.dumps(meta).encode()
        outage = bench.outage.is_set() or not r.routed()
        bench.sent[(r.name, seq)] = _Sent(time.time_ns(), outage)
        with contextlib.suppress(Exception):
            pub.put(jpeg, attachment=att)


def _status(session: Any, timeout: float = 2.0) -> dict | None:
    from a4d_edge import contract

    return query_status(session, contract.peer_status_key(PEER), timeout, required=False)


@contextlib.contextmanager
def _started(opts: BenchOptions, tmp: Path) -> Iterator[tuple[_Bench, subprocess.Popen, _Router, list[_Robot], Any]]:
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port, open_session

    bench = _Bench(opts, tmp)
    router = _Router(f"tcp/127.0.0.1:{free_loopback_port()}", tmp / "router.log",
                     ROUTER_EXTRA if opts.router_queue else {})
    bench.router_ep = router.endpoint
    secret = secrets.token_urlsafe(24)
    console_port = free_loopback_port()
    toml, bench.base_id = _write_peer(tmp, opts, router.endpoint, console_port, secret)
    bench.trusted = TrustedKeys.load([str(tmp / "peer.pub")])
    peer = None
    robots: list[_Robot] = []
    observer = None
    try:
        router.start()
        cmd = [sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)]
        for s in opts.overrides:
            cmd += ["--set", s]
        with open(tmp / "peer.log", "w") as err:
            peer = subprocess.Popen(cmd, cwd=tmp, stdout=subprocess.DEVNULL, stderr=err)
        observer = open_session(build_config(ZenohSettings(mode="client", listen=[], connect=[router.endpoint],
                                                           multicast_scouting=False, gossip=False,
                                                           extra={"connect/retry": RETRY})))

        def peer_up() -> dict | None:
            if peer is not None and peer.poll() is not None:
                raise RuntimeError(f"the peer exited with {peer.returncode}; see {tmp / 'peer.log'}")
            return _status(observer, 1.0)

        wait_until(peer_up, opts.start_timeout_s, "the peer's status through the router", interval=0.2)
        for i in range(opts.robots):
            r = _Robot(bench, f"robot{i:03d}")
            r.open()
            robots.append(r)
        wait_until(lambda: all(r.routed() for r in robots), opts.start_timeout_s,
              "every robot's route to the peer's subscription")
        for r in robots:
            r.startup_query()
        yield bench, peer, router, robots, (observer, console_port, secret)
    finally:
        bench.stop.set()
        for r in robots:
            r.close()
        if observer is not None:
            with contextlib.suppress(Exception):
                observer.close()
        if peer is not None and peer.poll() is None:
            peer.terminate()
            try:
                peer.wait(20)
            except subprocess.TimeoutExpired:
                peer.kill()
                peer.wait(10)
        router.stop()


def run_bench(opts: BenchOptions, tmp: Path) -> dict:
    """Run the fleet bench in ``tmp``; returns every figure (:func:`format_table` prints them)."""
    from .console.bench import TabClient

    load_start = [round(x, 2) for x in os.getloadavg()]
    with _started(opts, tmp) as (bench, peer, router, robots, (observer, console_port, secret)):
        rss = _RssSampler(peer.pid)
        rss.start()
        time.sleep(0.5)
        rss_idle = _proc_mem_kb(peer.pid).get("VmRSS")
        threads = [threading.Thread(target=bench.ack_loop, name="fleet-acks", daemon=True),
                   threading.Thread(target=bench.store_poller, args=(tmp / "store.sqlite",), name="fleet-store",
                                    daemon=True)]
        for t in threads:
            t.start()
        client = TabClient(f"http://127.0.0.1:{console_port}")
        if not client.login("fleet-bench", secret):
            raise RuntimeError("the bench could not log in to the peer's console")
        cpu0, t0 = _proc_cpu_s(peer.pid), time.monotonic()
        t_end = t0 + opts.seconds
        offer = threading.Thread(target=_offer, args=(bench, robots, t0, t_end), name="fleet-offer", daemon=True)
        offer.start()
        pushes: list[tuple[float, int]] = []  # (t, robots online then)
        events: dict[str, Any] = {}
        away: list[_Robot] = []
        dis_at = opts.disconnect_at or opts.seconds / 3
        next_push = t0 + (opts.push_every if opts.push_every > 0 else float("inf"))
        restart_at = t0 + opts.router_restart_at if opts.router_restart_at > 0 else float("inf")
        dis_t = t0 + dis_at if opts.disconnect else float("inf")
        back_t = float("inf")
        while time.monotonic() < t_end:
            now = time.monotonic()
            if now >= restart_at:
                restart_at = float("inf")
                events["router_restart"] = _restart_router(bench, router, robots, opts.router_down_s)
            if time.monotonic() >= next_push:  # not in the same moment as a restart
                next_push = now + opts.push_every
                online = sum(r.online and r.routed() for r in robots)
                tp = time.monotonic()
                with contextlib.suppress(Exception):
                    if client.post_form("/bundles/push", {"bundle_id": bench.base_id}) == 303:
                        pushes.append((tp, online))
            if now >= dis_t:
                dis_t = float("inf")
                away = robots[-opts.disconnect:]
                for r in away:
                    r.close()
                back_t = time.monotonic() + opts.disconnect_s
            if now >= back_t:
                back_t = float("inf")
                got = 0
                for r in away:
                    r.open()
                    wait_until(r.routed, 20, f"{r.name} routed again")
                    newest = r.startup_query()
                    if newest is not None and newest[0] == bench.base_id:
                        got += 1
                events["reconnect"] = {"robots": len(away), "got_newest": got}
            time.sleep(0.02)
        offer.join(10)
        cpu1, t1 = _proc_cpu_s(peer.pid), time.monotonic()
        t_last_send = max((s.t_ns for s in bench.sent.values()), default=time.time_ns())
        wanted = {k for k, s in bench.sent.items() if not s.outage}
        deadline = time.monotonic() + opts.drain_s
        n_prev, t_prev = -1, time.monotonic()
        while time.monotonic() < deadline and not wanted <= bench.stored.keys():
            n = len(bench.stored)
            if n != n_prev:
                n_prev, t_prev = n, time.monotonic()
            elif time.monotonic() - t_prev > 5.0:
                break  # nothing new for 5 s: the rest is not coming
            time.sleep(0.05)
        time.sleep(0.3)  # the last acks and the status refresh
        status = _status(observer, 3.0) or {}
        rss.stop.set()
        rss.join(2)
        mem = _proc_mem_kb(peer.pid)
        load_end = [round(x, 2) for x in os.getloadavg()]
        acks_stored = _acks_stored(tmp / "store.sqlite")
        return _figures(opts, bench, robots, pushes, events, status, rss, rss_idle, mem, cpu0, cpu1, t0, t1,
                        t_last_send, acks_stored, load_start, load_end)


def _restart_router(bench: _Bench, router: _Router, robots: list[_Robot], down_s: float) -> dict:
    bench.outage.set()
    t_kill = time.monotonic()
    kill_ns = time.time_ns()
    router.kill()
    for s in list(bench.sent.values()):  # in the router's buffers when it died: sent during the outage
        if s.t_ns >= kill_ns - IN_FLIGHT_NS:
            s.outage = True
    time.sleep(down_s)
    router.start()
    t_back = time.monotonic()
    t_back_ns = time.time_ns()
    pending = [r for r in robots if r.online]
    deadline = t_back + 30
    while pending and time.monotonic() < deadline:
        for r in list(pending):
            if r.routed():
                pending.remove(r)
        time.sleep(0.02)
    bench.outage.clear()
    return {"down_s": round(t_back - t_kill, 2), "kill_ns": kill_ns, "back_ns": t_back_ns,
            "not_rerouted": len(pending)}


def _acks_stored(path: Path) -> dict[str, int]:
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=5.0)
        try:
            return {r[0]: int(r[1]) for r in conn.execute("SELECT robot, count(*) FROM acks GROUP BY robot")}
        finally:
            conn.close()
    except sqlite3.Error:
        return {}


def _figures(opts: BenchOptions, bench: _Bench, robots: list[_Robot], pushes: list[tuple[float, int]],
             events: dict, status: dict, rss: _RssSampler, rss_idle: int | None, mem: dict, cpu0: float | None,
             cpu1: float | None, t0: float, t1: float, t_last_send_ns: int, acks_stored: dict[str, int],
             load_start: list, load_end: list) -> dict:
    sent, stored = bench.sent, bench.stored
    rr = events.get("router_restart")
    if rr is not None:  # for each robot the outage lasts until its first crop sent after it is stored again
        first_ok: dict[str, int] = {}
        for (robot, _), s in sent.items():
            if s.t_ns >= rr["back_ns"] and (robot, _) in stored:
                first_ok[robot] = min(first_ok.get(robot, s.t_ns), s.t_ns)
        for (robot, _), s in sent.items():
            if rr["kill_ns"] - IN_FLIGHT_NS <= s.t_ns < first_ok.get(robot, rr["back_ns"]):
                s.outage = True
    outside = [k for k, s in sent.items() if not s.outage]
    inside = [k for k, s in sent.items() if s.outage]
    ok = [k for k in outside if k in stored]
    delays = [(stored[k] - sent[k].t_ns) / 1e6 for k in ok]
    intake = status.get("intake") or {}
    drops = {k: int(v) for k, v in intake.items()  # the labeller's queue is not a crop lost: it is stored
             if v and not k.startswith("label") and (k.startswith("rejected_") or k.endswith("_full")
                                                     or k in ("duplicate", "intake_failed", "callback_failed"))}
    # what the peer's counters do not account for never reached it (no route, Zenoh's own drops)
    never = (sum(1 for k in sent if k not in stored) - sum(v for k, v in drops.items() if k != "duplicate"
                                                           and not k.startswith("ack")))
    if never > 0:
        drops["not_received_by_the_peer"] = never
    push_ms: list[float] = []
    per_push: list[int] = []
    for i, (tp, _) in enumerate(pushes):
        t_next = pushes[i + 1][0] if i + 1 < len(pushes) else float("inf")
        n = 0
        for r in robots:
            with r.rlock:
                got = [x.t for x in r.receipts if tp <= x.t < t_next]
            if got:
                n += 1
                push_ms.append((got[0] - tp) * 1e3)
        per_push.append(n)
    span = max(t1 - t0, 1e-9)
    stored_during = sum(1 for k in stored if k in sent and stored[k] <= t_last_send_ns)
    last_store = max((stored[k] for k in ok), default=None)
    if rr is not None:
        after = [v for k, v in stored.items() if v >= rr["back_ns"]]
        rr["first_stored_after_s"] = _r((min(after) - rr["back_ns"]) / 1e9, 2) if after else None
        back = [min(stored[k] for k in stored if k[0] == robot and k in sent and sent[k].t_ns >= rr["back_ns"])
                - rr["back_ns"] for robot in first_ok]
        rr["robots_back_p99_s"] = _r(pct([b / 1e9 for b in back], 99), 2)
        rr.pop("back_ns", None)
        rr.pop("kill_ns", None)
    n_acks = sum(acks_stored.values())
    return {
        "options": {k: v for k, v in opts.__dict__.items() if k != "overrides"} | {"overrides": opts.overrides},
        "cpus": os.cpu_count(), "loadavg_start": load_start, "loadavg_end": load_end,
        "offered": len(sent), "offered_rate": _r(len(sent) / span), "sent_in_outage": len(inside),
        "stored": sum(1 for k in sent if k in stored), "stored_rate": _r(stored_during / span),
        "stored_pct": _r(100.0 * len(ok) / len(outside), 2) if outside else None,
        "lost_outside_outage": len(outside) - len(ok),
        "lost_in_outage": sum(1 for k in inside if k not in stored),
        "drops": drops,
        "store_ms_p50": _r(pct(delays, 50)), "store_ms_p99": _r(pct(delays, 99)),
        "store_ms_max": _r(max(delays) if delays else None),
        "drain_s": _r((last_store - t_last_send_ns) / 1e9, 2) if last_store is not None else None,
        "pushes": len(pushes), "receipts_min": min(per_push, default=0), "receipts_max": max(per_push, default=0),
        "robots_connected_at_push_min": min((n for _, n in pushes), default=0),
        "push_ms_p50": _r(pct(push_ms, 50)), "push_ms_p99": _r(pct(push_ms, 99)),
        "acks_sent": bench.acks_sent, "acks_stored": n_acks,
        "acks_per_push": _r(n_acks / len(pushes), 2) if pushes else None,
        "rss_idle_mb": _r(rss_idle / 1024) if rss_idle else None,
        "rss_peak_mb": _r(mem["VmHWM"] / 1024) if "VmHWM" in mem else None,
        "rss_sampled_max_mb": _r(max(kb for _, kb in rss.samples) / 1024) if rss.samples else None,
        "peer_cpu_cores": _r((cpu1 - cpu0) / span, 2) if cpu0 is not None and cpu1 is not None else None,
        "peer_intake": intake,
        **({"router_restart": rr} if rr is not None else {}),
        **({"reconnect": events["reconnect"]} if "reconnect" in events else {}),
    }


__all__ = ["BenchOptions", "format_table", "pct", "register_bench", "run_bench"]
