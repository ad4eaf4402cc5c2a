"""The discovery store on real SQLite files and a real PostgreSQL server: dedup, round trips,
migrations, retention, threads, export through ``load_dataset``, and committed rows surviving
``kill -9``. The facade's behaviour is checked on both backends (``location``); what only a
file has (pragmas, a hand-made v1 file, kill -9 of a writer) on SQLite."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from store_writer import DIM, crop_for

from a4d_edge.dataset import load_dataset
from a4d_edge.discovery.oracles.base import Label, Proposal, Usage
from a4d_edge.discovery.store import MIGRATIONS, SCHEMA_VERSION, DiscoveryStore, UnknownCrop
from a4d_edge.errors import InputRejected, UserInputError
from helpers.wait import wait_until

HERE = Path(__file__).resolve().parent


def ack(robot: str, version: int, accepted: bool = True, reason: str | None = None) -> dict:
    active = {"id": f"b{version}" if accepted else "b0", "version": version if accepted else 0, "kind": "axis"}
    return {"schema": "a4d.ack/v1", "robot": robot, "accepted": accepted, "bundle_id": f"b{version}",
            "version": version, "kind": "axis", "reason": reason, "detail": "" if accepted else "bad", "active": active,
            "stamp_ns": 123}


def add(store: DiscoveryStore, k: int, **meta_overrides) -> int:
    jpeg, emb, meta = crop_for(k)
    meta.update(meta_overrides)
    crop_id, is_new = store.add_crop(jpeg, meta, emb, received_ns=1_000 + k)
    assert is_new
    return crop_id


def lbl(aff: str, value: int, oracle: str = "simulator", **kw) -> Label:
    return Label(affordance=aff, value=value, confidence=kw.pop("confidence", "high"), oracle=oracle, **kw)


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def location(request, tmp_path) -> str:
    """Where a store lives: a new SQLite file, or a new database on the session's PostgreSQL server."""
    if request.param == "postgresql":
        return request.getfixturevalue("postgres_url")
    return str(tmp_path / "store.db")


@pytest.fixture
def store(location):
    with DiscoveryStore(location) as s:
        yield s


@pytest.fixture
def sqlite_store(tmp_path):
    with DiscoveryStore(tmp_path / "store.db") as s:
        yield s


def test_pragmas_and_version(sqlite_store):
    store = sqlite_store
    c = sqlite3.connect(store.path)
    assert c.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert c.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == store.schema_version
    c.close()
    conn = store._conn
    assert conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert conn.execute("PRAGMA busy_timeout").fetchone()[0] > 0


def test_dedup_by_hash(store):
    jpeg, emb, meta = crop_for(1)
    a, new_a = store.add_crop(jpeg, meta, emb, 10)
    b, new_b = store.add_crop(jpeg, {**meta, "robot": "r2", "seq": 99}, emb * 2, 20)
    assert (new_a, new_b) == (True, False) and a == b
    assert store.counts()["crops"] == 1 and store.crop(a).robot == "r1"
    c, new_c = store.add_crop(crop_for(2)[0], meta, emb, 30)
    assert new_c and c != a


