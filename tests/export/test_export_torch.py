"""The fused graph from real open_clip encoders against torch + the numpy reference."""

import json

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec, load_backbone, save_random_weights
from a4d_edge.export.pipeline import ExportOptions, export_fused
from a4d_edge.method import CalibrationTables
from a4d_edge.preprocess import prepare
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.synthetic import shape_images
from a4d_edge.train.trainer import prompts_for
from a4d_edge.vocabulary import BASE_AFFORDANCES

pytestmark = pytest.mark.torch


def images_for(bb, n=24):
    return np.stack([prepare(im, bb.preprocess) for im in shape_images(n, 64, seed=1)])


def steep_tables(k):
    x = np.array([0.40, 0.48, 0.50, 0.52, 0.60], np.float32)
    y = np.array([0.0, 0.2, 0.5, 0.8, 1.0], np.float32)
    return CalibrationTables.from_knots([(x, y)] * k)


def _export(bb, tmp_path, int8="off", n=24, backends=("onnxruntime",), calib=None):
    axes = bb.axes(prompts_for(BASE_AFFORDANCES, "a photo of an object that is {word}"))
    rep = export_fused(bb, axes, steep_tables(axes.k), ExportOptions(out=str(tmp_path), int8=int8, timing_repeats=3,
                                                                     backends=backends),
                       images_for(bb, n), bundle_version=4, bundle_id="b", calib=calib)
    return rep, axes


def test_tiny_model_export_int8_gate_and_report(tmp_path, shapes_dataset):
    from a4d_edge.export.crops import calibration_crops

    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    calib = calibration_crops(str(shapes_dataset), bb.preprocess, 16)
    rep, axes = _export(bb, tmp_path, int8="auto", backends="auto", calib=calib)
    assert rep["parity"]["fp32"]["decision_flips"] == 0
    assert rep["parity"]["fp32"]["uncertain_flips"] == 0
    assert rep["parity"]["fp32"]["max_abs_embedding"] < 1e-5
    assert "int8" in rep["parity"] and rep["chosen"] in rep["candidates"]
    assert set(rep["parity"]) == set(rep["timing_batch1"]) == set(rep["candidates"])
    assert "flip rate" in rep["int8_decision"] and rep["decision"]["why"]
    # a ViT: static QDQ of its MatMuls, per-channel dynamic, and a per-block scan on the calib crops
    assert "MatMul-only" in rep["graph_notes"]["int8-static"] and {"int8-static", "int8-pc"} <= set(rep["parity"])
    assert rep["int8_sensitivity"] and all(r["decisions"] == len(calib) * 8 for r in rep["int8_sensitivity"])
    assert ("int8-mixed" in rep["parity"]) == rep["graph_notes"]["int8-mixed"].startswith("dynamic int8 except")
    assert rep["gflops_per_image"] > 0 and rep["reparameterized_blocks"] == 0
    eng = InferenceEngine(tmp_path / "model.onnx", backend=rep["backend"])
    assert eng.info.fingerprint == bb.encoder_fingerprint()
    assert eng.info.bundle_version == 4 and eng.info.affordances == axes.names
    saved = json.loads((tmp_path / "export_report.json").read_text())
    assert saved["chosen"] == rep["chosen"]


@pytest.mark.slow
@pytest.mark.parametrize("arch,quick_gelu", [("ViT-B-32", True), ("MobileCLIP2-S0", False)])
def test_real_architectures_have_zero_fp32_flips(tmp_path, arch, quick_gelu):
    path = save_random_weights(arch, tmp_path / "w.pt", layout="a4d", quick_gelu=quick_gelu)
    bb = load_backbone(ModelSpec(arch=arch, weights=str(path), quick_gelu=quick_gelu))
    rep, _ = _export(bb, tmp_path / "out", int8="off", n=16)
    p = rep["parity"]["fp32"]
    assert p["decision_flips"] == 0 and p["uncertain_flips"] == 0, p
    assert p["max_abs_embedding"] < 1e-4 and p["max_abs_lambda"] < 1e-3


def test_cli_keys_train_calibrate_export(tmp_path, shapes_dataset, capsys):
    from a4d_edge.cli import main

    k = tmp_path / "k" / "demo"
    assert main(["keys", "new", str(k)]) == 0
    assert main(["train", "--dataset", str(shapes_dataset), "--out", str(tmp_path / "run"),
                 "--set", "model.arch='a4d-tiny'", "--set", "train.epochs=1", "--variant", "frozen_text"]) == 0
    rep = str(tmp_path / "run" / "train_report.json")
    assert main(["calibrate", "--dataset", str(shapes_dataset), "--train-report", rep, "--key", str(k),
                 "--out", str(tmp_path / "b" / "base.a4db")]) == 0
    assert (tmp_path / "b" / "base_reliability.png").is_file()
    capsys.readouterr()
    assert main(["export", "--train-report", rep, "--bundle", str(tmp_path / "b" / "base.a4db"), "--trusted",
                 str(k) + ".pub", "--out", str(tmp_path / "exp"), "--int8", "off", "--verify-images", "8"]) == 0
    out = capsys.readouterr().out
    assert "decision flips 0/" in out
    eng = InferenceEngine(tmp_path / "exp" / "model.onnx")
    assert eng.info.affordances[:2] == ("rollable", "stackable")
    # a bundle for another encoder is refused by export
    other = tmp_path / "other.pt"
    save_random_weights("a4d-tiny", other, seed=77)
    assert main(["export", "--arch", "a4d-tiny", "--weights", str(other), "--bundle", str(tmp_path / "b" / "base.a4db"),
                 "--trusted", str(k) + ".pub", "--out", str(tmp_path / "exp2")]) == 2
    assert not (tmp_path / "exp2" / "model.onnx").exists()


