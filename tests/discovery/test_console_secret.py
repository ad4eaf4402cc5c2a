"""The console's secret minimum is one number: the check, docs/console.md and the example config agree."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from a4d_edge.discovery.console.config import MIN_SECRET_LEN, ConsoleCfg
from a4d_edge.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def test_one_minimum_everywhere(monkeypatch):
    assert MIN_SECRET_LEN == 16
    with pytest.raises(ConfigError, match=f"at least {MIN_SECRET_LEN} characters"):
        ConsoleCfg(bind="127.0.0.1:0", token="x" * (MIN_SECRET_LEN - 1))
    assert ConsoleCfg(bind="127.0.0.1:0", token="x" * MIN_SECRET_LEN).secret() == "x" * MIN_SECRET_LEN
    monkeypatch.setenv("A4D_TEST_SECRET", "y" * (MIN_SECRET_LEN - 1))
    with pytest.raises(ConfigError, match=f"at least {MIN_SECRET_LEN} characters"):
        ConsoleCfg(bind="127.0.0.1:0", password_env="A4D_TEST_SECRET").secret()
    said = {int(n) for text in ((ROOT / "docs" / "console.md").read_text(),
                                (ROOT / "configs" / "discovery.example.toml").read_text())
            for n in re.findall(r"at least (\d+) characters", text)}
    assert said == {MIN_SECRET_LEN}
