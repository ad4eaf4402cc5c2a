"""One decision per affordance: ``state`` from η and τ, defined once (a4d_edge.method), sent in every crop."""

import copy

import numpy as np
import pytest

from a4d_edge import method, schema
from a4d_edge.runtime.active import builtin_active
from a4d_edge.runtime.engine import Head, InferenceEngine
from a4d_edge.runtime.messages import affordance_message
from helpers.runtime import scene
from helpers.toy import TOY_GRAPH, toy_head

pytestmark = pytest.mark.lean


def test_state_splits_eta_at_tau_and_agrees_with_uncertain():
    tau = 0.1
    prob = np.array([[0.0, 0.1, 0.1000001, 0.5, 0.857, 0.8999999, 0.9, 1.0]], np.float32)
    st = method.state(prob, tau)
    assert st.tolist() == [["absent", "absent", "uncertain", "uncertain", "uncertain", "uncertain", "present",
                            "present"]]
    rng = np.random.default_rng(0)
    for t in (0.05, 0.1, 0.25, 0.49):
        p = rng.random((64, 9)).astype(np.float32)
        s = method.state(p, t)
        np.testing.assert_array_equal(s == "uncertain", method.uncertain(p, t))
        np.testing.assert_array_equal(s == "present", p >= np.float32(1) - np.float32(t))
    with pytest.raises(ValueError):
        method.state(prob, 0.5)


def test_the_runtime_message_carries_the_reference_state_of_the_graph_outputs():
    """The builder computes state from the graph's η with the τ it ran with: equal to the reference."""
    eng = InferenceEngine(TOY_GRAPH)
    active = builtin_active(eng, 0.2)
    from a4d_edge.preprocess import prepare

    crops = np.stack([prepare(scene(i), eng.info.preprocess) for i in range(6)])
    out = eng.run(crops, None, active.tau)
    boxes = [([0, 0, 10 + i, 10 + i], i, None) for i in range(6)]
    msg = affordance_message(robot="r", camera="c", seq=1, stamp_ns=5, source="zenoh", active=active, task=None,
                             rois_mode="frame", image_size=(160, 120), crops=boxes, outputs=out,
                             timings={k: 0.0 for k in ("decode", "roi_wait", "preprocess", "inference", "total")},
                             include_embedding=False)
    ref = method.state(out["prob"], 0.2)
    assert [c["state"] for c in msg["crops"]] == ref.tolist()
    # and the reference head computed from the embedding agrees with what the graph said
    axes, tables = toy_head()
    pred = method.predict(out["embedding"], axes, tables, 0.2)
    np.testing.assert_array_equal(method.state(pred.prob, 0.2), ref)
    assert Head(axes, tables).names == active.names


def _msg():
    return {"schema": schema.AFFORDANCE, "robot": "r", "camera": "c", "seq": 0, "stamp_ns": 0, "source": "zenoh",
            "bundle": {"id": "x", "version": 1, "kind": "axis"}, "encoder": "e", "names": ["a", "b"], "tau": 0.1,
            "task": None, "rois": "frame", "image_size": [4, 4],
            "crops": [{"box": [0, 0, 2, 2], "object_id": None, "prob": [0.857, 0.05], "label": [False, False],
                       "uncertain": [True, False], "state": ["uncertain", "absent"]}],
            "timings_ms": {k: 0.0 for k in ("decode", "roi_wait", "preprocess", "inference", "total")}}


def test_schema_state_is_optional_checked_per_name_and_consistent():
    schema.validate(schema.AFFORDANCE, _msg())
    older = _msg()
    del older["crops"][0]["state"]
    schema.validate(schema.AFFORDANCE, older)  # older producers
    for bad, where in ((["uncertain"], "crops[0].state"), (["present", "absent"], "crops[0].state[0]"),
                       (["maybe", "absent"], "crops[0].state[0]")):
        m = copy.deepcopy(_msg())
        m["crops"][0]["state"] = bad
        with pytest.raises(schema.SchemaError) as e:
            schema.validate(schema.AFFORDANCE, m)
        assert e.value.path == where
