"""A smoke run of the runtime benchmark with tiny counts (figures are not asserted)."""

from a4d_edge.runtime.bench import format_table, run_bench
from rt_helpers import TOY_GRAPH


def test_bench_smoke():
    r = run_bench(TOY_GRAPH, frames=10, saturation_s=0.5, width=160, height=120, crops=2)
    assert r["lost"] == 0 and r["e2e_p50_ms"] > 0 and r["bare_inference_p50_ms"] > 0
    assert r["saturation_fps"] > 0 and r["rss_mb"] > 0
    assert "saturation" in format_table(r)