def test_round_trip_every_field(store):
    jpeg, emb, meta = crop_for(5)
    meta.update(robot="robotA", camera="wrist", seq=42, stamp_ns=987654321, object_id="mug-3",
                detector_label="mug", box=[3, 4, 20, 22], task="clear the table",
                names=["movable", "graspable", "fragile_ish"], probs=[0.25, 0.5, 0.75], uncertain=[False, True, True],
                bundle={"id": "bundle-xyz", "version": 7, "kind": "model"}, encoder="enc-fp-1")
    crop_id, _ = store.add_crop(jpeg, meta, emb, received_ns=555)
    c = store.crop(crop_id)
    assert c.id == crop_id and c.jpeg == jpeg and c.sha256 == hashlib.sha256(jpeg).hexdigest()
    assert c.embedding.dtype == np.float32 and c.dim == DIM and np.array_equal(c.embedding, emb)
    assert (c.robot, c.camera, c.seq, c.stamp_ns, c.received_ns) == ("robotA", "wrist", 42, 987654321, 555)
    assert (c.object_id, c.detector_label, list(c.box), c.task) == ("mug-3", "mug", [3, 4, 20, 22], "clear the table")
    assert c.names == ("movable", "graspable", "fragile_ish") and c.probs == (0.25, 0.5, 0.75)
    assert c.uncertain == (False, True, True)
    assert (c.bundle_id, c.bundle_version, c.bundle_kind, c.encoder) == ("bundle-xyz", 7, "model", "enc-fp-1")
    assert c.prob_of("graspable") == 0.5 and c.prob_of("rollable") is None
    oc = c.to_oracle_crop()
    assert (oc.jpeg, oc.object_id, oc.task, oc.detector_label, oc.crop_id) == (jpeg, "mug-3", "clear the table", "mug",
                                                                               crop_id)
    # object ids keep their type; none becomes crop<id> where a string is needed
    i_int = add(store, 6, object_id=12)
    i_none = add(store, 7, object_id=None, detector_label=None)
    assert store.crop(i_int).object_id == 12 and store.crop(i_int).object_key == "12"
    assert store.crop(i_none).object_id is None and store.crop(i_none).object_key == f"crop{i_none}"
    with pytest.raises(UnknownCrop):
        store.crop(10_000)


def test_bad_crops_are_rejected_not_stored(store):
    jpeg, emb, meta = crop_for(1)
    with pytest.raises(InputRejected) as e:
        store.add_crop(b"\x89PNG not a jpeg", meta, emb, 1)
    assert e.value.kind == "bad_crop"
    with pytest.raises(InputRejected):
        store.add_crop(jpeg, meta, emb.reshape(4, -1), 1)
    with pytest.raises(InputRejected):
        store.add_crop(jpeg, meta, np.array([1.0, np.nan], np.float32), 1)
    with pytest.raises(InputRejected):
        store.add_crop(jpeg, {k: v for k, v in meta.items() if k != "robot"}, emb, 1)
    with pytest.raises(InputRejected):
        store.add_crop(jpeg, {**meta, "probs": [0.1, 0.2]}, emb, 1)
    assert store.counts()["crops"] == 0


def test_proposals_labels_and_usage_round_trip(store):
    cid = add(store, 1)
    usage = Usage(latency_s=1.5, tokens_in=100, tokens_out=20, cost=0.003, attempts=2)
    prop = Proposal(affordances={"movable": 1, "squishable": 0}, oracle="vlm:tiny", raw='{"movable": 1}',
                    usage=usage, template="propose@2")
    pid = store.add_proposal(cid, prop)
    [p] = store.proposals(crop_id=cid)
    assert p.id == pid and p.affordances == {"movable": 1, "squishable": 0} and p.oracle == "vlm:tiny"
    assert p.raw == '{"movable": 1}' and p.template == "propose@2" and p.usage == usage
    label = Label(affordance="movable", value=0, confidence="low", oracle="vlm:tiny", evidence="it is bolted",
                  raw_value=1, details={"main_object": "vise", "evidence_for": ["handle"]}, raw="RAW", usage=usage,
                  template="label@1")
    lid = store.add_label(cid, label, who="peer")
    [s] = store.labels(affordance="movable")
    assert s.id == lid and s.crop_id == cid and s.who == "peer" and s.created_ns > 0
    assert s.as_label() == label
    use = store.oracle_usage("vlm:tiny")["vlm:tiny"]
    assert use == {"calls": 4, "tokens_in": 200, "tokens_out": 40, "cost": pytest.approx(0.006)}
    store.record_usage("vlm:tiny", Usage(cost=1.0))
    assert store.oracle_usage(since_ns=time.time_ns())["vlm:tiny"]["cost"] == pytest.approx(1.006)
    assert store.oracle_usage(since_ns=time.time_ns() + 7_200 * 10**9) == {}
    assert store.crops_to_propose("vlm:tiny") == [] and store.crops_to_propose("simulator") == [cid]
    with pytest.raises(UnknownCrop):
        store.add_label(999, label)
    with pytest.raises(UserInputError):
        store.add_label(cid, lbl("Not A Name", 1))