def test_fp16_weight_storage_keeps_exact_parity_and_halves_the_file(tmp_path):
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    axes = bb.axes(prompts_for(BASE_AFFORDANCES, "a photo of an object that is {word}"))
    full = export_fused(bb, axes, steep_tables(axes.k), ExportOptions(out=str(tmp_path / "a"), int8="off",
                        timing_repeats=2), images_for(bb, 16))
    bb2 = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    half = export_fused(bb2, axes, steep_tables(axes.k), ExportOptions(out=str(tmp_path / "b"), int8="off",
                        timing_repeats=2, weights_fp16=True), images_for(bb2, 16))
    assert half["parity"]["fp32"]["decision_flips"] == 0
    assert half["parity"]["fp32"]["max_abs_embedding"] < 1e-5
    assert half["fp16_weight_rounding"]["decisions"] == 16 * axes.k
    assert half["encoder_fingerprint"] != full["encoder_fingerprint"]  # the rounded weights are a new encoder
    assert half["size_bytes"]["fp32"] < 0.75 * full["size_bytes"]["fp32"]


def test_static_int8_for_a_cnn_is_calibrated_on_calib_crops_and_keeps_the_head_feedable(tmp_path, shapes_dataset):
    import onnx

    from a4d_edge.export.candidates import build_graphs
    from a4d_edge.export.crops import calibration_crops
    from a4d_edge.export.encoder import export_encoder
    from a4d_edge.export.graph import build_fused
    from a4d_edge.preprocess import normalize
    from a4d_edge.runtime.engine import Head

    bb = load_backbone(ModelSpec(arch="a4d-small-cnn", seed=1))
    calib = calibration_crops(str(shapes_dataset), bb.preprocess, 16)
    rep, axes = _export(bb, tmp_path / "exp", int8="auto", n=16, calib=calib)
    assert rep["calibration_crops"] == len(calib) and "calib crops" in rep["graph_notes"]["int8-static"]
    assert rep["gflops_by_op"]["Conv"] / rep["gflops_per_image"] > 0.9
    p = rep["parity"]["int8-static"]
    assert p["decisions"] == 16 * axes.k and 0 <= p["flip_rate"] <= 1
    assert rep["weight_bytes"]["int8-static"] < 0.4 * rep["weight_bytes"]["fp32"]  # int8 weights
    # the graph itself: QDQ inside the encoder, the head untouched and still fed
    enc = export_encoder(bb.model, bb.preprocess.size)
    graphs, _ = build_graphs(enc, lambda e, prec: build_fused(e, bb.preprocess, axes, steep_tables(axes.k),
                                                              fingerprint="f", precision=prec).SerializeToString(),
                             int8="auto", conv_share=1.0, calib_pixels=normalize(calib, bb.preprocess),
                             backends=("onnxruntime",))
    model = onnx.load_from_string(graphs["int8-static"])
    assert {"QuantizeLinear", "DequantizeLinear"} <= {n.op_type for n in model.graph.node}
    assert not [n.name for n in model.graph.node if n.op_type == "QuantizeLinear" and n.name.startswith("a4d/")]
    inputs, inits = {i.name for i in model.graph.input}, {t.name for t in model.graph.initializer}
    assert {"tau", "axis_pos", "axis_neg", "calib_x", "calib_y"} <= inputs & inits
    eng = InferenceEngine(graphs["int8-static"])
    assert eng.info.precision == "int8"
    sub = axes.select(axes.names[:3])
    out = eng.run(images_for(bb, 2), Head(sub, CalibrationTables.identity(3)), 0.1)
    assert out["lambda"].shape == (2, 3)


def test_bench_export_sensitivity_prints_the_scan_and_plots_it(shapes_dataset, tmp_path, capsys):
    from a4d_edge.cli import main

    png = tmp_path / "sens.png"
    common = ["bench", "export", "--arch", "a4d-tiny", "--verify-dataset", str(shapes_dataset), "--verify-images",
              "8", "--calib-images", "8", "--batches", "1", "--repeats", "2", "--no-peak", "--sensitivity", str(png)]
    assert main(common) == 0
    out = capsys.readouterr().out
    table = out[out.index("int8 sensitivity"):]
    assert "block 0" in table and "block 1" in table and "/64" in table  # 8 crops × 8 axes per row
    assert png.stat().st_size > 1000
    # refused before any work when no scan can run
    assert main([*common, "--no-int8"]) == 2
    assert "--sensitivity scans a transformer" in capsys.readouterr().err
