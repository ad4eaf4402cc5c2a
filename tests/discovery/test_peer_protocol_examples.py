"""The discovery peer's inputs, built from their generated examples alone, are accepted.

The ``a4d.uncertain/v1`` and ``a4d.ack/v1`` examples are read from the committed reference
(docs/schemas/*.schema.json) and sent unchanged to a real peer over Zenoh on loopback. The
peer is set up to match what the examples refer to — its base bundle has the examples'
encoder, embedding dimension, names, bundle id and version — so the examples are what a
runtime of that fleet sends.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import zenoh

from a4d_edge import bundle as B
from a4d_edge import contract, schema
from a4d_edge.commands.monitor import format_top, snapshot
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.discovery.oracles import OracleCannotAnswer
from a4d_edge.discovery.peer import DiscoveryPeer
from a4d_edge.discovery.store import DiscoveryStore
from a4d_edge.keys import SigningKey
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.procs import query_status
from a4d_edge.protocol import schema_file_name
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port
from helpers.wait import wait_until

SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def committed_example(kind: str) -> dict:
    (ex,) = json.loads((SCHEMAS / schema_file_name(kind)).read_text())["examples"]
    return ex


class NoOracle:
    name = "none"

    def propose(self, crop, task, known):
        raise OracleCannotAnswer("no oracle in this test")

    def label(self, crop, affordance):
        raise OracleCannotAnswer("no oracle in this test")


def peer_status(session) -> dict | None:
    return query_status(session, contract.peer_status_key("lab"), 1.0, required=False)


def test_generated_uncertain_and_ack_examples_are_accepted_by_a_real_peer(tmp_path):
    unc, ack = committed_example(schema.UNCERTAIN), committed_example(schema.ACK)
    key = SigningKey.generate("protocol test peer")
    key.save(tmp_path / "peer")
    dim, names = len(unc["embedding"]), unc["names"]
    rng = np.random.default_rng(0)
    axes = AxisSet.from_text_embeddings(names, rng.normal(size=(len(names), dim)), rng.normal(size=(len(names), dim)))
    assert ack["bundle_id"] == ack["active"]["id"] == unc["bundle"]["id"]
    base = B.build(axes, CalibrationTables.identity(len(names)), prompts=None, encoder_fingerprint=unc["encoder"],
                   version=ack["version"], key=key, lineage="base", extra={"bundle_id": ack["bundle_id"]})
    B.write(base, tmp_path / "base.a4db")
    port = free_loopback_port()
    cfg = DiscoveryConfig(peer="lab", store=str(tmp_path / "store.sqlite"), key=str(tmp_path / "peer"),
                          base_bundle=str(tmp_path / "base.a4db"), trusted_keys=[str(tmp_path / "peer.pub")],
                          status_interval_s=0.2,
                          zenoh=ZenohSettings(listen=[f"tcp/127.0.0.1:{port}"], multicast_scouting=False))
    cfg.labeling.propose = False
    cfg.labeling.label_uncertain = False
    peer = DiscoveryPeer(cfg, oracle=NoOracle())
    robot = None
    try:
        peer.start()  # listening once it returns; the robot is a client of it, as through a router
        robot = zenoh.open(build_config(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                                      multicast_scouting=False)))
        wait_until(lambda: peer_status(robot), 30, "the peer's status")
        x0, y0, x1, y1 = unc["box"]
        crop = cv2.imencode(".jpg", rng.integers(0, 256, (y1 - y0, x1 - x0, 3), dtype=np.uint8))[1].tobytes()
        pub = robot.declare_publisher(contract.uncertain_key(unc["robot"], unc["camera"]),
                                      congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: pub.matching_status.matching, 20, "the peer's uncertain subscription")
        pub.put(crop, attachment=json.dumps(unc).encode())
        st = wait_until(lambda: (s := peer_status(robot)) and s["store"]["crops"] >= 1 and s, 30, "the crop stored")
        assert not {k: v for k, v in st["intake"].items() if k.startswith("rejected")}, st["intake"]
        ack_pub = robot.declare_publisher(contract.ack_key(ack["robot"]),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
        wait_until(lambda: ack_pub.matching_status.matching, 20, "the peer's ack subscription")
        ack_pub.put(json.dumps(ack).encode())
        st = wait_until(lambda: (s := peer_status(robot)) and ack["robot"] in s["fleet"] and s, 30, "the ack stored")
        assert not {k: v for k, v in st["intake"].items() if k.startswith("rejected")}, st["intake"]
        # a4d-edge top's view of the fleet sees the peer (liveliness + its status queryable)
        snap = snapshot(robot, 5.0)
        assert [p["peer"] for p in snap["peers"]] == ["lab"] and snap["peers"][0]["alive"], snap["peers"]
        assert snap["peers"][0]["valid"] and "lab" in format_top(snap)
    finally:
        if robot is not None:
            robot.close()
        peer.close()
    with DiscoveryStore(cfg.store) as store:
        (cid,) = store.crop_ids()
        c = store.crop(cid)
        assert c.robot == unc["robot"] and c.camera == unc["camera"] and c.seq == unc["seq"]