def test_future_schema_version_is_refused(tmp_path):
    path = tmp_path / "s.db"
    DiscoveryStore(path).close()
    c = sqlite3.connect(path)
    c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    c.commit()
    c.close()
    with pytest.raises(UserInputError, match="newer"):
        DiscoveryStore(path)


def test_migrates_a_v1_file(tmp_path):
    """A file written with only the first migration (by hand) opens, upgrades, keeps its rows."""
    assert len(MIGRATIONS) >= 2
    path = tmp_path / "v1.db"
    jpeg, emb, _ = crop_for(3)
    c = sqlite3.connect(path, isolation_level=None)
    c.execute("PRAGMA journal_mode = WAL")
    c.execute("BEGIN")
    for stmt in MIGRATIONS[0]:
        c.execute(stmt)
    c.execute("PRAGMA user_version = 1")
    c.execute("INSERT INTO crops (sha256, jpeg, embedding, dim, robot, camera, seq, stamp_ns, received_ns, object_id, "
              "box) VALUES (?, ?, ?, ?, 'r1', 'cam0', 1, 2, 3, 'obj', '[0, 0, 5, 5]')",
              (hashlib.sha256(jpeg).hexdigest(), jpeg, emb.tobytes(), DIM))
    c.execute("INSERT INTO crop_scores VALUES (1, 0, 'movable', 0.4, 1)")
    c.execute("INSERT INTO labels (crop_id, affordance, value, confidence, oracle, cost, tokens_in, created_ns) "
              "VALUES (1, 'movable', 1, 'high', 'vlm:x', 0.5, 10, ?)", (time.time_ns(),))
    c.execute("COMMIT")
    c.close()
    with DiscoveryStore(path, max_crops=1) as s:
        assert s.schema_version == SCHEMA_VERSION
        old = s.crop(1)
        assert old.jpeg == jpeg and np.array_equal(old.embedding, emb) and old.names == ("movable",)
        assert s.oracle_usage()["vlm:x"]["cost"] == 0.5  # carried into the usage table
        new = add(s, 4)  # the old crop is labelled, but the newcomer is never the one evicted
        assert s.crop_ids() == [new] and s.counts()["evicted_crops"] == 1  # counted in the new table


def test_refuses_files_that_are_not_stores(tmp_path):
    other = tmp_path / "other.db"
    c = sqlite3.connect(other)
    c.execute("CREATE TABLE t (x)")
    c.commit()
    c.close()
    with pytest.raises(UserInputError, match="not a discovery store"):
        DiscoveryStore(other)
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(UserInputError):
        DiscoveryStore(junk)
    with pytest.raises(UserInputError, match="no such"):
        DiscoveryStore(tmp_path / "missing.db", create=False)
    with pytest.raises(UserInputError):
        DiscoveryStore(tmp_path / "x.db", max_crops=0)


def test_retention_evicts_unlabelled_first(location):
    with DiscoveryStore(location, max_crops=4) as s:
        ids = [add(s, k) for k in range(4)]
        s.add_label(ids[0], lbl("movable", 1))
        s.add_label(ids[1], lbl("movable", 0))
        new = [add(s, k) for k in range(4, 7)]
        # unlabelled go oldest first (ids[2], ids[3], then new[0]); labelled stay
        assert s.crop_ids() == [ids[0], ids[1], new[1], new[2]]
        s.add_label(new[1], lbl("movable", 1))
        s.add_label(new[2], lbl("movable", 1))
        last = add(s, 7)
        # nothing unlabelled left but the newcomer: the oldest labelled crop goes, with its labels
        assert s.crop_ids() == [ids[1], new[1], new[2], last]
        assert [lab.crop_id for lab in s.labels()] == [ids[1], new[1], new[2]]
        assert s.evicted == 4 and s.counts()["evicted_crops"] == 4
    with DiscoveryStore(location) as s:  # the total is in the store
        assert s.counts()["evicted_crops"] == 4 and len(s.crop_ids()) == 4


