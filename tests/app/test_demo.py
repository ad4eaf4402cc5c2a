"""`a4d-edge demo` on the shipped default model: real processes, real Zenoh, real frames."""

from pathlib import Path

import pytest

pytest.importorskip("pybullet")

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"


@pytest.mark.slow
def test_demo_streams_infers_swaps_and_writes_frames(tmp_path):
    from a4d_edge.demo import DemoOptions, run_demo

    res = run_demo(DemoOptions(model_dir=DEFAULT, out=tmp_path / "demo", duration=8.0, rate=5.0, frames_to_save=3))
    assert res["messages"] >= 10
    v = res["status"]["active"]["version"] if res["status"] else None
    assert res["versions"][-1] == res["versions"][0] + 1, "the mid-run bundle swap must show in the messages"
    assert v == res["versions"][-1]
    pngs = list((tmp_path / "demo").glob("frame_*.png"))
    assert 1 <= len(pngs) <= 3 and all(p.read_bytes()[:4] == b"\x89PNG" for p in pngs)
