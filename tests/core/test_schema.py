"""Wire messages are checked by a4d_edge.schema, which names the path of the first problem."""

import copy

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


def _leaves(v, path=()):
    """Every (path, value) of a JSON message, containers included."""
    yield path, v
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _leaves(x, (*path, k))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _leaves(x, (*path, i))


def _replaced(msg, path, new):
    out = copy.deepcopy(msg)
    if not path:
        return new
    node = out
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = new
    return out


# What a mutated leaf becomes: wrong types, bounds, lengths, non-finite and huge numbers, extra keys.
MUTATIONS = (None, True, False, 0, -1, 1, 0.5, 1.5, -0.5, 2 ** 63, 10 ** 400, float("nan"), float("inf"), "", "x",
             "x" * 5000, "uncertain", [], [0], [0, 0, 4, 4], [True], {}, {"extra": 1})


def test_the_fast_path_accepts_exactly_what_check_accepts():
    """``Spec.ok`` (what validate runs first) and ``Spec.check`` agree on every message kind,
    with each leaf of its example replaced by values of every type, and with keys removed."""
    from a4d_edge import protocol

    accepted = refused = 0
    for kind, spec in schema.SPECS.items():
        if kind not in protocol.EXAMPLES:
            continue
        base = protocol.example(kind)
        variants = [base]
        for path, value in list(_leaves(base)):
            variants += [_replaced(base, path, m) for m in MUTATIONS]
            if path and isinstance(value, dict):
                variants.append(_replaced(base, path, {**value, "unexpected_key": 1}))
            if path:
                parent = copy.deepcopy(base)
                node = parent
                for k in path[:-1]:
                    node = node[k]
                if isinstance(node, dict):
                    del node[path[-1]]
                    variants.append(parent)
        for v in variants:
            try:
                spec.check(v, "")
                checked = True
            except schema.SchemaError:
                checked = False
            assert spec.ok(v) == checked, (kind, v)
            accepted += checked
            refused += not checked
    assert accepted > 100 and refused > 1000  # both verdicts compared, many times
