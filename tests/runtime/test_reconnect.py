"""Fast recovery: a router killed and restarted on the same port; remote frames are answered again.

The runtime and the camera reach each other only through a router-mode session in its own
process. The runtime's ``zenoh.connect_retry`` defaults (100 ms, doubling up to 500 ms) find
the restarted router again; Zenoh's own defaults back off to 4 s. The seconds are measured
and printed (``a4d-edge bench faults`` reports them); the test asserts recovery and that the
liveliness token comes back.
"""

import contextlib
import json
import signal
import time

import pytest
import zenoh

from a4d_edge.contract import affordance_key, alive_key
from a4d_edge.runtime.config import ROBOT_RETRY, RuntimeZenohSettings
from a4d_edge.zenoh_config import ZenohSettings, build_config
from helpers.runtime import RuntimeProc, free_port, put_frame, start_router, write_config

pytestmark = pytest.mark.lean
AFFORDANCES = affordance_key("r1", "cam0")


def test_robot_reconnect_defaults_reach_zenoh(tmp_path):
    conf = build_config(RuntimeZenohSettings(connect=["tcp/127.0.0.1:7447"]))
    assert json.loads(conf.get_json("connect/retry")) == ROBOT_RETRY
    tuned = build_config(RuntimeZenohSettings(connect_retry={"period_max_ms": 250}))
    assert json.loads(tuned.get_json("connect/retry"))["period_max_ms"] == 250
    # with a Zenoh config file and nothing set here, the file decides
    (tmp_path / "z.json5").write_text('{ connect: { retry: { period_init_ms: 700, period_max_ms: 900, '
                                      'period_increase_factor: 1.5 } } }')
    from_file = build_config(RuntimeZenohSettings(config_file=str(tmp_path / "z.json5")))
    assert json.loads(from_file.get_json("connect/retry"))["period_init_ms"] == 700


def _camera(port: int) -> zenoh.Session:
    extra = {"connect/retry": json.dumps(ROBOT_RETRY)}  # the camera is a robot node too
    return zenoh.open(build_config(ZenohSettings(mode="client", connect=[f"tcp/127.0.0.1:{port}"],
                                                 multicast_scouting=False, extra=extra)))


def test_router_restart_on_the_same_port(tmp_path):
    rport = free_port()
    router = start_router(rport)
    cfg = write_config(tmp_path, free_port(), settings={"zenoh": {"listen": [], "connect": [f"tcp/127.0.0.1:{rport}"]}})
    rt = RuntimeProc(cfg, tmp_path / "rt.log")
    cam = None
    got: dict[int, float] = {}
    try:
        cam = _camera(rport)
        rt.wait_alive(cam, "r1", timeout=60)
        sub = cam.declare_subscriber(AFFORDANCES, lambda s: got.setdefault(json.loads(s.payload.to_bytes())["seq"],
                                                                            time.perf_counter()))

        def answered_within(first_seq: int, timeout: float) -> tuple[int | None, float]:
            """Frames every 20 ms from ``first_seq`` on: the first one answered, and when it was sent."""
            t0, seq = time.perf_counter(), first_seq
            while time.perf_counter() - t0 < timeout:
                sent = time.perf_counter()
                with contextlib.suppress(zenoh.ZError):
                    put_frame(cam, "r1", "cam0", seq, fmt="jpeg", rois=False)
                deadline = time.perf_counter() + 0.02
                while time.perf_counter() < deadline:
                    done = [q for q in got if q >= first_seq]
                    if done:
                        return min(done), sent
                    time.sleep(0.002)
                seq += 1
            return None, 0.0

        assert answered_within(0, 20)[0] is not None, rt.log()
        recoveries = []
        for round_ in range(2):
            router.send_signal(signal.SIGKILL)
            router.wait(10)
            time.sleep(1.5)  # long enough for Zenoh's default back-off to grow past 1 s
            router = start_router(rport)
            t_up = time.perf_counter()
            seq, _ = answered_within(1000 * (round_ + 1), 30)
            assert seq is not None, rt.log()
            recoveries.append(round(got[seq] - t_up, 3))
            alive = list(cam.liveliness().get(alive_key("r1"), timeout=3.0))
            assert alive and str(alive[0].ok.key_expr) == alive_key("r1")
        print(f"remote frames answered again {recoveries} s after the router was back")
        del sub
    finally:
        if cam is not None:
            cam.close()
        rt.stop()
        router.kill()
        router.wait(5)
    assert rt.proc.returncode == 0
