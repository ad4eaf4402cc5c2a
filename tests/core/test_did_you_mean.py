"""A misspelled config key names the key it was probably meant to be, in every config the loader reads."""

from __future__ import annotations

import pytest

from a4d_edge.config import did_you_mean, load_config
from a4d_edge.discovery.config import DiscoveryConfig
from a4d_edge.errors import ConfigError
from a4d_edge.runtime.config import RuntimeConfig


def test_runtime_and_discovery_keys(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown keys \['tua'\]; did you mean 'tau'\? \(known: "):
        load_config(RuntimeConfig, None, ["tua=0.2"])
    with pytest.raises(ConfigError, match=r"zenoh: unknown keys \['lisen'\]; did you mean 'listen'\?"):
        load_config(RuntimeConfig, None, ['zenoh.lisen=["tcp/127.0.0.1:7447"]'])
    f = tmp_path / "peer.toml"
    f.write_text('summary_interval = 5.0\n')
    with pytest.raises(ConfigError, match=r"did you mean 'summary_interval_s'\?"):
        load_config(DiscoveryConfig, f)


def test_only_close_keys_are_suggested():
    assert did_you_mean(["zzzz"], ["tau", "model"]) == ""
    assert did_you_mean(["modle", "tua"], ["tau", "model"]) == "; did you mean 'model' for 'modle', 'tau' for 'tua'?"
