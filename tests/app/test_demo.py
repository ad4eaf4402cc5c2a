"""The whole A4D loop, end to end: `a4d-edge demo`'s processes on real Zenoh with the real runtime.

World camera → lean runtime (shipped default model, base bundle without the task's
affordance) → discovery peer (simulator oracle) → gate → signed bundle (only on an
accepted verdict) → runtime swap → planner. What the gate decides on the shipped model
is a measurement, not an invariant: the test checks the story, whatever the verdict.
"""

import json
from pathlib import Path

import pytest

pytest.importorskip("pybullet")

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"


@pytest.mark.slow
def test_the_loop_tells_the_truth_about_a_new_affordance(tmp_path):
    from a4d_edge.apps.demo import DemoOptions, run_demo
    from a4d_edge.discovery.gate import ACCEPTED, VERDICTS

    res = run_demo(DemoOptions(model_dir=DEFAULT, out=tmp_path / "frames", work=tmp_path / "work", duration=140.0,
                               frames_to_save=3, quiet=True))
    a = res["affordance"]
    assert a not in res["base_bundle"]["names"], "the story starts without the affordance"
    # the planner asked, the runtime forwarded whole frames, the peer stored crops and answered at once
    assert res["planner"]["requests"] >= 1 and res["requests"]["served_frames"] >= 1
    assert res["crops_stored"] >= 1 and res["resolutions"] >= 1 and res["planner"]["fallbacks"]
    assert res["labels_by_oracle"]["simulator"][a] >= 16
    # the gate gave a verdict with its evidence: counts of objects and, when it measured, a bound
    assert res["verdicts"], json.dumps(res["candidates"], indent=1)[:4000]
    for v in res["verdicts"]:
        assert v["verdict"] in VERDICTS and "objects" in v["evidence"], v
    # the base axes are what the robot started with, in every bundle the peer accepted
    assert res["base_unchanged"] is True
    # a bundle with the affordance went out only on an accepted verdict, and the runtime runs what went out
    accepted_versions = {v["version"] for v in res["verdicts"] if v["verdict"] == ACCEPTED}
    pushed = {x["version"] for x in res["acks"] if x["accepted"]} - {res["base_bundle"]["version"]}
    assert pushed <= accepted_versions, (pushed, res["verdicts"])
    cand = res["candidate"]
    if cand is None:  # nothing accepted: the fallback answers did the work
        assert not pushed and set(res["versions_published"]) == {res["base_bundle"]["version"]}
        pick = res["planner"]["pick"]
        assert pick is None or pick["source"] == "fallback", pick
    else:
        assert cand["version"] in pushed and cand["version"] in res["versions_published"]
        act = res["gate"]["per_affordance"][a]["acting"]
        assert act["lower"] >= res["gate"]["config"]["margin"] + 0.5
    frames = [Path(f) for f in res["frames"]]
    assert frames and all(f.read_bytes()[:4] == b"\x89PNG" for f in frames)
