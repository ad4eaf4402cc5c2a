"""A smoke run of the runtime benchmark with tiny counts (figures are not asserted)."""

import pytest

from a4d_edge.bench.runtime_latency import format_table, overhead_split, run_bench

pytestmark = pytest.mark.lean


def test_bench_smoke(toy_graph):
    r = run_bench(toy_graph, frames=10, saturation_s=0.5, width=160, height=120, crops=2)
    assert r["lost"] == 0 and r["e2e_p50_ms"] > 0 and r["bare_inference_p50_ms"] > 0
    assert r["saturation_fps"] > 0 and r["rss_mb"] > 0
    assert r["echo_lost"] == 0 and r["echo_p50_ms"] > 0 and r["echo_reply_bytes"] > 0
    assert r["echo_payload_bytes"] > 0 and isinstance(r["overhead_p50_ms"], float)
    table = format_table(r)
    assert "saturation" in table
    assert "zenoh echo round trip" in table and "runtime's own overhead (p50)" in table
    # the split comes from the runtime's own timings_ms of the same frames
    assert r["runtime_pipeline_p50_ms"] > 0 and r["outside_worker_p50_ms"] > 0
    assert "outside the worker's stages" in table


def test_overhead_split_is_computed_from_the_frames_own_timings():
    timings = [{"decode": 1.0, "preprocess": 0.5, "inference": 6.0, "roi_wait": 0.1, "total": 7.6}] * 3
    parts = overhead_split([8.4, 8.4, 8.4], timings, bare_pipeline_p50=7.2, echo_p50=0.25)
    assert parts["runtime_pipeline_p50_ms"] == 7.5
    assert abs(parts["overhead_pipeline_ms"] - 0.3) < 1e-9
    assert abs(parts["overhead_worker_rest_ms"] - 0.1) < 1e-9
    assert abs(parts["outside_worker_p50_ms"] - 0.8) < 1e-9 and abs(parts["overhead_outside_ms"] - 0.55) < 1e-9
    assert overhead_split([], [], 7.2, 0.25) == {}
