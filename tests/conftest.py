import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOY_GRAPH = ROOT / "tests" / "fixtures" / "toy_fused.onnx"

# Tests must never reach a hub.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="session")
def toy_graph() -> Path:
    return TOY_GRAPH


@pytest.fixture(scope="session")
def shapes_dataset(tmp_path_factory):
    from a4d_edge.synthetic import make_shapes_dataset

    return make_shapes_dataset(tmp_path_factory.mktemp("shapes"), n_per_class=16, seed=0)
