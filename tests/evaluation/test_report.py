"""``a4d-edge eval report --quick`` on a small generated world and a model exported from it.

The report must hold every section, its tables must be a function of results.json (the
test renders them again from the JSON), every figure it names must exist, and a second
run must reuse every finished experiment. Slow by nature (a world, a model and a dozen
tiny trainings): about three minutes here.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("pybullet")
pytest.importorskip("matplotlib")

from a4d_edge.evaluation import ReportConfig, markdown, run_report
from a4d_edge.evaluation.report import TITLES

pytestmark = [pytest.mark.slow, pytest.mark.torch, pytest.mark.sim]


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    from a4d_edge.world.generate import GenerateConfig, generate

    out = tmp_path_factory.mktemp("world")
    generate(GenerateConfig(out=out, objects=30, views=1, workers=2, seed=5, progress_bar=False))
    return out


@pytest.fixture(scope="module")
def model_dir(world, tmp_path_factory) -> Path:
    """What `a4d-edge train`, `calibrate` and `export` leave for a user: graph, signed bundle, key, checkpoint."""
    from a4d_edge import bundle as B
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.calibrate import calibrate
    from a4d_edge.dataset import load_dataset
    from a4d_edge.export.pipeline import ExportOptions, export_fused
    from a4d_edge.keys import SigningKey
    from a4d_edge.preprocess import load_image, prepare
    from a4d_edge.train.trainer import TrainConfig, TrainParams, embed_dataset, prompts_for, train
    from helpers.runtime import save_pub

    work = tmp_path_factory.mktemp("model")
    rep = train(TrainConfig(dataset=str(world), out=str(work / "run"), model=ModelSpec(arch="a4d-tiny"),
                            train=TrainParams(variant="frozen_text", epochs=1, max_steps_per_epoch=4, batch_size=16,
                                              lr=1e-3)), progress=False)
    out = work / "model"
    out.mkdir()
    bb = load_backbone(ModelSpec(arch="a4d-tiny", weights=rep["weights"]))
    ds = load_dataset(world)
    axes = bb.axes(prompts_for(ds.affordances, "a photo of an object that is {word}"))
    res = calibrate(embed_dataset(bb, ds), ds, axes)
    key = SigningKey.generate()
    b = B.build(axes, res.tables, prompts=None, encoder_fingerprint=bb.encoder_fingerprint(), version=1, key=key,
                calibration=res.provenance())
    B.write(b, out / "bundle.a4db")
    save_pub(key, out / "ops.pub")
    images = np.stack([prepare(load_image(world / r.image), bb.preprocess) for r in ds.records[:8]])
    export_fused(bb, axes, res.tables, ExportOptions(out=str(out), int8="off", timing_repeats=3), images,
                 bundle_version=1, bundle_id=b.bundle_id)
    shutil.copyfile(rep["weights"], out / "model.pt")
    return out


def _config(world: Path, model: Path, out: Path) -> ReportConfig:
    return ReportConfig(dataset=str(world), out=str(out), quick=True, model=str(model), arch="a4d-tiny", loo=1,
                        seeds=1, shots=(0, 4, 8), noise_levels=(0, 30), threads=2, progress=False)


@pytest.fixture(scope="module")
def report(world, model_dir, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("report")
    return out, run_report(_config(world, model_dir, out), argv=["eval", "report", "--quick"])


def test_the_report_has_every_section_its_figures_and_its_context(report):
    out, results = report
    text = (out / "report.md").read_text()
    for title in TITLES.values():
        assert f"## {title}" in text
    meta = results["meta"]
    assert meta["dataset"]["synthetic"] is True and "**Synthetic data.**" in text
    assert meta["seed"] == 0 and meta["threads"] == 2 and meta["machine"]["cpus"] and meta["wall_s"] > 0
    assert meta["quick"] is True
    names = [line.split("](")[1].rstrip(")") for line in text.splitlines() if line.startswith("![")]
    assert {"settings.png", "per_affordance.png", "acquisition.png", "noise.png", "incremental.png",
            "reliability.png", "risk_coverage.png", "fallback.png", "conformal.png"} <= set(names)
    for n in names:
        assert (out / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", n


def test_every_table_is_recomputed_from_results_json(report):
    out, _ = report
    again = markdown(json.loads((out / "results.json").read_text()))
    assert again == (out / "report.md").read_text()


def test_the_numbers_are_the_sections_measurements(report):
    _, results = report
    sec = results["sections"]
    rows = {r["name"]: r for r in sec["settings"]["rows"]}
    assert {"zero-shot (untrained)", "frozen_text", "frozen_vision", "unfrozen", "shipped model"} <= set(rows)
    for s in ("test_A", "test_B", "test_C", "test_D"):
        assert rows["shipped model"]["splits"][s]["n"] > 0
    assert sec["settings"]["latency"]["image_ms"] > 0
    # the shipped row is what `a4d-edge eval` measures through the graph
    assert rows["shipped model"]["kind"] == "graph"
    # export fidelity: the fp32 graph flips no decision of torch's
    assert sec["fidelity"]["same_encoder"] and sec["fidelity"]["graphs"]["fp32"]["decision_flips"] == 0
    # the conformal sets folded into the tables are the conformal rule on every test row
    assert sec["conformal"]["fold_check"]["mismatches"] == 0 and sec["conformal"]["fold_check"]["rows"] > 0
    assert set(sec["acquisition"]["curve"]) == {"text", "prototype"}
    assert [r["noise_percent"] for r in sec["noise"]["rows"]] == [0, 30]
    assert set(sec["incremental"]["strategies"]) == {"all", "5-shot", "10-shot"}
    assert len(sec["incremental"]["strategies"]["all"]) == 1 + len(sec["incremental"]["added"])
    assert sec["uncertainty"]["oracle_check"]["checked"] >= 1
    oc = sec["uncertainty"]["oracle_check"]
    assert oc["agree"] == oc["checked"]  # the simulator's physics agrees with the world's labels


def test_a_second_run_reuses_every_finished_experiment(report, world, model_dir):
    out, first = report
    again = run_report(_config(world, model_dir, out))
    assert all(s["_meta"]["cached"] for s in again["sections"].values())
    strip = ("_meta",)
    for name, sec in first["sections"].items():
        assert {k: v for k, v in again["sections"][name].items() if k not in strip} == \
            {k: v for k, v in sec.items() if k not in strip}, name


def test_eval_compare_reads_the_reports_shipped_row(report, model_dir, world, capsys):
    from a4d_edge.cli import main

    out, _ = report
    rc = main(["eval", "--model", str(model_dir / "model.onnx"), "--bundle", str(model_dir / "bundle.a4db"),
               "--trusted", str(model_dir / "ops.pub"), "--dataset", str(world), "--compare",
               str(out / "results.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert text.count("within sampling error") == 4  # the same world, model and head: every setting agrees
