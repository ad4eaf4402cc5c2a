"""A missing extra is one line naming the ``pip install`` to run, exit 2, for every extra.

Each case runs the real command in a subprocess in which the extra's module cannot be
imported (``sys.modules[name] = None`` makes ``import name`` raise ModuleNotFoundError, as a
robot install without the extra does).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from a4d_edge.errors import UserInputError
from a4d_edge.extras import EXTRA_OF, MissingExtra, missing_extra, require
from a4d_edge.shipped import default_model_dir
from helpers.runtime import free_port
from helpers.toy import TOY_GRAPH

BLOCKED_CLI = ("import sys\n"
               "for m in sys.argv[1].split(','):\n"
               "    sys.modules[m] = None\n"
               "from a4d_edge.cli import main\n"
               "sys.exit(main(sys.argv[2:]))\n")


def _blocked(tmp: Path, modules: str, *argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCKED_CLI, modules, *argv], cwd=tmp, capture_output=True,
                          text=True, timeout=120, env=dict(os.environ, **(env or {})))


def _one_line(r: subprocess.CompletedProcess, what: str, extra: str, module: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    errors = [line for line in r.stderr.splitlines() if line.startswith("a4d-edge: error:")]
    assert errors == [f"a4d-edge: error: {what} needs the '{extra}' extra: pip install 'a4d-edge[{extra}]' "
                      f"({module} is not installed)"], r.stderr[-2000:]
    assert "Traceback" not in r.stderr and "internal error" not in r.stderr, r.stderr[-2000:]


def test_train_without_the_train_extra(tmp_path):
    _one_line(_blocked(tmp_path, "torch", "train", "--dataset", "d", "--out", "o"), "`a4d-edge train`", "train",
              "torch")


def test_a_command_without_its_own_require_gets_the_same_line(tmp_path):
    # model list imports open_clip directly: the CLI's net turns the escaping ModuleNotFoundError into the line
    _one_line(_blocked(tmp_path, "open_clip", "model", "list"), "`a4d-edge model list`", "train", "open_clip")


def test_world_generate_without_the_sim_extra(tmp_path):
    r = _blocked(tmp_path, "pybullet", "world", "generate", "--out", "d", "--objects", "2")
    _one_line(r, "`a4d-edge world generate`", "sim", "pybullet")
    assert not (tmp_path / "d").exists()


def test_camera_replaying_mcap_without_the_ros_extra(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"")
    _one_line(_blocked(tmp_path, "mcap,rosbags", "camera", "--source", "x.mcap"),
              "`a4d-edge camera --source FILE.mcap`", "ros", "mcap")


def test_record_without_the_ros_extra(tmp_path):
    r = _blocked(tmp_path, "mcap", "record", "--out", "r.mcap")
    _one_line(r, "`a4d-edge record`", "ros", "mcap")
    assert not (tmp_path / "r.mcap").exists()


def test_ros_topics_without_rosbags(monkeypatch):
    from a4d_edge.runtime import ros

    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)
    monkeypatch.setattr(ros, "_typestore", None)
    with pytest.raises(MissingExtra) as e:
        ros.typestore()
    assert str(e.value) == ("ROS 2 messages needs the 'ros' extra: pip install 'a4d-edge[ros]' "
                            "(rosbags is not installed)")


def test_the_openvino_backend_without_the_openvino_extra(tmp_path):
    r = _blocked(tmp_path, "openvino", "run", "--model", str(TOY_GRAPH), "--set", 'backend="openvino"',
                 "--listen", f"tcp/127.0.0.1:{free_port()}")
    _one_line(r, "backend 'openvino'", "openvino", "openvino")


def test_the_console_without_the_console_extra(tmp_path):
    shipped = default_model_dir()
    assert shipped is not None
    keys = subprocess.run([sys.executable, "-m", "a4d_edge.cli", "keys", "new", "k"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert keys.returncode == 0, keys.stderr
    r = _blocked(tmp_path, "uvicorn", "discover", "--console", f"127.0.0.1:{free_port()}",
                 "--set", 'console.password_env="A4D_CONSOLE_SECRET"', "--set", 'key="k"',
                 "--set", 'store="s.sqlite"', "--set", f'base_bundle="{shipped / "bundle.a4db"}"',
                 "--set", f'trusted_keys=["{shipped / "demo_key.pub"}"]',
                 "--set", f'zenoh.listen=["tcp/127.0.0.1:{free_port()}"]', "--set", "zenoh.connect=[]",
                 env={"A4D_CONSOLE_SECRET": "a long team password"})
    _one_line(r, "the discovery console", "console", "uvicorn")


def test_require_names_the_extra_and_is_a_user_error():
    assert require("json", "x").__name__ == "json"  # present: the module itself
    with pytest.raises(UserInputError, match=r"^`x` needs the 'sim' extra: pip install 'a4d-edge\[sim\]' "
                                             r"\(pybullet_missing_here is not installed\)$"):
        require("pybullet_missing_here", "`x`", extra="sim")
    with pytest.raises(ModuleNotFoundError):  # not an extra's module: not ours to explain
        require("no_such_module_anywhere", "`x`")
    assert missing_extra(ModuleNotFoundError("no", name="torch.nn"), "`y`").extra == "train"
    assert missing_extra(ModuleNotFoundError("no", name="numpy"), "`y`") is None
    assert set(EXTRA_OF.values()) == {"train", "sim", "ros", "openvino", "console"}
