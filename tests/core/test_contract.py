"""The wire and graph contract is defined once (a4d_edge/contract.py) and pinned here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from a4d_edge import contract as C
from a4d_edge import schema
from a4d_edge.errors import UserInputError

ROOT = Path(__file__).resolve().parents[2]
SOURCE_DIRS = ("a4d_edge", "runtime", "export")


def test_key_expressions_are_the_documented_ones():
    # Pinned literally: changing one breaks every deployed robot and peer.
    assert C.image_key("r1", "front") == "a4d/r1/camera/front/image"
    assert C.rois_key("r1", "front") == "a4d/r1/camera/front/rois"
    assert C.affordance_key("r1", "front") == "a4d/r1/affordance/front"
    assert C.uncertain_key("r1", "front") == "a4d/r1/uncertain/front"
    assert C.resolution_key("r1", "front") == "a4d/r1/resolution/front"
    assert C.discovery_request_key("r1", "front") == "a4d/r1/discovery/request/front"
    assert C.ack_key("r1") == "a4d/r1/runtime/ack"
    assert C.status_key("r1") == "a4d/r1/runtime/status"
    assert C.alive_key("r1") == "a4d/r1/runtime/alive"
    assert C.robot_keys("r1") == "a4d/r1/**"
    assert C.bundle_key("lab", "base") == "a4d/discovery/lab/bundle/base"
    assert C.peer_status_key("lab") == "a4d/discovery/lab/status"
    assert C.peer_alive_key("lab") == "a4d/discovery/lab/alive"
    assert C.BUNDLE_KEYS == "a4d/discovery/*/bundle/**"
    assert C.parse_robot_camera("a4d/r1/uncertain/front", "uncertain") == ("r1", "front")
    for bad in ("a4d/r1/uncertain", "x/r1/uncertain/front", "a4d/r1/affordance/front", "a4d//uncertain/c"):
        with pytest.raises(ValueError):
            C.parse_robot_camera(bad, "uncertain")


def test_graph_names_are_pinned():
    assert C.GRAPH_CONTRACT == "a4d.fused/v2"
    assert C.GRAPH_CONTRACTS == ("a4d.fused/v1", "a4d.fused/v2")
    assert (C.INPUT_IMAGE, C.INPUT_TAU, *C.HEAD_INPUTS) == ("image", "tau", "axis_pos", "axis_neg", "calib_x",
                                                           "calib_y")
    assert C.OUTPUTS == ("embedding", "sim_pos", "sim_neg", "lambda", "prob", "label", "uncertain")
    meta = [C.META_CONTRACT, C.META_FINGERPRINT, C.META_PREPROCESS, C.META_AFFORDANCES, C.META_BUNDLE_VERSION,
            C.META_BUNDLE_ID, C.META_EMBEDDING_DIM, C.META_TAU_DEFAULT, C.META_PRECISION]
    assert meta == ["a4d.contract", "a4d.encoder_fingerprint", "a4d.preprocess", "a4d.affordances",
                    "a4d.bundle_version", "a4d.bundle_id", "a4d.embedding_dim", "a4d.tau_default", "a4d.precision"]


@pytest.mark.parametrize("tau", [0.0, 0.5, -0.1, 0.7, float("nan"), float("inf"), "0.1", True, None])
def test_tau_range_is_open_everywhere(tau):
    with pytest.raises(UserInputError):
        C.check_tau(tau)
    # the wire schema uses the same check: the closed interval is refused there too
    with pytest.raises(schema.SchemaError):
        schema.Tau().check(tau, "tau")


@pytest.mark.parametrize("tau", [1e-6, 0.1, 0.499])
def test_tau_inside_is_accepted(tau):
    assert C.check_tau(tau) == pytest.approx(tau)
    schema.Tau().check(tau, "tau")


def _source_files():
    for d in SOURCE_DIRS:
        yield from sorted((ROOT / d).rglob("*.py"))


def test_each_key_prefix_and_metadata_key_is_spelled_once():
    """Grep the installed source: wire strings live in contract.py and nowhere else."""
    # a key expression has at least two segments after "a4d/"; "a4d/img_n" is a graph node name
    key_literal = re.compile(r"""["']a4d/[^"'/\s]+/""")
    meta_literal = re.compile(r"""["']a4d\.(contract|encoder_fingerprint|preprocess|affordances|bundle_version|"""
                              r"""bundle_id|embedding_dim|tau_default|precision)["']""")
    offenders = []
    for path in _source_files():
        if path.name == "contract.py":
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if line.lstrip().startswith("#"):
                continue
            if key_literal.search(line) or meta_literal.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not offenders, "wire strings spelled outside a4d_edge/contract.py:\n" + "\n".join(offenders)
