"""Two ``a4d-edge discover`` processes on one real PostgreSQL database, 10 simulated robots.

The robots speak the documented protocol (docs/protocol.md: a JPEG on ``contract.uncertain_key``
with its ``a4d.uncertain/v1`` attachment), each session connected to both peers. The oracle is
a local chat-completions server (the VLM oracle's protocol) that answers by a hidden linear rule
per affordance on the crop's embedding, found from the image it is sent: cheap and exact.

What must hold: every crop is stored once however many peers received it; each crop is
proposed for once and each (crop, affordance) labelled once across both peers; one peer signs
and pushes at a time and the versions of the lineage increase strictly, one bundle per version;
after ``kill -9`` of the signing peer the other takes the lineage's lock and pushes the next
version within 10 s, and nothing stored is lost.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import tomli_w
import zenoh

from a4d_edge import bundle as B
from a4d_edge import contract, schema
from a4d_edge.discovery.store import DiscoveryStore
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.method import AxisSet, CalibrationTables, l2_normalize
from a4d_edge.procs import stop_process
from a4d_edge.vocabulary import BASE_AFFORDANCES
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port
from helpers.chat import ChatServer, Reply, completion
from helpers.wait import wait_until

pytestmark = [pytest.mark.postgres, pytest.mark.slow]

DIM = 16
ENCODER = "e" * 64
FIRST, SECOND = "traversable", "foldable"  # learned before the kill, and by the peer that takes over
ROBOTS, PER_ROBOT = 10, 8
TAKEOVER_S = 10.0


def _rule(name: str) -> np.ndarray:
    return l2_normalize(np.random.default_rng(sum(name.encode()) + 7).normal(size=DIM))


def truth(z: np.ndarray, name: str) -> int:
    return int(float(np.asarray(z) @ _rule(name)) > 0.0)


def objects_around(name: str, n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    side = np.where(rng.random(n) < 0.3, 1.0, -1.0)[:, None]
    return l2_normalize(0.5 * side * _rule(name)[None] + rng.normal(size=(n, DIM)) / np.sqrt(DIM))


def _jpeg(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, (40, 48, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _meta(robot: str, seq: int, z: np.ndarray, oid: str) -> dict:
    names = list(BASE_AFFORDANCES)
    return {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": robot, "camera": "cam0", "seq": seq,
            "stamp_ns": time.time_ns(), "object_id": oid, "detector_label": "thing", "box": [0, 0, 48, 40],
            "task": "drive onto the low platform", "names": names, "probs": [0.5] * len(names),
            "uncertain": [True] * len(names), "embedding": [float(v) for v in z],
            "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": ENCODER, "encoding": "jpeg"}


class RuleVLM:
    """The chat server's route: the crop's embedding from its image, then the hidden rule."""

    def __init__(self) -> None:
        self.by_sha: dict[str, np.ndarray] = {}
        self.proposed = {FIRST}  # the names proposals set to 1 (SECOND joins after the kill)
        self.lock = threading.Lock()

    def add(self, jpeg: bytes, z: np.ndarray) -> None:
        with self.lock:
            self.by_sha[hashlib.sha256(jpeg).hexdigest()] = z

    def __call__(self, body: dict) -> Reply:
        text = body["messages"][1]["content"][0]["text"]
        url = body["messages"][1]["content"][1]["image_url"]["url"]
        jpeg = base64.b64decode(url.split(",", 1)[1])
        with self.lock:
            z = self.by_sha.get(hashlib.sha256(jpeg).hexdigest())
            proposed = set(self.proposed)
        if z is None:
            return Reply({"error": "unknown image"}, status=400)
        if text.startswith("Task:"):  # a proposal: the base names the bundle has, and the new ones
            return Reply(completion({**{n: truth(z, n) for n in BASE_AFFORDANCES}, **{n: 1 for n in proposed}}))
        name = text.splitlines()[0].removeprefix("Property: ").strip()
        known = name in (FIRST, SECOND)
        return Reply(completion({"main_object": "a thing", "definition": "-", "evidence_for": "-",
                                 "evidence_against": "-", "confidence": "high" if known else "low",
                                 "evidence": "the hidden rule", "label": truth(z, name) if known else 0}))


def _status(session, peer: str) -> dict | None:
    for r in session.get(contract.peer_status_key(peer), timeout=1.0):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    return None


def _leader_of(url: str) -> set[str]:
    """The peers holding an advisory lock now, from PostgreSQL itself (application names)."""
    import psycopg

    with psycopg.connect(url, autocommit=True) as c:
        rows = c.execute("SELECT a.application_name FROM pg_locks l JOIN pg_stat_activity a ON a.pid = l.pid "
                         "WHERE l.locktype = 'advisory' AND l.granted AND a.datname = current_database()").fetchall()
    return {r[0].removeprefix("a4d-edge leader ") for r in rows if r[0].startswith("a4d-edge leader ")}


def _keys_and_base_bundle(tmp_path) -> SigningKey:
    """``peer``/``peer.pub`` and ``base.a4db`` (version 1 of lineage ``base``) in ``tmp_path``."""
    key = SigningKey.generate("shared peers")
    key.save(tmp_path / "peer")  # every peer sharing the store signs with the same key
    rng = np.random.default_rng(0)
    n = len(BASE_AFFORDANCES)
    axes = AxisSet.from_text_embeddings(list(BASE_AFFORDANCES), rng.normal(size=(n, DIM)), rng.normal(size=(n, DIM)))
    base = B.build(axes, CalibrationTables.identity(n), prompts=None, encoder_fingerprint=ENCODER, version=1,
                   key=key, lineage="base")
    B.write(base, tmp_path / "base.a4db")
    return key


def test_two_peers_share_the_work_and_the_survivor_signs_the_next_version(tmp_path, postgres_url):
    key = _keys_and_base_bundle(tmp_path)
    vlm = RuleVLM()
    server = ChatServer()
    server.route = vlm
    ports = {"lab-a": free_loopback_port(), "lab-b": free_loopback_port()}
    procs: dict[str, subprocess.Popen] = {}
    for name, port in ports.items():
        toml = tmp_path / f"{name}.toml"
        toml.write_text(tomli_w.dumps({
            "peer": name, "store": postgres_url, "key": "peer", "base_bundle": "base.a4db",
            "trusted_keys": ["peer.pub"], "oracles": ["vlm"], "refit_every": 0,
            "learn_interval_s": 0.3, "status_interval_s": 0.3, "summary_interval_s": 0,
            "vlm": {"base_url": server.url, "model": "test-vlm", "api_key_env": "A4D_UNSET_TEST_KEY",
                    "max_concurrency": 2, "backoff_s": 0.05, "timeout_s": 10.0},
            "learn": {"min_labels": 16, "gate": {"min_labels": 16}},
            "labeling": {"label_uncertain": False, "resolution": False, "sweep_s": 1.0},
            "intake": {"workers": 1},
            "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
        }))
        with open(tmp_path / f"{name}.log", "w") as log:
            procs[name] = subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)],
                                           cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=log)
    eps = [f"tcp/127.0.0.1:{p}" for p in ports.values()]
    robots = [zenoh.open(build_config(ZenohSettings(connect=eps, multicast_scouting=False))) for _ in range(ROBOTS)]
    trusted = TrustedKeys([key.public])
    received: list[B.Bundle] = []
    rec_lock = threading.Lock()

    def on_bundle(sample) -> None:
        b = B.verify(sample.payload.to_bytes(), trusted)
        with rec_lock:
            received.append(b)

    sub = robots[0].declare_subscriber(contract.BUNDLE_KEYS, on_bundle)
    sent: dict[str, str] = {}  # sha256 → robot
    seq = [0]

    def offer(name: str, seed: int) -> None:
        zs = objects_around(name, ROBOTS * PER_ROBOT, seed)
        for i, z in enumerate(zs):
            r = i % ROBOTS
            jpeg = _jpeg(seed * 10_000 + i)
            vlm.add(jpeg, z)
            sent[hashlib.sha256(jpeg).hexdigest()] = f"r{r}"
            robots[r].put(contract.uncertain_key(f"r{r}", "cam0"), jpeg,
                          attachment=json.dumps(_meta(f"r{r}", seq[0], z, f"{name}-{seed}-{i}")).encode())
            seq[0] += 1

    def newest_with(name: str) -> B.Bundle | None:
        with rec_lock:
            return next((b for b in reversed(received) if name in b.names), None)

    def all_labelled(store: DiscoveryStore) -> bool:
        ids = store.crop_ids()
        return len(ids) == len(sent) and len({p.crop_id for p in store.proposals()}) == len(ids)

    try:
        for name in ports:
            wait_until(lambda name=name: _status(robots[0], name), 90, f"peer {name} to answer")
        for i, robot in enumerate(robots):  # every robot reaches both peers (their subscriptions came first)
            for name in ports:
                wait_until(lambda robot=robot, name=name: _status(robot, name), 20, f"robot r{i} to reach {name}")
        with DiscoveryStore(postgres_url) as store:
            # before the kill: both peers take crops in and label, one learns FIRST, signs and pushes
            offer(FIRST, seed=1)
            first = wait_until(lambda: newest_with(FIRST), 120, f"a pushed bundle with {FIRST}")
            wait_until(lambda: all_labelled(store), 60, "every crop stored and asked about")
            signer = _leader_of(postgres_url)
            assert len(signer) == 1, signer
            (signer_name,) = signer
            other = next(n for n in ports if n != signer_name)
            wait_until(lambda: (s := _status(robots[0], signer_name)) and s["intake"].get("bundles_pushed", 0) >= 1,
                       10, f"{signer_name}'s status to count its push")
            st_other = wait_until(lambda: _status(robots[0], other), 10, f"{other}'s status")
            assert st_other["intake"].get("bundles_pushed", 0) == 0  # one signer
            assert st_other["bundles"]["leader"] is False and st_other["bundles"]["current"]["version"] >= 1
            v_before = store.latest_accepted_version("base")
            assert v_before == first.version >= 2

            # kill -9 of the signing peer: the other takes the lock and signs the next version
            os.kill(procs[signer_name].pid, signal.SIGKILL)
            procs[signer_name].wait(10)
            t_kill = time.monotonic()
            with vlm.lock:
                vlm.proposed.add(SECOND)
            offer(SECOND, seed=2)
            nxt = wait_until(lambda: (b := newest_with(SECOND)) and b.version > v_before and b, TAKEOVER_S,
                             f"the surviving peer to push v{v_before + 1}")
            took = time.monotonic() - t_kill
            assert nxt.version == v_before + 1 and FIRST in nxt.names, (nxt.version, nxt.names)
            assert _leader_of(postgres_url) == {other}
            wait_until(lambda: all_labelled(store), 60, "every crop of both phases stored and asked about")
            wait_until(lambda: (s := _status(robots[0], other)) and s["intake"].get("bundles_pushed", 0) >= 1
                       and s["bundles"]["leader"], 10, f"{other}'s status to count its push as the leader")

            # nothing lost, nothing twice: each crop stored once, proposed for once, each label once
            crops = [store.crop(cid) for cid in store.crop_ids()]
            assert sorted(c.sha256 for c in crops) == sorted(sent)
            assert all(c.robot == sent[c.sha256] for c in crops)
            props = [p.crop_id for p in store.proposals()]
            assert len(props) == len(set(props)) == len(crops)
            labels = [(lab.crop_id, lab.affordance) for lab in store.labels()]
            assert len(labels) == len(set(labels)), "a (crop, affordance) labelled twice"
            # versions strictly increasing, one bundle per version, in the store and on the wire
            accepted = store.bundles(status="accepted", lineage="base")
            versions = [b.version for b in accepted]
            assert versions == list(range(1, len(versions) + 1)), versions
            with rec_lock:
                seen = list(received)
            ids_by_version: dict[int, set[str]] = {}
            for b in seen:
                ids_by_version.setdefault(b.version, set()).add(b.bundle_id)
            assert all(len(v) == 1 for v in ids_by_version.values()), ids_by_version
            first_seen = list(dict.fromkeys(b.version for b in seen))
            assert first_seen == sorted(first_seen), first_seen
            print(f"takeover: v{nxt.version} pushed {took:.2f} s after kill -9 of {signer_name}; "
                  f"{len(crops)} crops, {len(labels)} labels, versions {versions}")
        del sub
    except BaseException:
        for name in ports:  # what the peers said, for the failure report
            with_status = _status(robots[0], name) if procs[name].poll() is None else None
            print(f"--- {name} status: {json.dumps(with_status)[:3000]}", file=sys.stderr)
            print(f"--- {name}.log\n" + (tmp_path / f"{name}.log").read_text()[-4000:], file=sys.stderr)
        raise
    finally:
        for s in robots:
            s.close()
        for p in procs.values():
            stop_process(p)
        server.close()


def test_a_discover_process_keeps_storing_across_a_restart_of_the_database(tmp_path, postgres_server, postgres_url):
    """pg_ctl restart under a running ``a4d-edge discover``: it stays up, stores the crops sent after the
    restart, loses none stored before, holds the lineage's lock again and says so once in its log."""
    _keys_and_base_bundle(tmp_path)
    port = free_loopback_port()
    toml = tmp_path / "lab.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": postgres_url, "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"], "learn_interval_s": 0.3,
        "status_interval_s": 0.3, "summary_interval_s": 0,
        "labeling": {"propose": False, "label_uncertain": False, "label_audit": False},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
    }))
    with open(tmp_path / "lab.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)],
                                cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=log)
    robot = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)))
    sent: list[str] = []

    def offer(first: int, n: int) -> None:
        for i, z in enumerate(objects_around(FIRST, n, first), start=first):
            jpeg = _jpeg(50_000 + i)
            sent.append(hashlib.sha256(jpeg).hexdigest())
            robot.put(contract.uncertain_key("r0", "cam0"), jpeg,
                      attachment=json.dumps(_meta("r0", i, z, f"obj-{i}")).encode())

    def stored(store: DiscoveryStore) -> list[str]:
        return sorted(store.crop(cid).sha256 for cid in store.crop_ids())

    try:
        wait_until(lambda: (s := _status(robot, "lab")) and s["bundles"]["leader"], 90, "the peer to lead")
        with DiscoveryStore(postgres_url) as store:
            offer(0, 6)
            wait_until(lambda: stored(store) == sorted(sent), 30, "the crops sent before the restart")
            postgres_server.restart()
            assert proc.poll() is None
            offer(6, 6)
            wait_until(lambda: stored(store) == sorted(sent), 30, "the crops sent after the restart")
            status = wait_until(lambda: (s := _status(robot, "lab")) and s["bundles"]["leader"]
                                and s["store"]["crops"] == len(sent) and s, 30,
                                "the peer's status from the database, holding the lock again")
            assert status["intake"].get("stored", 0) == len(sent) and not status["intake"].get("intake_failed")
            assert proc.poll() is None
        text = (tmp_path / "lab.log").read_text()
        assert text.count("lost the connection to the database") == 1, text[-3000:]
        assert text.count("the database is back") == 1, text[-3000:]
    except BaseException:
        print("--- lab.log\n" + (tmp_path / "lab.log").read_text()[-4000:], file=sys.stderr)
        raise
    finally:
        robot.close()
        stop_process(proc)
