"""The README's robot side as a new user runs it, on real processes and real Zenoh on loopback.

- the robot command on a fresh clone's example config, trusting the README's own key, serves
  `a4d-edge camera` with both commands' defaults;
- `a4d-edge camera` says so when nobody listens; a runtime nobody can reach says so at start;
- `a4d-edge bundle push` delivers a bundle and prints each robot's ack.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from a4d_edge import bundle as B
from a4d_edge import cli, contract, schema
from a4d_edge.keys import SigningKey
from a4d_edge.procs import ManagedProcess, wait_alive, wait_for
from helpers.runtime import Collector, client_session, free_port, make_bundle, scene, status
from helpers.toy import TOY_GRAPH

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
DEFAULT_PORT = 7447  # where the example config listens and `a4d-edge camera` connects by default


def a4d(*argv) -> list[str]:
    return [PY, "-m", "a4d_edge.cli", *(str(a) for a in argv)]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def _frames(folder: Path, n: int = 3) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(scene(i), cv2.COLOR_RGB2BGR))
    return folder



@pytest.mark.skipif(not (ROOT / "models" / "default" / "model.onnx").is_file(), reason="no shipped default model")
def test_the_readme_robot_command_serves_the_camera_with_both_defaults(tmp_path):
    if not _port_free(DEFAULT_PORT):
        pytest.skip(f"tcp/127.0.0.1:{DEFAULT_PORT} is in use here (the defaults under test need it)")
    clone = tmp_path / "clone"  # what a fresh clone has: the example config and the shipped model
    (clone / "configs").mkdir(parents=True)
    shutil.copy(ROOT / "configs" / "runtime.example.toml", clone / "configs")
    (clone / "models").mkdir()
    os.symlink(ROOT / "models" / "default", clone / "models" / "default")
    r = subprocess.run(a4d("keys", "new", "keys/ops", "--comment", "ops signing key"), cwd=clone,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    frames = _frames(clone / "frames")
    log = tmp_path / "run.log"
    rt = ManagedProcess("runtime", a4d("run", "--config", "configs/runtime.example.toml"), log, cwd=clone)
    session = None
    try:
        session = client_session(DEFAULT_PORT)
        wait_alive(session, contract.alive_key("robot"), 30.0, [rt])
        # the status lists the configured cameras before any frame arrived
        assert {"cam0", "wrist"} <= set(status(session, "robot")["cameras"])
        col = Collector(session, "robot")
        key = contract.affordance_key("robot", "cam0")
        cam = subprocess.run(a4d("camera", "--source", frames, "--rate", "5", "--duration", "3"), cwd=clone,
                             capture_output=True, text=True, timeout=60)
        assert cam.returncode == 0, cam.stderr[-2000:]
        assert col.wait(lambda: len(col.of(key)) >= 1, 10), (cam.stderr[-2000:], log.read_text()[-3000:])
        for msg in col.json_of(key):
            schema.validate(schema.AFFORDANCE, msg)
            assert msg["robot"] == "robot" and msg["rois"] == "frame"
            assert all(len(c["state"]) == len(msg["names"]) for c in msg["crops"])
        assert "nothing can reach" not in log.read_text()
    finally:
        if session is not None:
            session.close()
        assert rt.stop() == 0, log.read_text()[-3000:]


def test_camera_says_when_nobody_listens(tmp_path, capsys):
    frames = _frames(tmp_path / "frames", 1)
    assert cli.main(["camera", "--source", str(frames), "--listen", f"tcp/127.0.0.1:{free_port()}",
                     "--wait-subscriber", "1"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "nobody subscribes to a4d/robot/camera/cam0/image" in err[0], err


def test_a_runtime_nobody_can_reach_warns_at_start(tmp_path):
    cfg = tmp_path / "rt.toml"
    cfg.write_text(f'model = "{TOY_GRAPH}"\nstate_dir = "{tmp_path / "st"}"\nquery_bundles_at_start = false\n')
    log = tmp_path / "rt.log"
    proc = ManagedProcess("runtime", a4d("run", "--config", cfg), log, cwd=tmp_path)
    try:
        def warned() -> bool:
            assert proc.running, log.read_text()
            return "nothing can reach this runtime" in log.read_text()

        assert wait_for(warned, 20, interval=0.2), log.read_text()
    finally:
        proc.stop()


def test_bundle_push_prints_each_robots_ack(tmp_path, capsys, start_runtime, peer):
    port = free_port()
    with start_runtime(port, keys=[peer.pub]) as (_rt, session):
        ep = f"tcp/127.0.0.1:{port}"
        good = B.write(make_bundle(peer.key, 2), tmp_path / "v2.a4db")
        assert cli.main(["bundle", "push", str(good), "--connect", ep, "--timeout", "10"]) == 0
        out = capsys.readouterr().out
        assert "r1: accepted v2" in out, out
        assert status(session, "r1")["active"]["version"] == 2
        # the same bundle again: not decided again, but acked with the decision, so push learns it at once
        assert cli.main(["bundle", "push", str(good), "--connect", ep, "--robot", "r1", "--timeout", "10"]) == 0
        out = capsys.readouterr().out
        assert "r1: accepted v2 (already decided: active" in out, out
        assert status(session, "r1")["swaps"]["accepted"] == 1  # decided once
        # an untrusted signer: refused with the reason, one line on stderr, exit 2
        bad = B.write(make_bundle(SigningKey.generate(), 3), tmp_path / "v3.a4db")
        assert cli.main(["bundle", "push", str(bad), "--connect", ep, "--timeout", "10"]) == 2
        cap = capsys.readouterr()
        assert "r1: refused (untrusted_key)" in cap.out, cap.out
        err = [ln for ln in cap.err.splitlines() if ln.strip()]
        assert len(err) == 1 and "not accepted by 1 of 1" in err[0]
    # nobody alive: one line, exit 2
    assert cli.main(["bundle", "push", str(good), "--connect", ep, "--timeout", "1"]) == 2
    err = capsys.readouterr().err
    assert "could not reach a runtime at tcp/127.0.0.1:" in err and "(is it running?)" in err, err
    assert json.loads(B.read(good)[B.MANIFEST])["version"] == 2
