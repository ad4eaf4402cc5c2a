"""The fault campaign against runtimes it starts (phases 1–9 of :mod:`a4d_edge.reliability.faults`).

Fuzzed frames, attachments and ROI messages; the amplification inputs (stall of the next good
frame, peak memory) and a stream with them; fuzzed bundles and a burst; a mixed flood from two
publishers (the counter identity, :func:`flood`); hot-swaps under a stream; ``kill -9`` during
swaps; a router restarted on its port; the lines C libraries write to stderr.
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from a4d_edge import contract
from a4d_edge.procs import ManagedProcess, wait_until
from a4d_edge.zenoh_config import free_loopback_port

from .campaign import CampaignBase
from .harness import (
    ROBOT,
    Camera,
    Listener,
    Runtime,
    cam_counts,
    mem_mb,
    raw_stderr_lines,
    reset_hwm,
    session,
    start_proc,
    status,
)
from .inputs import (
    Input,
    amplification_inputs,
    bad_attachments,
    bad_rois,
    bit_flipped,
    flood_inputs,
    foreign_formats,
    jpeg,
    png,
    scene,
    trailing_bytes,
    truncated_with_eoi,
)


class RuntimePhases(CampaignBase):
    """Phases 1–9: inputs, bundles, floods, hot-swaps, kill -9, a router restart, native stderr."""

    def phase_frames(self) -> None:
        base = jpeg(scene(seed=1))
        groups = {
            "bitflip": bit_flipped(base, self.rng, self.n["bitflip"]),
            "truncated_eoi": truncated_with_eoi(base, self.rng, self.n["truncated"]),
            "foreign_declared": foreign_formats(scene(160, 120, seed=2), self.n["foreign"]),
            "trailing_bytes": trailing_bytes(base, self.rng, self.n["trailing"]),
        }
        before = cam_counts(status(self.s))
        out: dict[str, Any] = {}
        for name, inputs in groups.items():
            outcomes: dict[str, int] = {}
            for inp in inputs:
                kind, before = self.outcome(self.s, self.cam, inp, before)
                outcomes[kind] = outcomes.get(kind, 0) + 1
            out[name] = {"n": len(inputs), "served": outcomes.get("served", 0), "outcomes": outcomes}
        out["good_frame_after_ms"] = self.ping(self.listener, self.cam, self.good_frame())
        self.results["frames"] = out

    def phase_attachments_rois(self) -> None:
        good = png(scene(160, 120, seed=4))
        before = cam_counts(status(self.s))
        att: dict[str, str] = {}
        for inp in bad_attachments(good):
            kind, before = self.outcome(self.s, self.cam, inp, before)
            att[inp.name] = kind if kind == inp.expect else f"{kind} (expected {inp.expect})"
        errors_before = status(self.s)["errors"]
        answered = 0
        rois_sent = 0
        for _ in range(2):
            seq = self.seq + 1
            for data in bad_rois(seq):
                self.cam.rois.put(data)
                rois_sent += 1
            answered += self.ping(self.listener, self.cam, self.good_frame()) is not None
        errors = status(self.s)["errors"]
        roi_kinds = {k: errors.get(k, 0) - errors_before.get(k, 0) for k in ("bad_rois", "rois_too_large",
                                                                               "roi_queue_full")}
        self.results["attachments"] = att
        self.results["rois"] = {"sent": rois_sent, "counted": roi_kinds, "good_frames_answered": answered}

    def phase_amplification(self) -> None:
        """Each input, then a good frame 5 ms later: how much longer that frame waits than a normal one.

        For the frame that is served (the 4096×2160 one), the same frame with one ordinary ROI is
        measured too: the difference is what its 64 thin ROIs cost, apart from decoding 9 Mpx.
        """
        listener, cam = self.listener, self.cam
        good = self.good_frame()
        base = [lat for lat in (self.ping(listener, cam, good) for _ in range(self.n["baseline"])) if lat is not None]
        normal = float(np.median(base)) if base else float("nan")
        rows: dict[str, Any] = {}
        for inp in amplification_inputs():
            row = self._amplified(inp, good, normal)
            if inp.rois is not None:
                plain = Input(inp.name + "_one_roi", inp.payload, inp.encoding, inp.attachment,
                              rois=json.dumps({"boxes": [[100, 100, 400, 300]]}).encode())
                ref = self._amplified(plain, good, normal)
                row["same_frame_one_roi_stall_ms"] = ref.get("stall_ms")
                if row.get("stall_ms") is not None and ref.get("stall_ms") is not None:
                    row["stall_beyond_same_frame_ms"] = round(max(0.0, row["stall_ms"] - ref["stall_ms"]), 1)
            rows[inp.name] = row
        self.results["amplification"] = {"normal_frame_ms": round(normal, 2), "inputs": rows}

    def _amplified(self, inp: Input, good: Input, normal: float, gap: float = 0.005) -> dict[str, Any]:
        listener, cam, s, pid = self.listener, self.cam, self.s, self.rt.pid
        row: dict[str, Any] = {"payload_kb": round(len(inp.payload) / 1024, 1)}
        for _attempt in range(3):
            time.sleep(0.2)
            st0 = status(s)
            rss0, _ = mem_mb(pid)
            hwm_reset = reset_hwm(pid)
            seq = self.next_seq()
            t_in = time.perf_counter()
            cam.send(inp, seq)
            time.sleep(gap)
            gseq = self.next_seq()
            t_good = time.perf_counter()
            cam.send(good, gseq)
            ok = listener.wait(_has(listener.served, gseq), 30.0)
            _, hwm = mem_mb(pid)
            st1 = status(s)
            c0, c1 = cam_counts(st0), cam_counts(st1)
            if c1["stale_skipped"] > c0["stale_skipped"]:
                continue  # the input was replaced before the worker took it: not measured, try again
            kinds = {k: v - c0["frame_errors"].get(k, 0) for k, v in c1["frame_errors"].items()
                     if v > c0["frame_errors"].get(k, 0)}
            box_kinds = {k: v - st0["errors"].get(k, 0) for k, v in st1["errors"].items()
                         if v > st0["errors"].get(k, 0) and k not in kinds}
            row.update({
                "refused_as": ",".join(kinds) or "served",
                "boxes_refused": box_kinds,
                "input_served": seq in listener.served,
                "good_frame_answered": ok,
                "stall_ms": round(max(0.0, (listener.served[gseq] - t_good) * 1e3 - normal), 1) if ok else None,
                "input_to_answer_ms": round((listener.served[gseq] - t_in) * 1e3, 1) if ok else None,
                "peak_mb_above_steady": round(hwm - rss0, 1) if hwm_reset else None,
            })
            return row
        row["refused_as"] = "not measured (replaced unread three times)"
        return row

    def phase_amplification_stream(self) -> None:
        good = self.good_frame()
        # a 30 Hz stream of good frames, alone and with an amplification input every half second
        self.results["amplification_stream"] = {"without": self._stream(good, []),
                                                "with": self._stream(good, amplification_inputs())}

    def _stream(self, good: Input, amps: Sequence[Input]) -> dict[str, int]:
        listener, cam = self.listener, self.cam
        sent: list[int] = []
        t_start = time.monotonic()
        k = 0
        while time.monotonic() - t_start < self.n["stream_s"]:
            i = len(sent)
            if amps and i and i % 15 == 0:
                cam.send(amps[k % len(amps)], self.next_seq())
                k += 1
            seq = self.next_seq()
            cam.send(good, seq)
            sent.append(seq)
            time.sleep(max(0.0, t_start + (i + 1) / 30 - time.monotonic()))
        listener.wait(_has(listener.served, sent[-1]), 5.0)
        time.sleep(0.2)
        return {"good_sent": len(sent), "good_answered": sum(q in listener.served for q in sent),
                "amplification_inputs": k}

    def bad_bundles(self, version: int, salt: int = 0) -> list[tuple[str, bytes]]:
        """One of each kind of bad bundle; ``salt`` makes every round's bytes new (identical bytes are
        decided once and not acked again)."""
        from a4d_edge import bundle as B
        from a4d_edge.keys import SigningKey

        extra = {"salt": salt}
        nested = b"[" * 100_000 + str(salt).encode() + b"]" * 100_000
        good = self._bundle(version, extra=extra)
        f = dict(good.files)
        packed = B.pack(f)
        flipped = dict(f)
        flipped[B.SIGNATURE] = bytes([f[B.SIGNATURE][0] ^ 1]) + f[B.SIGNATURE][1:]
        return [
            ("garbage", os.urandom(self.rng.randint(1, 4096))),
            ("truncated", packed[: self.rng.randrange(8, len(packed) - 1)]),
            ("bit_flip", _flip(packed, self.rng.randrange(12, len(packed)), 1 << self.rng.randrange(8))),
            ("bad_signature", B.pack(flipped)),
            ("untrusted_key", self._bundle(version, key=SigningKey.generate(), extra=extra).pack()),
            ("dim_mismatch", self._bundle(version, dim=self._dim + 3, extra=extra).pack()),
            ("fingerprint_mismatch", self._bundle(version, fingerprint="0" * 64, extra=extra).pack()),
            ("manifest_nested", B.MAGIC + (1).to_bytes(4, "little") + len(B.MANIFEST).to_bytes(2, "little")
             + B.MANIFEST.encode() + len(nested).to_bytes(8, "little") + nested),
        ]

    def phase_bundles(self) -> None:
        import zenoh

        listener, s = self.listener, self.s
        pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        active0 = status(s)["active"]["version"]
        n_acks = len(listener.acks)
        sent = 0
        for i in range(self.n["bad_bundle_rounds"]):
            for _name, data in self.bad_bundles(active0 + 1, salt=i):
                pub.put(data)
                sent += 1
                listener.wait(_at_least(listener.acks, n_acks + sent), 5.0)
        bad_acks = listener.acks[n_acks:]
        st = status(s)
        self.results["bad_bundles"] = {"sent": sent, "acked": len(bad_acks),
                                       "accepted": sum(a["accepted"] for a in bad_acks),
                                       "reasons": _count(a["reason"] for a in bad_acks),
                                       "active_unchanged": st["active"]["version"] == active0}
        # a burst of valid bundles of one lineage, back to back
        v0 = st["active"]["version"]
        burst = [self._bundle(v0 + 1 + i).pack() for i in range(self.n["burst"])]
        n_acks = len(listener.acks)
        for data in burst:
            pub.put(data)
        listener.wait(lambda: len(listener.acks) >= n_acks + len(burst), 30.0)
        time.sleep(0.3)
        acks = listener.acks[n_acks:]
        versions = {a["version"] for a in acks}
        newest = v0 + len(burst)
        self.results["burst"] = {
            "sent": len(burst), "acked": len(acks), "unacked": len(set(range(v0 + 1, newest + 1)) - versions),
            "accepted": sum(a["accepted"] for a in acks), "reasons": _count(a["reason"] for a in acks if a["reason"]),
            "newest_active": status(s)["active"]["version"] == newest}
        pub.undeclare()

    def phase_flood(self) -> None:
        """Mixed inputs from two publishers, in small bursts as fast as the runtime takes them; the identity."""
        s2 = session(self.rt.port)
        try:
            cam2 = Camera(s2)
            cam2.matched()
            self.results["flood"] = flood([self.cam, cam2], lambda: status(self.s), self.n["flood"], self.rng)
        finally:
            s2.close()

    def phase_swaps(self) -> None:
        import zenoh

        listener, s, cam = self.listener, self.s, self.cam
        pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        st0 = status(s)
        v0 = st0["active"]["version"]
        c0 = cam_counts(st0)
        stop = threading.Event()
        sent: list[int] = []
        good = self.good_frame()

        def stream() -> None:
            t = time.monotonic()
            for i in range(100_000):
                if stop.is_set() or time.monotonic() - t > 120:
                    return
                seq = self.next_seq()
                cam.send(good, seq)
                sent.append(seq)
                time.sleep(max(0.0, t + (i + 1) / 30 - time.monotonic()))

        th = threading.Thread(target=stream, daemon=True)
        n_acks = len(listener.acks)
        th.start()
        try:
            for i in range(self.n["swaps"]):
                pub.put(self._bundle(v0 + 1 + i).pack())
                listener.wait(_at_least(listener.acks, n_acks + i + 1), 10.0)
                time.sleep(0.25)
        finally:
            stop.set()
            th.join(5)
        time.sleep(0.5)
        c = cam_counts(status(s))
        acks = listener.acks[n_acks:]
        lost = (c["frames_in"] - c0["frames_in"]) - (c["frames_out"] - c0["frames_out"])
        self.results["swaps"] = {"swaps": self.n["swaps"], "accepted": sum(a["accepted"] for a in acks),
                                 "frames_sent": len(sent), "frames_lost": lost,
                                 "frames_answered": sum(q in listener.served for q in sent)}
        pub.undeclare()

    # ------------------------------------------------------------ phases with their own processes

    def phase_stderr(self) -> None:
        """The same decoder-noisy inputs against native_stderr = inherit (before) and log (after)."""
        base = jpeg(scene(seed=8))
        noisy = truncated_with_eoi(base, random.Random(1), 20) + bit_flipped(base, random.Random(2), 40)
        good_png = png(scene(160, 120, seed=9))
        noisy += [Input(f"png_crc{i}", good_png[:60] + bytes([good_png[60] ^ 0xFF]) + good_png[61:], "image/png")
                  for i in range(5)]
        out = {}
        for mode in ("inherit", "log"):
            port = free_loopback_port()
            rt = Runtime(self.work, f"stderr-{mode}", self.model, port, settings={"native_stderr": mode})
            s = session(port)
            try:
                rt.wait_alive(s)
                cam = Camera(s)
                cam.matched()
                before = cam_counts(status(s))
                for inp in noisy:
                    _, before = self.outcome(s, cam, inp, before)
                native = status(s).get("native_stderr", {})
            finally:
                s.close()
                rt.stop()
            lines = rt.stderr_lines()
            out[mode] = {"inputs": len(noisy), "raw_stderr_lines": len(raw_stderr_lines(lines)),
                         "native_lines_logged": native.get("lines", 0),
                         "native_log_records": sum("a4d_edge.runtime.native" in ln for ln in lines)}
        self.results["stderr"] = out

    def phase_kill9(self) -> None:
        """kill -9 during swaps: the persisted bundle always verifies, and no acked bundle is lost."""
        import zenoh

        state = self.work / "kill9-state"
        port = free_loopback_port()
        rounds, corrupt, lost, acked = self.n["kill_rounds"], 0, 0, 0
        version = 1
        last_acked = 0
        for i in range(rounds):
            rt = Runtime(self.work, f"kill9-{i}", self.model, port, keys=[self.pub], state_dir=state)
            s = session(port)
            try:
                rt.wait_alive(s)
                st = status(s)
                if st["errors"].get("persisted_bundle_rejected"):
                    corrupt += 1
                if st["active"]["version"] < last_acked:
                    lost += 1
                listener = Listener(s)
                pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
                version = max(version, st["active"]["version"]) + 1
                pub.put(self._bundle(version).pack())
                time.sleep(self.rng.uniform(0.0, 0.3))  # sometimes before the decision, sometimes after
                with listener.cond:
                    if any(a["accepted"] and a["version"] == version for a in listener.acks):
                        last_acked = version
                        acked += 1
            finally:
                rt.kill()
                s.close()
        rt = Runtime(self.work, "kill9-final", self.model, port, keys=[self.pub], state_dir=state)
        s = session(port)
        try:
            rt.wait_alive(s)
            st = status(s)
            corrupt += bool(st["errors"].get("persisted_bundle_rejected"))
            lost += st["active"]["version"] < last_acked
        finally:
            s.close()
            rt.stop()
        self.results["kill9"] = {"rounds": rounds, "acked_before_kill": acked, "corrupt_state": corrupt,
                                 "acked_but_lost": lost}

    def phase_router(self) -> None:
        """A router-mode session killed and restarted on the same port; the runtime and camera reconnect."""
        rport = free_loopback_port()
        router_code = ("import json, sys, time, zenoh\n"
                       "c = zenoh.Config()\n"
                       "c.insert_json5('mode', '\"router\"')\n"
                       f"c.insert_json5('listen/endpoints', json.dumps(['tcp/127.0.0.1:{rport}']))\n"
                       "c.insert_json5('scouting/multicast/enabled', 'false')\n"
                       "s = zenoh.open(c)\nprint('up', flush=True)\ntime.sleep(3600)\n")

        def start_router(i: int) -> tuple[ManagedProcess, float]:
            p = start_proc([sys.executable, "-c", router_code], self.work, f"router-{i}")
            wait_until(lambda: "up" in p.log(), 30, f"router {i} to start", interval=0.01)
            return p, time.perf_counter()

        router, _ = start_router(0)
        rt = Runtime(self.work, "routed", self.model, free_loopback_port(), listen=False,
                     connect=[f"tcp/127.0.0.1:{rport}"])
        s = session(rport, mode="client", retry=True)
        rounds: list[dict[str, Any]] = []
        try:
            rt.wait_alive(s)
            listener, cam = Listener(s), Camera(s)
            cam.matched()
            good = self.good_frame()
            for i in range(self.n["router_rounds"]):
                if self.ping(listener, cam, good) is None:
                    raise RuntimeError("no answer through the router before the restart")
                router.kill()
                time.sleep(1.0)
                router, t_up = start_router(i + 1)
                answered_at = None
                deadline = time.perf_counter() + 20
                while time.perf_counter() < deadline:
                    seq = self.next_seq()
                    with contextlib.suppress(Exception):
                        cam.send(good, seq)
                    if listener.wait(_has(listener.served, seq), 0.05):
                        answered_at = listener.served[seq]
                        break
                alive = False
                with contextlib.suppress(Exception):
                    alive = bool(list(s.liveliness().get(contract.alive_key(ROBOT), timeout=2.0)))
                rounds.append({"reconnect_s": None if answered_at is None else round(answered_at - t_up, 3),
                               "liveliness_back": alive})
        finally:
            s.close()
            rt.stop()
            router.kill()
        worst = [r["reconnect_s"] for r in rounds]
        self.results["router"] = {"rounds": rounds,
                                  "worst_reconnect_s": None if None in worst or not worst else max(worst)}


def _flip(data: bytes, pos: int, mask: int) -> bytes:
    out = bytearray(data)
    out[pos] ^= mask
    return bytes(out)


def _has(d: Mapping[int, Any], key: int) -> Callable[[], bool]:
    return lambda: key in d


def _at_least(items: Sequence[Any], n: int) -> Callable[[], bool]:
    return lambda: len(items) >= n


def _count(items: Iterator[Any] | Sequence[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in items:
        out[str(x)] = out.get(str(x), 0) + 1
    return out


def flood(cams: Sequence[Camera], get_status: Callable[[], Mapping[str, Any]], n: int, rng: random.Random,
          time_limit_s: float = 120.0) -> dict[str, Any]:
    """``n`` mixed inputs from the publishers ``cams`` in turn (any seq: none, 0, repeated, 2^63 − 1), in
    bursts of 1–12 with a wait for the runtime to be idle after each, plus an ROI message every 50;
    then the counters: ``received = served + Σ errors + stale`` must hold and every input be received."""
    mix = flood_inputs()
    seqs: list[int | None] = [None, 0, 1, 7, 1 << 40, (1 << 63) - 1]

    def idle(at_least: int, timeout: float = 10.0, finished: bool = False) -> dict[str, Any]:
        """Wait until every input sent has arrived and the last one was taken (``finished``: and served/refused)."""
        deadline = time.monotonic() + timeout
        while True:
            c = cam_counts(get_status())
            if (c["frames_received"] - base["frames_received"] >= at_least
                    and c["frames_in"] + c["stale_skipped"] == c["frames_received"]
                    and (not finished or c["frames_in"] == c["frames_out"] + sum(c["frame_errors"].values()))) \
                    or time.monotonic() > deadline:
                return c
            time.sleep(0.0005)

    base = cam_counts(get_status())
    t, sent = time.monotonic(), 0
    while sent < n and time.monotonic() - t < time_limit_s:
        for _ in range(min(rng.randint(1, 12), n - sent)):
            cams[sent % len(cams)].send(mix[rng.randrange(len(mix))], seqs[rng.randrange(len(seqs))])
            sent += 1
            if sent % 50 == 0:
                cams[0].rois.put(json.dumps({"seq": sent, "boxes": [[0, 0, 40, 40]]}).encode())
        idle(sent)
    c = idle(sent, 30.0, finished=True)
    d = {k: c[k] - base[k] for k in ("frames_received", "frames_in", "frames_out", "stale_skipped")}
    errs = sum(c["frame_errors"].values()) - sum(base["frame_errors"].values())
    kinds = {k: v - base["frame_errors"].get(k, 0) for k, v in c["frame_errors"].items()
             if v > base["frame_errors"].get(k, 0)}
    return {"sent": sent, "publishers": len(cams), "send_s": round(time.monotonic() - t, 1),
            "received": d["frames_received"], "served": d["frames_out"], "errors": errs, "error_kinds": kinds,
            "stale": d["stale_skipped"],
            "identity": d["frames_received"] == d["frames_out"] + errs + d["stale_skipped"],
            "all_received": d["frames_received"] == sent}
