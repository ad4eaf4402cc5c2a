"""The discovery peer over real Zenoh on loopback: intake, bad input, learning, push, kill -9.

A fake robot publishes uncertain crops the way the runtime does (JPEG + ``a4d.uncertain/v1``
attachment). The embeddings are synthetic with a hidden rule per affordance, and the
oracle in the in-process tests answers by that rule (a stand-in for the simulator, which
the end-to-end demo test uses for real).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace as dataclasses_replace
from pathlib import Path

import cv2
import numpy as np
import pytest
import tomli_w
import zenoh

from a4d_edge import bundle as B
from a4d_edge import contract, schema
from a4d_edge.config import load_config
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.discovery.oracles import Crop, Label, OracleCannotAnswer, Proposal
from a4d_edge.discovery.peer import DiscoveryPeer
from a4d_edge.discovery.store import DiscoveryStore
from a4d_edge.errors import ConfigError, InputRejected
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.method import AxisSet, CalibrationTables, l2_normalize
from a4d_edge.procs import query_status
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port
from helpers.wait import wait_until

DIM = 16
ENCODER = "e" * 64
BASE = ("movable", "graspable")
NEW = "traversable"


def _rule(name: str, dim: int = DIM) -> np.ndarray:
    seed = sum(name.encode()) + 7  # stable across processes (str hash is salted)
    return l2_normalize(np.random.default_rng(seed).normal(size=dim))


def truth(emb: np.ndarray, name: str) -> int:
    emb = np.asarray(emb)
    return int(float(emb @ _rule(name, emb.shape[-1])) > 0.0)


def objects_around(name: str, n: int, seed: int, dim: int = DIM) -> np.ndarray:
    """Embeddings in two loose clusters either side of ``name``'s rule (CLIP-like structure), 30 % positive."""
    rng = np.random.default_rng(seed)
    side = np.where(rng.random(n) < 0.3, 1.0, -1.0)[:, None]
    return l2_normalize(0.5 * side * _rule(name, dim)[None] + rng.normal(size=(n, dim)) / np.sqrt(dim))


class RuleOracle:
    """Answers by the hidden rule; proposes the base names plus the new one for any task."""

    name = "rule"

    def __init__(self, embeddings: dict[str, np.ndarray]):
        self.embeddings = embeddings  # object id → embedding

    def propose(self, crop: Crop, task, known):
        z = self.embeddings[crop.object_id]
        return Proposal({n: truth(z, n) for n in (*BASE, NEW)}, self.name)

    def label(self, crop: Crop, affordance: str) -> Label:
        if crop.object_id not in self.embeddings or affordance not in (*BASE, NEW):
            raise OracleCannotAnswer("this oracle knows only its own objects and names")
        return Label(affordance, truth(self.embeddings[crop.object_id], affordance), "high", self.name,
                     evidence="the hidden rule")


def _jpeg(seed: int) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, (40, 48, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _meta(seq: int, emb: np.ndarray, oid: str, names=BASE, encoder=ENCODER, robot="r1", camera="cam0") -> dict:
    return {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": robot, "camera": camera, "seq": seq,
            "stamp_ns": time.time_ns(), "object_id": oid, "detector_label": "thing", "box": [0, 0, 48, 40],
            "task": "drive onto the low platform", "names": list(names), "probs": [0.5] * len(names),
            "uncertain": [True] * len(names), "embedding": [float(v) for v in emb],
            "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": encoder, "encoding": "jpeg"}


@pytest.fixture
def setup(tmp_path):
    key = SigningKey.generate("test peer")
    key.save(tmp_path / "peer")
    rng = np.random.default_rng(0)
    axes = AxisSet.from_text_embeddings(BASE, rng.normal(size=(2, DIM)), rng.normal(size=(2, DIM)))
    base = B.build(axes, CalibrationTables.identity(2), prompts=None, encoder_fingerprint=ENCODER, version=1,
                   key=key, lineage="base")
    B.write(base, tmp_path / "base.a4db")
    port = free_loopback_port()
    cfg = DiscoveryConfig(peer="lab", store=str(tmp_path / "store.sqlite"), key=str(tmp_path / "peer"),
                          base_bundle=str(tmp_path / "base.a4db"), trusted_keys=[str(tmp_path / "peer.pub")],
                          learn_interval_s=0.2, status_interval_s=0.2,
                          zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    cfg.learn.min_labels = 16
    cfg.learn.gate.min_labels = 16
    return {"tmp": tmp_path, "key": key, "cfg": cfg, "port": port}


def _robot_session(port: int):
    return zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False)))


