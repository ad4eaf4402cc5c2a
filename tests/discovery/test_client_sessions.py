"""Client commands never listen: ``discover status`` while a real peer process runs.

Before, ``discover status`` opened a session with the peer's own Zenoh settings: it bound the
peer's listen port ("Address already in use" while the peer ran), and with ``listen = []`` it was
a peer reaching the discovery peer only by gossip, after ``open`` had returned, so its query
often found no queryable. Now every client command opens a Zenoh *client* session
(:func:`a4d_edge.zenoh_config.open_client`) on the endpoints the config names.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w
import zenoh

from a4d_edge import bundle as B
from a4d_edge import cli, contract
from a4d_edge.keys import SigningKey
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.procs import query_status
from a4d_edge.zenoh_config import (
    ZenohSettings,
    build_config,
    client_settings,
    free_loopback_port,
    open_client,
    reach_endpoints,
)
from helpers.wait import wait_until


def write_peer_config(tmp: Path, listen_port: int, connect_port: int) -> Path:
    key = SigningKey.generate("status test peer")
    key.save(tmp / "peer")
    rng = np.random.default_rng(0)
    axes = AxisSet.from_text_embeddings(("movable", "graspable"), rng.normal(size=(2, 16)), rng.normal(size=(2, 16)))
    B.write(B.build(axes, CalibrationTables.identity(2), prompts=None, encoder_fingerprint="e" * 64, version=1,
                    key=key, lineage="base"), tmp / "base.a4db")
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"],
        "labeling": {"propose": False, "label_uncertain": False},
        # as configs/discovery.example.toml: listens for robots, connects to a runtime (absent here)
        "zenoh": {"listen": [f"tcp/127.0.0.1:{listen_port}"], "connect": [f"tcp/127.0.0.1:{connect_port}"],
                  "multicast_scouting": False},
    }))
    return toml


def peer_status(session: zenoh.Session) -> dict | None:
    return query_status(session, contract.peer_status_key("lab"), 2.0, required=False)


@pytest.fixture()
def peer_process(tmp_path):
    port = free_loopback_port()
    toml = write_peer_config(tmp_path, port, free_loopback_port())
    log = tmp_path / "peer.log"
    with open(log, "w") as f:
        proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml)], cwd=tmp_path,
                                stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    watcher = None
    try:
        def answers() -> dict | None:
            nonlocal watcher
            assert proc.poll() is None, log.read_text()
            if watcher is None:  # a client open fails while nothing listens yet: open again until the peer is up
                try:
                    watcher = open_client([f"tcp/127.0.0.1:{port}"])
                except Exception:  # noqa: BLE001 - not listening yet
                    return None
            return peer_status(watcher)

        wait_until(answers, 90, "the discovery peer process to answer its status query")
        yield {"toml": toml, "port": port, "log": log, "proc": proc}
    finally:
        if watcher is not None:
            watcher.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)


def test_discover_status_answers_20_times_in_a_row_while_the_peer_runs(peer_process, capsys):
    for i in range(20):
        rc = cli.main(["discover", "status", "-c", str(peer_process["toml"]), "--timeout", "10"])
        cap = capsys.readouterr()
        assert rc == 0, (i, cap.err, peer_process["log"].read_text()[-2000:])
        st = json.loads(cap.out)
        assert st["schema"] == "a4d.peer_status/v1" and st["peer"] == "lab", st
    assert peer_process["proc"].poll() is None  # the peer kept its port and kept running


def test_discover_status_of_a_peer_that_is_not_running_is_one_line(tmp_path, capsys):
    toml = write_peer_config(tmp_path, free_loopback_port(), free_loopback_port())
    assert cli.main(["discover", "status", "-c", str(toml), "--timeout", "1"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "could not reach discovery peer 'lab'" in err[0] and ".rs:" not in err[0], err


def test_client_settings_never_listen_and_keep_tls():
    like = ZenohSettings(mode="peer", listen=["tcp/0.0.0.0:7460"], connect=["tcp/192.0.2.1:7447"],
                         tls={"root_ca_certificate": "/ca.pem"}, extra={"listen/timeout_ms": "1"})
    assert reach_endpoints(like) == ["tcp/127.0.0.1:7460", "tcp/192.0.2.1:7447"]
    conf = build_config(client_settings(reach_endpoints(like), like))
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("listen/endpoints")) == []
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7460", "tcp/192.0.2.1:7447"]
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == "/ca.pem"
    # a port-0 listen endpoint cannot be dialled; [::] becomes [::1]
    assert reach_endpoints(ZenohSettings(listen=["tcp/[::]:7000", "tcp/127.0.0.1:0"])) == ["tcp/[::1]:7000"]


def test_every_client_command_takes_connect_and_never_listen():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    bundle_sub = next(a for a in sub.choices["bundle"]._actions if a.__class__.__name__ == "_SubParsersAction")
    for p in (bundle_sub.choices["push"], sub.choices["record"]):
        opts = {o for a in p._actions for o in a.option_strings}
        assert "--connect" in opts and "--listen" not in opts, p.prog
