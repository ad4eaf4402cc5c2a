"""``a4d-edge bench faults --quick`` as a test: the campaign's structural facts, never its timings."""

import shutil

import pytest

from a4d_edge.reliability.faults import VLM_CYCLE, format_table, run_campaign
from helpers.toy import TOY_GRAPH

pytestmark = pytest.mark.lean


def test_quick_fault_campaign(capsys):
    r = run_campaign(TOY_GRAPH, quick=True, seed=3, budget_s=240)
    table = format_table(r)
    with capsys.disabled():
        print("\n" + table)
    assert not r.get("failed") and not r.get("skipped"), table
    fr = r["frames"]
    assert fr["truncated_eoi"]["served"] == 0 and fr["foreign_declared"]["served"] == 0, table
    assert fr["trailing_bytes"]["served"] == fr["trailing_bytes"]["n"], table
    assert fr["good_frame_after_ms"] is not None
    assert all("expected" not in v for v in r["attachments"].values()), r["attachments"]
    assert r["rois"]["good_frames_answered"] == 2
    for name, row in r["amplification"]["inputs"].items():
        assert row["good_frame_answered"], (name, row)
    amp = r["amplification"]["inputs"]
    assert amp["jpeg_65500x2"]["refused_as"] == "bad_aspect_ratio"
    assert amp["png_16384x16384_zeros"]["refused_as"] == "too_many_pixels"
    assert amp["raw_65536x2"]["refused_as"] == "bad_aspect_ratio"
    assert amp["4096x2160_with_64_rois_2px"]["boxes_refused"] == {"roi_too_small": 64}
    assert r["bad_bundles"]["accepted"] == 0 and r["bad_bundles"]["acked"] == r["bad_bundles"]["sent"]
    assert r["bad_bundles"]["active_unchanged"]
    b = r["burst"]
    assert b["unacked"] == 0 and b["acked"] == b["sent"] == 40 and b["newest_active"], b
    f = r["flood"]
    assert f["identity"] and f["all_received"], f
    assert r["swaps"]["accepted"] == r["swaps"]["swaps"] and r["swaps"]["frames_lost"] == 0
    assert r["kill9"]["corrupt_state"] == 0 and r["kill9"]["acked_but_lost"] == 0
    assert all(x["reconnect_s"] is not None and x["liveliness_back"] for x in r["router"]["rounds"])
    assert r["stderr"]["log"]["raw_stderr_lines"] == 0 and r["stderr"]["inherit"]["raw_stderr_lines"] > 0
    assert r["main_stderr_raw_lines"] == 0 and r["main_tracebacks"] == 0 and r["main_exit"] == 0
    peer = r["peer"]
    if "skipped" not in peer:  # the discovery peer needs its package (absent from some installs)
        assert peer["malformed"]["rejected"] == peer["malformed"]["sent"]
        assert peer["malformed"]["stored"] == peer["malformed"]["good_sent"]
        assert all(x["lost"] == 0 and x["integrity"] == "ok" for x in peer["kill9"])
        att = peer["attacks"]  # bombs, forged acks, an ack flood, 10**30 numbers
        assert att["bombs"]["rejected_too_large"] == att["bombs"]["sent"] == 2
        assert att["forged_acks"]["refused"] == 2 and att["forged_acks"]["fleet_unchanged"]
        assert att["ack_flood"]["crops_stored"] == att["ack_flood"]["crops_sent"]
        assert att["ack_flood"]["intake_queue_full"] == 0
        assert att["huge_numbers"]["rejected_bad_attachment"] == 4 and att["huge_numbers"]["intake_failed"] == 0
        pc = r["peer_console"]  # the console under slowloris, guesses, a chunked body, huge ids
        if "skipped" not in pc:  # the console needs the web extra
            assert pc["slowloris"]["real_ok"] == pc["slowloris"]["real_requests"] == 20, pc
            assert pc["guesses"]["refused_429"] > 0 and pc["guesses"]["right_secret_elsewhere"] == 303, pc
            assert pc["chunked"]["status"] == 413, pc
            assert all(v in (400, 404) for v in pc["huge_ids"].values()), pc
            assert pc["peer_alive"] and pc["peer_tracebacks"] == 0, pc
    vlm = r["peer_vlm"]
    if "skipped" not in peer:  # a VLM server that flaps: the peer stays up, stores every crop, labels again
        assert "skipped" not in vlm, vlm
        assert [m["mode"] for m in vlm["modes"]] == list(VLM_CYCLE), vlm
        assert vlm["peer_alive"] and vlm["peer_exit"] == 0 and vlm["peer_tracebacks"] == 0, vlm
        assert vlm["stored"] == vlm["sent"] and vlm["stored_in_every_mode"], vlm
        assert vlm["modes"][0]["labels"] > 0 and vlm["recovered"] and vlm["back"]["labels"] > 0, vlm
        # every way of failing reached the client and was named
        assert {"connection", "timeout", "http_5xx", "http_429", "bad_response"} <= set(vlm["oracle_failures"]), vlm
        assert vlm["server_requests"].get("down", 0) == 0, vlm
        by_mode = {m["mode"]: m for m in vlm["modes"]}  # a dripping server, lying usage figures
        if by_mode["drip"]["server_requests"]:
            assert "timeout" in by_mode["drip"]["client_failures"], by_mode["drip"]
        if by_mode["negative_usage"]["server_requests"]:
            assert by_mode["negative_usage"]["tokens"] == 0 < by_mode["negative_usage"]["usage_clamped"]
        if by_mode["huge_usage"]["server_requests"]:
            m = by_mode["huge_usage"]
            assert m["usage_clamped"] > 0 and m["tokens"] <= 2_000_000 * m["server_requests"], m


def test_budget_help_says_what_the_code_does():
    import argparse

    from a4d_edge.reliability.cli import register_bench
    from a4d_edge.reliability.faults import BUDGET_S, QUICK_BUDGET_S, Campaign

    parser = argparse.ArgumentParser()
    register_bench(parser.add_subparsers())
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    text = " ".join(sub.choices["faults"].format_help().split())
    assert f"default: {BUDGET_S:g}, with --quick {QUICK_BUDGET_S:g}" in text, text
    for quick, want in ((False, BUDGET_S), (True, QUICK_BUDGET_S)):
        camp = Campaign(TOY_GRAPH, quick=quick)
        camp.work.rmdir()
        assert camp.budget == want


def test_the_checkouts_model_is_found_from_any_directory(tmp_path, monkeypatch):
    from a4d_edge.bench import fixtures as bench
    from a4d_edge.errors import UserInputError

    checkout, elsewhere = tmp_path / "checkout", tmp_path / "elsewhere"
    (checkout / "models" / "default").mkdir(parents=True)
    shutil.copy(TOY_GRAPH, checkout / "models" / "default" / "model.onnx")
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    # where a4d_edge.shipped finds the default model (the installed copy, else the checkout's)
    monkeypatch.setattr(bench, "default_model_dir", lambda: checkout / "models" / "default")
    assert bench.resolve_model() == checkout / "models" / "default" / "model.onnx"
    monkeypatch.setattr(bench, "default_model_dir", lambda: None)
    with pytest.raises(UserInputError, match="pass --model"):
        bench.resolve_model()
    with pytest.raises(UserInputError, match="does not exist"):
        bench.resolve_model(tmp_path / "missing.onnx")