def test_labelled_examples_latest_wins(store):
    a, b, c = add(store, 1, object_id="A"), add(store, 2, object_id=None), add(store, 3)
    store.add_label(a, lbl("movable", 1))
    store.add_label(b, lbl("movable", 1))
    store.add_label(a, lbl("movable", 0, oracle="human:alice"))  # corrects the simulator
    store.add_label(c, lbl("graspable", 1))
    ids, emb, values, objs = store.labelled_examples("movable")
    assert ids.tolist() == [a, b] and values.tolist() == [0, 1] and objs == ["A", f"crop{b}"]
    assert emb.dtype == np.float32 and emb.shape == (2, DIM)
    assert np.array_equal(emb[0], crop_for(1)[1]) and np.array_equal(emb[1], crop_for(2)[1])
    assert store.label_counts() == {"movable": {0: 1, 1: 1}, "graspable": {0: 0, 1: 1}}
    assert store.labels_by_oracle() == {"simulator": {"movable": 2, "graspable": 1}, "human:alice": {"movable": 1}}
    assert len(store.labels("movable")) == 3  # history kept
    ids, emb, values, objs = store.labelled_examples("rollable")
    assert ids.shape == (0,) and emb.shape[0] == 0 and objs == []
    assert store.labelled_examples("movable", encoder="other")[0].tolist() == []


def test_labelled_examples_refuses_mixed_encoders(store):
    jpeg, emb, meta = crop_for(1)
    a, _ = store.add_crop(jpeg, meta, emb, 1)
    jpeg2, _, meta2 = crop_for(2)
    b, _ = store.add_crop(jpeg2, {**meta2, "encoder": "big"}, np.ones(64, np.float32), 2)
    for cid in (a, b):
        store.add_label(cid, lbl("movable", 1))
    with pytest.raises(UserInputError, match="encoder"):
        store.labelled_examples("movable")
    assert store.labelled_examples("movable", encoder="big")[1].shape == (1, 64)


def test_crops_to_label_most_uncertain_first(store):
    p = {k: add(store, k, probs=[prob]) for k, prob in [(1, 0.9), (2, 0.46), (3, 0.2), (4, 0.58), (5, 0.5)]}
    other1 = add(store, 6, names=["graspable"], probs=[0.5], uncertain=[True])
    other2 = add(store, 7, names=["graspable"], probs=[0.5], uncertain=[True])
    store.add_label(p[5], lbl("movable", 1))
    store.add_label(p[3], lbl("graspable", 1))  # a label for another affordance does not count
    got = [c.id for c in store.crops_to_label("movable", limit=None)]
    assert got == [p[2], p[4], p[3], p[1], other2, other1]
    assert [c.id for c in store.crops_to_label("movable", 2)] == [p[2], p[4]]
    assert [c.id for c in store.crops_to_label("graspable", 2)] == [other2, other1]  # both at 0.5: newest first
    assert [c.id for c in store.crops(unlabelled_for="movable", limit=2)] == [p[1], p[2]]
    assert [c.id for c in store.crops(robot="nobody")] == []


