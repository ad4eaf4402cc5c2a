"""A running discovery peer with its console, a logged-in HTTP client, and the robot side.

Everything is real: a :class:`DiscoveryPeer` on Zenoh loopback with its SQLite store, the
console's uvicorn on 127.0.0.1:0, and a real ``a4d-edge run`` process on the committed toy
graph (:func:`real_runtime`) fed real camera frames (:class:`CameraFeed`). The peer's
bundles carry the toy graph's encoder fingerprint (``ENCODER``) and its 16-D axes, so the
runtime verifies and takes them. Only the oracle is a stand-in (a hidden rule per
affordance, as in ``test_peer.py``). :class:`StandInRuntime` (a subscriber that verifies
like the runtime and acks) stays for the tests that need an ack for every push: the real
runtime ignores bytes it has already decided on, so it cannot show a repeated push's
``not_newer`` refusal.
"""

from __future__ import annotations

import contextlib
import http.cookiejar
import json
import re
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

import cv2
import numpy as np
import zenoh

from a4d_edge import bundle as B
from a4d_edge import contract, schema
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.discovery.console.config import ConsoleCfg
from a4d_edge.discovery.console.server import ConsoleServer
from a4d_edge.discovery.oracles import Crop, Label, OracleCannotAnswer, Proposal
from a4d_edge.discovery.peer import DiscoveryPeer
from a4d_edge.errors import BundleRejected
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.method import AxisSet, CalibrationTables, l2_normalize
from a4d_edge.vocabulary import BASE_AFFORDANCES
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port
from helpers.runtime import TOY_DIM, RuntimeProc, put_frame, toy_fingerprint, wait_for_subscribers, write_config
from helpers.wait import wait_until

DIM = TOY_DIM
ENCODER = toy_fingerprint()  # the toy graph's encoder: a real runtime on it takes the peer's bundles
TOKEN = "console-test-token-0123"
ORACLE_KNOWS = "foldable"   # the stand-in simulator labels this one (the peer learns it → v2)
PEOPLE_LABEL = "traversable"  # … and cannot test this one: people must


def rule(name: str) -> np.ndarray:
    return l2_normalize(np.random.default_rng(sum(map(ord, name)) * 7 + 3).normal(size=DIM))


def truth(emb: np.ndarray, name: str) -> int:
    return int(float(np.asarray(emb) @ rule(name)) > 0.0)


def embeddings(n: int, seed: int) -> np.ndarray:
    """Two loose clusters either side of the oracle's rule (CLIP-like structure), ~40 % positive."""
    rng = np.random.default_rng(seed)
    side = np.where(rng.random(n) < 0.4, 1.0, -1.0)[:, None]
    r = rule(ORACLE_KNOWS)[None]
    return l2_normalize(0.6 * side * r + rng.normal(size=(n, DIM)) / np.sqrt(DIM))


