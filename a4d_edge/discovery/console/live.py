"""The Live page's view of the robots: the newest affordance message and frame per camera.

Why it is built this way: a robot's camera frames are large and frequent, and a console
must cost the fleet nothing when nobody looks. So the subscriptions exist only while
someone has the Live page open (they end ``live_idle_s`` after the last request); a
Zenoh callback only swaps the newest bytes into a bounded dict (no queue, no parsing, no
decoding); parsing, decoding and drawing happen when a page asks, at most once per new
message, in the console's worker threads. Rates come from arrival times, latency from
the message's own timings and the robot's status queryable (queried from this module's
thread while someone watches).
"""

from __future__ import annotations

import collections
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from a4d_edge import contract, schema

from .config import ConsoleCfg

log = logging.getLogger("a4d_edge.discovery.console.live")

FRAMES_KEPT = 4  # per camera, so the frame an affordance message was computed on is usually still here
ARRIVALS_KEPT = 64
MAX_PAYLOAD = 16 << 20
DISPLAY_WIDTH = 960
MAX_DISPLAY_HEIGHT = 1440  # a tall frame (or a declared 1×65535) is drawn at most this high


@dataclass
class _Msg:
    payload: bytes
    received_ns: int
    encoding: str = ""
    attachment: bytes | None = None


def _robot_cam(key: str, keyfn: Callable[[str, str], str]) -> tuple[str, str] | None:
    """(robot, camera) if ``key`` is exactly ``keyfn(robot, camera)`` (both key kinds put them at [1] and [3])."""
    parts = key.split("/")
    if len(parts) < 4:
        return None
    robot, cam = parts[1], parts[3]
    ok = contract.is_segment(robot) and contract.is_segment(cam) and keyfn(robot, cam) == key
    return (robot, cam) if ok else None


