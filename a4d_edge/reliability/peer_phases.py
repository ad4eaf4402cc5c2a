"""The fault campaign against the discovery peer, started as its own process (``a4d-edge discover``).

Malformed uncertain messages (none stored) and ``kill -9`` while it writes (a peer restarted
on the same store reports every crop the killed one reported); JPEG bombs, forged acks, an
ack flood and numbers beyond 63 bits; a VLM oracle that flaps (:class:`FlappingVLM`) while
crops flow in; the web console under slowloris, parallel guesses, a chunked body and huge
ids. The peer's state is read from its status queryable, as ``a4d-edge discover status`` does.
The runtime never imports the discovery package: the peer is a subprocess of the CLI.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from a4d_edge import contract
from a4d_edge.procs import ManagedProcess, query_status, wait_for
from a4d_edge.zenoh_config import free_loopback_port

from .campaign import CampaignBase
from .chat_server import ChatServer, Reply, completion
from .harness import CAM, ROBOT, mem_mb, reset_hwm, session, start_proc, write_toml
from .inputs import jpeg, jpeg_declaring, scene

VLM_CYCLE = ("up", "down", "slow", "http_500", "http_429", "malformed_json", "drip", "negative_usage", "huge_usage")


class FlappingVLM:
    """A chat-completions server on 127.0.0.1 (:class:`ChatServer`) whose behaviour the campaign switches.

    The discovery peer's VLM client (``a4d_edge.discovery.oracles.vlm``) meets what a real
    server does when it flaps: ``up`` answers (a label for the label prompt, every base name
    0/1 for a proposal); ``down`` closes the listening socket (connection refused); ``slow``
    answers after ``slow_s``, beyond the client's timeout; ``http_500`` / ``http_429`` reply
    with that status; ``malformed_json`` is HTTP 200 with a body that is not JSON; ``drip``
    sends a good answer 10 bytes every 0.1 s (each read succeeds, the whole takes longer than
    the client's timeout); ``negative_usage`` and ``huge_usage`` answer with usage figures of
    −5,000,000 and 10**30 tokens. The port stays the same throughout, as a restarted
    server's would. Standard library only.
    """

    def __init__(self, slow_s: float):
        self.slow_s = slow_s
        self.mode = "down"
        self.requests: dict[str, int] = {}
        self._lock = threading.Lock()
        self.server = ChatServer(free_loopback_port(), start=False)
        self.server.route = self._answer

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return self.server.url

    def set_mode(self, mode: str) -> None:
        if mode not in VLM_CYCLE:
            raise ValueError(f"mode {mode!r}; expected one of {VLM_CYCLE}")
        with self._lock:
            self.mode = mode
        if mode == "down":
            self.server.close()
        else:
            self.server.listen()

    def close(self) -> None:
        self.server.close()

    def _answer(self, body: Mapping[str, Any]) -> Reply:
        with self._lock:
            mode = self.mode
            self.requests[mode] = self.requests.get(mode, 0) + 1
        if mode == "http_500":
            return Reply(b'{"error": {"message": "internal error", "type": "server_error"}}', status=500)
        if mode == "http_429":
            return Reply(b'{"error": {"message": "rate limited", "type": "rate_limit"}}', status=429)
        if mode == "malformed_json":
            return Reply(b'{"id": "cmpl-1", "choices": [{"message": {"content": "{\\"label\\": 1')
        try:
            text = str(body["messages"][1]["content"][0]["text"])
        except (KeyError, IndexError, TypeError):
            text = ""
        if text.startswith("Property:"):  # the label template's user text
            answer: dict[str, Any] = {"main_object": "a block", "definition": "-", "evidence_for": "its shape",
                                      "evidence_against": "none", "evidence": "synthetic", "confidence": "high",
                                      "label": 1}
        else:  # a proposal: every base name, 0/1
            from a4d_edge.vocabulary import BASE_AFFORDANCES

            answer = {n: 0 for n in BASE_AFFORDANCES}
        tokens = {"negative_usage": (-5_000_000, -4_994_400), "huge_usage": (10 ** 30, 10 ** 30)}.get(mode, (10, 5))
        return Reply(completion(answer, tokens=tokens, model="flap"),
                     delay=self.slow_s if mode == "slow" else 0.0,  # the client has given up by then
                     drip_s=0.1 if mode == "drip" else 0.0)


class PeerPhases(CampaignBase):
    """Phases 10–11 and the console: the discovery peer (``a4d-edge discover``) as its own process."""

    def phase_peer(self) -> None:
        """The discovery peer as its own process: malformed uncertain messages; kill -9 while it writes."""
        import zenoh

        from a4d_edge import bundle as B

        block = zenoh.CongestionControl.BLOCK  # a 5 MB refused crop must not push the next ones out
        work = self.work / "peer"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        port = free_loopback_port()
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.05,
               "vlm": {"base_url": f"http://127.0.0.1:{free_loopback_port()}/v1", "model": "none"},
               "labeling": {"propose": False, "label_uncertain": False},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}}
        write_toml(work / "peer.toml", cfg)
        argv = [sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")]
        s = session(port)
        res: dict[str, Any] = {}
        peer: ManagedProcess | None = None
        try:
            peer = start_proc(argv, work, "peer0")
            st = self._peer_status(s, peer)
            if st is None:
                self.results["peer"] = {"skipped": "the discovery peer did not start: "
                                        + " | ".join(peer.stderr_lines()[-3:])[-300:]}
                peer.stop()
                return
            dim = self._dim
            ok_meta = self._uncertain_meta(0, dim)
            crop = jpeg(scene(48, 40, seed=11))
            bad = [("no_attachment", crop, None),
                   ("bad_attachment", crop, b"{not json"),
                   ("nested_attachment", crop, b"[" * 100_000 + b"]" * 100_000),
                   ("wrong_dim", crop, json.dumps({**ok_meta, "embedding": [0.1] * (dim + 3)}).encode()),
                   ("wrong_encoder", crop, json.dumps({**ok_meta, "encoder": "f" * 64}).encode()),
                   ("bad_jpeg", b"\xff\xd8\xff" + os.urandom(400), json.dumps(ok_meta).encode()),
                   ("truncated_jpeg", crop[: len(crop) // 2], json.dumps(ok_meta).encode()),
                   ("key_mismatch", crop, json.dumps({**ok_meta, "robot": "other"}).encode()),
                   ("too_large", os.urandom(5 << 20), json.dumps(ok_meta).encode())]
            key = contract.uncertain_key(ROBOT, CAM)
            for _name, payload, att in bad:
                s.put(key, payload, attachment=att, congestion_control=block)
            for i in range(self.n["peer_good"]):
                s.put(key, jpeg(scene(48, 40, seed=100 + i)),
                      attachment=json.dumps(self._uncertain_meta(i + 1, dim)).encode(), congestion_control=block)
            deadline = time.monotonic() + 15
            st = None
            while time.monotonic() < deadline:
                st = self._peer_status(s, peer, timeout=2.0)
                intake = (st or {}).get("intake", {})
                rejected = sum(v for k, v in intake.items() if k.startswith("rejected_"))
                if st and rejected >= len(bad) and st["store"]["crops"] >= self.n["peer_good"]:
                    break
                time.sleep(0.1)
            intake = (st or {}).get("intake", {})
            res["malformed"] = {"sent": len(bad), "rejected": sum(v for k, v in intake.items()
                                                                  if k.startswith("rejected_")),
                                "stored": (st or {}).get("store", {}).get("crops", 0), "good_sent": self.n["peer_good"],
                                "by_kind": {k: v for k, v in intake.items() if k.startswith("rejected_")}}
            res["attacks"] = self._peer_attacks(s, peer, key, dim)
            peer.kill()
            # kill -9 while it writes: a peer restarted on the same store reports (its status
            # queryable's store counts) every crop the killed one reported; that it opens and
            # counts the store after each kill is the integrity check
            rounds = []
            peer = start_proc(argv, work, "peer1")
            if self._peer_status(s, peer) is None:
                raise RuntimeError("the peer did not restart")
            for i in range(self.n["peer_kill_rounds"]):
                reported, t = 0, time.monotonic()
                j = 0
                while time.monotonic() - t < 3.0:
                    j += 1
                    s.put(key, jpeg(scene(48, 40, seed=1000 * (i + 1) + j)),
                          attachment=json.dumps(self._uncertain_meta(1000 * (i + 1) + j, dim)).encode(),
                          congestion_control=block)
                    if j % 5 == 0:
                        st = self._peer_status(s, peer, timeout=1.0)
                        reported = max(reported, (st or {}).get("store", {}).get("crops", 0))
                peer.kill()
                peer = start_proc(argv, work, f"peer{i + 2}")
                st = self._peer_status(s, peer)
                rows = None if st is None else int(st["store"]["crops"])
                rounds.append({"reported": reported, "in_store": rows,
                               "integrity": "ok" if st is not None else "the store did not reopen",
                               "lost": reported if rows is None else max(0, reported - rows)})
                if st is None:
                    break
            res["kill9"] = rounds
        finally:
            s.close()
            if peer is not None:
                peer.stop()
        self.results["peer"] = res

    def phase_peer_vlm(self) -> None:
        """A peer whose oracle is a VLM server that flaps: up, down, slow, 500, 429, malformed JSON, up.

        Uncertain crops flow in at a steady rate throughout. Per mode: crops stored, labels
        stored, requests the server saw, and the client's failures by kind (the peer's
        status). Then the server stays up: the seconds until labels are stored again.
        """
        if "skipped" in self.results.get("peer", {}):
            self.results["peer_vlm"] = {"skipped": self.results["peer"]["skipped"]}
            return
        import zenoh

        from a4d_edge import bundle as B

        work = self.work / "peer-vlm"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        timeout_s = 0.4
        vlm = FlappingVLM(slow_s=3 * timeout_s)
        port = free_loopback_port()
        # 2 of the crop's 4 uncertain names labelled per crop; no proposals, no refits: the
        # phase is about the client and the peer, not about learning
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.05, "refit_every": 0, "learn_interval_s": 60.0,
               "vlm": {"base_url": vlm.url, "model": "flap", "api_key_env": "", "timeout_s": timeout_s,
                       "max_retries": 1, "backoff_s": 0.05, "backoff_max_s": 0.2, "retry_after_max_s": 1.0,
                       "max_concurrency": 2, "hourly_budget": 0},
               # the peer backs off an unavailable oracle (1, 2, 4 … s by default); here it probes
               # every 0.25 s, so that each failure mode of the server reaches the client
               "labeling": {"propose": False, "label_uncertain": True, "max_labels_per_crop": 2,
                            "resolution": False, "retry_max_s": 0.25},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}}
        write_toml(work / "peer.toml", cfg)
        argv = [sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")]
        block = zenoh.CongestionControl.BLOCK
        key = contract.uncertain_key(ROBOT, CAM)
        s = session(port)
        peer: ManagedProcess | None = None
        modes = [*(VLM_CYCLE * self.n["vlm_cycles"])]
        res: dict[str, Any] = {"modes": [], "timeout_s": timeout_s, "slow_s": vlm.slow_s,
                               "mode_s": self.n["vlm_mode_s"], "crops_per_s": self.n["vlm_crops_per_s"]}
        sent = 0

        def snapshot() -> dict[str, Any]:
            st = self._peer_status(s, peer, timeout=3.0) if peer is not None else None
            if st is None:
                return {"alive": False}
            ora: dict[str, Any] = next(iter(st.get("oracles", {}).values()), {})
            return {"alive": True, "crops": st["store"].get("crops", 0), "labels": st["store"].get("labels", 0),
                    "labelled_crops": st["store"].get("labelled_crops", 0), "failures": ora.get("failures", {}),
                    "outcomes": ora.get("outcomes", {}), "intake": st.get("intake", {}),
                    "tokens": int(ora.get("tokens_in", 0)) + int(ora.get("tokens_out", 0)),
                    "usage_clamped": int(ora.get("usage_clamped", 0))}

        def send_for(seconds: float) -> int:
            nonlocal sent
            n, t0 = 0, time.monotonic()
            period = 1.0 / self.n["vlm_crops_per_s"]
            while time.monotonic() - t0 < seconds:
                seq = 50_000 + sent
                s.put(key, jpeg(scene(48, 40, seed=seq)), attachment=json.dumps(self._uncertain_meta(seq, self._dim))
                      .encode(), congestion_control=block)
                sent += 1
                n += 1
                time.sleep(max(0.0, t0 + n * period - time.monotonic()))
            return n

        def diff(a: Mapping[str, int], b: Mapping[str, int]) -> dict[str, int]:
            return {k: v - a.get(k, 0) for k, v in b.items() if v > a.get(k, 0)}

        try:
            vlm.set_mode("up")
            peer = start_proc(argv, work, "peer-vlm")
            if self._peer_status(s, peer) is None:
                res["skipped"] = "the peer did not start: " + " | ".join(peer.stderr_lines()[-3:])[-300:]
                return
            before = snapshot()
            for mode in modes:
                vlm.set_mode(mode)
                requests0 = vlm.requests.get(mode, 0)
                n = send_for(self.n["vlm_mode_s"])
                time.sleep(0.2)  # the peer's status is refreshed every 50 ms: let this mode's last errors in
                after = snapshot()
                if not after["alive"]:
                    res["modes"].append({"mode": mode, "sent": n, "peer_alive": False})
                    break
                res["modes"].append({"mode": mode, "sent": n, "stored": after["crops"] - before["crops"],
                                     "labels": after["labels"] - before["labels"],
                                     "server_requests": vlm.requests.get(mode, 0) - requests0,
                                     "client_failures": diff(before["failures"], after["failures"]),
                                     "tokens": after["tokens"] - before["tokens"],
                                     "usage_clamped": after["usage_clamped"] - before["usage_clamped"]})
                before = after
            # the server is back for good: how long until labels are stored again
            vlm.set_mode("up")
            t_back, labels_back = time.monotonic(), before.get("labels", 0)
            recovered_s = None
            while time.monotonic() - t_back < 15.0 and recovered_s is None:
                send_for(0.25)
                now = snapshot()
                if not now["alive"]:
                    break
                if now["labels"] > labels_back:
                    recovered_s = round(time.monotonic() - t_back, 2)
            if recovered_s is not None:  # one more window up: crops sent now are labelled as in the first
                first = snapshot()
                requests0 = vlm.requests.get("up", 0)
                n = send_for(self.n["vlm_mode_s"])
                time.sleep(0.2)
                last = snapshot()
                if first["alive"] and last["alive"]:
                    res["back"] = {"mode": "up again", "sent": n, "stored": last["crops"] - first["crops"],
                                   "labels": last["labels"] - first["labels"],
                                   "server_requests": vlm.requests.get("up", 0) - requests0,
                                   "client_failures": diff(first["failures"], last["failures"])}
            # every crop sent is stored (intake does not wait for the oracle)
            deadline = time.monotonic() + 10.0
            final = snapshot()
            while final["alive"] and final["crops"] < sent and time.monotonic() < deadline:
                time.sleep(0.1)
                final = snapshot()
            res.update({"sent": sent, "peer_alive": final["alive"] and peer.running,
                        "recovered_s": recovered_s, "recovered": recovered_s is not None})
            if final["alive"]:
                res.update({"stored": final["crops"], "labels": final["labels"],
                            "labelled_crops": final["labelled_crops"], "oracle_failures": final["failures"],
                            "oracle_outcomes": final["outcomes"],
                            "peer_counters": {k: v for k, v in final["intake"].items()
                                              if k in ("stored", "labels", "oracle_unavailable",
                                                       "label_unanswered", "label_failed", "intake_failed",
                                                       "label_queue_full")},
                            "stored_in_every_mode": all(m.get("stored", 0) > 0 for m in res["modes"]),
                            "server_requests": dict(vlm.requests)})
        finally:
            s.close()
            vlm.close()
            if peer is not None:
                res["peer_tracebacks"] = sum("Traceback" in ln for ln in peer.stderr_lines())
                peer.stop()
                res["peer_exit"] = peer.proc.returncode
            self.results["peer_vlm"] = res

    def _peer_attacks(self, s: Any, peer: ManagedProcess, key: str, dim: int) -> dict[str, Any]:
        """Hostile inputs against the running peer: JPEG bombs, forged acks, an ack flood, 10**30 numbers."""
        import zenoh

        block = zenoh.CongestionControl.BLOCK
        out: dict[str, Any] = {}
        seeds = iter(range(50_000, 60_000))

        def good() -> tuple[bytes, bytes]:
            i = next(seeds)
            return jpeg(scene(48, 40, seed=i)), json.dumps(self._uncertain_meta(i, dim)).encode()

        def settle(pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0) -> dict[str, Any]:
            deadline = time.monotonic() + timeout
            st: dict[str, Any] = {}
            while time.monotonic() < deadline:
                st = self._peer_status(s, peer, timeout=2.0) or {}
                if st and pred(st):
                    break
                time.sleep(0.05)
            return st

        def count(st: dict[str, Any], k: str) -> int:
            return int(st.get("intake", {}).get(k, 0))

        st0 = settle(lambda st: True)
        crops0 = st0.get("store", {}).get("crops", 0)
        # JPEG bombs: 629 bytes each, declaring 20000² and 65500² pixels (a decoded 20000² is 1.2 GB)
        hwm_ok = reset_hwm(peer.pid)
        hwm0 = mem_mb(peer.pid)[1]
        t0 = time.monotonic()
        meta = json.dumps(self._uncertain_meta(next(seeds), dim)).encode()
        for side in (20000, 65500):
            s.put(key, jpeg_declaring(side, side), attachment=meta, congestion_control=block)
        jp, at = good()
        s.put(key, jp, attachment=at, congestion_control=block)
        st = settle(lambda st: st["store"]["crops"] >= crops0 + 1
                    and count(st, "rejected_too_large") >= count(st0, "rejected_too_large") + 2)
        out["bombs"] = {"sent": 2, "rejected_too_large": count(st, "rejected_too_large")
                        - count(st0, "rejected_too_large"),
                        "good_crop_stored_after_s": round(time.monotonic() - t0, 3),
                        "peak_rss_delta_mb": round(mem_mb(peer.pid)[1] - hwm0, 1) if hwm_ok else None}
        # forged acks: another robot's name on this robot's key, and a bundle this peer never made
        def ack(robot: str, bundle_id: str, version: int) -> bytes:
            return json.dumps({"schema": contract.SCHEMA_ACK, "robot": robot, "accepted": True, "bundle_id": bundle_id,
                               "version": version, "kind": "axis", "reason": None, "detail": "forged",
                               "active": {"id": bundle_id, "version": version, "kind": "axis"},
                               "stamp_ns": time.time_ns()}).encode()

        st0 = settle(lambda st: True)
        s.put(contract.ack_key(ROBOT), ack("other", "f" * 16, 999), congestion_control=block)
        s.put(contract.ack_key(ROBOT), ack(ROBOT, "f" * 16, 999), congestion_control=block)
        st = settle(lambda st: count(st, "rejected_key_mismatch") > count(st0, "rejected_key_mismatch")
                    and count(st, "rejected_unknown_bundle") > count(st0, "rejected_unknown_bundle"))
        out["forged_acks"] = {"sent": 2, "refused": sum(count(st, k) - count(st0, k) for k in
                                                        ("rejected_key_mismatch", "rejected_unknown_bundle")),
                              "fleet_unchanged": st.get("fleet") == st0.get("fleet")}
        # an ack flood with crops among it: crops keep their own queue
        st0 = st
        crops0 = st0.get("store", {}).get("crops", 0)
        flood, crops = 2000, 20
        for i in range(flood):
            s.put(contract.ack_key(ROBOT), ack(ROBOT, "f" * 16, 999))
            if i % (flood // crops) == 0:
                jp, at = good()
                s.put(key, jp, attachment=at, congestion_control=block)
        st = settle(lambda st: st["store"]["crops"] >= crops0 + crops)
        out["ack_flood"] = {"acks": flood, "crops_sent": crops,
                            "crops_stored": st.get("store", {}).get("crops", 0) - crops0,
                            "intake_queue_full": count(st, "intake_queue_full") - count(st0, "intake_queue_full"),
                            "ack_queue_full": count(st, "ack_queue_full") - count(st0, "ack_queue_full")}
        # numbers beyond 63 bits: named refusals, not a failed insert
        st0 = st
        huge = 10 ** 30
        for name in ("seq", "stamp_ns", "object_id", "bundle"):
            jp, at = good()
            m = json.loads(at)
            if name == "bundle":
                m["bundle"]["version"] = huge
            else:
                m[name] = huge
            s.put(key, jp, attachment=json.dumps(m).encode(), congestion_control=block)
        st = settle(lambda st: count(st, "rejected_bad_attachment") >= count(st0, "rejected_bad_attachment") + 4)
        out["huge_numbers"] = {"sent": 4, "rejected_bad_attachment": count(st, "rejected_bad_attachment")
                               - count(st0, "rejected_bad_attachment"),
                               "intake_failed": count(st, "intake_failed") - count(st0, "intake_failed")}
        return out

    def phase_peer_console(self) -> None:
        """The peer's web console under attack: slowloris, parallel guesses, a chunked body, huge ids."""
        import concurrent.futures
        import http.client
        import socket
        from urllib.parse import urlencode

        from a4d_edge import bundle as B

        if "skipped" in self.results.get("peer", {}):
            self.results["peer_console"] = {"skipped": self.results["peer"]["skipped"]}
            return
        work = self.work / "peer_console"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        token = "faults-console-secret-0123"
        web = free_loopback_port()
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.2,
               "vlm": {"base_url": f"http://127.0.0.1:{free_loopback_port()}/v1", "model": "none"},
               "labeling": {"propose": False, "label_uncertain": False},
               "console": {"bind": f"127.0.0.1:{web}", "token": token, "header_timeout_s": 2.0},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{free_loopback_port()}"], "multicast_scouting": False}}
        write_toml(work / "peer.toml", cfg)
        peer = start_proc([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")], work,
                          "peer")
        res: dict[str, Any] = {}

        def login(secret: str, source: str = "127.0.0.1") -> tuple[int, str]:
            c = http.client.HTTPConnection("127.0.0.1", web, timeout=20, source_address=(source, 0))
            try:
                c.request("GET", "/login")
                r = c.getresponse()
                body = r.read()
                cookie = (r.getheader("set-cookie") or "").split(";")[0]
                m = re.search(rb'<meta name="csrf" content="([^"]+)"', body)
                c.request("POST", "/login", body=urlencode({"who": "faults", "secret": secret, "next": "/label",
                                                            "csrf": m.group(1).decode() if m else ""}),
                          headers={"Cookie": cookie, "Content-Type": "application/x-www-form-urlencoded"})
                r = c.getresponse()
                r.read()
                return r.status, (r.getheader("set-cookie") or cookie).split(";")[0]
            finally:
                c.close()

        def get(path: str, cookie: str) -> tuple[int, bytes]:
            c = http.client.HTTPConnection("127.0.0.1", web, timeout=20)
            try:
                c.request("GET", path, headers={"Cookie": cookie})
                r = c.getresponse()
                return r.status, r.read()
            finally:
                c.close()

        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and peer.running:
                try:
                    if get("/login", "")[0] == 200:
                        break
                except OSError:
                    time.sleep(0.1)
            if not peer.running or time.monotonic() >= deadline:
                res["skipped"] = "the console did not start: " + " | ".join(peer.stderr_lines()[-3:])[-300:]
                return
            status_ok, cookie = login(token, "127.0.0.9")
            page = get("/label", cookie)[1]
            m = re.search(rb'<meta name="csrf" content="([^"]+)"', page)
            csrf = m.group(1).decode() if m else ""
            # slowloris: 300 sockets with half a request head, then 20 logged-in requests
            slow = []
            try:
                for _ in range(300):
                    sk = socket.create_connection(("127.0.0.1", web))
                    sk.sendall(b"GET /label HTTP/1.1\r\nHost: x\r\n")
                    slow.append(sk)
                codes = [get(p, cookie)[0] for p in ("/api/vocabulary", "/bundles/fleet", "/api/queue?n=4",
                                                     "/label") * 5]
                t0 = time.monotonic()
                open_ = len(slow)
                while open_ and time.monotonic() - t0 < 20:
                    open_ = 0
                    for sk in slow:
                        try:
                            while sk.recv(65536, socket.MSG_DONTWAIT):
                                pass
                        except BlockingIOError:
                            open_ += 1
                        except OSError:
                            pass
                    time.sleep(0.1)
                res["slowloris"] = {"half_open": len(slow), "real_requests": len(codes),
                                    "real_ok": codes.count(200), "dropped_by_server": len(slow) - open_,
                                    "dropped_within_s": round(time.monotonic() - t0, 2), "header_timeout_s": 2.0}
            finally:
                for sk in slow:
                    sk.close()
            # 100 parallel wrong guesses from one address, then the right secret from another
            t0 = time.monotonic()
            with concurrent.futures.ThreadPoolExecutor(50) as pool:
                got = [st for st, _ in pool.map(lambda i: login(f"wrong-{i:04d}-guess"), range(100))]
            res["guesses"] = {"sent": 100, "checked_401": got.count(401), "refused_429": got.count(429),
                              "s": round(time.monotonic() - t0, 2),
                              "right_secret_elsewhere": login(token, "127.0.0.2")[0]}
            # a chunked 150 MB body, logged in
            hwm_ok = reset_hwm(peer.pid)
            hwm0 = mem_mb(peer.pid)[1]
            sk = socket.create_connection(("127.0.0.1", web), timeout=20)
            sk.sendall(b"POST /api/label HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                       + f"Cookie: {cookie}\r\nX-CSRF-Token: {csrf}\r\nTransfer-Encoding: chunked\r\n\r\n".encode())
            chunk = b"2000\r\n" + b"[" * 8192 + b"\r\n"
            sent, reply = 0, b""
            sk.settimeout(0.0)
            try:
                while sent < 150 << 20 and b"\r\n\r\n" not in reply:
                    with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionResetError):
                        sk.sendall(chunk)
                        sent += 8192
                    try:
                        reply += sk.recv(65536)
                    except BlockingIOError:
                        pass
                    except OSError:
                        break
            finally:
                sk.close()
            res["chunked"] = {"status": int(reply[9:12]) if reply[:5] == b"HTTP/" else None,
                              "client_sent_mb": round(sent / 2 ** 20, 1),
                              "peak_rss_delta_mb": round(mem_mb(peer.pid)[1] - hwm0, 1) if hwm_ok else None}
            # ids beyond 63 bits
            res["huge_ids"] = {"GET /crop/10^26.jpg": get("/crop/99999999999999999999999999.jpg", cookie)[0]}
            for name, raw in (("crop_id 10^30", json.dumps({"crop_id": 10 ** 30, "affordance": "movable",
                                                            "value": "y"})),
                              ("crop_id 1e400", '{"crop_id": 1e400, "affordance": "movable", "value": "y"}')):
                c = http.client.HTTPConnection("127.0.0.1", web, timeout=20)
                try:
                    c.request("POST", "/api/label", body=raw, headers={"Cookie": cookie, "X-CSRF-Token": csrf,
                                                                       "Content-Type": "application/json"})
                    r = c.getresponse()
                    r.read()
                    res["huge_ids"][f"POST /api/label {name}"] = r.status
                finally:
                    c.close()
            res["login_ok"] = status_ok
            res["peer_alive"] = peer.running
        finally:
            peer.stop()
            res["peer_tracebacks"] = sum("Traceback" in ln for ln in peer.stderr_lines())
            self.results["peer_console"] = res

    def _peer_status(self, s: Any, peer: ManagedProcess, timeout: float = 60.0) -> dict[str, Any] | None:
        """The lab peer's status once it reports its store; None if it exits first or the time is up."""
        found: list[dict[str, Any]] = []

        def done() -> bool:
            if not peer.running:
                return True
            msg = query_status(s, contract.peer_status_key("lab"), 0.5, required=False)
            if msg is not None and "store" in msg:  # not the empty status of a peer still starting
                found.append(msg)
                return True
            return False

        wait_for(done, timeout, interval=0.1)
        return found[0] if found else None

    def _uncertain_meta(self, seq: int, dim: int) -> dict[str, Any]:
        emb = np.random.default_rng(seq).normal(size=dim)
        emb = (emb / np.linalg.norm(emb)).tolist()
        return {"schema": contract.SCHEMA_UNCERTAIN, "reason": "uncertain", "robot": ROBOT, "camera": CAM, "seq": seq,
                "stamp_ns": time.time_ns(), "object_id": seq, "detector_label": "thing", "box": [0, 0, 48, 40],
                "task": None, "names": ["aff0", "aff1", "aff2", "aff3"], "probs": [0.5] * 4, "uncertain": [True] * 4,
                "embedding": emb, "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": self._fp,
                "encoding": "jpeg"}