def crop_jpeg(i: int) -> bytes:
    """A small synthetic object on a floor: a low platform, a box, a ramp or a ball."""
    rng = np.random.default_rng(100 + i)
    h, w = 120, 160
    yy = np.linspace(0, 1, h)[:, None, None]
    floor = (np.array([150, 160, 170]) * (0.7 + 0.3 * yy)).astype(np.uint8)
    img = np.broadcast_to(floor, (h, w, 3)).copy()
    color = tuple(int(c) for c in rng.integers(40, 230, 3))
    kind = i % 4
    if kind == 0:
        cv2.rectangle(img, (20, 78), (140, 100), color, -1)
    elif kind == 1:
        cv2.rectangle(img, (50, 25), (110, 100), color, -1)
    elif kind == 2:
        cv2.fillPoly(img, [np.array([[15, 100], [145, 100], [145, 45]], np.int32)], color)
    else:
        cv2.circle(img, (80, 70), 30, color, -1)
    cv2.putText(img, f"obj{i}", (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()


def uncertain_meta(seq: int, emb: np.ndarray, oid: str, names: list[str], probs: list[float]) -> dict:
    return {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": "r1", "camera": "cam0", "seq": seq,
            "stamp_ns": time.time_ns(), "object_id": oid, "detector_label": "thing", "box": [0, 0, 160, 120],
            "task": "drive onto the low platform", "names": names, "probs": probs,
            "uncertain": [0.1 < p < 0.9 for p in probs], "embedding": [float(v) for v in emb],
            "bundle": {"id": "base", "version": 1, "kind": "axis"}, "encoder": ENCODER, "encoding": "jpeg"}


ORACLE_LABELS = (ORACLE_KNOWS, "movable", "graspable")
LATE_NAME = "breakable"  # proposed only for the crops the peer asks about last: still pending ("proposed")


class RuleOracle:
    """Proposes the names for every crop; labels ``ORACLE_LABELS`` only, and only for the first ``knows`` objects."""

    name = "simulator"

    def __init__(self, objects: dict[str, np.ndarray], knows: int):
        self.objects = objects
        self.known = set(list(objects)[:knows])
        self.late = set(list(objects)[:6])  # the peer proposes newest first: these come last

    def propose(self, crop: Crop, task, known) -> Proposal:
        z = self.objects[crop.object_id]
        names = {PEOPLE_LABEL: truth(z, PEOPLE_LABEL), ORACLE_KNOWS: truth(z, ORACLE_KNOWS)}
        if crop.object_id in self.late:
            names[LATE_NAME] = 1
        return Proposal(names, self.name, raw=json.dumps({"task": task, "note": "from the task table"}))

    def label(self, crop: Crop, affordance: str) -> Label:
        if affordance not in ORACLE_LABELS or crop.object_id not in self.known:
            raise OracleCannotAnswer(f"no physics test for {affordance} on {crop.object_id}")
        v = truth(self.objects[crop.object_id], affordance)
        return Label(affordance, v, "high", self.name, evidence=f"physics test: {affordance} {'yes' if v else 'no'}")


@dataclass
class Rig:
    tmp: Path
    key: SigningKey
    cfg: DiscoveryConfig
    peer: DiscoveryPeer
    console: ConsoleServer
    port: int  # the peer's Zenoh port
    objects: dict[str, np.ndarray]
    crop_ids: dict[str, int] = field(default_factory=dict)  # object id → crop id

    @property
    def url(self) -> str:
        return self.console.url

    def truth_of(self, crop_id: int, name: str) -> int:
        oid = next(o for o, c in self.crop_ids.items() if c == crop_id)
        return truth(self.objects[oid], name)

    def client(self, who: str | None = "ana") -> Client:
        c = Client(self.url)
        if who is not None:
            c.login(who, TOKEN)
        return c


def make_base_bundle(key: SigningKey, path: Path) -> B.Bundle:
    rng = np.random.default_rng(0)
    names = list(BASE_AFFORDANCES)
    axes = AxisSet.from_text_embeddings(names, rng.normal(size=(len(names), DIM)), rng.normal(size=(len(names), DIM)))
    base = B.build(axes, CalibrationTables.identity(len(names)), prompts=None, encoder_fingerprint=ENCODER, version=1,
                   key=key, lineage="base")
    B.write(base, path)
    return base


@contextlib.contextmanager
def running_rig(tmp: Path, *, n_crops: int = 40, oracle_knows: int = 28, learn: bool = True,
                console: dict | None = None, store: str | None = None) -> Iterator[Rig]:
    """Peer + console; with ``learn`` it waits until the peer learned ``ORACLE_KNOWS`` (bundle v2).
    ``store``: the store's path or URL (default an SQLite file in ``tmp``)."""
    key = SigningKey.generate("console test peer")
    key.save(tmp / "peer")
    base = make_base_bundle(key, tmp / "base.a4db")
    port = free_loopback_port()
    cfg = DiscoveryConfig(peer="lab", store=store or str(tmp / "store.sqlite"), key=str(tmp / "peer"),
                          base_bundle=str(tmp / "base.a4db"), trusted_keys=[str(tmp / "peer.pub")],
                          learn_interval_s=0.2, status_interval_s=0.5, refit_every=0, batch_size=32,
                          zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    cfg.labeling.propose = learn
    cfg.console = ConsoleCfg(bind="127.0.0.1:0", token=TOKEN, live_idle_s=2.0, status_poll_s=0.5,
                             **(console or {}))
    zs = embeddings(n_crops, seed=3)
    objects = {f"obj{i}": z for i, z in enumerate(zs)}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects, oracle_knows if learn else 0))
    rng = np.random.default_rng(9)
    crop_ids = {}
    for i, (oid, z) in enumerate(objects.items()):
        probs = [float(p) for p in rng.uniform(0.05, 0.95, len(base.names))]
        meta = uncertain_meta(i, z, oid, base.names, probs)
        crop_ids[oid], _ = peer.ingest(contract.uncertain_key("r1", "cam0"), crop_jpeg(i), json.dumps(meta).encode(),
                                       time.time_ns())
    if not learn:  # the names people label, without the oracle's proposals
        peer.store.vocab_propose(PEOPLE_LABEL, "blocking", "simulator", crop_id=crop_ids["obj0"])
    server = ConsoleServer(peer, cfg.console)
    try:
        peer.start()
        server.start()
        rig = Rig(tmp, key, cfg, peer, server, port, objects, crop_ids)
        if learn:
            wait(lambda: peer.current.version >= 2, 60, "the peer to learn foldable from the oracle's labels")
            wait(lambda: not peer.store.crops_to_propose(), 30, "proposals for every crop")
            wait(lambda: _late_support(peer) == 6, 30, "the last proposals in the vocabulary")
            wait(_settled(peer), 30, "the oracle's last labels")
        yield rig
    finally:
        server.stop()
        peer.close()


def _late_support(peer: DiscoveryPeer) -> int:
    e = peer.store.vocab_entry(LATE_NAME)
    return 0 if e is None else int((e.provenance.get("memory") or {}).get("support", 0))


def _settled(peer: DiscoveryPeer):
    """True once the store's label count has not moved for half a second (the labeler is idle)."""
    seen = {"n": -1, "since": time.monotonic()}

    def pred() -> bool:
        n = len(peer.store.labels())
        if n != seen["n"]:
            seen.update(n=n, since=time.monotonic())
        return time.monotonic() - seen["since"] > 0.5

    return pred


wait = wait_until


# ---------------------------------------------------------------- HTTP

class Client:
    """A browser-like client: cookie jar, CSRF token from the pages, JSON or form posts."""

    def __init__(self, url: str, jar: http.cookiejar.CookieJar | None = None):
        self.url = url
        self.jar = jar if jar is not None else http.cookiejar.CookieJar()  # a shared jar: tabs of one browser
        self.opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(self.jar), _NoRedirect())
        self.csrf = ""

    def request(self, method: str, path: str, *, data: bytes | None = None, headers: dict | None = None
                ) -> tuple[int, dict, bytes]:
        req = urllib.request.Request(self.url + path, data=data, method=method, headers=headers or {})
        try:
            with self.opener.open(req, timeout=10) as r:
                return r.status, {k.lower(): v for k, v in r.headers.items()}, r.read()
        except urllib.error.HTTPError as e:
            with e:
                return e.code, {k.lower(): v for k, v in e.headers.items()}, e.read()

    def get(self, path: str, **kw: Any) -> tuple[int, dict, bytes]:
        status, headers, body = self.request("GET", path, **kw)
        m = re.search(rb'<meta name="csrf" content="([^"]+)"', body)
        if m:
            self.csrf = m.group(1).decode()
        return status, headers, body

    def json(self, path: str) -> tuple[int, Any]:
        status, _, body = self.get(path, headers={"Accept": "application/json"})
        return status, json.loads(body)

    def post_json(self, path: str, obj: Any, *, csrf: str | None = None) -> tuple[int, Any]:
        token = self.csrf if csrf is None else csrf
        status, _, body = self.request("POST", path, data=json.dumps(obj).encode(),
                                       headers={"Content-Type": "application/json", "X-CSRF-Token": token,
                                                "Accept": "application/json"})
        return status, json.loads(body)

    def post_form(self, path: str, fields: dict, *, csrf: str | None = None, accept_json: bool = False
                  ) -> tuple[int, dict, bytes]:
        data = urlencode({**fields, "csrf": self.csrf if csrf is None else csrf}).encode()
        headers = {"Content-Type": "application/x-www-form-urlencoded"}
        if accept_json:
            headers["Accept"] = "application/json"
        return self.request("POST", path, data=data, headers=headers)

    def login(self, who: str, secret: str) -> int:
        self.get("/login")
        status, headers, _ = self.post_form("/login", {"who": who, "secret": secret, "next": "/label"})
        if status == 303:
            self.get("/label")  # the session's new CSRF token
        return status


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *a: Any, **kw: Any) -> None:
        return None


