"""The discovery peer under attack: bounded intake, acks bound to their key, bounded numbers.

Real peers (the ``a4d-edge discover`` process, or :class:`DiscoveryPeer` started on Zenoh),
real Zenoh on loopback (explicit tcp/127.0.0.1 endpoints, no multicast scouting). Every wait
is bounded and waits for a condition.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import test_peer
import tomli_w
import zenoh
from test_peer import DIM, RuleOracle, _jpeg, _meta, _robot_session, _status, _uncertain_publisher

from a4d_edge import contract, schema
from a4d_edge.discovery.peer import DiscoveryPeer
from a4d_edge.errors import InputRejected
from a4d_edge.method import l2_normalize
from a4d_edge.reliability.inputs import jpeg_declaring
from helpers.runtime import stop_process
from helpers.wait import wait_until

KEY = contract.uncertain_key("r1", "cam0")
setup = pytest.fixture(test_peer.setup.__wrapped__, name="setup")  # the same peer config, keys and base bundle


def _peer_toml(setup, **extra) -> Path:
    tmp = setup["tmp"]
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"], "status_interval_s": 0.05,
        "labeling": {"propose": False, "label_uncertain": False},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{setup['port']}"], "multicast_scouting": False}, **extra,
    }))
    return toml


def _start_peer_process(setup, name: str = "peer") -> subprocess.Popen:
    toml = _peer_toml(setup)
    log = open(setup["tmp"] / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
    return subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)], cwd=setup["tmp"],
                            stdout=subprocess.DEVNULL, stderr=log)


def _mem_kb(pid: int) -> dict[str, int]:
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            out[k] = int(v.split()[0])
    return out


# ---------------------------------------------------------------- 1. image bombs at intake

def test_jpeg_bombs_are_refused_as_too_large_from_their_header(setup):
    """The 20000² and 65500² bombs (633 bytes each) never reach a decoder: rejected_too_large, peak RSS flat."""
    proc = _start_peer_process(setup)
    robot = _robot_session(setup["port"])
    try:
        wait_until(lambda: _status(robot), 60, "the peer process to answer its status")
        pub = _uncertain_publisher(robot)
        z = l2_normalize(np.ones(DIM))
        pub.put(_jpeg(0), attachment=json.dumps(_meta(0, z, "warm")).encode())  # warm the decode path up
        wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] == 1, 20, "the warm-up crop stored")
        Path(f"/proc/{proc.pid}/clear_refs").write_text("5")  # peak RSS := current RSS
        before = _mem_kb(proc.pid)
        bombs = [jpeg_declaring(20000, 20000), jpeg_declaring(65500, 65500), jpeg_declaring(30000, 30000)]
        assert all(len(b) < 1000 for b in bombs)
        for i, bomb in enumerate(bombs):
            pub.put(bomb, attachment=json.dumps(_meta(10 + i, z, f"bomb{i}")).encode())
        pub.put(_jpeg(1), attachment=json.dumps(_meta(20, z, "after")).encode())
        st = wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] == 2
                        and s["intake"].get("rejected_too_large", 0) == len(bombs) and s, 20,
                        "the bombs refused and the next crop stored")
        after = _mem_kb(proc.pid)
        grew_mb = (after["VmHWM"] - before["VmHWM"]) / 1024
        print(f"peer peak RSS {before['VmHWM'] / 1024:.1f} -> {after['VmHWM'] / 1024:.1f} MB "
              f"(+{grew_mb:.1f} MB) over {len(bombs)} bombs")
        assert grew_mb <= 20, (before, after)  # a decoded 20000² bomb alone is 1200 MB
        assert st["intake"].get("intake_failed", 0) == 0
    finally:
        robot.close()
        stop_process(proc)


# ---------------------------------------------------------------- 4. acks bound to their key, their own queue

def _ack(robot: str, bundle_id: str | None, version: int | None, accepted: bool = True, active=None) -> bytes:
    active = active or {"id": bundle_id, "version": version, "kind": "axis"}
    return json.dumps({"schema": schema.ACK, "robot": robot, "accepted": accepted, "bundle_id": bundle_id,
                       "version": version, "kind": "axis", "reason": None if accepted else "not_newer",
                       "detail": "ok", "active": active, "stamp_ns": time.time_ns()}).encode()


def test_forged_acks_are_refused_and_the_fleet_is_unchanged(setup):
    peer = DiscoveryPeer(setup["cfg"], oracle=RuleOracle({}))
    base = peer.current
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        wait_until(lambda: _status(robot), 20, "the peer's status")
        # r2's identity on r1's key; a bundle this peer never made; the real base bundle on the right key
        robot.put(contract.ack_key("r1"), _ack("r2", base.bundle_id, base.version))
        robot.put(contract.ack_key("r2"), _ack("r2", "f" * 16, 999))
        robot.put(contract.ack_key("r2"), _ack("r2", base.bundle_id, base.version, accepted=False,
                                                active={"id": "f" * 16, "version": 999, "kind": "axis"}))
        robot.put(contract.ack_key("r2"), _ack("r2", base.bundle_id, base.version + 1))  # wrong version
        robot.put(contract.ack_key("r1"), _ack("r1", base.bundle_id, base.version))
        st = wait_until(lambda: (s := _status(robot)) and s["fleet"].get("r1")
                        and s["intake"].get("rejected_unknown_bundle", 0) == 3 and s, 20, "the acks decided")
        assert st["intake"]["rejected_key_mismatch"] == 1
        assert set(st["fleet"]) == {"r1"} and st["fleet"]["r1"]["version"] == base.version
        assert peer.store.fleet().keys() == {"r1"}
    finally:
        robot.close()
        peer.close()


def test_an_ack_flood_leaves_crop_intake_alone(setup):
    cfg = setup["cfg"]
    cfg.labeling.propose = False
    cfg.labeling.label_uncertain = False
    peer = DiscoveryPeer(cfg, oracle=RuleOracle({}))
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        wait_until(lambda: _status(robot), 20, "the peer's status")
        pub = _uncertain_publisher(robot)
        acks = robot.declare_publisher(contract.ack_key("r1"), congestion_control=zenoh.CongestionControl.BLOCK)
        forged = _ack("r1", "f" * 16, 999)
        n_crops = 40
        rng = np.random.default_rng(3)
        for i in range(2000):
            acks.put(forged)
            if i % 50 == 0:
                pub.put(_jpeg(100 + i), attachment=json.dumps(_meta(i, l2_normalize(rng.normal(size=DIM)),
                                                                    f"o{i}")).encode())
        st = wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] == n_crops and s, 30,
                        f"all {n_crops} crops stored")
        intake = st["intake"]
        assert intake.get("intake_queue_full", 0) == 0, intake
        decided = intake.get("rejected_unknown_bundle", 0) + intake.get("ack_queue_full", 0)
        assert intake.get("ack_received", 0) + intake.get("ack_queue_full", 0) == 2000, intake
        assert decided <= 2000 and peer.store.fleet() == {}
    finally:
        robot.close()
        peer.close()


# ---------------------------------------------------------------- 6. numbers from outside, 11. names from keys

HUGE = 10 ** 30


@pytest.mark.parametrize("field", ["seq", "stamp_ns", "object_id", "bundle.version", "box", "probs", "embedding"])
def test_out_of_range_numbers_in_uncertain_messages_are_bad_attachments(setup, field):
    cfg = setup["cfg"]
    peer = DiscoveryPeer(cfg, oracle=RuleOracle({}))
    try:
        meta = _meta(1, l2_normalize(np.ones(DIM)), "o1")
        if field == "bundle.version":
            meta["bundle"]["version"] = HUGE
        elif field == "box":
            meta["box"] = [0, 0, 48, HUGE]
        elif field == "probs":
            meta["probs"] = [10 ** 400] + meta["probs"][1:]
        elif field == "embedding":
            meta["embedding"] = [10 ** 400] + meta["embedding"][1:]
        else:
            meta[field] = HUGE
        with pytest.raises(InputRejected) as e:
            peer.ingest(KEY, _jpeg(1), json.dumps(meta).encode(), time.time_ns())
        assert e.value.kind == "bad_attachment", e.value
        # 1e400 in JSON is a float infinity: refused too
        raw = json.dumps(_meta(2, l2_normalize(np.ones(DIM)), "o2")).replace('"seq": 2', '"seq": 1e400')
        with pytest.raises(InputRejected) as e:
            peer.ingest(KEY, _jpeg(2), raw.encode(), time.time_ns())
        assert e.value.kind == "bad_attachment"
        assert peer.store.counts()["crops"] == 0
    finally:
        peer.store.close()


def test_names_off_the_key_pattern_and_zero_embeddings_are_refused(setup):
    peer = DiscoveryPeer(setup["cfg"], oracle=RuleOracle({}))
    try:
        z = l2_normalize(np.ones(DIM))
        for robot in ("..", "<b>r1</b>", "r 1", "r'1", "a" * 65, ".hidden"):
            meta = _meta(1, z, "o1", robot=robot)
            with pytest.raises(InputRejected) as e:
                peer.ingest(f"a4d/{robot}/uncertain/cam0", _jpeg(1), json.dumps(meta).encode(), time.time_ns())
            assert e.value.kind == "bad_key", (robot, e.value)
        with pytest.raises(InputRejected) as e:
            peer.ingest(KEY, _jpeg(1), json.dumps(_meta(1, np.zeros(DIM), "o1")).encode(), time.time_ns())
        assert e.value.kind == "bad_embedding"
        huge = json.dumps(_meta(1, np.full(DIM, 1e300), "o1")).encode()  # finite in JSON, inf in float32
        with pytest.raises(InputRejected) as e:
            peer.ingest(KEY, _jpeg(1), huge, time.time_ns())
        assert e.value.kind == "bad_embedding"
        crop_id, new = peer.ingest(contract.uncertain_key("r1.lab-2_x", "cam0"), _jpeg(2),
                                   json.dumps(_meta(2, z, "o2", robot="r1.lab-2_x")).encode(), time.time_ns())
        assert new and peer.store.counts()["crops"] == 1
    finally:
        peer.store.close()


# ---------------------------------------------------------------- 12. kill -9 during a push, then restart

def test_after_kill_9_during_a_push_the_restarted_peer_answers_and_stores_new_crops(setup, monkeypatch):
    """The peer process learns from a VLM stand-in and pushes; it is killed the moment its push reaches the
    robot, and restarted on the same port. The robot session that stayed open (with the runtime's
    connect/retry, as real robots have) gets the status answered again, the restarted peer serves the pushed
    bundle and stores the crops sent after the restart. (With Zenoh's default connect/retry — 1 s, ×2, at
    most 4 s — a session retries at 1, 3, 7 s whatever the peer does, so a 3 s wait would prove nothing.)"""
    import base64
    import os
    import signal

    from test_peer import BASE, NEW, objects_around, truth

    from a4d_edge import bundle as B
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.runtime.config import ROBOT_RETRY
    from a4d_edge.vocabulary import BASE_AFFORDANCES
    from a4d_edge.zenoh_config import ZenohSettings, build_config
    from helpers.chat import ChatServer, Reply, completion

    objects = objects_around(NEW, 300, seed=1)
    by_jpeg: dict[str, np.ndarray] = {}
    chat = ChatServer()

    def route(body: dict) -> Reply:  # a VLM that answers by the hidden rule of the crop's object
        z = by_jpeg.get(body["messages"][1]["content"][1]["image_url"]["url"].split(",", 1)[1])
        text = body["messages"][1]["content"][0]["text"]
        if z is None:
            return Reply({"error": "unknown crop"}, status=400)
        if text.startswith("Task:"):
            return Reply(completion({**{n: 0 for n in BASE_AFFORDANCES}, **{n: truth(z, n) for n in (*BASE, NEW)}}))
        name = text.splitlines()[0].split(": ", 1)[1]
        return Reply(completion({"main_object": "x", "definition": "-", "evidence_for": "-", "evidence_against": "-",
                                 "confidence": "high", "evidence": "-", "label": truth(z, name)}))

    chat.route = route
    monkeypatch.setenv("A4D_TEST_KEY", "sk-test")
    toml = setup["tmp"] / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["vlm"], "status_interval_s": 0.05, "learn_interval_s": 0.2,
        "refit_every": 0, "learn": {"min_labels": 16}, "labeling": {"resolution": False},
        "vlm": {"base_url": chat.url, "model": "m", "api_key_env": "A4D_TEST_KEY", "timeout_s": 5.0,
                "max_retries": 0},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{setup['port']}"], "multicast_scouting": False}}))

    def start(i: int) -> subprocess.Popen:
        log = open(setup["tmp"] / f"peer{i}.log", "w")  # noqa: SIM115 - the process holds it
        return subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)],
                                cwd=setup["tmp"], stdout=subprocess.DEVNULL, stderr=log)

    robot = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{setup['port']}"],
                                                  multicast_scouting=False,
                                                  extra={"connect/retry": json.dumps(ROBOT_RETRY)})))
    pushed: list[bytes] = []
    sub = robot.declare_subscriber(contract.BUNDLE_KEYS, lambda s: pushed.append(s.payload.to_bytes()))
    seq = iter(range(len(objects)))

    def put() -> None:
        i = next(seq)
        jpeg = _jpeg(7000 + i)
        by_jpeg[base64.b64encode(jpeg).decode()] = objects[i]
        robot.put(KEY, jpeg, attachment=json.dumps(_meta(i, objects[i], f"o{i}")).encode())

    proc = start(0)
    try:
        wait_until(lambda: _status(robot), 60, "the peer process to answer")

        def push_seen() -> bool:
            if not pushed:
                put()  # crops keep coming while the peer learns
            return bool(pushed)

        wait_until(push_seen, 120, "a learned bundle pushed to the robot", interval=0.05)
        os.kill(proc.pid, signal.SIGKILL)  # the moment the push reached the robot
        proc.wait(10)
        version = B.verify(pushed[-1], TrustedKeys([setup["key"].public])).version
        t_kill = time.monotonic()
        proc = start(1)
        st = wait_until(lambda: _status(robot), 60, "the restarted peer's status, on the session that stayed open")
        answered_s = time.monotonic() - t_kill
        before = st["store"]["crops"]
        assert st["bundles"]["current"]["version"] == version  # it resumed from the bundle it was pushing
        for _ in range(10):
            put()
        st = wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] >= before + 10 and s, 30,
                        "10 crops sent after the restart stored")
        print(f"killed right after pushing v{version}; the restarted peer answered its status "
              f"{answered_s:.2f} s after the restart began; 10 new crops stored ({st['store']['crops']} in all)")
        replies = [r.ok.payload.to_bytes() for r in robot.get(contract.bundle_key("lab", "base"), timeout=5.0)
                   if r.ok is not None]
        assert replies and B.verify(replies[0], TrustedKeys([setup["key"].public])).version == version
    finally:
        sub.undeclare()
        robot.close()
        stop_process(proc)
        chat.close()