_wait = wait_until


def _uncertain_publisher(robot):
    """The robot's publisher of uncertain crops, once the peer's subscription has reached it
    (a put before that is dropped by Zenoh: the robot may still be connecting)."""
    pub = robot.declare_publisher(contract.uncertain_key("r1", "cam0"),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
    _wait(lambda: pub.matching_status.matching, 20, "the peer's subscription routed to the robot")
    return pub


def _status(session, peer="lab") -> dict | None:
    return query_status(session, contract.peer_status_key(peer), 1.0, required=False)


def test_peer_learns_a_new_affordance_gates_signs_and_pushes(setup):
    # no refits of the base axes here (every object is labelled for them too, and a fast
    # machine refits movable before the check below); refits have their own test
    cfg = dataclasses_replace(setup["cfg"], refit_every=0)
    objects = {f"obj{i}": z for i, z in enumerate(objects_around(NEW, 80, seed=1))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    robot = _robot_session(setup["port"])
    received, resolutions = [], []
    try:
        peer.start()
        sub_b = robot.declare_subscriber(contract.BUNDLE_KEYS, lambda s: received.append(s.payload.to_bytes()))
        sub_r = robot.declare_subscriber(contract.resolution_key("r1", "cam0"),
                                         lambda s: resolutions.append(json.loads(s.payload.to_bytes())))
        pub = _uncertain_publisher(robot)
        for i, (oid, z) in enumerate(objects.items()):
            pub.put(_jpeg(i), attachment=json.dumps(_meta(i, z, oid)).encode())
            time.sleep(0.01)
        trusted = TrustedKeys([setup["key"].public])

        def pushed_with_new():
            for data in reversed(received):
                b = B.verify(data, trusted)
                if NEW in b.names:
                    return b
            return None

        # base names the bundle lacks (the peer's memory has all eight) may be learned first
        b = _wait(pushed_with_new, 60, f"a pushed bundle with {NEW}")
        assert b.version >= 2 and b.fingerprint == ENCODER
        assert b.manifest["discovery"]["gate"]["accepted"] is True
        # the new axis decides like the hidden rule on objects it never saw
        test = objects_around(NEW, 400, seed=99)
        from a4d_edge.method import decide, project
        pred = decide(project(test, b.axes))[:, b.names.index(NEW)]
        y = np.array([truth(z, NEW) for z in test])
        balanced = 0.5 * (np.mean(pred[y == 1]) + np.mean(~pred[y == 0]))
        constant = max(y.mean(), 1 - y.mean())
        assert balanced > 0.7 and np.mean(pred == y) > constant, (balanced, np.mean(pred == y), constant)
        # what robots act on (η > ½ from the pushed table) holds on those objects within the gate's bound
        from a4d_edge.method import calibrate
        act = b.manifest["discovery"]["gate"]["per_affordance"][NEW]["acting"]
        eta = calibrate(project(test, b.axes), b.tables)[:, b.names.index(NEW)]
        fresh = 0.5 * (np.mean(eta[y == 1] > 0.5) + np.mean(eta[y == 0] <= 0.5))
        assert fresh >= act["lower"], (fresh, act)
        # the earlier axes are untouched by the prototype learner
        base = B.verify(B.read(setup["tmp"] / "base.a4db"), trusted)
        for n in BASE:
            np.testing.assert_array_equal(b.axes.axis_pos[b.names.index(n)], base.axes.axis_pos[base.names.index(n)])
        # fallback answers went straight back to the robot, schema-valid
        _wait(lambda: len(resolutions) >= 16, 10, "resolutions")
        assert all(r["source"] == "rule" for r in resolutions)
        # a runtime that starts later gets the bundle by query
        def settled():  # learning may still be going on: wait until status, pushes and queries agree
            newest = max(B.verify(d, trusted).version for d in received)
            got = [r.ok.payload.to_bytes() for r in robot.get(contract.BUNDLE_KEYS, timeout=2.0) if r.ok is not None]
            st = _status(robot)
            if got and st and B.verify(got[0], trusted).version == newest == st["bundles"]["current"]["version"]:
                return st
            return None

        st = _wait(settled, 20, "status, pushes and queries to agree")
        assert NEW in st["bundles"]["accepted"]
        # learning can finish before the intake has stored the last crops: every one must land
        st = _wait(lambda: (s := _status(robot)) and s["store"]["crops"] >= len(objects) and s, 20,
                   f"all {len(objects)} crops stored")
        assert st["store"]["crops"] == len(objects)
        # an ack from the robot is recorded per robot
        ack = {"schema": schema.ACK, "robot": "r1", "accepted": True, "bundle_id": b.bundle_id, "version": b.version,
               "kind": "axis", "reason": None, "detail": "ok",
               "active": {"id": b.bundle_id, "version": b.version, "kind": "axis"},
               "stamp_ns": time.time_ns()}
        robot.put(contract.ack_key("r1"), json.dumps(ack).encode())
        st = _wait(lambda: (s := _status(robot)) and s["fleet"].get("r1") and s, 5, "fleet")
        assert st["fleet"]["r1"]["version"] == b.version
        del sub_b, sub_r
    finally:
        robot.close()
        peer.close()


def test_peer_refits_an_existing_axis_on_plenty_of_fresh_labels(setup):
    """A base axis the labels contradict is refitted, gated against the old one, and pushed."""
    cfg = dataclasses_replace(setup["cfg"], refit_every=16)
    cfg.learn.min_labels = cfg.learn.gate.min_labels = 16  # a refit needs max(2·16, last + 16) labels
    objects = {f"obj{i}": z for i, z in enumerate(objects_around("movable", 80, seed=3))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    robot = _robot_session(setup["port"])
    received = []
    trusted = TrustedKeys([setup["key"].public])
    base = B.verify(B.read(setup["tmp"] / "base.a4db"), trusted)
    k = base.names.index("movable")
    try:
        peer.start()
        sub_b = robot.declare_subscriber(contract.BUNDLE_KEYS, lambda s: received.append(s.payload.to_bytes()))
        pub = _uncertain_publisher(robot)
        for i, (oid, z) in enumerate(objects.items()):
            pub.put(_jpeg(i), attachment=json.dumps(_meta(i, z, oid)).encode())
            time.sleep(0.01)

        def refitted():
            for data in received:
                b = B.verify(data, trusted)
                if not np.array_equal(b.axes.axis_pos[b.names.index("movable")], base.axes.axis_pos[k]):
                    return b
            return None

        b = _wait(refitted, 60, "a pushed bundle with movable refitted")
        assert b.version >= 2 and b.manifest["parent_version"] is not None
        assert b.manifest["discovery"]["gate"]["accepted"] is True
        test = objects_around("movable", 400, seed=98)
        y = np.array([truth(z, "movable") for z in test])
        from a4d_edge.method import decide, project

        def balanced(bundle):
            pred = decide(project(test, bundle.axes))[:, bundle.names.index("movable")]
            return 0.5 * (np.mean(pred[y == 1]) + np.mean(~pred[y == 0]))

        assert balanced(b) > 0.7 and balanced(b) > balanced(base) + 0.1, (balanced(b), balanced(base))
        sub_b.undeclare()
    finally:
        robot.close()
        peer.close()


class NoiseOracle(RuleOracle):
    """Answers the new affordance at random (labels that carry no signal); nothing else."""

    def __init__(self, embeddings: dict[str, np.ndarray], seed: int):
        super().__init__(embeddings)
        self.rng = np.random.default_rng(seed)

    def label(self, crop: Crop, affordance: str) -> Label:
        if affordance != NEW:
            raise OracleCannotAnswer("this oracle only answers the new affordance")
        return Label(affordance, int(self.rng.integers(0, 2)), "high", self.name, evidence="a coin")


def _feed(peer: DiscoveryPeer, objects: dict[str, np.ndarray], learn_every: int, offset: int = 0) -> list:
    """Ingest and label every object's crop as the intake and labeller threads would; learn as labels arrive."""
    cands = []
    for i, (oid, z) in enumerate(objects.items()):
        cid, _ = peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(offset + i),
                             json.dumps(_meta(offset + i, z, oid)).encode(), time.time_ns())
        peer.discover(cid)
        if (i + 1) % learn_every == 0:
            cands += peer.learn_once()
    return cands + peer.learn_once()


def test_labels_without_signal_push_nothing_in_20_loops(setup):
    """The gate's first promise: on labels that carry no signal, the real peer (its store, labeller, learning
    passes and gate) pushes nothing — 20 loops, each with another order of objects and other labels."""
    verdicts: list[str] = []
    pushed = 0
    # the stores live in memory-backed files when the machine has them: every label is an fsync'd commit
    where = Path("/dev/shm") if Path("/dev/shm").is_dir() else setup["tmp"]
    for loop in range(20):
        cfg = dataclasses_replace(setup["cfg"], refit_every=0,
                                  store=str(where / f"a4d-noise-{os.getpid()}-{loop}.sqlite"))
        rng = np.random.default_rng(loop)
        z = objects_around(NEW, 48, seed=1000 + loop)
        objects = {f"l{loop}o{i}": z[i] for i in rng.permutation(len(z))}
        peer = DiscoveryPeer(cfg, oracle=NoiseOracle(objects, seed=loop))
        peer._bundle_pub = _Recorder()
        try:
            cands = _feed(peer, objects, learn_every=8)
            verdicts += [c.verdict for c in cands if c.name == NEW]
            pushed += len(peer._bundle_pub.sent)
            assert NEW not in peer.current.names
        finally:
            peer.store.close()
            for f in where.glob(f"a4d-noise-{os.getpid()}-{loop}.sqlite*"):
                f.unlink()
    assert pushed == 0 and "accepted" not in verdicts
    assert set(verdicts) <= {"rejected", "insufficient_evidence"} and "rejected" in verdicts, verdicts


def test_refits_in_one_window_go_out_as_one_bundle(setup):
    """Both base axes are contradicted by the labels: one pass refits both, paired against the running axes,
    and signs them into ONE bundle; the next pass inside the window tries no refit."""
    cfg = dataclasses_replace(setup["cfg"], refit_every=16, refit_window_s=3600.0)
    cfg.labeling.label_uncertain = True
    rng = np.random.default_rng(5)
    objects = {f"r{i}": z for i, z in enumerate(l2_normalize(rng.normal(size=(96, DIM))))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    peer._bundle_pub = _Recorder()
    try:
        cands = _feed(peer, objects, learn_every=10_000)  # one learning pass, after every label is in
        refits = [c for c in cands if c.name in BASE]
        assert sorted(c.name for c in refits) == sorted(BASE) and all(c.accepted for c in refits), \
            [(c.name, c.reasons) for c in refits]
        assert len(peer._bundle_pub.sent) == 1
        b = B.verify(peer._bundle_pub.sent[0], TrustedKeys([setup["key"].public]))
        # the new affordance, learned in the same pass, rides in the same bundle
        assert b.version == 2 and set(BASE) <= set(b.manifest["discovery"]["gate"]["changed_all"])
        for c in refits:
            assert c.figures["gate"]["per_affordance"][c.name]["paired"]["lower"] > 0
        assert [s.version for s in peer.store.bundles(status="accepted")].count(2) == 1
        # more labels inside the window: no second refit bundle
        more = {f"s{i}": z for i, z in enumerate(l2_normalize(rng.normal(size=(40, DIM))))}
        peer.oracle.embeddings.update(more)
        _feed(peer, more, learn_every=10_000, offset=1000)
        assert len(peer._bundle_pub.sent) == 1
    finally:
        peer.store.close()


def test_bad_uncertain_messages_are_counted_and_never_stored(setup):
    cfg = setup["cfg"]
    cfg.labeling.propose = False
    cfg.labeling.label_uncertain = False
    peer = DiscoveryPeer(cfg, oracle=RuleOracle({}))
    z = l2_normalize(np.ones(DIM))
    good = json.dumps(_meta(1, z, "o1")).encode()
    cases = {
        "no_attachment": (_jpeg(1), None),
        "wrong_dim": (_jpeg(2), json.dumps(_meta(2, np.ones(DIM + 3), "o2")).encode()),
        "wrong_encoder": (_jpeg(3), json.dumps(_meta(3, z, "o3", encoder="f" * 64)).encode()),
        "bad_jpeg": (b"\xff\xd8\xff" + os.urandom(500), json.dumps(_meta(4, z, "o4")).encode()),
        "bad_attachment": (_jpeg(5), b"{not json"),
        "key_mismatch": (_jpeg(6), json.dumps(_meta(6, z, "o6", robot="r2")).encode()),
    }
    for kind, (payload, att) in cases.items():
        with pytest.raises(InputRejected) as e:
            peer.ingest(contract.uncertain_key("r1", "cam0"), payload, att, time.time_ns())
        assert e.value.kind == kind, (kind, e.value)
    truncated = _jpeg(7)[:-200]
    with pytest.raises(InputRejected, match="bad_jpeg"):
        peer.ingest(contract.uncertain_key("r1", "cam0"), truncated, good, time.time_ns())
    assert peer.store.counts()["crops"] == 0
    # the same inputs over Zenoh: counted by kind, the good one stored, the peer still serving
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        pub = _uncertain_publisher(robot)
        for payload, att in cases.values():
            pub.put(payload, attachment=att)
        pub.put(_jpeg(8), attachment=good)
        st = _wait(lambda: (s := _status(robot)) and s["store"]["crops"] == 1 and s, 10, "the good crop")
        intake = st["intake"]
        for kind in cases:
            assert intake.get(f"rejected_{kind}") == 1, (kind, intake)
        assert intake["stored"] == 1
    finally:
        robot.close()
        peer.close()


def test_text_learner_updates_only_the_text_tower_and_is_gated(setup):
    """The paper's learner in the peer: axes from a fine-tuned text tower, the encoder untouched."""
    pytest.importorskip("torch")
    from a4d_edge.backbone import ModelSpec, load_backbone, save_random_weights
    from a4d_edge.vocabulary import AffordancePrompt

    tmp, cfg, key = setup["tmp"], setup["cfg"], setup["key"]
    weights = save_random_weights("a4d-tiny", tmp / "tiny.pt", seed=3)
    bb = load_backbone(ModelSpec(arch="a4d-tiny", weights=str(weights)))
    dim, fp = bb.embed_dim, bb.encoder_fingerprint()
    base = B.build(bb.axes([AffordancePrompt.default(n) for n in BASE]), CalibrationTables.identity(2),
                   prompts=None, encoder_fingerprint=fp, version=1, key=key)
    B.write(base, tmp / "base_text.a4db")
    cfg.base_bundle = str(tmp / "base_text.a4db")
    cfg.store = str(tmp / "store_text.sqlite")
    cfg.model.arch, cfg.model.weights = "a4d-tiny", str(weights)
    cfg.learn.learner = "text"
    cfg.learn.text.steps, cfg.learn.text.lr = 60, 1e-3
    cfg.labeling.label_uncertain = False
    objects = {f"obj{i}": z for i, z in enumerate(objects_around(NEW, 60, seed=2, dim=dim))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    try:
        for i, (oid, z) in enumerate(objects.items()):
            cid, new = peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(i),
                                   json.dumps(_meta(i, z, oid, encoder=fp)).encode(), time.time_ns())
            assert new
            peer.discover(cid)
        peer._bundle_pub = _Recorder()
        cands = peer.learn_once()
        text_cands = [c for c in cands if c.learner == "text" and c.name == NEW]
        assert text_cands, [(c.name, c.learner, c.reasons) for c in cands]
        c = text_cands[0]
        assert c.figures["gate"]["per_affordance"][NEW]["n"] > 0 and c.figures["training"]
        assert peer.backbone().encoder_fingerprint() == fp  # the robots' encoder never changes
        stored = peer.store.bundles()
        assert any(b.learner == "text" for b in stored)
        if c.accepted:  # then every axis came from the updated text tower and the push went out
            b = B.verify(peer._bundle_pub.sent[-1], TrustedKeys([key.public]))
            assert NEW in b.names and b.fingerprint == fp
            # the default update trains only the new prompts' own tokens: the base axes stay bit for bit
            assert cfg.learn.text.update == "tokens"
            assert np.array_equal(b.axes.axis_pos[:2], base.axes.axis_pos) and b.axes.k == 3
    finally:
        peer.store.close()


class _Recorder:
    def __init__(self):
        self.sent: list[bytes] = []

    def put(self, data: bytes) -> None:
        self.sent.append(bytes(data))


def test_discover_export_writes_a_dataset_the_other_commands_read(setup, tmp_path):
    from a4d_edge.cli import main
    from a4d_edge.dataset import load_dataset

    cfg = setup["cfg"]
    cfg.labeling.label_uncertain = False
    objects = {f"obj{i}": z for i, z in enumerate(objects_around(NEW, 30, seed=4))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    try:
        for i, (oid, z) in enumerate(objects.items()):
            cid, _ = peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(i),
                                 json.dumps(_meta(i, z, oid)).encode(), time.time_ns())
            peer.discover(cid)
    finally:
        peer.store.close()
    out = tmp_path / "exported"
    assert main(["discover", "export", "--store", cfg.store, "--out", str(out)]) == 0
    ds = load_dataset(out)
    labelled = [r for r in ds.records if r.affordance == NEW]
    assert len(labelled) == 30 and {r.split for r in ds.records} == {"train", "calib"}
    assert main(["discover", "export", "--store", str(tmp_path / "missing.sqlite"), "--out", str(out)]) == 2


def _vlm_config(setup, monkeypatch, server, **vlm) -> DiscoveryConfig:
    """The setup's peer config asking the local chat-completions ``server`` (no resolutions sent)."""
    monkeypatch.setenv("A4D_TEST_KEY", "sk-test")
    cfg = setup["cfg"]
    cfg.oracles = ["vlm"]
    cfg.vlm = dataclasses_replace(cfg.vlm, base_url=server.url, model="test-vlm", api_key_env="A4D_TEST_KEY",
                                  backoff_s=0.01, **vlm)
    cfg.labeling.resolution = False
    return cfg


def test_the_peer_with_a_vlm_oracle_stores_proposals_gated_labels_and_usage(setup, monkeypatch):
    """oracles = ["vlm"]: the peer's own config builds the client; the server speaks chat-completions."""
    from a4d_edge.vocabulary import BASE_AFFORDANCES
    from helpers.chat import ChatServer, Reply, completion

    server = ChatServer()

    def route(body: dict) -> Reply:
        text = body["messages"][1]["content"][0]["text"]
        if text.startswith("Task:"):  # the proposal template's user text
            return Reply(completion({**{n: 0 for n in BASE_AFFORDANCES}, "movable": 1, "Drivable": 1,
                                     "has_wheels": 1}, tokens=(900, 40)))
        low = text.splitlines()[0] == "Property: movable"  # one answer comes back unsure: the gate must turn it into 0
        return Reply(completion({"main_object": "a low slab", "definition": "-", "evidence_for": "flat",
                                 "evidence_against": "none", "confidence": "low" if low else "high",
                                 "evidence": "flat and low", "label": 1}, tokens=(700, 30)))

    server.route = route
    cfg = _vlm_config(setup, monkeypatch, server, timeout_s=5.0, max_retries=1)
    peer = DiscoveryPeer(cfg)
    try:
        z = objects_around(NEW, 1, seed=8)[0]
        cid, _ = peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(1), json.dumps(_meta(1, z, "o1")).encode(),
                             time.time_ns())
        labels = peer.discover(cid)
        (prop,) = peer.store.proposals(crop_id=cid)
        assert prop.oracle == "vlm:test-vlm" and prop.affordances["Drivable"] == 1
        # the vocabulary memory canonicalised "Drivable" to traversable and refused "has_wheels"
        assert NEW in peer.learning_targets() and "has_wheels" not in peer.vocab.known_names()
        got = {lab.affordance: lab for lab in labels}
        assert got[NEW].value == 1 and got[NEW].confidence == "high"
        assert got["movable"].value == 0 and got["movable"].raw_value == 1 and got["movable"].confidence == "low"
        stored = peer.store.labels(crop_id=cid)
        assert {s.oracle for s in stored} == {"vlm:test-vlm"} and all(s.usage.tokens_in == 700 for s in stored)
        # the image went along as a data URL, JSON mode was asked for, and the key from the environment
        req = server.requests[-1]
        assert req["headers"]["authorization"] == "Bearer sk-test"
        assert req["body"]["response_format"] == {"type": "json_object"}
        assert req["body"]["messages"][1]["content"][1]["image_url"]["url"].startswith("data:image/jpeg;base64,")
    finally:
        peer.store.close()
        server.close()


def test_crops_that_arrive_while_the_vlm_is_down_are_labelled_once_it_answers(setup, monkeypatch):
    """No crop is lost to an outage: they wait, the peer backs off, and the first answer brings them back."""
    from helpers.chat import ChatServer, Reply, completion

    server = ChatServer()
    down = threading.Event()
    down.set()

    def route(body: dict) -> Reply:
        if down.is_set():
            return Reply({"error": "overloaded"}, status=503)
        return Reply(completion({"main_object": "a box", "definition": "-", "evidence_for": "-",
                                 "evidence_against": "-", "confidence": "high", "evidence": "-", "label": 1}))

    server.route = route
    cfg = _vlm_config(setup, monkeypatch, server, timeout_s=2.0, max_retries=0)
    cfg.labeling.propose = False
    cfg.labeling.retry_max_s = 0.4
    peer = DiscoveryPeer(cfg)
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        pub = _uncertain_publisher(robot)
        rng = np.random.default_rng(3)
        for i in range(12):
            pub.put(_jpeg(i), attachment=json.dumps(_meta(i, l2_normalize(rng.normal(size=DIM)), f"o{i}")).encode())
        _wait(lambda: len(peer.store.crop_ids()) == 12, 20, f"12 crops stored ({dict(peer.counters)})")
        _wait(lambda: peer.counters["oracle_unavailable"] >= 3, 20, "the outage seen")
        assert not peer.store.labels()
        down.clear()
        # every crop gets its labels, with no restart
        _wait(lambda: {lab.crop_id for lab in peer.store.labels()} == set(peer.store.crop_ids()), 30,
              "every crop labelled after the outage")
        assert peer.counters["requeued"] >= 1
        pairs = [(lab.crop_id, lab.affordance) for lab in peer.store.labels()]
        assert len(pairs) == len(set(pairs)) and {a for _, a in pairs} >= set(BASE)  # each asked once
    finally:
        peer.close()
        robot.close()
        server.close()


def test_one_slow_vlm_request_does_not_hold_up_the_crops_behind_it(setup, monkeypatch):
    """vlm.max_concurrency = 3 gives three labeller workers: five crops are labelled while one request hangs
    (until the test releases it; with one worker the five would wait behind it and this times out)."""
    import base64

    from helpers.chat import ChatServer, Reply, completion

    server = ChatServer()
    slow_image = base64.b64encode(_jpeg(0)).decode("ascii")
    answer = completion({"main_object": "a box", "definition": "-", "evidence_for": "-", "evidence_against": "-",
                         "confidence": "high", "evidence": "-", "label": 1})
    slow_asked, release = threading.Event(), threading.Event()

    def route(body: dict) -> Reply:
        if slow_image in json.dumps(body) and not slow_asked.is_set():
            slow_asked.set()
            return Reply(answer, delay=90.0, hold=release)  # the first request about crop 0 hangs until released
        return Reply(answer)

    server.route = route
    cfg = _vlm_config(setup, monkeypatch, server, timeout_s=120.0, max_retries=0, max_concurrency=3)
    cfg.labeling.propose = False
    peer = DiscoveryPeer(cfg)
    robot = _robot_session(setup["port"])
    try:
        peer.start()
        assert peer.label_workers() == 3
        assert sum(t.name.startswith("a4d-discovery-labeler-") for t in threading.enumerate()) == 3
        pub = _uncertain_publisher(robot)
        rng = np.random.default_rng(4)
        pub.put(_jpeg(0), attachment=json.dumps(_meta(0, l2_normalize(rng.normal(size=DIM)), "o0")).encode())
        _wait(lambda: slow_asked.is_set() and server.in_flight == 1, 20, "the slow request in flight")
        for i in range(1, 6):
            pub.put(_jpeg(i), attachment=json.dumps(_meta(i, l2_normalize(rng.normal(size=DIM)), f"o{i}")).encode())

        def fast_ones_labelled() -> bool:
            oids = {peer.store.crop(lab.crop_id).object_id for lab in peer.store.labels()}
            return {f"o{i}" for i in range(1, 6)} <= oids

        _wait(fast_ones_labelled, 60, f"the five other crops labelled while one request hangs ({dict(peer.counters)})")
        assert server.in_flight == 1 and not release.is_set()  # the others did not wait for it
        release.set()
        _wait(lambda: len({lab.crop_id for lab in peer.store.labels()}) == 6, 60, "the slow crop labelled too")
        pairs = [(lab.crop_id, lab.affordance) for lab in peer.store.labels()]
        assert len(pairs) == len(set(pairs))  # no crop asked twice by two workers
    finally:
        release.set()
        peer.close()
        robot.close()
        server.close()


def test_config_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError, match="oracles"):
        load_config(DiscoveryConfig, None, ['oracles=["crystal_ball"]'])
    with pytest.raises(ConfigError, match="key"):
        DiscoveryPeer(DiscoveryConfig(store=str(tmp_path / "s.sqlite")))
    with pytest.raises(ConfigError, match="tau"):
        load_config(DiscoveryConfig, None, ["tau=0.5"])
    assert load_config(DiscoveryConfig, None, ["labeling.lease_s=20.0"]).labeling.lease_s == 20.0
    assert DiscoveryConfig().labeling.lease_s == 300.0
    for bad in ("0.0", "-1.0", "nan"):
        with pytest.raises(ConfigError, match="labeling.lease_s"):
            load_config(DiscoveryConfig, None, [f"labeling.lease_s={bad}"])


WRITER = r"""
import json, sys, time
from a4d_edge.config import load_config
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.discovery.peer import run_peer
sys.exit(run_peer(load_config(DiscoveryConfig, sys.argv[1])))
"""


def test_kill_9_mid_stream_loses_no_crop_the_peer_reported_stored(setup):
    """The peer's status counts committed rows; after SIGKILL and a restart every one is there."""
    tmp, cfg = setup["tmp"], setup["cfg"]
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"], "status_interval_s": 0.05,
        "labeling": {"propose": False, "label_uncertain": False},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{setup['port']}"], "multicast_scouting": False},
    }))
    rng = np.random.default_rng(5)
    sent: dict[str, int] = {}
    robot = _robot_session(setup["port"])
    seq = 0
    try:
        for round_ in range(2):
            with open(tmp / f"peer{round_}.log", "w") as log:
                proc = subprocess.Popen([sys.executable, "-c", WRITER, str(toml)], cwd=tmp,
                                        stdout=subprocess.DEVNULL, stderr=log)
            try:
                _wait(lambda: _status(robot), 60, "the peer to answer")
                reported = 0
                deadline = time.monotonic() + 30
                while reported < 15 * (round_ + 1) and time.monotonic() < deadline:
                    z = l2_normalize(rng.normal(size=DIM))
                    jpeg = _jpeg(1000 + seq)
                    robot.put(contract.uncertain_key("r1", "cam0"), jpeg,
                              attachment=json.dumps(_meta(seq, z, f"o{seq}")).encode())
                    import hashlib
                    sent[hashlib.sha256(jpeg).hexdigest()] = seq
                    seq += 1
                    st = _status(robot)
                    reported = max(reported, st["store"]["crops"] if st else 0)
                assert reported >= 15 * (round_ + 1), reported
            finally:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(10)
            with DiscoveryStore(cfg.store) as store:
                ids = store.crop_ids()
                assert len(ids) >= reported, (len(ids), reported)
                for cid in ids:
                    c = store.crop(cid)
                    assert c.sha256 in sent and c.embedding.shape == (DIM,)
    finally:
        robot.close()


