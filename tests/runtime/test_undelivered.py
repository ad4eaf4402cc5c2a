"""Crops with nowhere to go are counted and the newest few per camera held, then sent once a subscriber matches.

A runtime process on the toy graph, real Zenoh on loopback: uncertain crops are forwarded while
nothing subscribes to the uncertain key, then a subscriber appears.
"""

import json
import threading

import numpy as np
import pytest
import zenoh

from a4d_edge import contract, schema
from a4d_edge.contract import affordance_key, uncertain_key
from a4d_edge.runtime.forward import UncertainForwarder
from a4d_edge.runtime.status import Stats
from helpers.runtime import BLOCK, boxes_for, encode, free_port, meta, scene, status
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
AFF, UNC = affordance_key("r1", "cam0"), uncertain_key("r1", "cam0")
KEEP = 3


class Inbox:
    """Every sample on one key: (payload, attachment) in arrival order."""

    def __init__(self, session: zenoh.Session, key: str):
        self.items: list[tuple[bytes, bytes | None]] = []
        self._lock = threading.Lock()
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.items.append((sample.payload.to_bytes(), att))

    def all(self) -> list[tuple[bytes, bytes | None]]:
        with self._lock:
            return list(self.items)


def put(s: zenoh.Session, served: Inbox, seq: int) -> dict:
    """One frame with its ROIs (unique object ids); returns its affordance message once served."""
    boxes = boxes_for(seq)
    s.put(contract.rois_key("r1", "cam0"), json.dumps({"seq": seq, "boxes": boxes,
                                                       "object_ids": [f"o{seq}-{j}" for j in range(len(boxes))]}
                                                      ).encode(), congestion_control=BLOCK)
    img = scene(seq)
    s.put(contract.image_key("r1", "cam0"), encode(img, "png"), encoding=zenoh.Encoding.IMAGE_PNG,
          attachment=meta(seq, "png", img), congestion_control=BLOCK)

    def answer():
        return next((m for m in (json.loads(p) for p, _ in served.all()) if m["seq"] == seq), None)
    return wait_until(answer, 30, f"frame {seq} served")


def uncertain_crops(msg: dict) -> list[tuple[int, str]]:
    return [(msg["seq"], c["object_id"]) for c in msg["crops"] if any(c["uncertain"])]


def test_undelivered_crops_are_counted_held_newest_per_camera_and_sent_when_a_subscriber_appears(start_runtime):
    settings = {"tau": 0.01,  # nearly every crop uncertain
                "limits": {"uncertain_rate": 0.0, "uncertain_burst": 1000, "uncertain_queue": 256,
                           "dedup_window_s": 60.0, "audit_fraction": 0.0, "keep_undelivered": KEEP}}
    with start_runtime(free_port(), settings=settings) as (_, s):
        served = Inbox(s, AFF)  # the affordance key only: nothing subscribes to the uncertain key yet
        offered: list[tuple[int, str]] = []
        for seq in range(6):
            offered += uncertain_crops(put(s, served, seq))
        assert len(offered) > KEEP + 1, offered

        def all_undelivered():
            u = status(s, "r1")["uncertain"]
            return u if u["undelivered"]["crops"] == len(offered) else None
        u = wait_until(all_undelivered, 15, "every crop counted undelivered")
        und = u["undelivered"]
        assert und["by_cause"] == {"no_route": len(offered)}, und
        assert und["held"] == KEEP and und["held_by_camera"] == {"cam0": KEEP}, und
        assert und["evicted"] == len(offered) - KEEP and und["resent"] == 0 and und["keep_per_camera"] == KEEP
        assert u["sent"] == 0 and u["dropped_by_cause"] == {"undelivered": len(offered) - KEEP}, u

        forwarded = Inbox(s, UNC)  # the discovery peer comes back
        wait_until(lambda: len(forwarded.all()) >= KEEP, 15, "the held crops delivered")

        def resent():
            u = status(s, "r1")["uncertain"]
            return u if u["undelivered"]["resent"] == KEEP else None
        u = wait_until(resent, 15, "the held crops counted as resent")
        und = u["undelivered"]
        assert und["held"] == 0 and und["held_by_camera"] == {} and und["crops"] == len(offered), und
        assert u["sent"] == KEEP and u["sent"] + u["dropped"] + und["held"] == len(offered), u
        got = [schema.validate(schema.UNCERTAIN, json.loads(att)) for _, att in forwarded.all()]
        assert [(m["seq"], m["object_id"]) for m in got] == offered[-KEEP:]  # the newest, oldest first

        # with the route back, the next crops go out directly
        more = uncertain_crops(put(s, served, 6))
        assert more
        wait_until(lambda: len(forwarded.all()) == KEEP + len(more), 15, "the next frame's crops delivered")
        u = status(s, "r1")["uncertain"]
        assert u["sent"] == KEEP + len(more) and u["undelivered"]["crops"] == len(offered), u
        assert [(m["seq"], m["object_id"]) for m in (json.loads(a) for _, a in forwarded.all()[KEEP:])] == more


