"""The runtime's TOML config with ``--set`` overrides (a4d_edge.runtime.config)."""

import pytest
import tomli_w

from a4d_edge.runtime import config as runtime_config
from helpers.toy import TESTS

pytestmark = pytest.mark.lean


def test_config_toml_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(tomli_w.dumps({"robot": "a", "model": "m.onnx", "cameras": [{"name": "front", "crop": [0, 0, 10, 10]}],
                                "zenoh": {"listen": ["tcp/127.0.0.1:1"]}, "limits": {"roi_wait_ms": 5}}))
    cfg = runtime_config.load(p, ['zenoh.connect=["tcp/127.0.0.1:7447"]', "tau=0.2", "robot=b",
                                  "limits.uncertain_rate=3", 'cameras=[{name="x"}, {name="y", crop=[1,1,5,5]}]',
                                  "output.include_embedding=true"])
    assert cfg.robot == "b" and cfg.tau == 0.2 and cfg.limits.roi_wait_ms == 5.0
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.model == str(tmp_path / "m.onnx")
    assert [c.name for c in cfg.cameras] == ["x", "y"] and cfg.cameras[1].crop == [1, 1, 5, 5]
    assert cfg.output.include_embedding is True and cfg.limits.uncertain_rate == 3.0
    with pytest.raises(ValueError, match="unknown keys"):
        runtime_config.load(p, ["limits.roi_wait=5"])
    with pytest.raises(ValueError, match="tau"):
        runtime_config.load(p, ["tau=0.7"])
    with pytest.raises(ValueError, match="expected an integer"):
        runtime_config.load(p, ["threads=two"])


def test_example_config_loads():
    cfg = runtime_config.load(TESTS.parent / "configs" / "runtime.example.toml")
    assert [c.name for c in cfg.cameras] == ["cam0", "wrist"] and not cfg.zenoh.multicast_scouting
