"""The committed toy graph the lean tests run on is exactly what helpers.toy builds."""

import pytest

pytest.importorskip("onnx")

from helpers.toy import TOY_GRAPH, build_toy_graph

pytestmark = pytest.mark.torch


def test_committed_toy_graph_equals_a_fresh_build():
    assert TOY_GRAPH.read_bytes() == build_toy_graph(), "regenerate it: cd tests && python -m helpers.toy"
