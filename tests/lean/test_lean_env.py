"""Runs in the robot's lean environment: the base install can serve a fused graph."""

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest

from a4d_edge.runtime.engine import InferenceEngine

pytestmark = pytest.mark.lean

ROOT = Path(__file__).resolve().parents[2]
HEAVY = ("torch", "open_clip", "sklearn", "pybullet", "onnx")


@pytest.mark.skipif(not os.environ.get("A4D_LEAN"), reason="only meaningful in the lean environment")
def test_lean_environment_has_no_heavy_packages():
    present = [m for m in HEAVY if importlib.util.find_spec(m) is not None]
    assert present == [], f"the robot install pulled in {present}"


def test_base_install_runs_the_fused_graph():
    graphs = [ROOT / "tests" / "fixtures" / "toy_fused.onnx"]
    default = ROOT / "models" / "default" / "model.onnx"
    if default.exists():
        graphs.append(default)
    for g in graphs:
        eng = InferenceEngine(g, threads=1)
        s = eng.size
        out = eng.run(np.random.default_rng(0).integers(0, 256, (2, s, s, 3), dtype=np.uint8))
        k = len(eng.info.affordances)
        assert out["prob"].shape == (2, k) and np.isfinite(out["prob"]).all()
        assert out["label"].dtype == bool
