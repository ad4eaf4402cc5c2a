"""Signed artefacts are never replaced silently.

``calibrate`` twice on one ``--out`` made two different bundles with the same version (a robot
that took the first refuses the second as not_newer); ``export`` overwrote its folder and a
Ctrl-C'd export left an empty one. Now an existing output is one line and exit 2 unless
``--force``; a forced re-calibration of the same lineage takes the next version; a folder is
written aside and renamed into place, so an interrupted write leaves nothing.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from a4d_edge import bundle as B
from a4d_edge.cli import main
from a4d_edge.fsutil import staged_dir


def one_error_line(capsys) -> str:
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1, err
    return err[0]


def manifest(path: Path) -> dict:
    return json.loads(B.read(path)[B.MANIFEST])


@pytest.fixture()
def key(tmp_path):
    k = tmp_path / "keys" / "ops"
    assert main(["keys", "new", str(k)]) == 0
    return k


def test_calibrate_refuses_an_existing_bundle_and_a_forced_one_takes_the_next_version(tmp_path, key,
                                                                                     shapes_dataset, capsys):
    out = tmp_path / "bundles" / "base.a4db"
    cal = ["calibrate", "--arch", "a4d-tiny", "--random-weights", "--dataset", str(shapes_dataset),
           "--key", str(key), "--out", str(out)]
    assert main(cal) == 0
    first = manifest(out)
    assert first["version"] == 1 and first["lineage"] == "base"
    capsys.readouterr()
    before = out.read_bytes()
    assert main(cal) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "--force" in line, line
    assert out.read_bytes() == before  # untouched
    assert main([*cal, "--force"]) == 0
    second = manifest(out)
    assert second["version"] == 2 and second["lineage"] == "base" and second["bundle_id"] != first["bundle_id"]
    assert second["parent_version"] == 1
    # at another path, following the bundle the robots run: its lineage, its version + 1
    follow = tmp_path / "bundles" / "next.a4db"
    assert main([*cal[:-1], str(follow), "--parent", str(out)]) == 0
    m = manifest(follow)
    assert (m["version"], m["lineage"], m["parent_version"]) == (3, "base", 2)
    capsys.readouterr()
    assert main([*cal[:-1], str(tmp_path / "x.a4db"), "--parent", str(out), "--lineage", "other"]) == 2
    assert "is lineage 'base'" in one_error_line(capsys)
    capsys.readouterr()
    # an explicit version that a robot running v2 would refuse is refused here, before any work
    assert main([*cal, "--force", "--version", "2"]) == 2
    line = one_error_line(capsys)
    assert "not above v2" in line and "not_newer" in line, line
    # another lineage at the same path starts at its own version
    assert main([*cal, "--force", "--lineage", "extra"]) == 0
    assert manifest(out)["version"] == 1 and manifest(out)["lineage"] == "extra"


def test_export_refuses_an_existing_folder_and_an_interrupted_export_leaves_nothing(tmp_path, key, capsys,
                                                                                   monkeypatch):
    out = tmp_path / "models" / "mine"

    def export_to(path: Path) -> list[str]:
        return ["export", "--arch", "a4d-tiny", "--random-weights", "--affordances", "movable", "graspable",
                "--key", str(key), "--out", str(path), "--int8", "off", "--verify-images", "4", "--dedup-objects", "0"]

    exp = export_to(out)
    out.mkdir(parents=True)
    (out / "model.onnx").write_bytes(b"an older graph")
    assert main(exp) == 2
    line = one_error_line(capsys)
    assert str(out) in line and "--force" in line, line
    assert (out / "model.onnx").read_bytes() == b"an older graph"

    import a4d_edge.export.pipeline as pipeline

    real = pipeline.export_fused

    def interrupted(bb, axes, tables, opts, *a, **kw):
        (Path(opts.out) / "model.onnx").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "export_fused", interrupted)
    assert main([*exp, "--force"]) == 130
    assert (out / "model.onnx").read_bytes() == b"an older graph"  # the old folder is untouched
    assert sorted(p.name for p in out.parent.iterdir()) == ["mine"]  # no temporary folder left behind
    fresh = tmp_path / "models" / "fresh"
    assert main(export_to(fresh)) == 130
    assert not fresh.exists()

    monkeypatch.setattr(pipeline, "export_fused", real)
    capsys.readouterr()
    assert main([*exp, "--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["bundle.a4db", "export_report.json", "model.onnx"]
    assert manifest(out / "bundle.a4db")["version"] == 1
    assert sorted(p.name for p in out.parent.iterdir()) == ["mine"]


def test_rollback_refuses_an_existing_output(tmp_path, key, capsys):
    from a4d_edge.keys import SigningKey
    from helpers.runtime import make_bundle

    sk = SigningKey.load(key)
    old = B.write(make_bundle(sk, 1), tmp_path / "v1.a4db")
    taken = B.write(make_bundle(sk, 2), tmp_path / "v2.a4db")
    before = taken.read_bytes()
    rb = ["bundle", "rollback", str(old), "--key", str(key), "--trusted", f"{key}.pub", "--out", str(taken)]
    assert main(rb) == 2
    line = one_error_line(capsys)
    assert str(taken) in line and "--force" in line, line
    assert taken.read_bytes() == before
    assert main([*rb, "--force"]) == 0
    assert manifest(taken)["rollback"] is True


def test_staged_dir_renames_on_success_and_removes_on_failure(tmp_path):
    out = tmp_path / "d"
    with staged_dir(out) as tmp:
        (tmp / "a").write_text("1")
        assert not out.exists()
    assert (out / "a").read_text() == "1"
    with pytest.raises(RuntimeError), staged_dir(out) as tmp:
        (tmp / "b").write_text("2")
        raise RuntimeError
    assert sorted(p.name for p in out.iterdir()) == ["a"] and sorted(p.name for p in tmp_path.iterdir()) == ["d"]
    # a bundle folder is written the same way
    B.write({"x": b"1"}, tmp_path / "bf")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bf", "d"]
