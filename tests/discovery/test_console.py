"""The discovery console over real HTTP: a running peer (Zenoh loopback, SQLite store), its
console on 127.0.0.1:0 (uvicorn), a cookie-keeping client; for the Live page a real
``a4d-edge run`` on the toy graph fed camera frames, for push and rollback a stand-in that
acks every push (the real runtime ignores bytes it has decided on, so a repeated push would
show nothing).

What must hold: writes need a login and the session's CSRF token; bad requests get a clear
4xx and change nothing; people's answers land in the store as ``human:<who>`` with the
time; the queue asks about what the learner needs; vocabulary curation sticks in the
peer's memory; push and signed rollback go out through the peer's publisher and come back
as acks; the Live page shows a robot's newest frame; the console never holds up the peer.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import socket
import threading
import time

import cv2
import numpy as np
import pytest

if os.environ.get("A4D_LEAN"):
    pytest.skip("the lean robot environment has no console extra", allow_module_level=True)

from console_helpers import (
    LATE_NAME,
    PEOPLE_LABEL,
    TOKEN,
    CameraFeed,
    Client,
    StandInRuntime,
    crop_jpeg,
    make_base_bundle,
    real_runtime,
    robot_session,
    running_rig,
    truth,
    uncertain_meta,
    wait,
)

from a4d_edge import bundle as B
from a4d_edge import contract
from a4d_edge.config import load_config
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.discovery.console.config import ConsoleCfg, is_loopback, parse_bind
from a4d_edge.discovery.console.server import ConsoleServer, announce
from a4d_edge.discovery.peer import run_peer
from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.zenoh_config import ZenohSettings, free_loopback_port
from helpers.runtime import Collector


def _label_rows(rig) -> int:
    return len(rig.peer.store.labels())


# ---------------------------------------------------------------- login, CSRF, bad requests

def test_writes_need_login_and_csrf_and_bad_requests_change_nothing(tmp_path):
    with running_rig(tmp_path, learn=False) as rig:
        anon = rig.client(None)
        crop = rig.crop_ids["obj3"]
        body = {"crop_id": crop, "affordance": PEOPLE_LABEL, "value": "y"}
        # no login: pages redirect to the login form, the API and every write refuse with 401
        status, headers, _ = anon.get("/label")
        assert status == 303 and headers["location"].startswith("/login")
        assert anon.json("/api/queue")[0] == 401
        assert anon.get(f"/crop/{crop}.jpg")[0] == 401
        assert anon.post_json("/api/label", body)[0] == 401
        # a wrong secret, a login without the form's CSRF token
        assert anon.login("ana", "not-the-token-at-all") == 401
        anon.get("/login")
        assert anon.post_form("/login", {"who": "ana", "secret": TOKEN}, csrf="forged")[0] == 403
        assert anon.json("/api/queue")[0] == 401

        ana = rig.client("ana")
        assert ana.post_json("/api/label", body, csrf="forged")[0] == 403
        assert ana.post_json("/api/label", body, csrf="")[0] == 403
        # a cross-site form post, even with the right token, is refused by its Origin
        status, _, _ = ana.request("POST", "/api/label", data=json.dumps(body).encode(),
                                   headers={"Content-Type": "application/json", "X-CSRF-Token": ana.csrf,
                                            "Origin": "http://evil.example"})
        assert status == 403
        bad = [
            ({"crop_id": 99_999, "affordance": PEOPLE_LABEL, "value": "y"}, 404, "unknown_crop"),
            ({"crop_id": crop, "affordance": "flyable", "value": "y"}, 422, "not_in_vocabulary"),
            ({"crop_id": crop, "affordance": "Not A Name", "value": "y"}, 422, "not_in_vocabulary"),
            ({"crop_id": crop, "affordance": PEOPLE_LABEL, "value": "maybe"}, 400, "bad_request"),
            ({"crop_id": "three", "affordance": PEOPLE_LABEL, "value": "y"}, 400, "bad_request"),
        ]
        for req, want, kind in bad:
            status, reply = ana.post_json("/api/label", req)
            assert (status, reply["error"]) == (want, kind), req
            assert reply["detail"]
        status, _, _ = ana.request("POST", "/api/label", data=b"{not json",
                                   headers={"Content-Type": "application/json", "X-CSRF-Token": ana.csrf})
        assert status == 400
        assert ana.post_json("/api/undo", {"label_id": 12345})[0] == 404
        assert _label_rows(rig) == 0  # nothing above wrote anything

        # the one good request is stored as the human oracle, with who and when
        t0 = time.time_ns()
        status, reply = ana.post_json("/api/label", body)
        assert status == 200 and reply["oracle"] == "human:ana"
        (lab,) = rig.peer.store.labels(crop_id=crop)
        assert (lab.affordance, lab.value, lab.oracle, lab.who, lab.confidence) == (PEOPLE_LABEL, 1, "human:ana",
                                                                                    "ana", "high")
        assert t0 <= lab.created_ns <= time.time_ns()

        # a label for a name the vocabulary rejected is refused too
        assert ana.post_form("/vocabulary", {"action": "reject", "name": PEOPLE_LABEL})[0] == 303
        status, reply = ana.post_json("/api/label", {**body, "crop_id": rig.crop_ids["obj4"]})
        assert (status, reply["error"]) == (422, "not_in_vocabulary")
        assert _label_rows(rig) == 1

        # logging out ends the session
        assert ana.post_form("/logout", {})[0] == 303
        assert ana.post_json("/api/label", body)[0] == 401


# ---------------------------------------------------------------- the label queue

def test_queue_is_stratified_most_uncertain_first_and_undo_is_per_person(tmp_path):
    with running_rig(tmp_path) as rig:
        ana, bo = rig.client("ana"), rig.client("bo")
        status, q = ana.json("/api/queue?n=12")
        assert status == 200
        items = q["items"]
        needy = [t["name"] for t in q["targets"] if t["need"] > 0]
        assert set(needy) == {PEOPLE_LABEL, LATE_NAME}
        # names that still need labels take turns, before any name that has enough
        assert [it["affordance"] for it in items[:4]] in ([PEOPLE_LABEL, LATE_NAME] * 2, [LATE_NAME, PEOPLE_LABEL] * 2)
        assert all(it["need"] > 0 for it in items[:len(items) // 2])
        it = items[0]
        assert it["question"] == f"Is this object {it['affordance']} for the robot?"
        assert it["antonym"] and it["answers"]  # the oracle's proposal for the crop, with its evidence
        trav = next(x for x in items if x["affordance"] == PEOPLE_LABEL)
        assert "drive or climb" in trav["definition"]  # the operational meaning the VLM oracle is given
        # names the running bundle has come next: η from the bundle, the most uncertain crop first
        held = ",".join(f"{c}:{n}" for c in rig.crop_ids.values() for n in needy)
        status, q = ana.json(f"/api/queue?n=32&exclude={held}")
        assert status == 200 and q["items"] and not {x["affordance"] for x in q["items"]} & set(needy)
        later = [x for x in q["items"] if x["affordance"] == "foldable"]
        assert later and all(x["eta"] is not None and x["eta_source"] == "running bundle v2" for x in later)
        margins = [x["margin"] for x in later]
        assert margins == sorted(margins)

        # answering takes the item out of everyone's queue; undo brings it back, only for its author
        status, reply = ana.post_json("/api/label", {"crop_id": it["crop_id"], "affordance": it["affordance"],
                                                     "value": "n", "think_ms": 640})
        assert status == 200
        keys = [x["key"] for x in bo.json("/api/queue?n=12")[1]["items"]]
        assert it["key"] not in keys
        assert bo.post_json("/api/undo", {"label_id": reply["label_id"]})[0] == 404  # not bo's label
        (lab,) = [x for x in rig.peer.store.labels(crop_id=it["crop_id"]) if x.oracle == "human:ana"]
        assert lab.usage.latency_s == pytest.approx(0.64)
        status, undone = ana.post_json("/api/undo", {"label_id": reply["label_id"]})
        assert status == 200 and undone["crop_id"] == it["crop_id"]
        assert not [x for x in rig.peer.store.labels(crop_id=it["crop_id"]) if x.oracle == "human:ana"]
        assert it["key"] in [x["key"] for x in bo.json("/api/queue?n=12")[1]["items"]]
        # exclude: what a tab holds or skipped is not offered again to that tab
        keys = [x["key"] for x in ana.json(f"/api/queue?n=12&exclude={it['key']}")[1]["items"]]
        assert it["key"] not in keys
        # the crop itself
        status, headers, jpeg = ana.get(f"/crop/{it['crop_id']}.jpg")
        assert status == 200 and headers["content-type"] == "image/jpeg" and jpeg == crop_jpeg(
            int(it["object_id"][3:]))
        assert ana.get("/crop/99999.jpg")[0] == 404


# ---------------------------------------------------------------- vocabulary

def test_vocabulary_curation_sticks_in_the_peer_and_counts_move(tmp_path):
    with running_rig(tmp_path) as rig:
        ana = rig.client("ana")
        store, peer = rig.peer.store, rig.peer

        def entry(name):
            return next((e for e in ana.json("/api/vocabulary")[1]["entries"] if e["name"] == name), None)

        late = entry(LATE_NAME)
        assert late["status"] == "proposed" and late["proposed_by"] == ["simulator"] and late["n_crops"] == 6
        assert entry("foldable")["in_bundle"] and entry("foldable")["labels"] >= 16
        # labels move the counts on the page
        before = entry(PEOPLE_LABEL)["labels"]
        for oid in ("obj10", "obj11", "obj12"):
            cid = rig.crop_ids[oid]
            assert ana.post_json("/api/label", {"crop_id": cid, "affordance": PEOPLE_LABEL,
                                                "value": truth(rig.objects[oid], PEOPLE_LABEL)})[0] == 200
        assert entry(PEOPLE_LABEL)["labels"] == before + 3

        # base names and the running bundle's axes cannot be taken away here
        for name in ("movable", "foldable"):
            status, _, body = ana.post_form("/vocabulary", {"action": "reject", "name": name}, accept_json=True)
            assert status == 409, body
        assert ana.post_form("/vocabulary", {"action": "reject", "name": "nosuchname"})[0] == 404
        assert ana.post_form("/vocabulary", {"action": "explode", "name": LATE_NAME})[0] == 400
        assert ana.post_form("/vocabulary", {"action": "rename", "name": LATE_NAME, "target": "Bad Name"})[0] == 400
        assert ana.post_form("/vocabulary", {"action": "merge", "name": LATE_NAME, "target": LATE_NAME})[0] == 409
        assert ana.post_form("/vocabulary", {"action": "accept", "name": LATE_NAME}, csrf="forged")[0] == 403
        assert entry(LATE_NAME)["status"] == "proposed"

        # accept: the name joins the memory the labeler and learner use
        assert ana.post_form("/vocabulary", {"action": "accept", "name": LATE_NAME})[0] == 303
        assert entry(LATE_NAME)["status"] == "accepted" and entry(LATE_NAME)["curated"]["by"] == "human:ana"
        assert LATE_NAME in peer.vocab.known_names()
        # rename: labels follow the name; the old spelling merges into the new one
        cid = rig.crop_ids["obj1"]
        assert ana.post_json("/api/label", {"crop_id": cid, "affordance": LATE_NAME, "value": "y"})[0] == 200
        status, _, body = ana.post_form("/vocabulary", {"action": "rename", "name": LATE_NAME, "target": "fragile"},
                                        accept_json=True)
        assert status == 200 and json.loads(body)["labels_copied"] == 1
        assert entry(LATE_NAME)["status"] == "rejected" and entry(LATE_NAME)["merged_into"] == "fragile"
        assert entry("fragile")["labels"] == 1 and "fragile" in peer.learning_targets()
        assert LATE_NAME not in peer.learning_targets()
        assert peer.vocab.resolve(LATE_NAME) == "fragile"  # a later proposal of the old name counts for the new
        # merge: traversable into fragile (a deliberately odd merge, to see the labels travel)
        n_trav = entry(PEOPLE_LABEL)["labels"]
        assert ana.post_form("/vocabulary", {"action": "merge", "name": PEOPLE_LABEL, "target": "fragile"})[0] == 303
        assert entry(PEOPLE_LABEL)["status"] == "rejected" and entry("fragile")["labels"] == 1 + n_trav
        assert PEOPLE_LABEL not in peer.learning_targets()
        # the peer's own next proposal writes the same decisions back instead of undoing them
        peer.discover(rig.crop_ids["obj2"])
        assert store.vocab_entry(PEOPLE_LABEL).status == "rejected"
        assert store.vocab_entry("fragile").status == "accepted"
        # and a restarted peer's memory resumes them from the store
        rec = store.vocab_entry(PEOPLE_LABEL).provenance["memory"]
        assert rec["status"] == "alias" and rec["merged_into"] == "fragile"
        # the page renders all of it
        status, _, html = ana.get("/vocabulary")
        assert status == 200 and b'id="vocab-fragile"' in html


# ---------------------------------------------------------------- bundles, fleet, push, rollback

def test_push_and_signed_rollback_go_out_through_the_peer_and_acks_come_back(tmp_path):
    with running_rig(tmp_path) as rig:
        ana = rig.client("ana")
        v2 = rig.peer.current
        base = B.read(tmp_path / "base.a4db")
        robot = robot_session(rig.port)
        try:
            runtime = StandInRuntime(robot, rig.key, "r1", active=B.verify(base, TrustedKeys([rig.key.public])))
            runtime.sync()  # the peer knows the runtime's subscription before anything is pushed
            status, bundles = ana.json("/api/bundles")
            row = next(b for b in bundles["bundles"] if b["bundle_id"] == v2.bundle_id)
            assert row["status"] == "accepted" and row["changed"] == "foldable" and row["current"]
            changed = next(f for f in row["per_affordance"] if f["role"] == "changed")
            assert changed["after"] > changed["before"]
            assert any(f["role"] == "earlier" for f in row["per_affordance"])  # the earlier axes before/after
            assert ana.json("/api/fleet")[1]["robots"] == []
            # bad pushes: unknown, not accepted, no CSRF
            assert ana.post_form("/bundles/push", {"bundle_id": "nope"})[0] == 404
            rejected = rig.peer.store.add_bundle("cafe0000cafe0000", rig.peer.lineage, 3, ["movable"],
                                                 status="rejected")
            assert ana.post_form("/bundles/push", {"bundle_id": rejected.bundle_id})[0] == 409
            # a refused candidate carries the version it would have had: listed apart, never as a pushed v2
            refused_v2 = rig.peer.store.add_bundle("cafe0000cafe0002", rig.peer.lineage, 2, ["foldable"],
                                                   status="rejected", figures={"reasons": ["lower bound 0.44"]})
            def listed():  # the page's data is shared for a second
                d = ana.json("/api/bundles")[1]
                return d if refused_v2.bundle_id in {c["bundle_id"] for c in d["candidates"]} else None

            data = wait(listed, 10, "the refused candidate on the bundles page")
            assert [b["version"] for b in data["bundles"]].count(2) == 1
            cands = {b["bundle_id"]: b for b in data["candidates"]}
            assert {rejected.bundle_id, refused_v2.bundle_id} <= set(cands)
            assert cands[refused_v2.bundle_id]["version_label"] == "candidate for v2"
            assert not any(c["pushed"] or c["can_push"] for c in cands.values())
            status, _, page = ana.get("/bundles")
            pushed_table, cand_table = page.split(b'id="candidates"')
            assert status == 200 and pushed_table.count(b"<b>v2</b>") == 1 and b"candidate for v2" not in pushed_table
            assert b"candidate for v2 <span class=\"tag\">not pushed</span>" in cand_table
            assert b"refused by the gate, not pushed" in cand_table and b"lower bound 0.44" in cand_table
            assert ana.post_form("/bundles/push", {"bundle_id": v2.bundle_id}, csrf="x")[0] == 403
            assert ana.post_form("/bundles/rollback", {"bundle_id": v2.bundle_id})[0] == 409  # not older
            assert not runtime.received

            # push v2 from the page: the runtime gets it from the peer's publisher and acks
            pushed = rig.peer.counters["bundles_pushed"]
            assert ana.post_form("/bundles/push", {"bundle_id": v2.bundle_id})[0] == 303
            wait(lambda: runtime.received, 10, "the pushed bundle at the runtime")
            assert rig.peer.counters["bundles_pushed"] == pushed + 1

            def fleet_version():
                robots = ana.json("/api/fleet")[1]["robots"]
                return robots and robots[0]["last_ack"]["accepted"] and robots[0]["version"]

            assert wait(fleet_version, 10, "the ack on the fleet page") == 2
            status, _, html = ana.get("/bundles/fleet")
            assert b"robot-r1" in html and b"v2" in html
            # the same bundle again: the runtime refuses it as not newer, and the page says why
            assert ana.post_form("/bundles/push", {"bundle_id": v2.bundle_id})[0] == 303
            wait(lambda: len(runtime.received) == 2, 10, "the second push")
            wait(lambda: ana.json("/api/fleet")[1]["robots"][0]["last_ack"]["reason"] == "not_newer", 10,
                 "the refusal on the fleet page")
            assert b"not_newer" in ana.get("/bundles/fleet")[2]

            # signed rollback to v1: re-signed by the peer, stored, served, pushed, accepted by the runtime
            v1_id = json.loads(base[B.MANIFEST])["bundle_id"]
            status, _, body = ana.post_form("/bundles/rollback", {"bundle_id": v1_id}, accept_json=True)
            assert status == 200, body
            out = json.loads(body)
            assert out["pushed"] and out["version"] == 1
            rb = rig.peer.current
            assert rb.bundle_id == out["rollback"] and rb.manifest["rollback"] and rb.version == 1
            assert rb.manifest["key_id"] == rig.key.key_id and rb.manifest["rollback_of"] == v1_id
            wait(lambda: runtime.active["id"] == rb.bundle_id, 10, "the runtime to take the rollback")
            wait(lambda: ana.json("/api/fleet")[1]["robots"][0]["bundle_id"] == rb.bundle_id, 10, "the rollback ack")
            store = rig.peer.store
            assert store.bundle(rb.bundle_id).status == "accepted" and store.bundle(rb.bundle_id).learner == "rollback"
            old = store.bundle(v2.bundle_id)
            assert old.status == "rejected" and old.figures["rolled_back"]["to"] == rb.bundle_id
            assert store.latest_accepted(rig.peer.lineage).bundle_id == rb.bundle_id  # what a restart resumes
            # a late robot asking the queryable gets the rollback too
            replies = [r.ok.payload.to_bytes() for r in robot.get(contract.bundle_key("lab", rig.peer.lineage),
                                                                  timeout=3.0) if r.ok is not None]
            assert replies and B.unpack(replies[0])[B.MANIFEST] == rb.files[B.MANIFEST]
            rows = {b["bundle_id"]: b for b in ana.json("/api/bundles")[1]["bundles"]}
            assert rows[v2.bundle_id]["display_status"] == "rolled back" and rows[rb.bundle_id]["current"]
            labels = [b["version_label"] for b in rows.values()]
            assert len(labels) == len(set(labels)) and rows[rb.bundle_id]["version_label"] == "v1 (rollback)", labels
            runtime.close()
        finally:
            robot.close()


# ---------------------------------------------------------------- live

def test_live_page_shows_a_real_runtimes_messages_only_while_watched(tmp_path):
    """A real ``a4d-edge run`` on the toy graph, fed camera frames: the Live page shows its messages and status."""
    with running_rig(tmp_path, learn=False) as rig, real_runtime(rig) as rt:
        ana = rig.client("ana")
        monitor = rig.console.app.live
        assert not monitor.active  # nobody watching: no subscription to the robots' frames
        col = Collector(rt.session, "r1")
        feed = CameraFeed(rt.session, hz=5.0)
        try:
            assert ana.get("/live")[0] == 200
            cams = wait(lambda: ana.json("/api/live")[1]["cameras"], 20, "the live camera")
            (cam,) = cams
            assert (cam["robot"], cam["camera"]) == ("r1", "cam0")
            # the runtime's own messages: the same boxes, names and bundle as it published for that seq
            sent = {m["seq"]: m for m in col.json_of(contract.affordance_key("r1", "cam0"))}
            assert cam["seq"] in sent, (cam["seq"], sorted(sent)[-5:])
            msg = sent[cam["seq"]]
            assert [o["box"] for o in cam["objects"]] == [c["box"] for c in msg["crops"]]
            assert cam["names"] == msg["names"] == list(rig.peer.current.names)
            assert cam["bundle"]["version"] == 1 and cam["timings_ms"] == msg["timings_ms"]
            for o, c in zip(cam["objects"], msg["crops"], strict=True):  # marked as the robot said
                unsure = {n for n, u in zip(msg["names"], c["uncertain"], strict=True) if u}
                likely = {n for n, lab, u in zip(msg["names"], c["label"], c["uncertain"], strict=True)
                          if lab and not u}
                assert {n for n, _ in o["uncertain"]} <= unsure and len(o["uncertain"]) == min(6, len(unsure))
                assert {n for n, _ in o["likely"]} <= likely and len(o["likely"]) == min(6, len(likely))
            wait(lambda: ana.json("/api/live")[1]["cameras"][0]["rate_hz"] > 0, 10, "a message rate")
            # the robot's own rates and latency, from its status queryable (measured by the runtime)
            st = wait(lambda: (s := ana.json("/api/live")[1]["cameras"][0]["status"]) and s["in_hz"] and s, 15,
                      "the robot's status with its rates")
            assert st["in_hz"] > 0 and st["out_hz"] > 0 and st["bundle_version"] == 1
            assert st["latency_ms"]["n"] > 0 and 0 < st["latency_ms"]["p50"] <= st["latency_ms"]["p99"]
            status, headers, jpeg = ana.get("/live/r1/cam0.jpg")
            assert status == 200 and headers["content-type"] == "image/jpeg"
            img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape[1] >= 160 and img.shape[0] >= 120
            assert float(img.std()) > 20  # the camera's frame under the boxes, not the grey stand-in
            assert ana.get("/live/r9/cam0.jpg")[0] == 404
            assert rig.client(None).get("/live/r1/cam0.jpg")[0] == 401
            # only the newest message per camera is kept
            assert len(monitor._aff) == 1 and len(monitor._frames.get(("r1", "cam0"), ())) <= 4
        finally:
            feed.close()
            col.sub.undeclare()
        assert feed.sent > 0
        wait(lambda: not monitor.active, 15, "the subscriptions to end once nobody watches")


# ---------------------------------------------------------------- never blocking the peer

def test_slow_and_many_browsers_do_not_hold_up_intake_or_push(tmp_path):
    with running_rig(tmp_path, learn=False) as rig:
        ana = rig.client("ana")
        stop = threading.Event()
        errors: list[str] = []
        # 20 slow clients: connected, half a request sent, never finished
        slow = []
        for _ in range(20):
            s = socket.create_connection(("127.0.0.1", rig.console.port))
            s.sendall(b"GET /label HTTP/1.1\r\nHost: x\r\n")
            slow.append(s)

        def tab():  # a busy open tab: queue, fleet and vocabulary over and over
            c = Client(rig.url, ana.jar)
            while not stop.is_set():
                for p in ("/api/queue?n=8", "/bundles/fleet", "/api/vocabulary", "/vocabulary"):
                    try:
                        status = c.get(p)[0]
                    except OSError as e:  # a timeout is a failure too, not a silently dead tab
                        errors.append(f"{p}: {type(e).__name__}: {e}")
                        continue
                    if status not in (200, 503):
                        errors.append(f"{p}: {status}")

        tabs = [threading.Thread(target=tab, daemon=True) for _ in range(12)]
        robot = robot_session(rig.port)
        try:
            for t in tabs:
                t.start()
            runtime = StandInRuntime(robot, rig.key)
            runtime.sync()
            before = rig.peer.store.counts()["crops"]
            rng = np.random.default_rng(5)
            for i in range(30):  # a robot keeps sending uncertain crops over Zenoh meanwhile
                z = rng.normal(size=16)
                meta = uncertain_meta(1000 + i, z / np.linalg.norm(z), f"late{i}", list(rig.peer.current.names),
                                      [0.5] * len(rig.peer.current.names))
                robot.put(contract.uncertain_key("r1", "cam0"), crop_jpeg(1000 + i),
                          attachment=json.dumps(meta).encode())
            wait(lambda: rig.peer.store.counts()["crops"] == before + 30, 30, "every crop stored")
            # the peer's own push (not the console's); repeated only in case the runtime's
            # subscription had not reached the peer yet on this busy machine
            wait(lambda: runtime.received or rig.peer.push(rig.peer.current), 10, "the bundle at the runtime")
            runtime.close()
        finally:
            stop.set()
            for t in tabs:
                t.join(timeout=10)
            for s in slow:
                s.close()
            robot.close()
        assert not errors, errors[:5]
        assert ana.json("/api/metrics")[1]["latency"]["n"] > 0


# ---------------------------------------------------------------- config and the peer's hook

def test_console_config_has_no_default_secret_and_binds_loopback(tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="no default"):
        ConsoleCfg(bind="127.0.0.1:8080")
    with pytest.raises(ConfigError, match="not both"):
        ConsoleCfg(bind="127.0.0.1:8080", token=TOKEN, password_env="A4D_CONSOLE_SECRET")
    with pytest.raises(ConfigError, match="at least"):
        ConsoleCfg(bind="127.0.0.1:8080", token="short")
    for bad in ("127.0.0.1:notaport", "127.0.0.1:70000", "example.com:80"):
        with pytest.raises(ConfigError):
            ConsoleCfg(bind=bad, token=TOKEN)
    assert parse_bind("8080") == ("127.0.0.1", 8080) and parse_bind("[::1]:9") == ("::1", 9)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and not is_loopback("0.0.0.0")
    assert not ConsoleCfg().enabled  # off unless bound
    cfg = ConsoleCfg(bind="127.0.0.1:0", password_env="A4D_CONSOLE_TEST_SECRET")
    monkeypatch.delenv("A4D_CONSOLE_TEST_SECRET", raising=False)
    with pytest.raises(ConfigError, match="unset"):
        cfg.secret()
    monkeypatch.setenv("A4D_CONSOLE_TEST_SECRET", "an-env-secret-long-enough")
    assert cfg.secret() == "an-env-secret-long-enough"
    # the peer's TOML and --set reach it
    toml = tmp_path / "d.toml"
    toml.write_text('key = "k"\n[console]\nbind = "127.0.0.1:8099"\npassword_env = "A4D_CONSOLE_TEST_SECRET"\n')
    got = load_config(DiscoveryConfig, toml, ['console.live_idle_s=9.0'])
    assert got.console.bind == "127.0.0.1:8099" and got.console.live_idle_s == 9.0
    with pytest.raises(ConfigError):
        load_config(DiscoveryConfig, None, ['console.bind="127.0.0.1:8099"'])
    assert isinstance(DiscoveryConfig().console, ConsoleCfg)


def test_a_console_bound_beyond_loopback_warns_at_start(caplog):
    """What ``ConsoleServer.start`` logs for its bind (tests never bind a non-loopback address)."""
    caplog.set_level(logging.INFO, logger="a4d_edge.discovery.console")
    for bind, host in (("0.0.0.0:8080", "0.0.0.0"), ("[::]:8080", "::"), ("192.168.1.20:8080", "192.168.1.20")):
        assert parse_bind(bind)[0] == host
        caplog.clear()
        assert announce(f"http://{host}:8080", host) is False
        (rec,) = caplog.records
        assert rec.levelno == logging.WARNING, bind
        assert "NOT loopback" in rec.getMessage() and f"bound to {host}," in rec.getMessage()
    for bind in ("8080", "127.0.0.1:8080", "[::1]:8080", "localhost:8080"):
        host = parse_bind(bind)[0]
        caplog.clear()
        assert announce(f"http://{host}:8080", host) is True
        (rec,) = caplog.records
        assert rec.levelno == logging.INFO and "loopback only" in rec.getMessage(), bind


def test_run_peer_serves_the_console_and_stops_it(tmp_path, caplog):
    key = SigningKey.generate("t")
    key.save(tmp_path / "peer")
    make_base_bundle(key, tmp_path / "base.a4db")
    port = free_loopback_port()
    cfg = DiscoveryConfig(peer="lab", store=str(tmp_path / "s.sqlite"), key=str(tmp_path / "peer"),
                          base_bundle=str(tmp_path / "base.a4db"), trusted_keys=[str(tmp_path / "peer.pub")],
                          zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{free_loopback_port()}"],
                                              multicast_scouting=False))
    # a port already taken: the peer refuses to start, with the reason, before opening Zenoh
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        cfg.console = ConsoleCfg(bind=f"127.0.0.1:{taken.getsockname()[1]}", token=TOKEN)
        with pytest.raises(UserInputError, match="cannot listen"):
            run_peer(cfg, threading.Event())
    cfg.console = dataclasses.replace(cfg.console, bind=f"127.0.0.1:{port}")
    stop = threading.Event()
    caplog.set_level(logging.INFO, logger="a4d_edge.discovery.console")
    t = threading.Thread(target=run_peer, args=(cfg, stop), daemon=True)
    try:
        t.start()
        c = Client(f"http://127.0.0.1:{port}")
        wait(lambda: _up(c), 20, "the console")
        assert c.login("ana", TOKEN) == 303
        assert c.json("/api/fleet")[0] == 200
        wait(lambda: any("loopback only" in r.getMessage() for r in caplog.records), 5, "the start-up message")
    finally:
        stop.set()
        t.join(timeout=20)
    assert not t.is_alive()
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", port), timeout=1).close()


def test_discover_console_flag(tmp_path):
    """``a4d-edge discover --console HOST:PORT``: refused without a secret; served, then stopped by SIGTERM."""
    import signal
    import subprocess
    import sys

    cli = [sys.executable, "-m", "a4d_edge.cli", "discover"]
    env = {k: v for k, v in os.environ.items() if k != "A4D_CONSOLE_TEST_SECRET"}
    r = subprocess.run([*cli, "--console", "127.0.0.1:0"], capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 2 and "no default" in r.stderr, r.stderr
    key = SigningKey.generate("t")
    key.save(tmp_path / "peer")
    make_base_bundle(key, tmp_path / "base.a4db")
    zport, port = free_loopback_port(), free_loopback_port()
    (tmp_path / "d.toml").write_text(
        'peer = "lab"\nstore = "s.sqlite"\nkey = "peer"\nbase_bundle = "base.a4db"\ntrusted_keys = ["peer.pub"]\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\nmulticast_scouting = false\n'
        '[console]\npassword_env = "A4D_CONSOLE_TEST_SECRET"\n')
    r = subprocess.run([*cli, "-c", str(tmp_path / "d.toml"), "--console", f"127.0.0.1:{port}", "--print-config"],
                       capture_output=True, text=True, timeout=60, env=env)
    assert r.returncode == 0 and json.loads(r.stdout)["console"]["bind"] == f"127.0.0.1:{port}"
    proc = subprocess.Popen([*cli, "-c", str(tmp_path / "d.toml"), "--console", f"127.0.0.1:{port}"],
                            env={**env, "A4D_CONSOLE_TEST_SECRET": TOKEN}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        c = Client(f"http://127.0.0.1:{port}")
        wait(lambda: proc.poll() is not None or _up(c), 30, "the console of a4d-edge discover")
        assert proc.poll() is None
        assert c.login("ana", TOKEN) == 303 and c.json("/api/fleet")[0] == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert f"console on http://127.0.0.1:{port} (loopback only" in err


def _up(c: Client) -> bool:
    try:
        return c.get("/login")[0] == 200
    except OSError:
        return False


def test_console_server_refuses_a_missing_secret_before_binding(tmp_path, monkeypatch):
    monkeypatch.delenv("A4D_CONSOLE_TEST_SECRET", raising=False)

    with pytest.raises(ConfigError, match="unset"):  # before it looks at the peer or binds
        ConsoleServer(None, ConsoleCfg(bind="127.0.0.1:0", password_env="A4D_CONSOLE_TEST_SECRET"))


@pytest.mark.postgres
def test_on_a_shared_store_only_the_lock_holder_pushes_or_rolls_back(tmp_path, postgres_url):
    with running_rig(tmp_path, store=postgres_url) as rig:
        ana = rig.client("ana")
        v2 = rig.peer.current
        v1_id = json.loads(B.read(tmp_path / "base.a4db")[B.MANIFEST])["bundle_id"]
        # another peer on the same database takes the lineage's lock (a real advisory lock, its own session)
        other = rig.peer.store.leader_lock(rig.peer.lineage, owner="other peer")

        def other_holds():
            rig.peer._leader.release()  # the peer's learner retries every 0.2 s: race it for the lock
            return other.try_acquire()

        wait(other_holds, 10, "the other peer holding the lock")
        try:
            pushed = rig.peer.counters["bundles_pushed"]
            for path, bid in (("/bundles/push", v2.bundle_id), ("/bundles/rollback", v1_id)):
                status, _, body = ana.post_form(path, {"bundle_id": bid}, accept_json=True)
                assert status == 409 and b"holds the signing lock" in body, (path, body)
            assert rig.peer.counters["bundles_pushed"] == pushed and rig.peer.current.bundle_id == v2.bundle_id
        finally:
            other.release()
        assert ana.post_form("/bundles/push", {"bundle_id": v2.bundle_id})[0] == 303  # the lock is free again