def crop_meta(i: int, camera: str, reason: str = "uncertain") -> dict:
    return schema.validate(schema.UNCERTAIN, {
        "schema": schema.UNCERTAIN, "reason": reason, "robot": "r1", "camera": camera, "seq": i, "stamp_ns": 1,
        "object_id": f"o{i}", "detector_label": None, "box": [0, 0, 8, 8], "task": None, "names": ["a"],
        "probs": [0.5], "uncertain": [reason == "uncertain"], "embedding": [1.0, 0.0],
        "bundle": {"id": "b", "version": 1, "kind": "builtin"}, "encoder": "enc", "encoding": "jpeg"})


def test_failed_puts_are_held_per_camera_within_the_bound_and_sent_when_the_route_is_back():
    published: list[tuple[str, int]] = []
    failing = threading.Event()
    failing.set()

    def publish(cam: str, jpeg: bytes, att: bytes) -> None:
        if failing.is_set():
            raise RuntimeError("session closing")
        published.append((cam, json.loads(att)["seq"]))

    routes = {"a": True, "b": False}
    stats = Stats()
    fw = UncertainForwarder(publish, stats, rate=0.0, burst=1000, dedup_window_s=10.0, dedup_threshold=None,
                            queue_size=64, route=lambda cam: routes[cam], keep_undelivered=2)
    emb = np.array([1.0, 0.0], np.float32)
    for i in range(5):  # camera a: a route, but every put raises; camera b: no route
        assert fw.offer(np.full((8, 8, 3), i, np.uint8), emb, crop_meta(i, "a"))
        assert fw.offer(np.full((8, 8, 3), 50 + i, np.uint8), emb, crop_meta(50 + i, "b"))
    fw.start()
    try:
        und = wait_until(lambda: (u := stats.snapshot()["uncertain"]["undelivered"])["crops"] == 10 and u, 10,
                         "ten crops undelivered")
        assert und["by_cause"] == {"put_failed": 5, "no_route": 5}, und
        assert und["held_by_camera"] == {"a": 2, "b": 2} and und["evicted"] == 6 and published == []
        failing.clear()
        fw.route_back("a")  # a's route works again; b still has none
        wait_until(lambda: published == [("a", 3), ("a", 4)], 10, "camera a's newest two delivered")
        routes["b"] = True
        fw.route_back("b")
        wait_until(lambda: published[2:] == [("b", 53), ("b", 54)], 10, "camera b's newest two delivered")
        u = wait_until(lambda: (x := stats.snapshot()["uncertain"])["undelivered"]["resent"] == 4 and x, 10,
                       "four resent")
    finally:
        fw.stop()
    assert u["sent"] == 4 and u["dropped_by_cause"] == {"undelivered": 6} and u["undelivered"]["held"] == 0, u
