"""Audit crops and object-aware dedup end to end: a runtime process on the toy graph, real Zenoh on loopback."""

import json
import math
from pathlib import Path

import pytest
import zenoh

from a4d_edge import contract, schema
from a4d_edge.contract import META_DEDUP_COSINE, affordance_key, uncertain_key
from helpers.runtime import BLOCK, Collector, boxes_for, encode, free_port, meta, put_frame, scene, status
from helpers.toy import TOY_GRAPH
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
AFF, UNC = affordance_key("r1", "cam0"), uncertain_key("r1", "cam0")


def put(s, col: Collector, seq: int, img, boxes: list, ids: list | None) -> None:
    """One frame and, first, its ROI message (``ids`` None: none given); returns once it is served
    (the runtime keeps only the newest frame: one sent faster could be skipped)."""
    roi = {"seq": seq, "boxes": boxes}
    if ids is not None:
        roi["object_ids"] = ids
    s.put(contract.rois_key("r1", "cam0"), json.dumps(roi).encode(), congestion_control=BLOCK)
    s.put(contract.image_key("r1", "cam0"), encode(img, "png"), encoding=zenoh.Encoding.IMAGE_PNG,
          attachment=meta(seq, "png", img), congestion_control=BLOCK)
    assert col.wait(lambda: any(m["seq"] == seq for m in col.json_of(AFF)), 30), f"frame {seq} not served"


def settle(s, col: Collector, seq: int) -> dict:
    """A last frame with an empty ROI set (served without crops, so nothing is offered for it): once its
    message is out, every earlier frame's crops have been offered; then wait for the forwarder to drain."""
    put(s, col, seq, scene(seq), [], [])

    def drained():
        st = status(s, "r1")
        u = st["uncertain"]
        return st if len(col.of(UNC)) == u["sent"] + u["audit"]["sent"] else None
    return wait_until(drained, 15, "every queued crop published")


def crops_by_state(col: Collector) -> tuple[set, set]:
    unsure, sure = set(), set()
    for m in col.json_of(AFF):
        for c in m["crops"]:
            (unsure if any(c["uncertain"]) else sure).add(c["object_id"])
    return unsure, sure


def forwarded(col: Collector) -> list[dict]:
    return [schema.validate(schema.UNCERTAIN, json.loads(att)) for _, _, att in col.of(UNC)]


def unique_frames(s, col: Collector, n: int) -> None:
    for seq in range(n):
        boxes = boxes_for(seq)
        put(s, col, seq, scene(seq), boxes, [f"o{seq}-{j}" for j in range(len(boxes))])


BUDGET = {"uncertain_rate": 0.0, "uncertain_burst": 1000, "uncertain_queue": 256, "dedup_window_s": 60.0}


def test_audit_crops_arrive_at_their_share_and_uncertain_crops_keep_their_budget(start_runtime):
    fraction, n_frames = 0.3, 40
    settings = {"tau": 0.45,  # the toy graph then decides about two thirds of the crops
                "limits": {**BUDGET, "audit_fraction": fraction, "audit_seed": 7, "audit_rate": 0.0,
                           "audit_burst": 1000}}
    with start_runtime(free_port(), settings=settings) as (_, s):
        col = Collector(s, "r1")
        unique_frames(s, col, n_frames)
        st = settle(s, col, n_frames)
    unsure, sure = crops_by_state(col)
    assert len(unsure) >= 10 and len(sure) >= 30, (len(unsure), len(sure))
    out = forwarded(col)
    audits = [m for m in out if m["reason"] == "audit"]
    assert all(not any(m["uncertain"]) and m["object_id"] in sure for m in audits)
    assert len({m["object_id"] for m in audits}) == len(audits)
    a = st["uncertain"]["audit"]
    drawn = a["sent"] + a["dropped"]
    sd = math.sqrt(len(sure) * fraction * (1 - fraction))
    assert abs(drawn - fraction * len(sure)) <= 4 * sd + 1, (drawn, len(sure))
    assert a["sent"] == len(audits) == drawn  # the budget was large enough for every drawn crop
    # every uncertain crop went out as such, none taken by the audits
    rest = [m for m in out if m["reason"] == "uncertain"]
    assert {m["object_id"] for m in rest} == unsure and all(any(m["uncertain"]) for m in rest)
    assert st["uncertain"]["sent"] == len(unsure) and st["uncertain"]["dropped"] == 0


