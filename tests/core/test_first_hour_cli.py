"""A new user's first hour: each common mistake is one clear line and exit 2, never a traceback.

In-process through ``a4d_edge.cli.main`` (what the ``a4d-edge`` script runs), so the line
checked is exactly what the user reads on stderr.
"""

from __future__ import annotations

import argparse
import json
import re
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest

from a4d_edge import bundle as B
from a4d_edge import cli
from a4d_edge.keys import SigningKey
from a4d_edge.model_args import report_path
from helpers.runtime import make_bundle, save_pub
from helpers.toy import TOY_GRAPH, toy_head

ROOT = Path(__file__).resolve().parents[2]


def one_line_error(capsys, argv, rc=2) -> str:
    """Run the CLI; it must exit ``rc`` with exactly one line on stderr, no traceback."""
    assert cli.main([str(a) for a in argv]) == rc
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("a4d-edge: error: "), err
    return err[0]


@pytest.fixture()
def busy_port():
    """A loopback port something else already listens on."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(1)
    try:
        yield s.getsockname()[1]
    finally:
        s.close()


# ---------------------------------------------------------------- item 10: tracebacks → one line

def test_keys_new_on_an_existing_key_or_a_folder(tmp_path, capsys):
    assert cli.main(["keys", "new", str(tmp_path / "k" / "ops")]) == 0  # its folder is made
    capsys.readouterr()
    assert "exists" in one_line_error(capsys, ["keys", "new", tmp_path / "k" / "ops"])
    assert "is a folder" in one_line_error(capsys, ["keys", "new", tmp_path / "k"])


def test_a_missing_folder_or_non_onnx_model_in_eval_and_run(tmp_path, capfd):
    junk = tmp_path / "junk.onnx"
    junk.write_text("not a graph")
    (tmp_path / "dir").mkdir()
    for model, says in ((tmp_path / "missing.onnx", "does not exist"), (junk, "not a loadable ONNX graph"),
                        (tmp_path / "dir", "is a folder")):
        assert says in one_line_error(capfd, ["eval", "--model", model, "--dataset", tmp_path])
        assert says in one_line_error(capfd, ["run", "--model", model, "--state-dir", tmp_path / "st"])
    # a folder holding the graph gets the file named
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "model.onnx").write_bytes(TOY_GRAPH.read_bytes())
    assert "did you mean" in one_line_error(capfd, ["run", "--model", tmp_path / "m"])


def test_a_port_in_use_is_one_line(tmp_path, capsys, busy_port):
    ep = f"tcp/127.0.0.1:{busy_port}"
    assert "zenoh could not start" in one_line_error(
        capsys, ["run", "--model", TOY_GRAPH, "--state-dir", tmp_path / "st", "--listen", ep,
                 "--set", "query_bundles_at_start=false"])
    (tmp_path / "f").mkdir()
    import cv2

    cv2.imwrite(str(tmp_path / "f" / "a.png"), np.zeros((8, 8, 3), np.uint8))
    assert "zenoh could not start" in one_line_error(capsys, ["camera", "--source", tmp_path / "f", "--listen", ep])


def test_resuming_a_run_with_another_arch_or_a_finished_run(tmp_path, capsys):
    torch = pytest.importorskip("torch")
    out = tmp_path / "run"
    out.mkdir()
    torch.save({"config": {"model": {"arch": "a4d-tiny", "quick_gelu": None, "image_size": None,
                                     "config_file": None}}}, out / "checkpoint_epoch1.pt")
    line = one_line_error(capsys, ["train", "--dataset", tmp_path, "--out", out, "--set", "model.arch='a4d-small'"])
    assert "another model" in line and "a4d-tiny" in line and "--no-resume" in line
    # item 14: a finished run is not silently re-run (its results would be overwritten)
    (out / "train_report.json").write_text("{}")
    torch.save({"config": {"model": {"arch": "a4d-tiny"}}}, out / "checkpoint_epoch5.pt")
    assert "finished run" in one_line_error(capsys, ["train", "--dataset", tmp_path, "--out", out,
                                                     "--set", "model.arch='a4d-tiny'"])


# ---------------------------------------------------------------- items 7, 8, 5: calibrate

def _key(tmp_path) -> Path:
    SigningKey.generate().save(tmp_path / "signing")
    return tmp_path / "signing"


def test_calibrate_refuses_a_random_encoder_and_conflicting_flags(tmp_path, capsys, shapes_dataset):
    pytest.importorskip("open_clip")
    key = _key(tmp_path)
    line = one_line_error(capsys, ["calibrate", "--arch", "a4d-tiny", "--dataset", shapes_dataset, "--key", key,
                                   "--out", tmp_path / "b.a4db"])
    assert "randomly initialised" in line and "--random-weights" in line
    assert not (tmp_path / "b.a4db").exists()
    # export refuses the same way, before it writes anything
    line = one_line_error(capsys, ["export", "--arch", "a4d-tiny", "--affordances", "movable", "--key", key,
                                   "--out", tmp_path / "m"])
    assert "randomly initialised" in line and "--random-weights" in line
    assert not (tmp_path / "m" / "model.onnx").exists()
    rep = tmp_path / "run" / "train_report.json"
    rep.parent.mkdir()
    rep.write_text(json.dumps({"model": {"arch": "a4d-tiny"}, "weights": "model.pt", "prompts": []}))
    line = one_line_error(capsys, ["calibrate", "--train-report", rep, "--arch", "a4d-small", "--dataset",
                                   shapes_dataset, "--key", key, "--out", tmp_path / "b.a4db"])
    assert "conflicting" in line and "--arch a4d-small" in line


def test_report_paths_resolve_from_any_directory(tmp_path, monkeypatch):
    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    (run / "model.pt").write_bytes(b"x")
    rep = run / "train_report.json"
    monkeypatch.chdir(tmp_path.parent)  # not where train ran
    assert report_path(rep, "model.pt") == str(run / "model.pt")  # relative to the report (new reports)
    assert report_path(rep, "runs/r1/model.pt") == str(run / "model.pt")  # relative to train's cwd (old reports)
    assert report_path(rep, str(run / "model.pt")) == str(run / "model.pt")


# ---------------------------------------------------------------- items 9, 13: bundle verify / rollback

def test_bundle_verify_takes_trusted_in_either_order_and_rejections_are_one_line(tmp_path, capsys):
    key = SigningKey.generate()
    pub = save_pub(key, tmp_path / "ops.pub")
    path = B.write(make_bundle(key, 2), tmp_path / "b.a4db")
    for argv in (["bundle", "verify", "--trusted", pub, path], ["bundle", "verify", path, "--trusted", pub],
                 ["bundle", "verify", "--trusted", tmp_path, "--trusted", pub, path]):
        assert cli.main([str(a) for a in argv]) == 0
        assert capsys.readouterr().out.startswith("ok:")
    (tmp_path / "other").mkdir()
    other = save_pub(SigningKey.generate(), tmp_path / "other" / "x.pub")
    for argv in (["bundle", "verify", "--trusted", other, path],
                 ["bundle", "verify", "--trusted", pub, "--active-version", "5", path],
                 ["bundle", "rollback", path, "--key", _key(tmp_path), "--trusted", other, "--out", tmp_path / "r"]):
        line = one_line_error(capsys, argv)
        assert line.startswith("a4d-edge: error: bundle rejected (")
        assert capsys.readouterr().out == ""


def test_run_refuses_missing_or_unreadable_files_the_config_names(tmp_path, capsys):
    key = SigningKey.generate()
    pub = save_pub(key, tmp_path / "ops.pub")
    garbage = tmp_path / "garbage.a4db"
    garbage.write_bytes(b"A4DBNDL1 not really")
    base = ["run", "--model", TOY_GRAPH, "--state-dir", tmp_path / "st"]
    assert "trusted_keys" in one_line_error(capsys, [*base, "--set", f'trusted_keys=["{tmp_path / "no.pub"}"]'])
    assert "does not exist" in one_line_error(capsys, [*base, "--set", f'trusted_keys=["{pub}"]',
                                                       "--set", f'bundle="{tmp_path / "none.a4db"}"'])
    assert "not a bundle file" in one_line_error(capsys, [*base, "--set", f'bundle="{garbage}"'])


# ---------------------------------------------------------------- item 4: eval on the built-in head

def test_eval_reads_the_graph_s_built_in_head(tmp_path, capsys, shapes_dataset):
    pytest.importorskip("onnx")
    assert cli.main(["eval", "--model", str(TOY_GRAPH), "--dataset", str(shapes_dataset),
                     "--json", str(tmp_path / "builtin.json")]) == 0
    assert "built-in head v1" in capsys.readouterr().out
    key = SigningKey.generate()
    axes, tables = toy_head()
    from helpers.runtime import toy_fingerprint

    b = B.write(B.build(axes, tables, prompts=None, encoder_fingerprint=toy_fingerprint(), version=1, key=key),
                tmp_path / "same.a4db")
    assert cli.main(["eval", "--model", str(TOY_GRAPH), "--dataset", str(shapes_dataset), "--bundle", str(b),
                     "--trusted", str(save_pub(key, tmp_path / "k.pub")), "--json", str(tmp_path / "b.json")]) == 0
    assert json.loads((tmp_path / "builtin.json").read_text()) == json.loads((tmp_path / "b.json").read_text())


# ---------------------------------------------------------------- items 6, 12: help, -v, --version, ignores


def _subparsers(p: argparse.ArgumentParser, path=()):
    yield path, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sp in a.choices.items():
                yield from _subparsers(sp, (*path, name))


def test_every_option_has_help_and_defaults_show():
    """Every parser of every installed command, not a list: a new command is checked too."""
    parser = cli.build_parser()
    parsers = list(_subparsers(parser))
    assert len(parsers) > 30  # the walk reaches the nested commands (bench *, discover *, recipe default, ...)
    missing = [f"{' '.join(path)} {a.option_strings[0]}" for path, sp in parsers for a in sp._actions
               if a.option_strings and a.help in (None, "") and not isinstance(a, argparse._HelpAction)]
    assert not missing, missing
    hidden = [f"{' '.join(path)} {a.option_strings[0]}={a.default!r}" for path, sp in parsers for a in sp._actions
              if a.option_strings and a.help and a.default not in (None, False, [], argparse.SUPPRESS)
              and "default" not in sp._get_formatter()._expand_help(a)]
    assert not hidden, hidden


def test_help_text_shows_the_defaults(capsys):
    for argv, shows in ((["eval", "--help"], "(default: 2)"), (["camera", "--help"], "(default: cam0)"),
                        (["train", "--help"], "--print-config"), (["calibrate", "--help"], "a robot accepts"),
                        (["run", "--help"], "tcp/127.0.0.1:7447")):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 0
        assert shows in " ".join(capsys.readouterr().out.split()), argv


def test_list_arches_and_print_the_resolved_train_config(capsys):
    assert cli.main(["train", "--print-config", "--set", "train.epochs=3"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["train"]["epochs"] == 3 and "lr" in cfg["train"] and cfg["model"]["arch"]
    pytest.importorskip("open_clip")
    assert cli.main(["model", "list"]) == 0
    assert "a4d-small" in capsys.readouterr().out
    assert "lr" in one_line_error(capsys, ["train", "--print-config", "--set", "train.lr=-1"])


def test_verbose_after_the_command(tmp_path, capsys):
    assert cli.main(["keys", "new", "-v", str(tmp_path / "a")]) == 0
    assert cli.main(["run", "-v", "--print-config"]) == 0
    assert cli.main(["-v", "bundle", "show", "-v", str(B.write(make_bundle(SigningKey.generate(), 1),
                                                             tmp_path / "b.a4db"))]) == 0


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0 and "a4d-edge" in capsys.readouterr().out


def test_demo_from_another_directory_says_what_is_missing(tmp_path, capsys, monkeypatch):
    from a4d_edge.commands.demo import CHECKOUT_MODELS

    assert (CHECKOUT_MODELS / "model.onnx").is_file()  # the default does not depend on the working directory
    monkeypatch.chdir(tmp_path)
    assert "missing" in one_line_error(capsys, ["demo", "--model-dir", "nowhere"])


def test_the_readme_workflow_outputs_are_ignored():
    # every output the README's workflow block writes (--out …, keys new …), read from the README itself
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    block = readme.split("## Workstation workflow", 1)[1].split("```sh", 1)[1].split("```", 1)[0]
    written = sorted(set(re.findall(r"(?:--out|keys new)\s+(\S+)", block)))
    assert {"keys/ops", "models/mine", "reports/mine"} <= set(written), written
    # a folder is checked through a file inside it (git matches "dir/" patterns on existing folders only)
    paths = sorted({*(w if "." in w.rsplit("/", 1)[-1] else w + "/file" for w in written),
                    "keys/ops", "keys/ops.pub", "state/active.a4db"})
    r = subprocess.run(["git", "check-ignore", *paths], cwd=ROOT, capture_output=True, text=True)
    assert sorted(r.stdout.split()) == sorted(paths), r.stdout
    r = subprocess.run(["git", "check-ignore", "models/default/model.onnx"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 1  # the shipped model is not


def test_open_clip_s_random_init_warning_is_silenced_where_local_weights_load(caplog):
    """load_backbone builds every model; open_clip's "initialized randomly" (said before local weights load) never
    reaches the user from it, while open_clip on its own does say it (so the filter is what silences it)."""
    open_clip = pytest.importorskip("open_clip")
    import logging

    from a4d_edge.backbone import ModelSpec, load_backbone

    def warned() -> bool:
        return any("initialized randomly" in r.getMessage() for r in caplog.records)

    with caplog.at_level(logging.WARNING, logger="open_clip"):
        open_clip.create_model("a4d-tiny", pretrained=None)
        assert warned()  # what open_clip says on its own
        caplog.clear()
        load_backbone(ModelSpec(arch="a4d-tiny"))
        assert not warned()