# ---------------------------------------------------------------- the robot side

def robot_session(port: int) -> zenoh.Session:
    return zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)))


class StandInRuntime:
    """Takes pushed bundles as the runtime does (verify, check_against the running version) and acks each."""

    def __init__(self, session: zenoh.Session, key: SigningKey, robot: str = "r1", active: B.Bundle | None = None):
        self.session = session
        self.robot = robot
        self.trusted = TrustedKeys([key.public])
        self.active = {"id": active.bundle_id, "version": active.version, "kind": active.kind} if active else \
            {"id": "builtin", "version": 0, "kind": "builtin"}
        self.received: list[dict] = []
        self._lock = threading.Lock()
        self._pub = session.declare_publisher(contract.ack_key(robot))
        self._sub = session.declare_subscriber(contract.BUNDLE_KEYS, self._on_bundle)

    def sync(self, peer: str = "lab", lineage: str = "base", timeout: float = 10.0) -> None:
        """Return once the peer has seen this runtime's subscription.

        A query answered by the peer travels the same link after the subscriber's
        declaration, so the peer has processed the declaration by the time it replies.
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in self.session.get(contract.bundle_key(peer, lineage), timeout=2.0)):
                return
        raise AssertionError("the peer never answered the runtime's bundle query")

    def _on_bundle(self, sample: Any) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            try:
                b = B.verify(data, self.trusted, expect_fingerprint=ENCODER, active_version=self.active["version"])
                self.active = {"id": b.bundle_id, "version": b.version, "kind": b.kind}
                ack = {"accepted": True, "bundle_id": b.bundle_id, "version": b.version, "kind": b.kind,
                       "reason": None, "detail": "swapped" + (" (rollback)" if b.manifest.get("rollback") else "")}
            except BundleRejected as e:
                manifest = json.loads(B.unpack(data)[B.MANIFEST])
                ack = {"accepted": False, "bundle_id": manifest["bundle_id"], "version": manifest["version"],
                       "kind": manifest["kind"], "reason": e.reason.value, "detail": e.detail}
            msg = schema.validate(schema.ACK, {"schema": schema.ACK, "robot": self.robot, **ack,
                                               "active": dict(self.active), "stamp_ns": time.time_ns()})
            self.received.append(msg)
        self._pub.put(json.dumps(msg).encode())

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


# ---------------------------------------------------------------- the real runtime and its camera

@dataclass
class RealRuntime:
    proc: RuntimeProc
    session: zenoh.Session  # connected to the runtime and the peer: the camera's and the test's side
    robot: str
    port: int


@contextlib.contextmanager
def real_runtime(rig: Rig, robot: str = "r1") -> Iterator[RealRuntime]:
    """``a4d-edge run`` on the toy graph, connected to the rig's peer and trusting the peer's key.

    It starts on the rig's base bundle (v1) the way a robot restarts on a bundle it persisted
    earlier: resumed silently (no ack) and without the start-up bundle query, so the peer's
    fleet table has no row for it until it acks a push, and it still runs v1 although the
    peer already learned v2. Its uncertain crops are off (``uncertain_rate`` 0), so the label
    queue holds the rig's known objects only (the oracle's hidden rule needs them).
    Returns once the runtime is alive, the peer has seen it (its liveliness token comes
    after its subscriptions, on the same link) and it subscribes to the camera's keys.
    """
    from a4d_edge.runtime.swap import ACTIVE_FILE

    tmp = rig.tmp / f"runtime-{robot}"
    state = tmp / "state"
    state.mkdir(parents=True)
    (state / ACTIVE_FILE).write_bytes((rig.tmp / "base.a4db").read_bytes())
    port = free_loopback_port()
    cfg = write_config(tmp, port, robot=robot, keys=[rig.tmp / "peer.pub"], state_dir=state, connect_to=rig.port,
                       settings={"query_bundles_at_start": False,
                                 "limits": {"uncertain_rate": 0.0, "uncertain_burst": 0,
                                            "audit_fraction": 0.0}})
    proc = RuntimeProc(cfg, tmp / "runtime.log")
    session = None
    try:
        session = zenoh.open(build_config(ZenohSettings(
            mode="peer", connect=[f"tcp/127.0.0.1:{port}", f"tcp/127.0.0.1:{rig.port}"], multicast_scouting=False)))
        proc.wait_alive(session, robot, timeout=30)
        proc.wait_alive(rig.peer.session, robot, timeout=15)  # the peer knows its bundle subscription
        wait_for_subscribers(session, [contract.image_key(robot, "cam0"), contract.rois_key(robot, "cam0")])
        yield RealRuntime(proc, session, robot, port)
    finally:
        if session is not None:
            session.close()
        proc.stop()


class CameraFeed:
    """A camera and its detector: :func:`helpers.runtime.put_frame` JPEG frames with ROIs at ``hz``, in a thread.

    Bounded: it stops after ``max_frames`` frames or ``max_s`` seconds, or when closed.
    """

    def __init__(self, session: zenoh.Session, robot: str = "r1", camera: str = "cam0", hz: float = 5.0,
                 max_s: float = 60.0, max_frames: int = 600):
        self.session, self.robot, self.camera, self.hz = session, robot, camera, hz
        self.max_s, self.max_frames = max_s, max_frames
        self.sent = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, name="camera-feed", daemon=True)
        self._t.start()

    def _run(self) -> None:
        t0 = time.monotonic()
        try:
            while (not self._stop.is_set() and self.sent < self.max_frames
                   and time.monotonic() - t0 < self.max_s):
                put_frame(self.session, self.robot, self.camera, self.sent, fmt="jpeg")
                self.sent += 1
                self._stop.wait(max(0.0, t0 + self.sent / self.hz - time.monotonic()))
        except BaseException as e:  # noqa: BLE001 - reported by close(), not lost in the thread
            self.error = e

    def close(self) -> None:
        self._stop.set()
        self._t.join(timeout=10)
        if self.error is not None:
            raise AssertionError(f"the camera feed failed: {self.error!r}")
