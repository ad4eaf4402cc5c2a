"""Zenoh configuration: a full JSON5 file, explicit ``[zenoh]`` keys on top, loopback only.

Real ``zenoh.Config`` objects are read back with ``get_json``; the session test opens
two real sessions on 127.0.0.1 with multicast scouting off.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import tomli_w
import zenoh

from a4d_edge.config import load_config
from a4d_edge.errors import ConfigError
from a4d_edge.runtime.config import RuntimeConfig
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port, loopback

FILE_TEXT = """// a robot's Zenoh config, as Zenoh users write it
{
  mode: "client",                       /* the file's choice */
  connect: { endpoints: ["tcp/127.0.0.1:%(connect)d"] },
  listen: { endpoints: ["tcp/127.0.0.1:%(listen)d"] },
  scouting: {
    multicast: { enabled: false },      // loopback only
    gossip: { enabled: false },
  },
  transport: { unicast: { max_sessions: 7 } },   // a key the [zenoh] table has no name for
}
"""


def get(conf, key: str):
    return json.loads(conf.get_json(key))


def write_file(tmp_path: Path, name: str = "zenoh.json5", listen: int = 17001, connect: int = 17002) -> Path:
    path = tmp_path / name
    path.write_text(FILE_TEXT % {"listen": listen, "connect": connect})
    return path


def test_file_values_survive_when_no_key_is_set(tmp_path):
    conf = build_config(ZenohSettings(config_file=str(write_file(tmp_path))))
    assert get(conf, "mode") == "client"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:17001"]
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:17002"]
    assert get(conf, "scouting/multicast/enabled") is False
    # the project's defaults (peer, gossip on, listen nowhere) must not override the file
    assert get(conf, "scouting/gossip/enabled") is False
    assert get(conf, "transport/unicast/max_sessions") == 7


def test_explicit_keys_override_the_file_and_the_rest_is_kept(tmp_path):
    s = ZenohSettings(config_file=str(write_file(tmp_path)), mode="peer", listen=["tcp/127.0.0.1:17005"],
                      multicast_scouting=False, gossip=True, extra={"transport/unicast/max_links": "2"},
                      tls={"root_ca_certificate": "/x/ca.pem", "enable_mtls": True})
    conf = build_config(s)
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:17005"]
    assert get(conf, "scouting/gossip/enabled") is True
    assert get(conf, "transport/link/tls/root_ca_certificate") == "/x/ca.pem"
    assert get(conf, "transport/link/tls/enable_mtls") is True
    assert get(conf, "transport/unicast/max_links") == 2
    # not set explicitly: still the file's
    assert get(conf, "connect/endpoints") == ["tcp/127.0.0.1:17002"]
    assert get(conf, "transport/unicast/max_sessions") == 7
    # an explicitly empty list is a setting too (connect nowhere)
    assert get(build_config(ZenohSettings(config_file=s.config_file, connect=[])), "connect/endpoints") == []
    # extra entries go on top of everything, file keys included
    conf = build_config(ZenohSettings(config_file=s.config_file, extra={"transport/unicast/max_sessions": "3"}))
    assert get(conf, "transport/unicast/max_sessions") == 3


@pytest.mark.lean
def test_explicit_settings_without_a_file():
    s = ZenohSettings(mode="client", connect=["tcp/127.0.0.1:7447"], multicast_scouting=False, gossip=False,
                      tls={"root_ca_certificate": "/x/ca.pem", "enable_mtls": True})
    conf = build_config(s)
    assert get(conf, "mode") == "client" and get(conf, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(conf, "scouting/multicast/enabled") is False and get(conf, "scouting/gossip/enabled") is False
    assert get(conf, "transport/link/tls/root_ca_certificate") == "/x/ca.pem"
    assert get(conf, "transport/link/tls/enable_mtls") is True
    with pytest.raises(ValueError):
        ZenohSettings(mode="mesh")


def test_without_a_file_unset_keys_take_the_project_defaults():
    conf = build_config(ZenohSettings())
    assert get(conf, "mode") == "peer"
    assert get(conf, "listen/endpoints") == []  # Zenoh's own default would listen on tcp/[::]:0
    assert get(conf, "scouting/multicast/enabled") is False
    assert get(conf, "scouting/gossip/enabled") is True
    assert get(conf, "connect/endpoints") == []


@pytest.mark.parametrize("text,what", [
    (None, "no such file"),
    ("{ mode: 'peer', oops }", "not a valid Zenoh config"),
    ("{ mode: 'mesh' }", "not a valid Zenoh config"),
    ("{ no_such_section: 1 }", "not a valid Zenoh config"),
])
def test_a_missing_or_invalid_file_is_a_config_error_naming_it(tmp_path, text, what):
    path = tmp_path / "broken.json5"
    if text is not None:
        path.write_text(text)
    with pytest.raises(ConfigError, match=what) as err:
        build_config(ZenohSettings(config_file=str(path)))
    assert str(path) in str(err.value)
    assert ".rs:" not in str(err.value)  # Zenoh's Rust source location is noise for a user


def test_unsupported_file_type_and_bad_explicit_keys_are_config_errors(tmp_path):
    path = tmp_path / "zenoh.txt"
    path.write_text("{ mode: 'peer' }")
    with pytest.raises(ConfigError, match="zenoh.txt"):
        build_config(ZenohSettings(config_file=str(path)))
    with pytest.raises(ConfigError, match="no/such/key"):
        build_config(ZenohSettings(extra={"no/such/key": "1"}))
    with pytest.raises(ConfigError, match="zenoh.mode"):
        ZenohSettings(mode="mesh")


def test_relative_file_is_resolved_against_the_toml_folder(tmp_path, monkeypatch):
    cfg_dir = tmp_path / "robot"
    cfg_dir.mkdir()
    write_file(cfg_dir)
    toml = cfg_dir / "runtime.toml"
    toml.write_text(tomli_w.dumps({"zenoh": {"config_file": "zenoh.json5", "listen": ["tcp/127.0.0.1:17009"]}}))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(RuntimeConfig, toml)
    assert cfg.zenoh.config_file == str(cfg_dir / "zenoh.json5")
    assert cfg.zenoh.mode is None and cfg.zenoh.multicast_scouting is None  # not set in the TOML
    conf = build_config(cfg.zenoh)
    assert get(conf, "transport/unicast/max_sessions") == 7
    assert get(conf, "listen/endpoints") == ["tcp/127.0.0.1:17009"]
    # --set paths and settings made in code are relative to the working directory
    with pytest.raises(ConfigError, match="no such file"):
        build_config(load_config(RuntimeConfig, toml, ["zenoh.config_file=zenoh.json5"]).zenoh)
    monkeypatch.chdir(cfg_dir)
    assert get(build_config(ZenohSettings(config_file="zenoh.json5")), "mode") == "client"


def test_a_session_from_a_file_exchanges_a_message_on_loopback(tmp_path):
    port = free_loopback_port()
    path = tmp_path / "listener.json5"
    path.write_text(f"""{{
      // peer listening on loopback only, no multicast
      mode: "peer",
      listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }},
      scouting: {{ multicast: {{ enabled: false }} }},
    }}""")
    conf = build_config(ZenohSettings(config_file=str(path)))
    assert get(conf, "listen/endpoints") == [f"tcp/127.0.0.1:{port}"]
    key = "test/zenoh_config/ping"  # not a wire key: any key crosses a session
    listener = other = None
    try:
        listener = zenoh.open(conf)
        other = zenoh.open(build_config(loopback(port, listen=False)))
        sub = listener.declare_subscriber(key, zenoh.handlers.FifoChannel(16))
        pub = other.declare_publisher(key)
        got = None
        deadline = time.monotonic() + 15.0
        for _ in range(300):  # bounded: publish until the route exists and a sample arrives
            pub.put(b"hello over loopback")
            time.sleep(0.05)
            got = sub.try_recv()
            if got is not None or time.monotonic() > deadline:
                break
        assert got is not None, "no message crossed the loopback link"
        assert got.payload.to_bytes() == b"hello over loopback"
    finally:
        for s in (other, listener):
            if s is not None:
                s.close()
