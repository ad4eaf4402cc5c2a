"""A robot install that stands alone: the built wheel, installed in a fresh venv outside the checkout,
runs `a4d-edge run` in an empty folder on the default model it carries and serves `a4d-edge camera`.

The venv gets a4d-edge from the wheel alone (``pip install --no-deps``); its base dependencies
(numpy, onnxruntime, opencv, zenoh, cryptography) come from an existing environment through a
``.pth`` line: ``.venv-lean``'s site-packages when it exists, else this interpreter's. That path
comes after the venv's own site-packages, and ``a4d_edge`` is a regular package, so every module
and data file of a4d_edge is the wheel's; the test checks it.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import time
import zipfile
from pathlib import Path

import cv2

from a4d_edge import contract, schema
from helpers.runtime import Collector, client_session, free_port, scene, stop_process

ROOT = Path(__file__).resolve().parents[2]
LEAN_SITE = ROOT / ".venv-lean" / "lib" / f"python{sys.version_info.major}.{sys.version_info.minor}" / "site-packages"
SOURCES = ("pyproject.toml", "README.md", "a4d_edge", "runtime", "export", "models", "configs")


def _wheel(tmp: Path) -> Path:
    """``pip wheel`` of a copy of the source (the shared checkout's build/ stays untouched)."""
    src = tmp / "src"
    src.mkdir()
    for name in SOURCES:
        p = ROOT / name
        if p.is_dir():
            shutil.copytree(p, src / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "*.pyc"))
        else:
            shutil.copy(p, src / name)
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        "-w", str(tmp / "dist"), str(src)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "is absent from the `packages` configuration" not in r.stderr, r.stderr[-3000:]
    (wheel,) = (tmp / "dist").glob("a4d_edge-*.whl")
    return wheel


def _venv(tmp: Path, wheel: Path) -> Path:
    venv = tmp / "venv"
    r = subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    py = venv / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "-q", "--no-deps", "--no-index",
                        str(wheel)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    # only now the dependencies: before, pip would see the other environment's a4d-edge as installed
    deps = LEAN_SITE if LEAN_SITE.is_dir() else Path(sysconfig.get_paths()["purelib"])
    (site / "a4d_test_deps.pth").write_text(f"{deps}\n")
    return venv



def test_the_wheel_in_a_fresh_venv_serves_a_camera_from_an_empty_folder(tmp_path):
    wheel = _wheel(tmp_path)
    names = set(zipfile.ZipFile(wheel).namelist())
    for f in ("model.onnx", "bundle.a4db", "demo_key.pub", "MODEL_CARD.md", "a4d-small-cnn.json"):
        assert f"a4d_edge/default_model/{f}" in names
    assert {"a4d_edge/example_configs/runtime.example.toml", "a4d_edge/example_configs/discovery.example.toml",
            "a4d_edge/templates/model_card.md", "a4d_edge/prompts/label.toml"} <= names
    assert not any(n.endswith((".pt", ".pem")) for n in names), sorted(n for n in names if "default_model" in n)

    venv = _venv(tmp_path, wheel)
    exe = venv / "bin" / "a4d-edge"
    empty = tmp_path / "robot"
    empty.mkdir()
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import a4d_edge.runtime; print(a4d_edge.__file__)"],
                           cwd=empty, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(venv), where.stdout  # the wheel's copy, not the checkout

    # model install-default writes the shipped files; a second time refuses them (exit 2) without --force
    inst = subprocess.run([str(exe), "model", "install-default", "--dir", "copy"], cwd=empty, capture_output=True,
                          text=True, timeout=60)
    assert inst.returncode == 0, inst.stderr
    assert (empty / "copy" / "models" / "default" / "model.onnx").stat().st_size > 1_000_000
    assert (empty / "copy" / "configs" / "runtime.example.toml").is_file()
    again = subprocess.run([str(exe), "model", "install-default", "--dir", "copy"], cwd=empty, capture_output=True,
                           text=True, timeout=60)
    assert again.returncode == 2 and "--force" in again.stderr, again.stderr
    shutil.rmtree(empty / "copy")

    frames = empty.parent / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"f{i}.png"), cv2.cvtColor(scene(i), cv2.COLOR_RGB2BGR))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "run.log"
    with open(log, "w") as f:
        rt = subprocess.Popen([str(exe), "run", "--listen", endpoint], cwd=empty, stdout=f, stderr=subprocess.STDOUT,
                              env=dict(os.environ, PYTHONUNBUFFERED="1"))
    session = None
    try:
        session = client_session(port)
        deadline = time.monotonic() + 60
        while not list(session.liveliness().get(contract.alive_key("robot"), timeout=0.5)):
            assert rt.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, log.read_text()[-3000:]
        text = log.read_text()
        assert "using the default model installed with a4d-edge" in text, text[-3000:]
        assert str(venv) in text and "default_model/model.onnx" in text, text[-3000:]
        col = Collector(session, "robot")
        key = contract.affordance_key("robot", "cam0")
        cam = subprocess.run([str(exe), "camera", "--source", str(frames), "--connect", endpoint, "--rate", "5",
                              "--duration", "3"], cwd=empty, capture_output=True, text=True, timeout=120)
        assert cam.returncode == 0, cam.stderr[-2000:]
        assert col.wait(lambda: len(col.of(key)) >= 1, 30), (cam.stderr[-2000:], log.read_text()[-3000:])
        for msg in col.json_of(key):
            schema.validate(schema.AFFORDANCE, msg)
            assert msg["robot"] == "robot" and len(msg["names"]) == 8
    finally:
        if session is not None:
            session.close()
        assert stop_process(rt) == 0, log.read_text()[-3000:]
    assert not (empty / "models").exists()