def test_audits_never_exceed_their_budget(start_runtime):
    settings = {"tau": 0.45, "limits": {**BUDGET, "audit_fraction": 1.0, "audit_rate": 0.0, "audit_burst": 3}}
    with start_runtime(free_port(), settings=settings) as (_, s):
        col = Collector(s, "r1")
        unique_frames(s, col, 20)
        st = settle(s, col, 20)
    unsure, sure = crops_by_state(col)
    assert len(sure) > 3
    a = st["uncertain"]["audit"]
    assert a["sent"] == 3 and a["dropped_by_cause"] == {"rate_limited": len(sure) - 3}
    assert sum(m["reason"] == "audit" for m in forwarded(col)) == 3
    assert st["uncertain"]["sent"] == len(unsure)  # audits out of budget still take nothing from these


def test_object_ids_merge_repeats_of_one_object_and_keep_others_with_identical_crops(start_runtime):
    # the embedding rule at 0.5 would merge nearly everything: with ids it is never consulted
    settings = {"tau": 0.01, "limits": {**BUDGET, "dedup_threshold": 0.5, "audit_fraction": 0.0}}
    n = 6
    with start_runtime(free_port(), settings=settings) as (_, s):
        col = Collector(s, "r1")
        for seq in range(n):  # "mug" in every frame (other pixels each time), two twins sharing one box
            put(s, col, seq, scene(seq), [[10, 10, 90, 90], [20, 20, 100, 100], [20, 20, 100, 100]],
                ["mug", f"twin{seq}a", f"twin{seq}b"])
        st = settle(s, col, n)
    ids = [m["object_id"] for m in forwarded(col)]
    assert sorted(ids) == sorted(["mug"] + [f"twin{i}{x}" for i in range(n) for x in "ab"])
    u = st["uncertain"]
    assert u["dropped_by_cause"] == {"duplicate": n - 1} and u["duplicate_by"] == {"object_id": n - 1}


def with_dedup_cosine(src: Path, dst: Path, value: float) -> Path:
    """``src`` with ``a4d.dedup_cosine`` added, without onnx (the lean env has none): one more
    ``metadata_props`` entry (ModelProto field 14) appended; protobuf merges repeated fields."""
    def varint(n: int) -> bytes:
        out = bytearray()
        while True:
            b, n = n & 0x7F, n >> 7
            out.append(b | (0x80 if n else 0))
            if not n:
                return bytes(out)

    def field(num: int, payload: bytes) -> bytes:
        return varint(num << 3 | 2) + varint(len(payload)) + payload

    entry = field(1, META_DEDUP_COSINE.encode()) + field(2, repr(value).encode())
    dst.write_bytes(src.read_bytes() + field(14, entry))
    return dst


@pytest.mark.parametrize("graph_cosine,threshold,sent,by", [
    (None, None, 2, {"image_hash": 1}),  # no metadata: no embedding rule
    (0.999, None, 1, {"embedding": 1, "image_hash": 1}),  # the graph's validated threshold applies
    (0.999, 0.0, 2, {"image_hash": 1}),  # limits.dedup_threshold = 0 overrides it
])
def test_embedding_dedup_only_with_the_graphs_threshold(start_runtime, tmp_path, graph_cosine, threshold, sent, by):
    model = TOY_GRAPH if graph_cosine is None else with_dedup_cosine(TOY_GRAPH, tmp_path / "m.onnx", graph_cosine)
    limits = {**BUDGET, "audit_fraction": 0.0, **({} if threshold is None else {"dedup_threshold": threshold})}
    img = scene(3)
    near = img.copy()
    near[60, 80] = 255 - near[60, 80]  # one pixel: another hash, the same embedding (nearly)
    with start_runtime(free_port(), settings={"tau": 0.01, "model": str(model), "limits": limits}) as (_, s):
        col = Collector(s, "r1")
        for seq, im in enumerate((img, near, img)):  # whole frames, no detector: no object ids
            put_frame(s, "r1", "cam0", seq, rois=False, img=im)
            assert col.wait(lambda seq=seq: len(col.of(AFF)) > seq, 30), f"frame {seq} not served"

        def decided():
            x = status(s, "r1")
            u = x["uncertain"]
            return x if u["sent"] + u["dropped"] >= 3 and len(col.of(UNC)) == u["sent"] else None
        st = wait_until(decided, 15, "three crops decided")
    u = st["uncertain"]
    assert u["sent"] == sent and u["duplicate_by"] == by, u
