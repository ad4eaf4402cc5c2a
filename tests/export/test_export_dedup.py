"""The export measures the embedding's same-object vs different-object cosines and stores the
dedup threshold they validate in the graph's metadata (a4d.dedup_cosine, export/dedup.py)."""

import argparse

import cv2
import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec, load_backbone
from a4d_edge.contract import META_DEDUP_COSINE
from a4d_edge.dataset import Record, append_records, write_meta
from a4d_edge.dedup_threshold import measure, pair_cosines
from a4d_edge.export.dedup import object_crops
from a4d_edge.export.pipeline import ExportOptions, export_fused
from a4d_edge.method import CalibrationTables
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.runtime.forward import graph_dedup_cosine
from a4d_edge.synthetic import SHAPES, draw
from a4d_edge.train.trainer import prompts_for
from a4d_edge.vocabulary import BASE_AFFORDANCES

pytestmark = pytest.mark.torch


def multiview_dataset(root, n_objects=14, views=3, seed=0):
    """Objects seen several times: one drawing each, shifted and re-noised per view."""
    (root / "images").mkdir(parents=True)
    records = []
    for o in range(n_objects):
        base = draw(SHAPES[o % len(SHAPES)], bool(o % 2), np.random.default_rng(seed * 1000 + o), 64)
        for v in range(views):
            rng = np.random.default_rng(seed * 1000 + o * 10 + v + 1)
            img = np.roll(base, tuple(int(x) for x in rng.integers(-3, 4, 2)), axis=(0, 1))
            img = np.clip(img.astype(np.int16) + rng.integers(-6, 7, img.shape), 0, 255).astype(np.uint8)
            name = f"images/o{o:02d}_v{v}.png"
            cv2.imwrite(str(root / name), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            records.append(Record(image=name, affordance="graspable", label=o % 2, object_class=SHAPES[o % 5],
                                  split="calib" if o < 2 else "test_A", object_id=f"o{o:02d}"))
    write_meta(root, {"affordances": ["graspable"], "split_letters": "paper", "seen_affordances": ["graspable"],
                      "unseen_affordances": [], "seen_classes": list(SHAPES), "unseen_classes": []})
    append_records(root, records)
    return root


def _export(bb, out, dedup_set):
    axes = bb.axes(prompts_for(BASE_AFFORDANCES, "a photo of an object that is {word}"))
    crops = dedup_set[0] if dedup_set else object_crops_for(bb)
    return export_fused(bb, axes, CalibrationTables.identity(axes.k),
                        ExportOptions(out=str(out), int8="off", timing_repeats=3, backends=("onnxruntime",)),
                        crops[:8], dedup_set=dedup_set)


def object_crops_for(bb):
    from a4d_edge.preprocess import prepare
    from a4d_edge.synthetic import shape_images

    return np.stack([prepare(im, bb.preprocess) for im in shape_images(8, 64)])


def test_export_stores_the_threshold_that_keeps_99_percent_of_different_objects_apart(tmp_path):
    ds = multiview_dataset(tmp_path / "ds")
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    crops, ids = object_crops(str(ds), bb.preprocess, max_objects=64)
    assert len(crops) == 12 * 3 and sorted(set(ids)) == [f"o{o:02d}" for o in range(2, 14)]  # calib left out
    rep = _export(bb, tmp_path / "out", (crops, ids))
    d = rep["dedup"]
    thr = d["threshold"]
    assert thr is not None, d
    eng = InferenceEngine(tmp_path / "out" / "model.onnx")
    assert eng.metadata[META_DEDUP_COSINE] == repr(thr) and graph_dedup_cosine(eng.metadata) == thr
    # the figures again, from the shipped graph's own embeddings
    same, diff = pair_cosines(eng.run(crops)["embedding"], ids)
    assert d["same_object"]["n"] == len(same) == 12 * 3 and d["different_object"]["n"] == len(diff)
    k = int(np.floor(0.01 * len(diff)))
    assert np.sum(diff >= np.float32(thr)) <= k < np.sum(diff >= np.float32(thr - 2e-6))  # at most 1 %, and the least
    assert d["same_pairs_caught"] == pytest.approx(float(np.mean(same >= np.float32(thr))), abs=1e-6)
    assert d["different_pairs_merged"] <= 0.01 and 0 <= d["window_merge_rate"] <= 1
    saved = (tmp_path / "out" / "export_report.json").read_text()
    assert '"dedup"' in saved and repr(thr)[:6] in saved


def test_without_object_crops_or_enough_pairs_no_threshold_is_stored(tmp_path):
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    rep = _export(bb, tmp_path / "plain", None)
    assert rep["dedup"] is None
    eng = InferenceEngine(tmp_path / "plain" / "model.onnx")
    assert META_DEDUP_COSINE not in eng.metadata and graph_dedup_cosine(eng.metadata) is None
    # one view per object: no same-object pairs, nothing validated
    r = measure(np.random.default_rng(0).normal(size=(40, 8)), [f"o{i}" for i in range(40)])
    assert r["threshold"] is None and "same-object" in r["why"]
    # different objects identical beyond 1 % of pairs: no cosine ≤ 1 separates them
    e = np.ones((30, 8))
    r = measure(e, [f"o{i // 2}" for i in range(30)])
    assert r["threshold"] is None and "identical" in r["why"]


def test_export_cli_measures_on_the_verify_dataset(tmp_path):
    from a4d_edge.export.cli import _dedup_crops

    ds = multiview_dataset(tmp_path / "ds", n_objects=6)
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=2))
    crops, ids = _dedup_crops(argparse.Namespace(verify_dataset=str(ds), dedup_objects=3), bb.preprocess)
    assert len(set(ids)) == 3 and len(crops) == 9
    assert _dedup_crops(argparse.Namespace(verify_dataset=str(ds), dedup_objects=0), bb.preprocess) is None
    assert _dedup_crops(argparse.Namespace(verify_dataset=None, dedup_objects=64), bb.preprocess) is None


def test_export_command_writes_the_threshold_and_says_so(tmp_path, capsys):
    from a4d_edge.cli import main

    ds = multiview_dataset(tmp_path / "ds")
    out = tmp_path / "exp"
    assert main(["export", "--arch", "a4d-tiny", "--seed", "2", "--random-weights", "--out", str(out),
                 "--int8", "off", "--backends", "onnxruntime", "--verify-images", "8",
                 "--verify-dataset", str(ds)]) == 0
    printed = capsys.readouterr().out
    thr = graph_dedup_cosine(InferenceEngine(out / "model.onnx").metadata)
    assert thr is not None and f"dedup on 36 crops of 12 objects: cosine {thr}" in printed, printed
    assert "-> a4d.dedup_cosine" in printed
