"""The runtime never imports torch, open_clip, sklearn or pybullet, directly or not."""

import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.lean
RUNTIME_DIR = Path(__file__).resolve().parents[2] / "runtime"
BLOCKED = ("torch", "open_clip", "sklearn", "pybullet")

SCRIPT = r"""
import importlib, importlib.abc, sys
BLOCKED = %r

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked heavy import: {name}")
        return None

sys.meta_path.insert(0, Block())
import a4d_edge.runtime
for mod in %r:
    importlib.import_module("a4d_edge.runtime." + mod)
import a4d_edge.cli, a4d_edge.schema, a4d_edge.zenoh_config
try:
    a4d_edge.cli.main(["run", "--help"])
except SystemExit as e:
    assert e.code == 0, e.code
try:
    a4d_edge.cli.main(["bench", "runtime", "--help"])
except SystemExit as e:
    assert e.code == 0, e.code
loaded = sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)
assert not loaded, loaded
print("LEAN-OK")
"""


def test_runtime_imports_are_lean():
    mods = sorted(p.stem for p in RUNTIME_DIR.glob("*.py") if p.stem not in ("__init__", "__main__"))
    assert {"node", "swap", "intake", "cli", "engine", "ros"} <= set(mods)
    r = subprocess.run([sys.executable, "-c", SCRIPT % (BLOCKED, mods)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "LEAN-OK" in r.stdout and "usage: a4d-edge run" in r.stdout