def test_vocabulary(store):
    store.vocab_upsert("movable", "anchored", "base", {"source": "base"})
    e = store.vocab_propose("squishable", "rigid", "vlm:a", crop_id=1)
    assert e.status == "proposed" and e.provenance["n_crops"] == 1 and e.provenance["first_crop"] == 1
    store.vocab_propose("squishable", None, "vlm:b", crop_id=2)
    store.vocab_propose("squishable", None, "vlm:a", crop_id=3)
    e = store.vocab_entry("squishable")
    assert e.provenance["n_crops"] == 3 and e.provenance["proposed_by"] == ["vlm:a", "vlm:b"] and e.antonym == "rigid"
    store.set_vocab_status("squishable", "accepted")
    store.vocab_propose("squishable", None, "vlm:c")  # seeing it again does not demote it
    assert store.vocab_entry("squishable").status == "accepted"
    store.vocab_propose("squashy", None, "vlm:a")
    store.set_vocab_status("squashy", "rejected", merged_into="squishable")
    assert store.vocab_entry("squashy").provenance["merged_into"] == "squishable"
    assert [v.name for v in store.vocab()] == ["movable", "squashy", "squishable"]
    assert [v.name for v in store.vocab(status=("base", "accepted"))] == ["movable", "squishable"]
    assert store.vocab_upsert("movable", provenance={"note": "x"}).provenance == {"source": "base", "note": "x"}
    with pytest.raises(UserInputError):
        store.set_vocab_status("nope", "accepted")
    with pytest.raises(UserInputError):
        store.vocab_upsert("movable", status="maybe")
    with pytest.raises(UserInputError):
        store.vocab_upsert("Bad Name")


def test_bundles(store):
    assert store.next_version("base") == 1 and store.latest_accepted("base") is None
    store.add_bundle("b1", "base", 1, ["movable"], learner="text", packed=b"one", figures={"n": 3})
    store.add_bundle("b2", "base", 2, ["movable", "squishable"], parent_version=1, learner="proto", packed=b"two")
    store.add_bundle("x1", "other", 1, ["rollable"], packed=b"x")
    store.set_bundle_status("b1", "accepted", {"gate": {"acc": 0.9}})
    b = store.set_bundle_status("b2", "rejected", {"gate": {"acc": 0.4}})
    assert b.status == "rejected" and b.figures == {"gate": {"acc": 0.4}}
    acc = store.latest_accepted("base")
    assert acc.bundle_id == "b1" and acc.packed == b"one" and acc.figures == {"n": 3, "gate": {"acc": 0.9}}
    store.set_bundle_status("b2", "accepted")
    assert store.latest_accepted("base").bundle_id == "b2" and store.latest_accepted("base").parent_version == 1
    assert [x.bundle_id for x in store.bundles(status="accepted")] == ["b1", "b2"]
    assert [x.bundle_id for x in store.bundles(lineage="other")] == ["x1"] and store.bundles()[0].packed is None
    assert store.bundle("b2").affordances == ["movable", "squishable"] and store.next_version("base") == 3
    with pytest.raises(UserInputError):
        store.add_bundle("b1", "base", 9, ["movable"])
    with pytest.raises(UserInputError):
        store.set_bundle_status("zzz", "accepted")


def test_acks_and_fleet(store):
    store.add_ack(ack("r1", 1))
    store.add_ack(ack("r1", 2, accepted=False, reason="bad_signature"))
    store.add_ack(ack("r2", 2))
    fleet = store.fleet()
    assert fleet["r1"]["version"] == 0 and fleet["r1"]["last_ack"]["accepted"] is False
    assert fleet["r1"]["last_ack"]["reason"] == "bad_signature" and fleet["r1"]["acks"] == 2
    assert fleet["r1"]["rejected"] == 1
    assert fleet["r2"]["bundle_id"] == "b2" and fleet["r2"]["version"] == 2 and fleet["r2"]["rejected"] == 0
    with pytest.raises(InputRejected) as e:
        store.add_ack({"robot": "r3"})
    assert e.value.kind == "bad_ack"


def test_counts_summary_is_json(store):
    a, _ = add(store, 1), add(store, 2, robot="r2")
    store.add_label(a, lbl("movable", 1))
    store.add_proposal(a, Proposal(affordances={"movable": 1}, oracle="simulator"))
    store.vocab_upsert("movable", "anchored", "base")
    store.add_bundle("b1", "base", 1, ["movable"])
    store.add_ack(ack("r1", 1))
    c = json.loads(json.dumps(store.counts()))
    assert c["crops"] == 2 and c["crops_by_robot"] == {"r1": 1, "r2": 1} and c["labelled_crops"] == 1
    assert c["labels"] == 1 and c["proposals"] == 1 and c["evicted_crops"] == 0
    assert c["labels_by_affordance"] == {"movable": {"0": 0, "1": 1}}
    assert c["labels_by_oracle"] == {"simulator": {"movable": 1}}
    assert c["vocabulary"]["base"] == ["movable"] and c["bundles"]["candidate"] == 1
    assert c["fleet"]["r1"]["version"] == 1 and c["schema_version"] == SCHEMA_VERSION


