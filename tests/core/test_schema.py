"""Wire messages are checked by a4d_edge.schema, which names the path of the first problem."""

import pytest

from a4d_edge import schema

pytestmark = pytest.mark.lean


def _aff_msg(**over):
    msg = {"schema": schema.AFFORDANCE, "robot": "r", "camera": "c", "seq": 1, "stamp_ns": 5, "source": "zenoh",
           "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": "ab", "names": ["x", "y"], "tau": 0.1,
           "task": None, "rois": "frame", "image_size": [4, 4],
           "crops": [{"box": [0, 0, 4, 4], "object_id": None, "prob": [0.1, 0.9], "label": [False, True],
                      "uncertain": [False, False]}],
           "timings_ms": {k: 0.1 for k in ("decode", "roi_wait", "preprocess", "inference", "total")}}
    msg.update(over)
    return msg


def test_schema_accepts_and_names_the_problem():
    schema.validate(schema.AFFORDANCE, _aff_msg())
    bad = _aff_msg()
    bad["crops"][0]["prob"] = [0.1, 1.5]
    with pytest.raises(schema.SchemaError, match=r"crops\[0\]\.prob\[1\]"):
        schema.validate(schema.AFFORDANCE, bad)
    bad = _aff_msg()
    bad["crops"][0]["label"] = [True]
    with pytest.raises(schema.SchemaError, match="1 entries for 2"):
        schema.validate(schema.AFFORDANCE, bad)
    with pytest.raises(schema.SchemaError, match="unexpected keys"):
        schema.validate(schema.AFFORDANCE, _aff_msg(extra=1))
    with pytest.raises(schema.SchemaError, match="missing"):
        schema.validate(schema.AFFORDANCE, {k: v for k, v in _aff_msg().items() if k != "seq"})
    with pytest.raises(schema.SchemaError):
        schema.validate(schema.AFFORDANCE, _aff_msg(tau=float("nan")))
    assert not schema.is_valid(schema.ROIS, {"seq": 1, "boxes": [[0, 0, 1]]})
    assert schema.is_valid(schema.ROIS, {"seq": 1, "boxes": [[0, 0, 1, 1]], "extra": "ok"})
