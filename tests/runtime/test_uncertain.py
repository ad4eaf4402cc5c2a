"""Uncertain crops leave rate-limited and deduplicated, as JPEG + a schema-checked attachment."""

import json
import time

import cv2
import numpy as np
import pytest

from a4d_edge import schema
from a4d_edge.contract import affordance_key, alive_key, uncertain_key
from helpers.runtime import Collector, free_port, put_frame, scene, status
from helpers.wait import wait_until

pytestmark = pytest.mark.lean
AFFORDANCES = affordance_key("r1", "cam0")


def test_uncertain_forwarding_rate_dedup_and_liveliness(start_runtime):
    port = free_port()
    # τ = 0.01: nearly every crop is uncertain; 1 token/s with a burst of 3
    settings = {"tau": 0.01, "limits": {"uncertain_rate": 1.0, "uncertain_burst": 3, "dedup_threshold": 0.9999,
                                        "dedup_window_s": 30.0, "audit_fraction": 0.0}}
    with start_runtime(port, settings=settings) as (rt, s):
        col = Collector(s, "r1")
        same = scene(0)
        t0 = time.monotonic()
        for seq in range(8):  # the same image again and again: duplicates
            put_frame(s, "r1", "cam0", seq, fmt="png", rois=False, img=same)
            time.sleep(0.03)
        for seq in range(8, 30):  # different images, faster than the rate: rate-limited
            put_frame(s, "r1", "cam0", seq, fmt="png", rois=False)
            time.sleep(0.03)
        assert col.wait(lambda: len(col.of(AFFORDANCES)) >= 28, 30)
        elapsed = time.monotonic() - t0

        def settled() -> dict | None:
            """The status once every uncertain crop of the messages seen is accounted for and received."""
            st = status(s, "r1")
            crops = sum(any(c["uncertain"]) for m in col.json_of(AFFORDANCES) for c in m["crops"])
            u = st["uncertain"]
            return st if u["sent"] + u["dropped"] == crops and len(col.of(uncertain_key("r1", "cam0"))) == u["sent"] \
                else None

        st = wait_until(settled, 20, "every uncertain crop sent or dropped, and each sent one received")
        unc = col.of(uncertain_key("r1", "cam0"))
        alive = list(s.liveliness().get(alive_key("r1"), timeout=1.0))
        msgs = col.json_of(AFFORDANCES)
    assert alive and str(alive[0].ok.key_expr) == alive_key("r1")
    n_unc_crops = sum(any(c["uncertain"]) for m in msgs for c in m["crops"])
    assert n_unc_crops >= 20
    u = st["uncertain"]
    assert u["sent"] == len(unc) and 2 <= u["sent"] <= 3 + elapsed + 1, u
    assert u["dropped_by_cause"].get("duplicate", 0) >= 6 and u["dropped_by_cause"].get("rate_limited", 0) >= 5, u
    assert u["sent"] + u["dropped"] == n_unc_crops
    for _key, jpeg, att in unc:
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[:2] == (120, 160)
        meta = schema.validate(schema.UNCERTAIN, json.loads(att))
        assert meta["robot"] == "r1" and len(meta["embedding"]) == 16 and len(meta["probs"]) == 8
        assert any(meta["uncertain"]) and meta["bundle"]["kind"] == "builtin"