def test_concurrent_writers(location):
    """Two threads on one store object and a third on a second connection to the same store."""
    s1, s2 = DiscoveryStore(location), DiscoveryStore(location)
    errors: list[BaseException] = []
    per = 40

    def work(store: DiscoveryStore, base: int) -> None:
        try:
            for k in range(base, base + per):
                cid = add(store, k)
                store.add_label(cid, lbl("movable", k % 2))
                store.vocab_propose("squishable", None, f"t{base}")
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(s, base)) for s, base in ((s1, 0), (s1, 1000), (s2, 2000))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)
    c = s1.counts()
    assert c["crops"] == 3 * per and c["labels"] == 3 * per
    assert s2.vocab_entry("squishable").provenance["n_crops"] == 3 * per  # no lost update
    s1.close()
    s2.close()


def test_export_dataset_round_trip(store, tmp_path):
    objects = ["mugA", "mugA", "boxB", "boxB", "canC", None, "ballD", "ballE"]
    ids = [add(store, k, object_id=o, detector_label=None if k == 2 else "thing") for k, o in enumerate(objects)]
    for i, cid in enumerate(ids):
        store.add_label(cid, lbl("movable", i % 2))
        if i < 4:
            store.add_label(cid, lbl("graspable", 1))
    store.add_label(ids[0], lbl("movable", 1))  # latest wins in the export too
    store.vocab_upsert("movable", "anchored", "base")
    out = store.export_dataset(tmp_path / "ds", calib_fraction=0.25, seed=3)
    ds = load_dataset(out)
    assert sorted(ds.affordances) == ["graspable", "movable"] and ds.meta["antonyms"] == {"movable": "anchored"}
    assert len(ds.records) == 8 + 4
    by_key = {(r.image, r.affordance): r for r in ds.records}
    for i, cid in enumerate(ids):
        r = by_key[(f"images/crop{cid}.jpg", "movable")]
        assert r.label == (1 if i == 0 else i % 2)
        assert r.object_id == (objects[i] if objects[i] else f"crop{cid}")
        assert r.object_class == ("unknown" if i == 2 else "thing")
        img = (out / r.image).read_bytes()
        assert img == crop_for(i)[0] and cv2.imdecode(np.frombuffer(img, np.uint8), cv2.IMREAD_COLOR) is not None
    train = {r.object_id for r in ds.split("train")}
    calib = {r.object_id for r in ds.split("calib")}
    assert train and calib and not train & calib and len(calib) == 2  # round(0.25 * 7 objects)
    again = load_dataset(store.export_dataset(tmp_path / "ds2", calib_fraction=0.25, seed=3))
    assert {r.object_id for r in again.split("calib")} == calib  # deterministic by seed
    only = load_dataset(store.export_dataset(tmp_path / "ds3", affordances=["graspable"]))
    assert only.affordances == ["graspable"] and len(only.records) == 4
    with pytest.raises(UserInputError):
        store.export_dataset(out)  # not an empty folder
    with pytest.raises(UserInputError):
        store.export_dataset(tmp_path / "ds4", affordances=["rollable"])
    assert not (tmp_path / "ds4").exists()


