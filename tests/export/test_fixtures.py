from pathlib import Path
import importlib.util

import pytest

pytest.importorskip("onnx")


def test_committed_toy_graph_equals_a_fresh_build():
    path = Path(__file__).resolve().parents[1] / "fixtures" / "make_fixtures.py"
    spec = importlib.util.spec_from_file_location("make_fixtures", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.TOY_GRAPH.read_bytes() == mod.build_toy_graph(), "run tests/fixtures/make_fixtures.py"
