"""The peer's crop intake (``a4d_edge/discovery/intake.py``): fair bounded queue, validators, group commits.

The queue is a plain data structure and is tested as one; the rest runs a real peer on real
Zenoh (tcp/127.0.0.1, multicast scouting off) and a real SQLite store.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace as dataclasses_replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import test_peer
import tomli_w
import zenoh
from test_peer import DIM, _jpeg, _meta, _robot_session, _status

from a4d_edge import contract
from a4d_edge.discovery.config import IntakeCfg
from a4d_edge.discovery.intake import FairQueue, Pending
from a4d_edge.discovery.peer import DiscoveryPeer
from a4d_edge.discovery.store import DiscoveryStore
from a4d_edge.errors import ConfigError, InputRejected
from a4d_edge.method import l2_normalize
from helpers.wait import wait_until

setup = pytest.fixture(test_peer.setup.__wrapped__, name="setup")


def _item(robot: str, n: int, size: int = 100) -> Pending:
    return Pending(robot, f"a4d/{robot}/uncertain/cam0", bytes([n % 256]) * size, None, n)


def test_a_flooding_robot_loses_its_own_crops_and_the_others_are_served_in_turn():
    q = FairQueue(max_items=10, max_bytes=1 << 20, per_robot=8)
    kept = [q.put(_item("flood", i))[0] for i in range(20)]
    assert kept == [True] * 8 + [False] * 12  # its own bound: the flood's new crops go
    assert q.put(_item("quiet", 0)) == (True, 0) and q.put(_item("other", 0)) == (True, 0)
    # the queue is full (10): a third robot's crop takes the flood's oldest place, not the quiet ones'
    assert q.put(_item("third", 0)) == (True, 1)
    # served robot by robot: one of each before the flood's second crop
    order = [q.get(0.1).robot for _ in range(4)]  # type: ignore[union-attr]
    assert sorted(order) == ["flood", "other", "quiet", "third"], order
    assert len(q) == 6 and all(it.robot == "flood" for it in iter(lambda: q.get(0.0), None))


def test_the_queue_is_bounded_in_bytes_too():
    q = FairQueue(max_items=1000, max_bytes=1000, per_robot=1000)
    assert [q.put(_item("a", i, 300))[0] for i in range(4)] == [True, True, True, False]
    assert q.nbytes == 900
    assert q.put(_item("b", 0, 300)) == (True, 1)  # a's oldest makes room
    assert q.nbytes == 900
    assert q.put(_item("c", 0, 2000)) == (False, 1)  # larger than the whole queue


def test_intake_config_is_checked():
    with pytest.raises(ConfigError, match="queue_bytes"):
        IntakeCfg(queue_bytes=1 << 20)
    with pytest.raises(ConfigError, match="commit_ms"):
        IntakeCfg(commit_ms=-1)
    with pytest.raises(ConfigError, match="workers"):
        IntakeCfg(workers=0)


def test_a_group_commit_stores_each_crop_once_and_refuses_bad_ones_alone(tmp_path):
    rng = np.random.default_rng(0)
    with DiscoveryStore(tmp_path / "s.sqlite", max_crops=5) as store:
        old = [store.add_crop(_jpeg(100 + i), _meta(i, l2_normalize(rng.normal(size=DIM)), f"o{i}"),
                              l2_normalize(rng.normal(size=DIM)), i)[0] for i in range(3)]
        group = [(_jpeg(i), _meta(10 + i, np.ones(DIM), f"g{i}"), np.ones(DIM, np.float32), 10 + i)
                 for i in range(4)]
        group.insert(2, (_jpeg(1), group[1][1], np.ones(DIM, np.float32), 99))  # the same JPEG twice in a group
        group.append((b"not a jpeg", group[0][1], np.ones(DIM, np.float32), 98))
        group.append((_jpeg(100), group[0][1], np.ones(DIM, np.float32), 97))  # stored before the group
        out = store.add_crops(group)
        new = [r for r in out if isinstance(r, tuple) and r[1]]
        assert len(new) == 4
        assert out[2] == (out[1][0], False)  # type: ignore[index]
        assert isinstance(out[5], InputRejected) and out[5].kind == "bad_crop"
        assert out[6] == (old[0], False)
        # retention: 3 + 4 crops with max_crops 5 evicts the two oldest, never a crop of the group
        ids = store.crop_ids()
        assert len(ids) == 5 and set(ids) >= {r[0] for r in new} and old[0] not in ids


def test_one_robots_flood_does_not_starve_another_and_stored_counts_only_committed_crops(setup):
    cfg = dataclasses_replace(setup["cfg"], refit_every=0)
    cfg.labeling.propose = cfg.labeling.label_uncertain = False
    # the flood may hold 16 crops, the queue 64: the quiet robot's fair share (half of a full queue
    # once the consumers stall) is more than the 12 crops it sends
    cfg.intake = IntakeCfg(queue=64, robot_queue=16, workers=1, commit_max=16, commit_ms=5.0)
    peer = DiscoveryPeer(cfg, oracle=test_peer.RuleOracle({}))
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        flood = robot.declare_publisher(contract.uncertain_key("flood", "cam0"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        quiet = robot.declare_publisher(contract.uncertain_key("quiet", "cam0"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: flood.matching_status.matching and quiet.matching_status.matching, 20,
                   "the peer's subscription routed to the robots")
        rng = np.random.default_rng(3)
        quiet_sent = 0
        for i in range(600):
            z = l2_normalize(rng.normal(size=DIM))
            flood.put(_jpeg(10_000 + i), attachment=json.dumps(_meta(i, z, f"f{i}", robot="flood")).encode())
            if i % 50 == 0:
                quiet.put(_jpeg(20_000 + i), attachment=json.dumps(_meta(i, z, f"q{i}", robot="quiet")).encode())
                quiet_sent += 1
        total = 600 + quiet_sent

        def settled():  # every crop offered is accounted for: stored, or dropped as intake_queue_full
            s = _status(robot)
            return s and s["intake"].get("stored", 0) + s["intake"].get("intake_queue_full", 0) == total and s
        st = wait_until(settled, 60, f"all {total} crops stored or counted as dropped")
        intake = st["intake"]
        assert intake.get("intake_queue_full", 0) > 0, intake  # the flood did overflow the queue
        refused_new = intake["intake_queue_full"] - intake.get("intake_fair_drops", 0)
        assert intake["uncertain_received"] + refused_new == total, intake
        assert intake.get("intake_commits", 0) >= 1
        with DiscoveryStore(cfg.store) as store:  # "stored" counted committed rows only
            assert len(store.crop_ids()) == intake["stored"]
            assert len(store.crop_ids(robot="quiet")) == quiet_sent  # none of the quiet robot's crops was lost
    finally:
        peer.close()
        robot.close()


def test_a_crop_over_the_size_limit_is_refused_in_the_callback_and_never_queued(setup):
    cfg = dataclasses_replace(setup["cfg"], refit_every=0)
    cfg.labeling.propose = cfg.labeling.label_uncertain = False
    cfg.intake = IntakeCfg(max_payload_bytes=16384, queue_bytes=8 << 20)
    peer = DiscoveryPeer(cfg, oracle=test_peer.RuleOracle({}))
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        pub = test_peer._uncertain_publisher(robot)
        z = l2_normalize(np.random.default_rng(1).normal(size=DIM))
        pub.put(_jpeg(1) + b"\0" * 20000, attachment=json.dumps(_meta(1, z, "big")).encode())
        pub.put(_jpeg(2), attachment=json.dumps(_meta(2, z, "small")).encode())
        st = wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] == 1 and
                        s["intake"].get("rejected_too_large") == 1 and s, 30, "one stored, one too large")
        assert st["intake"]["uncertain_received"] == 1  # the large one was never copied into the queue
    finally:
        peer.close()
        robot.close()


@pytest.mark.parametrize("shared_memory", [None, "true"])
def test_the_peer_maps_no_senders_shared_memory_unless_its_config_asks(setup, shared_memory):
    """A robot on the same host puts its crops (over 3 KiB) in its own shared-memory pool; the peer's
    session does not map it by default (it mapped 16 MiB per sender: docs/discovery.md, "A fleet")."""
    tmp = setup["tmp"]
    zenoh_table: dict = {"listen": [f"tcp/127.0.0.1:{setup['port']}"], "multicast_scouting": False}
    if shared_memory is not None:
        zenoh_table["extra"] = {"transport/shared_memory/enabled": shared_memory}
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"], "status_interval_s": 0.05,
        "labeling": {"propose": False, "label_uncertain": False}, "zenoh": zenoh_table}))
    with open(tmp / "peer.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)], cwd=tmp,
                                stdout=subprocess.DEVNULL, stderr=log)
    robot = _robot_session(setup["port"])  # Zenoh's defaults: shared memory on
    try:
        wait_until(lambda: _status(robot), 60, "the peer to answer")
        pub = test_peer._uncertain_publisher(robot)
        rng = np.random.default_rng(7)
        for i in range(20):
            img = np.random.default_rng(30_000 + i).integers(0, 256, (96, 96, 3), dtype=np.uint8)
            jpeg = cv2.imencode(".jpg", img)[1].tobytes()
            assert len(jpeg) > 3072  # over Zenoh's threshold for shared memory
            pub.put(jpeg, attachment=json.dumps(_meta(i, l2_normalize(rng.normal(size=DIM)), f"s{i}")).encode())
        wait_until(lambda: (s := _status(robot)) and s["store"]["crops"] == 20, 60, "20 crops stored")
        maps = [line for line in Path(f"/proc/{proc.pid}/maps").read_text().splitlines() if ".zenoh" in line]
        if shared_memory is None:
            assert not maps, maps
        else:  # the control: the same robot's pool is mapped when the peer's config turns it on
            assert maps
    finally:
        robot.close()
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
