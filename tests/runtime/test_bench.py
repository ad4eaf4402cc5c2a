"""A smoke run of the runtime benchmark with tiny counts (figures are not asserted)."""

import pytest

from a4d_edge.bench.runtime_latency import format_table, run_bench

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
