"""``a4d-edge bench console`` with tiny numbers: it runs, prints its one table, and every crop is stored.

Speed is the bench's to report, not this test's to assert: it checks the rows, that each
phase stored every crop and received every push, that the tabs were logged in and polled
without an error, and nothing about how fast.
"""

from __future__ import annotations

import json
import os

import pytest

if os.environ.get("A4D_LEAN"):
    pytest.skip("the lean robot environment has no console extra", allow_module_level=True)

from a4d_edge.cli import main

ROWS = ("crops stored", "crops stored / s", "store delay p50 (ms)", "store delay p99 (ms)",
        "peer push → robot p50 (ms)", "peer push → robot p99 (ms)", "console push → robot p50 (ms)",
        "console push → robot p99 (ms)", "pushes received", "HTTP requests served (tabs)", "HTTP requests / s",
        "HTTP p50 (ms)", "HTTP p99 (ms)", "HTTP errors (not 2xx/3xx)")


def test_bench_console_prints_the_table_and_stores_every_crop(capsys):
    rc = main(["bench", "console", "--tabs", "10", "--crops", "20", "--pushes", "2", "--warmup-s", "1.5",
               "--budget-s", "120", "--json"])
    out = capsys.readouterr().out
    assert rc == 0, out
    table, _, js = out.partition("\n{")
    res = json.loads("{" + js)
    lines = table.splitlines()
    assert "20 crops" in lines[0] and "10 tabs logged in" in lines[0]
    assert lines[1].split() == ["quiet", "10", "tabs", "loaded/quiet"]
    assert [line[:len(r)] for line, r in zip(lines[2:], ROWS, strict=True)] == list(ROWS)
    assert lines[2].split()[-2:] == ["20/20", "20/20"]  # every crop stored, in both phases
    assert lines[10].split()[-2:] == ["4/4", "4/4"]  # every push reached the robot
    for name in ("quiet", "loaded"):
        phase = res["phases"][name]
        assert phase["stored"] == 20 and phase["pushes_received"] == 4, (name, phase)
        assert phase["crops_per_s"] > 0 and phase["store_ms_p50"] <= phase["store_ms_p99"]
    loaded = res["phases"]["loaded"]
    assert loaded["tabs_ready"] == 10 and loaded["http_errors"] == 0
    assert loaded["http_requests"] > 0 and res["phases"]["quiet"]["http_requests"] == 0
    assert [(p, n) for p, _, n in res["tab_mix"]] == [("fleet", 4), ("live", 3), ("label", 3)]
    assert "loaded/quiet" in table and lines[3].split()[-1].replace(".", "").isdigit()  # a ratio is printed


def test_bench_console_refuses_unbounded_numbers(capsys):
    assert main(["bench", "console", "--tabs", "100000"]) == 2
    assert "--tabs must lie in 0..500" in capsys.readouterr().err
