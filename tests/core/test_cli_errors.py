"""Bad input is one line and exit 2; a bug is said to be a bug, exit 1, traceback under -v."""

from __future__ import annotations

import subprocess
import sys

import pytest

from a4d_edge import bundle as bundle_mod
from a4d_edge import cli


def _run(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "a4d_edge.cli", *argv], capture_output=True, text=True, timeout=120)


def test_bad_input_is_one_line_and_exit_2(tmp_path):
    garbage = tmp_path / "garbage.a4db"
    garbage.write_bytes(b"not a bundle at all")
    for argv in (("bundle", "show", str(tmp_path / "missing.a4db")),
                 ("bundle", "show", str(garbage))):
        r = _run(*argv)
        assert r.returncode == 2, (argv, r.stdout, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("a4d-edge: error: "), r.stderr
        assert "Traceback" not in r.stderr


def test_fewshot_with_a_missing_model_is_bad_input(tmp_path):
    r = _run("fewshot", "--dataset", str(tmp_path), "--model", str(tmp_path / "models" / "model.onnx"),
             "--affordance", "traversable")
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "does not exist" in r.stderr and "internal error" not in r.stderr


def test_a_bug_is_reported_as_one_with_traceback_under_verbose(tmp_path, monkeypatch, capsys):
    def broken_read(path):
        return {}["manifest.json"]  # a KeyError from inside the command: a bug, not bad input

    monkeypatch.setattr(bundle_mod, "read", broken_read)
    rc = cli.main(["bundle", "show", str(tmp_path / "x.a4db")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "internal error" in err and "KeyError" in err and "Traceback" not in err and "-v" in err

    rc = cli.main(["-v", "bundle", "show", str(tmp_path / "x.a4db")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "Traceback (most recent call last)" in err and "broken_read" in err and "internal error" in err


def test_value_error_inside_a_command_is_not_called_bad_input(tmp_path, monkeypatch, capsys):
    """A plain ValueError from deep inside (numpy, a library) is a bug too, not the user's fault."""
    def broken_read(path):
        raise ValueError("operands could not be broadcast together")

    monkeypatch.setattr(bundle_mod, "read", broken_read)
    assert cli.main(["bundle", "show", str(tmp_path / "x.a4db")]) == 1
    assert "internal error" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["run", "--config", "/nonexistent/runtime.toml"],
                                  ["run", "--set", "tau=0.7"]])
def test_config_errors_stay_user_errors(argv):
    r = _run(*argv)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert r.stderr.strip().startswith("a4d-edge: error: ") and "Traceback" not in r.stderr
