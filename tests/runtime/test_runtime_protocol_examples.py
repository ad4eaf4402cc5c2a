"""Each runtime input, built from its generated example alone, is accepted by a real runtime process.

The messages are read from the committed reference (docs/schemas/*.schema.json, generated
from a4d_edge/schema.py) and sent unchanged: a frame whose attachment is the
``a4d.image_meta/v1`` example, the ``a4d.rois/v1`` example for it, then the
``a4d.discovery_request/v1`` example.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from a4d_edge import contract, schema
from a4d_edge.protocol import schema_file_name
from helpers.runtime import BLOCK, Collector, free_port, put_frame, status
from helpers.wait import wait_until

pytestmark = pytest.mark.lean

SCHEMAS = Path(__file__).resolve().parents[2] / "docs" / "schemas"


def committed_example(kind: str) -> dict:
    (ex,) = json.loads((SCHEMAS / schema_file_name(kind)).read_text())["examples"]
    return ex


def test_generated_examples_of_the_runtime_inputs_are_accepted(tmp_path, start_runtime):
    meta, rois, request = (committed_example(k) for k in (schema.IMAGE_META, schema.ROIS, schema.DISCOVERY_REQUEST))
    port = free_port()
    with start_runtime(port) as (_rt, session):
        col = Collector(session, "r1")
        aff = contract.affordance_key("r1", "cam0")
        session.put(contract.rois_key("r1", "cam0"), json.dumps(rois).encode(), congestion_control=BLOCK)
        img = np.random.default_rng(0).integers(0, 256, (meta["height"], meta["width"], 3), dtype=np.uint8)
        jpeg = cv2.imencode(".jpg", img)[1].tobytes()
        session.put(contract.image_key("r1", "cam0"), jpeg, attachment=json.dumps(meta).encode(),
                    congestion_control=BLOCK)
        assert col.wait(lambda: len(col.of(aff)) >= 1, 30), status(session, "r1")
        (msg,) = col.json_of(aff)
        schema.validate(schema.AFFORDANCE, msg)
        assert msg["seq"] == meta["seq"] == rois["seq"] and msg["stamp_ns"] == meta["stamp_ns"]
        assert msg["image_size"] == [meta["width"], meta["height"]] and msg["rois"] == "detector"
        assert [c["box"] for c in msg["crops"]] == rois["boxes"], msg["crops"]
        assert [c["object_id"] for c in msg["crops"]] == rois["object_ids"] and msg["task"] == rois["task"]
        assert not status(session, "r1")["errors"]

        session.put(contract.discovery_request_key("r1", "cam0"), json.dumps(request).encode(),
                    congestion_control=BLOCK)
        wait_until(lambda: status(session, "r1")["requests"]["received"] >= 1, 30, "the request to be counted")
        st = status(session, "r1")
        assert st["requests"]["received"] == 1 and not st["requests"]["refused"], st["requests"]
        put_frame(session, "r1", "cam0", meta["seq"] + 1)
        unc = contract.uncertain_key("r1", "cam0")
        assert col.wait(lambda: any(json.loads(a)["reason"] == "requested" for _, _, a in col.of(unc) if a), 30), \
            status(session, "r1")
        forwarded = [json.loads(a) for _, _, a in col.of(unc) if a]
        assert all(f["task"] == request["task"] for f in forwarded if f["reason"] == "requested"), forwarded
        assert status(session, "r1")["requests"]["served_frames"] == 1