def test_committed_crops_survive_kill_9(tmp_path):
    """A writer process is SIGKILLed mid-stream; every crop it reported stored is intact.

    Lines still in the pipe after the kill count too: the writer printed them only after
    add_crop returned, so each of those crops must have been committed.
    """
    path = tmp_path / "crash.db"
    reported: dict[int, tuple[int, str]] = {}
    for rnd in range(3):
        proc = subprocess.Popen([sys.executable, str(HERE / "store_writer.py"), str(path), str(rnd * 100_000),
                                 "100000"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines: queue.Queue = queue.Queue()
        def pump(lines: queue.Queue = lines, proc: subprocess.Popen = proc) -> None:
            for x in proc.stdout:
                lines.put(x)

        reader = threading.Thread(target=pump, daemon=True)
        reader.start()
        got: list[str] = []
        deadline = time.monotonic() + 60
        try:
            while len(got) < 40:
                got.append(lines.get(timeout=max(0.1, deadline - time.monotonic())))
            os.kill(proc.pid, signal.SIGKILL)  # mid-stream: the writer is inside a later add_crop
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout=30)
        reader.join(timeout=30)
        while not lines.empty():
            got.append(lines.get())
        assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
        for line in got:
            _, cid, k, sha = line.split()
            reported[int(cid)] = (int(k), sha)
        with DiscoveryStore(path) as s:
            assert s._conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
            for cid, (k, sha) in reported.items():
                jpeg, emb, _ = crop_for(k)
                c = s.crop(cid)
                assert c.sha256 == sha == hashlib.sha256(c.jpeg).hexdigest() and c.jpeg == jpeg
                assert np.array_equal(c.embedding, emb) and c.seq == k
            jpeg, emb, meta = crop_for(10_000_000 + rnd)
            _, new = s.add_crop(jpeg, meta, emb, 1)
            assert new  # still takes writes
    assert len(reported) >= 3 * 40


def test_acks_keep_the_newest_per_robot(location):
    with DiscoveryStore(location, keep_acks=3) as s:
        for v in range(1, 7):
            s.add_ack({**ack("r1", v), "stamp_ns": v})
        s.add_ack({**ack("r2", 1), "stamp_ns": 1})
        s.add_ack({**ack("r1", 6), "stamp_ns": 6})  # the same ack again (a second peer heard it too): stored once
        fleet = s.fleet()
        assert fleet["r1"]["acks"] == 3 and fleet["r1"]["version"] == 6 and fleet["r2"]["acks"] == 1
    with pytest.raises(UserInputError, match="keep_acks"):
        DiscoveryStore(location, keep_acks=0)


def test_label_leases(location):
    with DiscoveryStore(location) as s, DiscoveryStore(location) as other:
        a, b = add(s, 1), add(s, 2)
        assert s.claim_crop(a, "lab-a", 60) and s.claim_crop(a, "lab-a", 60)  # the owner renews
        assert not other.claim_crop(a, "lab-b", 60)  # another owner waits for the lease
        assert other.claim_crop(b, "lab-b", 60) and not s.claim_crop(b, "lab-a", 60)
        s.release_crop(a, "lab-a")
        assert other.claim_crop(a, "lab-b", 60)
        assert s.claim_crop(b, "lab-a", 60, now_ns=time.time_ns() + 61 * 10**9)  # an expired lease is taken
        assert not s.claim_crop(9999, "lab-a", 60)  # no such crop
        assert set(s.claims()) == {a, b}


@pytest.mark.postgres
def test_postgres_leader_lock_is_exclusive_and_taken_over_when_its_session_ends(postgres_url):
    with DiscoveryStore(postgres_url) as s1, DiscoveryStore(postgres_url) as s2:
        assert s1.shared and s1.backend == "postgresql"
        a, b = s1.leader_lock("base", owner="a"), s2.leader_lock("base", owner="b")
        assert a.try_acquire() and a.try_acquire() and not b.try_acquire()
        assert s2.leader_lock("other").try_acquire()  # one lock per lineage
        a._conn.raw.close()  # the session ends (as with kill -9): the lock goes with it
        wait_until(b.try_acquire, 10, "the other store to take the lock")
        assert not a.try_acquire() and b.try_acquire()
        a.release()
        b.release()


@pytest.mark.postgres
def test_postgres_refuses_a_database_that_is_not_a_store(postgres_url):
    import psycopg

    with psycopg.connect(postgres_url, autocommit=True) as c:
        c.execute("CREATE TABLE other_app (x int)")
    with pytest.raises(UserInputError, match="not a discovery store"):
        DiscoveryStore(postgres_url)


def test_sqlite_is_not_shared_and_always_leads(tmp_path):
    with DiscoveryStore(tmp_path / "s.db") as s:
        assert not s.shared and s.backend == "sqlite" and s.leader_lock("base").try_acquire()


def _store_waits_on_a_lock(url: str) -> bool:
    import psycopg

    with psycopg.connect(url, autocommit=True) as c:
        return bool(c.execute("SELECT count(*) FROM pg_stat_activity WHERE application_name = 'a4d-edge store' "
                              "AND wait_event_type = 'Lock'").fetchone()[0])


@pytest.mark.postgres
def test_postgres_store_and_leader_lock_outlive_a_restart_of_the_database(postgres_server, postgres_url, caplog):
    """pg_ctl restart ends every session: the store re-opens its connection on the next call (one WARNING,
    one INFO), crops sent after it are stored, none stored before is lost, the lock is taken again."""
    caplog.set_level(logging.INFO, logger="a4d_edge.discovery.store")
    with DiscoveryStore(postgres_url) as s, DiscoveryStore(postgres_url) as other:
        before = [add(s, k) for k in range(5)]
        lock, rival = s.leader_lock("base", owner="a"), other.leader_lock("base", owner="b")
        assert lock.try_acquire() and not rival.try_acquire()
        postgres_server.restart()
        after = [add(s, k) for k in range(5, 10)]  # the first call re-opens the connection
        assert s.counts()["crops"] == 10 and [c.id for c in s.crops()] == before + after
        assert other.crop_ids() == before + after
        lost = [r for r in caplog.records if r.levelno == logging.WARNING and "lost the connection" in r.message]
        back = [r for r in caplog.records if r.levelno == logging.INFO and "database is back" in r.message]
        assert len(lost) == 2 and len(back) == 2  # once per store object, not once per call
        # the lock's session went with the restart: the next tries take it again, and only one holds it
        wait_until(lambda: lock.try_acquire() or rival.try_acquire(), 10, "a peer to take the lock again")
        assert lock.held != rival.held and lock.try_acquire() == lock.held
        assert s.next_version("base") == 1
        lock.release()
        rival.release()


@pytest.mark.postgres
def test_postgres_transaction_cut_short_by_a_restart_runs_again_as_a_whole(postgres_server, postgres_url):
    """A restart while add_crop's transaction waits inside the database: the server rolls it back, the store
    runs it again on a new connection, and the crop is stored once and reported new only after COMMIT."""
    import psycopg

    with DiscoveryStore(postgres_url) as s:
        first = add(s, 0)
        blocker = psycopg.connect(postgres_url, autocommit=True)
        try:
            blocker.execute("BEGIN")
            blocker.execute("LOCK TABLE crops IN EXCLUSIVE MODE")  # SELECTs pass, the store's INSERT waits
            got: queue.Queue = queue.Queue()
            jpeg, emb, meta = crop_for(1)
            t = threading.Thread(target=lambda: got.put(s.add_crop(jpeg, meta, emb, received_ns=1)), daemon=True)
            t.start()
            wait_until(lambda: _store_waits_on_a_lock(postgres_url), 10, "add_crop to wait inside its transaction")
            assert got.empty()
            postgres_server.restart()  # ends the blocker's session and the store's transaction with it
            crop_id, new = got.get(timeout=30)
            t.join(timeout=10)
        finally:
            blocker.close()
        assert new and crop_id != first
        assert s.crop_ids() == [first, crop_id] and s.crop(crop_id).sha256 == hashlib.sha256(jpeg).hexdigest()
        assert s.add_crop(jpeg, meta, emb, received_ns=2) == (crop_id, False)
