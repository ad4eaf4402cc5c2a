"""The whole A4D loop, end to end: `a4d-edge demo`'s processes on real Zenoh with the real runtime.

World camera → lean runtime (shipped default model, base bundle without the task's
affordance) → discovery peer (simulator oracle) → signed bundle → runtime swap → planner.
"""

import json
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"


@pytest.mark.slow
def test_a_new_affordance_goes_from_unknown_to_published_by_the_runtime(tmp_path):
    from a4d_edge.demo import DemoOptions, run_demo

    res = run_demo(DemoOptions(model_dir=DEFAULT, out=tmp_path / "frames", work=tmp_path / "work", duration=140.0,
                               frames_to_save=3, quiet=True))
    a = res["affordance"]
    assert a not in res["base_bundle"]["names"], "the story starts without the affordance"
    # the planner asked, the runtime forwarded whole frames, the peer answered at once
    assert res["planner"]["requests"] >= 1 and res["requests"]["served_frames"] >= 1
    assert res["resolutions"] >= 1 and res["planner"]["fallbacks"]
    assert res["labels_by_oracle"]["simulator"][a] >= 16
    # learned, gated and accepted, then acked and published by the runtime
    cand = res["candidate"]
    assert cand is not None, json.dumps(res["candidates"], indent=1)[:4000]
    accepted = [x["version"] for x in res["acks"] if x["accepted"]]
    assert cand["version"] in accepted and cand["version"] in res["versions_published"]
    gate = res["gate"]["per_affordance"]
    new = gate[a]
    assert new["after"]["balanced_accuracy"] > new["before"]["balanced_accuracy"]
    assert new["after"]["balanced_accuracy"] >= new["zero_shot"]["balanced_accuracy"] + 0.1, new
    limit = res["gate"]["config"]["max_drop_points"] / 100
    for name, f in gate.items():
        if name != a:
            assert f["after"]["balanced_accuracy"] >= f["before"]["balanced_accuracy"] - limit, (name, f)
    # the planner picked on the new bundle — from the robot's own confident prediction, or, where the
    # robot stayed unsure, from an oracle's answer for an object in view — and physics agrees
    pick = res["planner"]["pick"]
    assert pick is not None and pick["bundle_version"] >= cand["version"], res["planner"]
    assert pick["source"] in ("model", "fallback")
    assert res["pick_is_physically_right"] is True, pick
    frames = [Path(f) for f in res["frames"]]
    assert frames and all(f.read_bytes()[:4] == b"\x89PNG" for f in frames)