class _Session:
    def __init__(self):
        self.puts: list[tuple[str, bytes]] = []

    def put(self, key: str, payload: bytes) -> None:
        self.puts.append((key, bytes(payload)))


def test_short_evidence_queues_stored_crops_and_asks_the_robots_for_frames_once_per_interval(setup):
    cfg = dataclasses_replace(setup["cfg"], refit_every=0)
    cfg.labeling.request_frames, cfg.labeling.request_interval_s = 2, 3600.0
    objects = {f"e{i}": z for i, z in enumerate(objects_around(NEW, 6, seed=4))}
    peer = DiscoveryPeer(cfg, oracle=RuleOracle(objects))
    peer.session = _Session()
    try:
        for i, (oid, z) in enumerate(objects.items()):
            peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(i), json.dumps(_meta(i, z, oid)).encode(),
                        time.time_ns())
        peer._ask_for_evidence(NEW)
        assert peer._label_q.qsize() == len(objects)  # every stored crop with no label for it
        (key, payload), = peer.session.puts
        assert key == contract.discovery_request_key("r1", "cam0")
        req = schema.validate(schema.DISCOVERY_REQUEST, json.loads(payload))
        assert req["frames"] == 2 and req["affordance"] == NEW
        peer._ask_for_evidence(NEW)  # inside the interval: nothing more is sent
        assert len(peer.session.puts) == 1 and NEW in peer._wanted
        # the labeller now asks for the wanted name on every crop, as for a learning target
        cid = peer._label_q.get_nowait()
        assert NEW in {lab.affordance for lab in peer.discover(cid)}
    finally:
        peer.store.close()
