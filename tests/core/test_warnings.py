"""Warnings that name the fix: an unfinished dataset, a calibration that made held-out ECE worse,
a few-shot curve with too few positives (exit 2 with the reason, not an empty table)."""

from __future__ import annotations

import json
import logging
import shutil

import numpy as np
import pytest

from a4d_edge import cli
from a4d_edge.dataset import Dataset, Record, load_dataset
from a4d_edge.method import AxisSet
from helpers.toy import TOY_GRAPH


def _incomplete(src, dst):
    shutil.copytree(src, dst)
    meta = json.loads((dst / "dataset.json").read_text())
    meta.update(complete=False, objects=120, objects_done=80)
    (dst / "dataset.json").write_text(json.dumps(meta))
    return dst


def _warnings(caplog, needle: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING and needle in r.getMessage()]


def test_an_unfinished_dataset_is_named_with_the_fix(tmp_path, caplog, shapes_dataset):
    caplog.set_level(logging.WARNING)
    load_dataset(shapes_dataset)
    assert not _warnings(caplog, "complete: false")
    ds = _incomplete(shapes_dataset, tmp_path / "half")
    caplog.clear()
    # eval (and train, calibrate, fewshot: every command reads datasets through load_dataset)
    assert cli.main(["eval", "--model", str(TOY_GRAPH), "--dataset", str(ds), "--json", str(tmp_path / "e.json")]) == 0
    (msg,) = _warnings(caplog, "complete: false")
    assert "80 of 120 objects" in msg and f"a4d-edge world generate --out {ds}" in msg and "resumes" in msg


def _calibration_case(calib_shifted: bool):
    """One axis; λ of each crop known; test_A labelled by λ > ½, calib the same or (shifted) by λ > 0.9."""
    rng = np.random.default_rng(0)
    pos, neg = np.eye(4)[0], np.eye(4)[1]
    axes = AxisSet.from_text_embeddings(["movable"], pos[None], neg[None])
    z, recs = {}, []
    for split, n in (("calib", 120), ("test_A", 120)):
        for i in range(n):
            t = rng.uniform(-0.2, 1.2)
            z[f"{split}{i}.png"] = t * pos + (1 - t) * neg + 0.05 * rng.normal(size=4)
            label = int(t > (0.9 if split == "calib" and calib_shifted else 0.5))
            recs.append(Record(image=f"{split}{i}.png", affordance="movable", label=label, object_class="box",
                               split=split, object_id=f"{split}-{i}"))
    return z, Dataset(root=None, meta={"affordances": ["movable"]}, records=recs), axes


def test_a_calibration_that_made_held_out_ece_worse_says_so(caplog):
    pytest.importorskip("sklearn")
    from a4d_edge.calibrate import calibrate

    caplog.set_level(logging.WARNING)
    res = calibrate(*_calibration_case(calib_shifted=False), report_splits=("calib", "test_A"))
    assert res.ece_after["test_A"] < res.ece_before["test_A"]
    assert not _warnings(caplog, "calibration made")
    res = calibrate(*_calibration_case(calib_shifted=True), report_splits=("calib", "test_A"))
    assert res.ece_after["test_A"] > res.ece_before["test_A"] + 0.05
    (msg,) = _warnings(caplog, "calibration made")
    assert (f"held-out test_A worse: ECE {res.ece_before['test_A']:.3f} before, {res.ece_after['test_A']:.3f} after"
            in msg) and "add calib objects" in msg


def test_fewshot_with_too_few_positives_exits_2_with_the_reason(tmp_path, capsys, shapes_dataset):
    base = ["fewshot", "--model", str(TOY_GRAPH), "--affordance", "rollable", "--learners", "prototype",
            "--seeds", "2", "--shots", "4"]
    assert cli.main([*base, "--dataset", str(shapes_dataset)]) == 0
    assert "| prototype |" in capsys.readouterr().out
    ds = tmp_path / "few"
    shutil.copytree(shapes_dataset, ds)
    lines = [json.loads(x) for x in (ds / "labels.jsonl").read_text().splitlines() if x.strip()]
    keep = sorted({r["object_id"] for r in lines if r["affordance"] == "rollable" and r["label"] == 1})[:2]
    for r in lines:
        if r["affordance"] == "rollable" and r["object_id"] not in keep:
            r["label"] = 0
    (ds / "labels.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    assert cli.main([*base, "--dataset", str(ds)]) == 2
    cap = capsys.readouterr()
    assert "| prototype |" not in cap.out
    err = [x for x in cap.err.splitlines() if x.startswith("a4d-edge: error:")]
    assert len(err) == 1 and "rollable: nothing measured: 2 positive and" in err[0], cap.err
    assert "label more positive objects or pass smaller --shots" in err[0]


def test_probe_with_no_measured_draw_names_the_positives():
    from a4d_edge.commands.fewshot import _probe_unmeasured

    def curve(draws):
        return {"affordance": "traversable", "crops": 40, "objects": 20, "positive_objects": 1,
                "rows": [{"shots": 4, "draws": draws}, {"shots": 8, "draws": 0}]}

    res = {"affordances": ["traversable"], "models": [{"fewshot": {"traversable": curve(0)}}]}
    (line,) = _probe_unmeasured(res)
    assert line.startswith("traversable: no few-shot draw measured: 1 positive of 20 objects") and "--shots" in line
    res["models"][0]["fewshot"]["traversable"] = curve(3)  # one shot count measured: the curve stands
    assert _probe_unmeasured(res) == []
