"""The one process harness (a4d_edge/procs.py) on real child processes and a real Zenoh session on loopback."""

from __future__ import annotations

import json
import signal
import sys
import threading
import time

import pytest
import zenoh

from a4d_edge.procs import ManagedProcess, query_status, wait_alive, wait_for, wait_until
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port

# a child that declares a liveliness token on argv[2] through the session listening on port argv[1]
TOKEN_CHILD = """
import sys, time, zenoh
from a4d_edge.zenoh_config import ZenohSettings, build_config
s = zenoh.open(build_config(ZenohSettings(mode="peer", connect=["tcp/127.0.0.1:" + sys.argv[1]],
                                          multicast_scouting=False)))
token = s.liveliness().declare_token(sys.argv[2])
print("declared", flush=True)
time.sleep(60)
"""


def test_wait_for_polls_until_true_and_gives_up_in_time():
    t0 = time.monotonic()
    calls = []
    assert wait_for(lambda: calls.append(1) or len(calls) >= 3 and "done", 5.0, interval=0.01) == "done"
    assert wait_for(lambda: 0, 0.2, interval=0.05) is None
    assert 0.2 <= time.monotonic() - t0 < 5.0
    once = []
    assert wait_for(lambda: once.append(1), 0.0) is None and once == [1]  # evaluated even without time
    with pytest.raises(TimeoutError, match="the impossible"):
        wait_until(lambda: False, 0.1, "the impossible", interval=0.02)


def test_wait_for_on_a_condition_wakes_when_notified():
    cond, box = threading.Condition(), []

    def later():
        time.sleep(0.05)
        with cond:
            box.append("x")
            cond.notify_all()

    threading.Thread(target=later, daemon=True).start()
    t0 = time.monotonic()
    assert wait_for(lambda: list(box), 10.0, interval=5.0, cond=cond) == ["x"]
    assert time.monotonic() - t0 < 4.0  # woken by the notify, not by the 5 s interval


def test_a_child_that_ignores_sigterm_is_killed_after_the_bound(tmp_path):
    code = ("import signal, sys, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "print('out line', flush=True)\nprint('err line', file=sys.stderr, flush=True)\ntime.sleep(60)\n")
    p = ManagedProcess("stubborn", [sys.executable, "-c", code], tmp_path / "s.out", stderr_path=tmp_path / "s.err",
                       cwd=tmp_path)
    assert wait_until(lambda: "err line" in p.tail(), 20, "the child's stderr line")
    assert p.running and "out line" in p.log() and "out line" not in p.tail()
    assert p.stop(timeout=0.5) == -signal.SIGKILL and not p.running


def test_wait_alive_sees_the_token_and_fails_early_when_the_child_dies(tmp_path):
    port = free_loopback_port()
    session = zenoh.open(build_config(ZenohSettings(mode="peer", listen=[f"tcp/127.0.0.1:{port}"],
                                                    multicast_scouting=False)))
    try:
        with ManagedProcess("token", [sys.executable, "-c", TOKEN_CHILD, str(port), "a4d/test/alive"],
                            tmp_path / "token.log", cwd=tmp_path) as child:
            assert wait_alive(session, "a4d/test/alive", 60.0, [child]) >= 0
        dead = ManagedProcess("dead", [sys.executable, "-c", "import sys; print('bye', file=sys.stderr); sys.exit(3)"],
                              tmp_path / "dead.log", cwd=tmp_path)
        t0 = time.monotonic()
        with pytest.raises(RuntimeError, match=r"dead exited with 3:\nbye"):
            wait_alive(session, "a4d/test/never", 60.0, [dead])
        assert time.monotonic() - t0 < 30.0
        with pytest.raises(TimeoutError, match="a4d/test/never"):
            wait_alive(session, "a4d/test/never", 0.5)
    finally:
        session.close()


def test_query_status_returns_the_first_reply_or_says_there_is_none():
    port = free_loopback_port()
    server = zenoh.open(build_config(ZenohSettings(mode="peer", listen=[f"tcp/127.0.0.1:{port}"],
                                                   multicast_scouting=False)))
    client = zenoh.open(build_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                   multicast_scouting=False)))
    try:
        q = server.declare_queryable("a4d/test/status", lambda query: query.reply(
            "a4d/test/status", json.dumps({"alive": True}).encode()))
        assert wait_until(lambda: query_status(client, "a4d/test/status", 1.0, required=False), 20,
                          "the queryable routed to the client") == {"alive": True}
        assert query_status(client, "a4d/test/nobody", 0.3, required=False) is None
        with pytest.raises(TimeoutError, match="a4d/test/nobody"):
            query_status(client, "a4d/test/nobody", 0.3)
        q.undeclare()
    finally:
        client.close()
        server.close()
