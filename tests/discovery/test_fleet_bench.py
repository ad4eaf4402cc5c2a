"""``a4d-edge bench fleet``, short: a real router process, a real ``a4d-edge discover`` process and three
simulated robots on loopback, through a router restart and a robot that leaves and comes back.

It asserts what the bench reports and that nothing sent outside the outage is lost; speed
figures belong to the bench's own runs (docs/discovery.md), not to this test.
"""

from __future__ import annotations

from a4d_edge.cli import build_parser
from a4d_edge.discovery.fleet_bench import BenchOptions, format_table, run_bench


def test_the_fleet_bench_loses_nothing_outside_the_router_outage_and_reports_every_figure(tmp_path):
    opts = BenchOptions(robots=3, rate=4.0, seconds=8.0, dim=16, crop_px=48, push_every=1.5,
                        router_restart_at=2.5, router_down_s=1.0, disconnect=1, disconnect_at=5.5,
                        disconnect_s=1.0, drain_s=20.0)
    res = run_bench(opts, tmp_path)
    print(format_table(res))
    assert res["offered"] > 0 and res["sent_in_outage"] > 0  # the robots kept sending while the router was down
    assert res["lost_outside_outage"] == 0, res
    assert res["stored"] >= res["offered"] - res["sent_in_outage"]
    assert res["store_ms_p50"] is not None and res["store_ms_p99"] >= res["store_ms_p50"]
    rr = res["router_restart"]
    assert rr["not_rerouted"] == 0 and rr["first_stored_after_s"] is not None
    assert res["reconnect"] == {"robots": 1, "got_newest": 1}  # the start-up query found the peer's bundle
    assert res["pushes"] >= 3 and res["receipts_max"] == 3 and res["push_ms_p99"] is not None
    assert res["acks_stored"] == res["acks_sent"] > 0  # every ack a robot sent was stored by the peer
    assert res["rss_peak_mb"] and res["rss_peak_mb"] >= res["rss_idle_mb"] > 0 and res["peer_cpu_cores"] is not None
    assert not {k for k in res["drops"] if k not in ("not_received_by_the_peer",)}, res["drops"]
    table = format_table(res)
    for line in ("crops stored", "send → store p50 / p99", "push → receipt p50 / p99", "acks stored per push",
                 "peer RSS idle / peak", "router restart", "robots that reconnected"):
        assert line in table


def test_bench_fleet_is_a_cli_subcommand():
    args = build_parser().parse_args(["bench", "fleet", "--robots", "5", "--rate", "2", "--seconds", "3"])
    assert (args.robots, args.rate, args.seconds) == (5, 2.0, 3.0) and callable(args.func)
