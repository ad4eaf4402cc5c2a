"""``a4d-edge echo`` / ``hz`` / ``top`` against a real runtime process on loopback.

Each command runs as its own process (the CLI a user types), a Zenoh client of the runtime,
while the test publishes camera frames; every wait is bounded by the command's own
``--count`` / ``--duration`` and a subprocess timeout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time

import pytest

from a4d_edge import contract, schema
from a4d_edge.commands.monitor import classify, decode, render, resolve_key
from helpers.runtime import PY, put_frame

pytestmark = pytest.mark.lean


def a4d(*args: object) -> list[str]:
    return [PY, "-m", "a4d_edge.cli", *(str(a) for a in args)]


def start(tmp, *args: object) -> subprocess.Popen[str]:
    return subprocess.Popen(a4d(*args), cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))


def publish_until_done(session, procs: list[subprocess.Popen[str]], timeout: float = 90, hz: float = 10.0) -> None:
    """Camera frames at ``hz`` until every command exited (each is bounded by its --duration)."""
    deadline = time.monotonic() + timeout
    seq, tick = 0, threading.Event()
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        put_frame(session, "r1", "cam0", seq)
        seq += 1
        tick.wait(1.0 / hz)  # the camera's frame rate, not a wait for a condition
    for p in procs:
        if p.poll() is None:
            p.kill()


def finish(p: subprocess.Popen[str]) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=30)
    return p.returncode, out, err


def test_echo_hz_and_top_show_a_running_runtime(tmp_path, start_runtime):
    from helpers.runtime import free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with start_runtime(port) as (rt, session):
        echo_json = start(tmp_path, "echo", "affordance", "--robot", "r1", "--count", 5, "--duration", 60,
                          "--json", "--connect", ep)
        echo_text = start(tmp_path, "echo", contract.affordance_key("r1", "cam0"), "--count", 2, "--duration", 60,
                          "--connect", ep)
        hz = start(tmp_path, "hz", "affordance", "--count", 15, "--duration", 60, "--json", "--connect", ep)
        publish_until_done(session, [echo_json, echo_text, hz])
        rc, out, err = finish(echo_json)
        assert rc == 0, (err, rt.log()[-2000:])
        recs = [json.loads(ln) for ln in out.splitlines() if ln.strip()]
        assert len(recs) == 5
        for r in recs:
            assert r["kind"] == "affordance" and r["valid"] is True and r["schema"] == schema.AFFORDANCE, r
            schema.validate(schema.AFFORDANCE, r["message"])
            assert r["message"]["robot"] == "r1" and r["stamp_ns"] > 0
        rc, out, err = finish(echo_text)
        assert rc == 0, err
        assert out.count("\n---\n") + out.endswith("---\n") >= 2 and "schema: a4d.affordance/v1" in out, out
        assert "INVALID" not in out
        rc, out, err = finish(hz)
        assert rc == 0, err
        reports = [json.loads(ln) for ln in out.splitlines() if ln.strip()]
        final = [r for r in reports if r["final"]]
        assert len(final) == 1 and final[0]["key"] == contract.affordance_key("r1", "cam0"), reports
        f = final[0]
        assert f["count"] >= 15 and f["rate_hz"] and f["rate_hz"] > 0, f
        assert f["latency_ms"]["n"] >= 15 and f["latency_ms"]["min"] >= 0, f  # frames carry stamp_ns
        assert f["runtime_total_ms"]["n"] >= 15

        # hz in its human form: ros2 topic hz's lines
        hz_text = start(tmp_path, "hz", "affordance", "--robot", "r1", "--count", 5, "--duration", 60, "--connect", ep)
        publish_until_done(session, [hz_text])
        rc, out, err = finish(hz_text)
        assert rc == 0 and "average rate:" in out and "latency (receipt - stamp_ns)" in out, (out, err)

        # the status queryable, queried by echo; the fleet view
        rc, out, err = finish(start(tmp_path, "echo", "status", "--robot", "r1", "--count", 2, "--period", 0.2,
                                    "--duration", 30, "--json", "--connect", ep))
        assert rc == 0, err
        st = [json.loads(ln) for ln in out.splitlines()]
        assert len(st) == 2 and all(s["valid"] and s["kind"] == "status" for s in st), st
        rc, out, err = finish(start(tmp_path, "top", "--count", 1, "--timeout", 5, "--json", "--connect", ep))
        assert rc == 0, err
        snap = json.loads(out)
        assert [r["robot"] for r in snap["runtimes"]] == ["r1"] and snap["runtimes"][0]["alive"], snap
        assert snap["runtimes"][0]["valid"] and "cam0" in snap["runtimes"][0]["status"]["cameras"]
        rc, out, err = finish(start(tmp_path, "top", "--count", 2, "--period", 0.2, "--connect", ep))
        assert rc == 0 and out.count("1 runtime(s), 0 discovery peer(s)") == 2, (out, err)
        assert "r1" in out and "cam0" in out and "IN Hz" in out

    # nothing on the key within --duration: one line, exit 2; nobody reachable: one line, exit 2
    rc, out, err = finish(start(tmp_path, "echo", "ack", "--count", 1, "--duration", 0.5, "--connect", ep))
    assert rc == 2 and "could not reach" in err, err


def test_echo_counts_short_of_count_is_exit_2(tmp_path, start_runtime):
    from helpers.runtime import free_port

    port = free_port()
    with start_runtime(port) as (_rt, _session):
        rc, out, err = finish(start(tmp_path, "echo", "ack", "--count", 1, "--duration", 0.5, "--connect",
                                    f"tcp/127.0.0.1:{port}"))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "0 of 1 messages on a4d/*/runtime/ack within 0.5 s" in lines[0], err


def test_decode_classifies_every_key_and_flags_invalid_messages():
    assert classify(contract.uncertain_key("r", "c")).schema == schema.UNCERTAIN
    assert classify(contract.resolution_key("r", "c")).schema == schema.RESOLUTION
    assert classify(contract.ack_key("r")).schema == schema.ACK
    assert classify(contract.status_key("r")).query and classify(contract.peer_status_key("p")).query
    assert classify(contract.discovery_request_key("r", "c")).schema == schema.DISCOVERY_REQUEST
    assert classify(contract.bundle_key("p", "base")).name == "bundle"
    assert classify(contract.alive_key("r")).liveliness and classify(contract.peer_alive_key("p")).liveliness
    assert classify(contract.rois_key("r", "c")).schema == schema.ROIS
    bad = decode(contract.ack_key("r"), b'{"schema": "a4d.ack/v1"}', None)
    assert bad["valid"] is False and "missing" in bad["error"]
    garbage = decode(contract.affordance_key("r", "c"), b"\xff\x00", None)
    assert garbage["valid"] is False and garbage["error"].startswith("cannot decode")
    unc = decode(contract.uncertain_key("r", "c"), b"\xff\xd8\xff\xe0" + b"0" * 100, None)
    assert unc["valid"] is False and unc["error"] == "no attachment" and unc["payload"]["encoding"] == "jpeg"
    text = render(decode(contract.ack_key("r"), json.dumps({"robot": "r", "accepted": True, "probs": list(range(20)),
                                                           "detail": "a: b"}).encode(), None))
    assert "accepted: true" in text and "... # 20 items" not in text and "...]  # 20 items" in text
    assert 'detail: "a: b"' in text and text.endswith("---")

    class A:
        key, robot, camera, peer = "uncertain", "r1", "*", "*"
    assert resolve_key(A) == "a4d/r1/uncertain/*"
    A.key = "nonsense"
    with pytest.raises(Exception, match="neither a key expression"):
        resolve_key(A)


def test_the_monitor_imports_nothing_heavy():
    code = ("import sys, a4d_edge.commands.monitor as m, a4d_edge.cli as c; c.build_parser(); "
            "bad = [x for x in ('torch', 'open_clip', 'sklearn', 'pybullet', 'onnx') if x in sys.modules]; "
            "print(bad)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", (r.stdout, r.stderr)