class LiveMonitor:
    """Newest-only subscriber for ``a4d/*/affordance/*`` and ``a4d/*/camera/*/image`` (see module doc)."""

    def __init__(self, session_fn: Callable[[], Any], cfg: ConsoleCfg):
        self._session_fn = session_fn  # the peer's Zenoh session (None until the peer started)
        self.cfg = cfg
        self._lock = threading.Lock()
        self._aff: collections.OrderedDict[tuple[str, str], _Msg] = collections.OrderedDict()
        self._frames: dict[tuple[str, str], collections.deque[_Msg]] = {}
        self._arrivals: dict[tuple[str, str], collections.deque[int]] = {}
        self._status: dict[str, tuple[dict, int]] = {}
        self._parsed: dict[tuple[str, str], tuple[int, dict | None]] = {}
        self._rendered: dict[tuple[str, str], tuple[tuple[int, int], bytes]] = {}
        self._last_view = 0.0
        self._subs: list[Any] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counters: collections.Counter[str] = collections.Counter()

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="a4d-console-live", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._undeclare()

    def touch(self) -> None:
        """A Live page asked: keep (or start) the subscriptions."""
        self._last_view = time.monotonic()

    @property
    def active(self) -> bool:
        return bool(self._subs)

    def _loop(self) -> None:
        next_status = 0.0
        while not self._stop.wait(0.2):
            try:
                watching = time.monotonic() - self._last_view < self.cfg.live_idle_s
                if watching and not self._subs:
                    self._declare()
                elif not watching and self._subs:
                    self._undeclare()
                if watching and self._subs and time.monotonic() >= next_status:
                    next_status = time.monotonic() + self.cfg.status_poll_s
                    self._query_status()
            except Exception:  # noqa: BLE001 - the Live page is best effort; the peer never depends on it
                self.counters["loop_failed"] += 1
                log.debug("live monitor", exc_info=True)

    def _declare(self) -> None:
        s = self._session_fn()
        if s is None:
            return
        self._subs = [s.declare_subscriber(contract.affordance_key("*", "*"), self._on_affordance),
                      s.declare_subscriber(contract.image_key("*", "*"), self._on_image)]
        log.info("live page open: subscribed to the robots' affordance messages and frames")

    def _undeclare(self) -> None:
        subs, self._subs = self._subs, []
        for sub in subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closing
                log.debug("undeclare", exc_info=True)
        if subs:
            log.info("live page idle: unsubscribed")

    # ------------------------------------------------------------ callbacks: swap the newest bytes in, nothing else

    def _on_affordance(self, sample: Any) -> None:
        try:
            rc = _robot_cam(str(sample.key_expr), contract.affordance_key)
            payload = sample.payload.to_bytes()
            if rc is None or len(payload) > MAX_PAYLOAD:
                self.counters["ignored"] += 1
                return
            now = time.time_ns()
            with self._lock:
                self._aff[rc] = _Msg(payload, now)
                self._aff.move_to_end(rc)
                self._arrivals.setdefault(rc, collections.deque(maxlen=ARRIVALS_KEPT)).append(now)
                while len(self._aff) > self.cfg.live_max_cameras:
                    old, _ = self._aff.popitem(last=False)
                    for d in (self._frames, self._arrivals, self._parsed, self._rendered):
                        d.pop(old, None)
        except Exception:  # noqa: BLE001 - never let a callback raise
            self.counters["callback_failed"] += 1

    def _on_image(self, sample: Any) -> None:
        try:
            rc = _robot_cam(str(sample.key_expr), contract.image_key)
            payload = sample.payload.to_bytes()
            if rc is None or len(payload) > MAX_PAYLOAD:
                self.counters["ignored"] += 1
                return
            att = sample.attachment
            msg = _Msg(payload, time.time_ns(), str(sample.encoding), None if att is None else att.to_bytes())
            with self._lock:
                if rc not in self._frames and len(self._frames) >= self.cfg.live_max_cameras:
                    self.counters["cameras_over_limit"] += 1
                    return
                self._frames.setdefault(rc, collections.deque(maxlen=FRAMES_KEPT)).append(msg)
        except Exception:  # noqa: BLE001
            self.counters["callback_failed"] += 1

    def _query_status(self) -> None:
        s = self._session_fn()
        if s is None:
            return
        for reply in s.get(contract.status_key("*"), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                msg = schema.validate(schema.STATUS, json.loads(reply.ok.payload.to_bytes()))
            except (ValueError, UnicodeDecodeError):
                self.counters["bad_status"] += 1
                continue
            with self._lock:
                self._status[str(msg["robot"])] = (msg, time.time_ns())
                while len(self._status) > self.cfg.live_max_cameras:
                    self._status.pop(next(iter(self._status)))

    # ------------------------------------------------------------ reads (console worker threads)

    def _message(self, rc: tuple[str, str], m: _Msg) -> dict | None:
        got = self._parsed.get(rc)
        if got is not None and got[0] == m.received_ns:
            return got[1]
        try:
            msg: dict | None = schema.validate(schema.AFFORDANCE, json.loads(m.payload))
        except (ValueError, UnicodeDecodeError, RecursionError):
            self.counters["bad_affordance"] += 1
            msg = None
        self._parsed[rc] = (m.received_ns, msg)
        return msg

    def snapshot(self) -> dict:
        """Every camera's newest message, summarised for the page (likely / uncertain names per object)."""
        now = time.time_ns()
        with self._lock:
            items = list(self._aff.items())
            arrivals = {rc: list(d) for rc, d in self._arrivals.items()}
            status = dict(self._status)
            frames = {rc: bool(d) for rc, d in self._frames.items()}
        cams = []
        for rc, m in items:
            msg = self._message(rc, m)
            if msg is None:
                continue
            names, tau = msg["names"], msg["tau"]
            objects = []
            for c in msg["crops"]:
                rows = list(zip(names, c["prob"], c["label"], c["uncertain"], strict=True))
                likely = sorted(((n, p) for n, p, lab, unc in rows if lab and not unc), key=lambda x: -x[1])
                unsure = sorted(((n, p) for n, p, unc in zip(names, c["prob"], c["uncertain"], strict=True) if unc),
                                key=lambda x: abs(x[1] - 0.5))
                objects.append({"box": c["box"], "object_id": c["object_id"], "detector_label": c.get("detector_label"),
                                "likely": [[n, round(p, 3)] for n, p in likely[:6]],
                                "uncertain": [[n, round(p, 3)] for n, p in unsure[:6]]})
            t = arrivals.get(rc, [])
            recent = [x for x in t if now - x <= 5_000_000_000]
            rate = (len(recent) - 1) / max((recent[-1] - recent[0]) / 1e9, 1e-3) if len(recent) >= 2 else 0.0
            st = status.get(rc[0])
            rs = None
            if st is not None:
                s, at = st
                camstat = (s.get("cameras") or {}).get(rc[1]) or {}
                rs = {"in_hz": camstat.get("in_hz"), "out_hz": camstat.get("out_hz"),
                      "latency_ms": s.get("latency_ms"), "bundle_version": (s.get("active") or {}).get("version"),
                      "age_s": round((now - at) / 1e9, 1)}
            cams.append({"robot": rc[0], "camera": rc[1], "seq": msg["seq"], "stamp_ns": msg["stamp_ns"],
                         "received_ns": m.received_ns, "age_s": round((now - m.received_ns) / 1e9, 2),
                         "bundle": msg["bundle"], "tau": tau, "task": msg["task"], "names": names,
                         "objects": objects, "rate_hz": round(rate, 2), "timings_ms": msg["timings_ms"],
                         "has_frame": frames.get(rc, False), "status": rs,
                         "image": f"/live/{rc[0]}/{rc[1]}.jpg?v={m.received_ns}"})
        cams.sort(key=lambda c: (c["robot"], c["camera"]))
        return {"cameras": cams, "subscribed": self.active, "idle_after_s": self.cfg.live_idle_s}

    def annotated_jpeg(self, robot: str, camera: str) -> bytes | None:
        """The camera's newest frame with the newest message's boxes drawn (rendered once per new message)."""
        rc = (robot, camera)
        with self._lock:
            m = self._aff.get(rc)
            frames = list(self._frames.get(rc, ()))
        if m is None:
            return None
        msg = self._message(rc, m)
        if msg is None:
            return None
        frame = next((f for f in reversed(frames) if _frame_seq(f) == msg["seq"]), frames[-1] if frames else None)
        key = (m.received_ns, 0 if frame is None else frame.received_ns)
        got = self._rendered.get(rc)
        if got is not None and got[0] == key:
            return got[1]
        jpeg = _draw(msg, frame)
        self._rendered[rc] = (key, jpeg)
        return jpeg


def _display_size(w: int, h: int) -> tuple[int, int]:
    """The drawn size of a w×h picture: DISPLAY_WIDTH wide when wider, at least 480 wide, at most
    MAX_DISPLAY_HEIGHT high — computed, so nothing of the declared size is allocated."""
    s = DISPLAY_WIDTH / w if w > DISPLAY_WIDTH else max(1.0, 480 / w)
    s = min(s, MAX_DISPLAY_HEIGHT / h)
    return max(1, round(w * s)), max(1, round(h * s))


def _frame_seq(f: _Msg) -> int | None:
    try:
        return int(json.loads(f.attachment or b"{}").get("seq"))
    except (ValueError, TypeError, AttributeError, OverflowError, RecursionError):
        return None


def _draw(msg: dict, frame: _Msg | None) -> bytes:
    import cv2

    w, h = (int(v) for v in msg["image_size"])
    img = None
    if frame is not None:
        try:
            from a4d_edge.runtime.intake import frame_from_sample  # the runtime's own decoder (raw, png, jpeg)

            rgb = frame_from_sample(msg["camera"], frame.payload, frame.encoding, frame.attachment, MAX_PAYLOAD).image
            img = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        except Exception:  # noqa: BLE001 - a bad frame: draw the boxes on grey instead
            img = None
    w, h = max(w, 1), max(h, 1)  # the schema bounds them to 1..65535: never a canvas of that size
    if img is None:
        dw, dh = _display_size(w, h)
        img = np.full((dh, dw, 3), 48, np.uint8)
    else:
        dw, dh = _display_size(img.shape[1], img.shape[0])
        if (dw, dh) != (img.shape[1], img.shape[0]):
            img = cv2.resize(img, (dw, dh), interpolation=cv2.INTER_AREA if dw < img.shape[1] else cv2.INTER_LINEAR)
    sx, sy = dw / w, dh / h  # message coordinates → display pixels
    names = msg["names"]
    for c in msg["crops"]:
        # clamped to the picture: a box far outside it (the schema allows up to 65535) is drawn at its edge
        x0, y0, x1, y1 = (min(max(int(round(v * s)), -1), lim) for v, s, lim in
                          zip(c["box"], (sx, sy, sx, sy), (dw, dh, dw, dh), strict=True))
        rows = list(zip(names, c["prob"], c["label"], c["uncertain"], strict=True))
        likely = [(n, p) for n, p, lab, unc in rows if lab and not unc]
        unsure = [(n, p) for n, p, unc in zip(names, c["prob"], c["uncertain"], strict=True) if unc]
        color = (0, 165, 255) if unsure else ((80, 200, 80) if likely else (170, 170, 170))  # BGR
        cv2.rectangle(img, (x0, y0), (x1, y1), color, 2)
        lines = [f"{n} {p:.2f}" for n, p in sorted(likely, key=lambda x: -x[1])[:3]]
        lines += [f"? {n} {p:.2f}" for n, p in sorted(unsure, key=lambda x: abs(x[1] - 0.5))[:2]]
        if c["object_id"] is not None:
            lines.insert(0, f"#{c['object_id']}")
        font, fs = cv2.FONT_HERSHEY_SIMPLEX, 0.45
        (_, th), base = cv2.getTextSize("Ag?", font, fs, 1)  # one line height for every line
        for i, text in enumerate(lines):
            tw = cv2.getTextSize(text, font, fs, 1)[0][0]
            y = y0 + 2 + (th + base + 3) * (i + 1)
            cv2.rectangle(img, (x0 + 2, y - th - 2), (x0 + 6 + tw, y + base), (32, 32, 32), -1)
            cv2.putText(img, text, (x0 + 4, y - 1), font, fs,
                        (0, 165, 255) if text.startswith("?") else (255, 255, 255), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise ValueError("could not encode the annotated frame")
    return buf.tobytes()
