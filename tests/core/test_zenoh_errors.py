"""A Zenoh error reaches the user as one clean line: no Rust source path (``…/.cargo/…/src/tcp.rs:61``).

The failure is real: Zenoh asked to listen on a loopback port another socket holds. The
full text, locations included, is logged at DEBUG (``-v``).
"""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
from collections.abc import Iterator

import pytest

from a4d_edge.errors import ConfigError, without_source_locations


@pytest.fixture
def taken_port() -> Iterator[int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    try:
        yield s.getsockname()[1]
    finally:
        s.close()


@pytest.mark.lean
def test_source_locations_are_stripped_wherever_they_are():
    raw = ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in "
           "use (os error 98) at /root/.cargo/registry/src/index.crates.io-6f17d22bba15001f/zenoh-link-commons-1.5.0/"
           "src/tcp.rs:61.] at /root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980/io/zenoh-links/"
           "zenoh-link-tcp/src/unicast.rs:338.")
    assert without_source_locations(raw) == ("Can not create a new TCP listener bound to tcp/127.0.0.1:7447: "
                                             "[127.0.0.1:7447: Address already in use (os error 98)]")
    assert without_source_locations("bad key at src/config.rs:12:5") == "bad key"
    assert without_source_locations("a port at 7447 is taken") == "a port at 7447 is taken"  # no .rs: kept


@pytest.mark.lean
def test_opening_on_a_taken_port_is_one_config_error_without_source_paths(taken_port, caplog):
    from a4d_edge.zenoh_config import ZenohSettings, build_config, open_session

    conf = build_config(ZenohSettings(listen=[f"tcp/127.0.0.1:{taken_port}"], multicast_scouting=False))
    with caplog.at_level(logging.DEBUG, logger="a4d_edge.zenoh_config"), pytest.raises(ConfigError) as err:
        open_session(conf).close()
    text = str(err.value)
    assert "Address already in use" in text and f"127.0.0.1:{taken_port}" in text, text
    assert ".rs:" not in text and ".cargo" not in text and "\n" not in text, text
    full = [r.getMessage() for r in caplog.records if "full text" in r.getMessage()]
    assert full and ".rs:" in full[0], full  # what a bug report needs is still there, at DEBUG


def test_a_command_that_listens_on_a_taken_port_says_one_clean_line(taken_port, tmp_path):
    import cv2
    import numpy as np

    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "f0.png"), np.zeros((32, 32, 3), np.uint8))
    argv = [sys.executable, "-m", "a4d_edge.cli", "camera", "--source", str(frames), "--listen",
            f"tcp/127.0.0.1:{taken_port}", "--wait-subscriber", "0", "--duration", "1"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert lines[0].startswith("a4d-edge: error: zenoh could not start") and "Address already in use" in lines[0]
    assert ".rs:" not in lines[0] and ".cargo" not in lines[0], lines[0]
    r = subprocess.run([*argv, "-v"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and ".rs:" in r.stderr and r.stderr.splitlines()[-1] == lines[0], r.stderr
