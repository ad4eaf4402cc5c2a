"""The runtime's TOML config (a4d_edge.runtime.config) through the one loader, with ``--set`` overrides."""

import pytest
import tomli_w

from a4d_edge.config import load_config
from a4d_edge.errors import ConfigError
from a4d_edge.runtime.config import RuntimeConfig
from helpers.toy import TESTS

pytestmark = pytest.mark.lean


def test_config_toml_and_overrides(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text(tomli_w.dumps({"robot": "a", "model": "m.onnx", "cameras": [{"name": "front", "crop": [0, 0, 10, 10]}],
                                "zenoh": {"listen": ["tcp/127.0.0.1:1"]}, "limits": {"roi_wait_ms": 5}}))
    cfg = load_config(RuntimeConfig, p, ['zenoh.connect=["tcp/127.0.0.1:7447"]', "tau=0.2", "robot=b",
                                  "limits.uncertain_rate=3", 'cameras=[{name="x"}, {name="y", crop=[1,1,5,5]}]',
                                  "output.include_embedding=true"])
    assert cfg.robot == "b" and cfg.tau == 0.2 and cfg.limits.roi_wait_ms == 5.0
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg.model == str(tmp_path / "m.onnx")
    assert [c.name for c in cfg.cameras] == ["x", "y"] and cfg.cameras[1].crop == [1, 1, 5, 5]
    assert cfg.output.include_embedding is True and cfg.limits.uncertain_rate == 3.0
    with pytest.raises(ValueError, match="unknown keys"):
        load_config(RuntimeConfig, p, ["limits.roi_wait=5"])
    with pytest.raises(ValueError, match="tau"):
        load_config(RuntimeConfig, p, ["tau=0.7"])
    with pytest.raises(ValueError, match="expected an integer"):
        load_config(RuntimeConfig, p, ["threads=two"])


def test_example_config_loads():
    cfg = load_config(RuntimeConfig, TESTS.parent / "configs" / "runtime.example.toml")
    assert [c.name for c in cfg.cameras] == ["cam0", "wrist"] and not cfg.zenoh.multicast_scouting


def test_frame_limits_are_derived_from_the_limits_table():
    """The decoder's per-frame limits are read from [limits] (not a copy to keep in step), defaults included."""
    from a4d_edge.runtime.intake import FrameLimits

    assert RuntimeConfig().limits.frame() == FrameLimits()
    cfg = load_config(RuntimeConfig, None, ["limits.max_aspect_ratio=4", "limits.max_side=640",
                                            "limits.max_attachment_bytes=1000"])
    lim = cfg.limits.frame()
    assert (lim.max_aspect, lim.max_side, lim.max_attachment_bytes) == (4.0, 640, 1000)
    with pytest.raises(ConfigError, match=r"limits.smoke_crops must be at least 1, got 0"):
        load_config(RuntimeConfig, None, ["limits.smoke_crops=0"])
