import json

import numpy as np
from learn_helpers import world

from a4d_edge.discovery.fewshot import format_table, measure_fewshot
from a4d_edge.learning.prototype import PrototypeLearner


def test_fewshot_curve_on_synthetic_embeddings():
    d = world(n_obj=200, seed=2, views=1)["new"]
    zero_shot = PrototypeLearner().fit_axis("new", d.subset(np.arange(0, 200, 7)))  # some earlier axis
    res = measure_fewshot(d.embeddings, d.labels, d.object_ids, shots=(4, 16), learners=("prototype", "text",
                          "prototype:centroid_unit"), seeds=3, name="new", zero_shot_axes=zero_shot)
    json.dumps(res)
    assert any("text learner skipped" in n for n in res["notes"])   # no backbone given
    rows = {(r["learner"], r["shots"]): r for r in res["results"]}
    assert set(rows) == {("prototype", 4), ("prototype", 16), ("prototype:centroid_unit", 4),
                         ("prototype:centroid_unit", 16)}
    assert rows[("prototype", 16)]["n_train"] == 16 and rows[("prototype", 16)]["accuracy"]["n"] == 3
    assert rows[("prototype", 16)]["balanced_accuracy"]["mean"] > 0.75
    assert rows[("prototype", 16)]["n_test"] == 200 - 16  # every crop of the objects not drawn
    base = {(r["learner"], r["shots"]): r for r in res["baselines"]}
    assert base[("constant", 16)]["balanced_accuracy"]["mean"] == 0.5
    assert ("zero_shot", 4) in base
    table = format_table(res)
    assert "| prototype |" in table and "constant guess" in table and "zero-shot axis" in table


def test_a_shot_count_that_uses_up_a_class_is_skipped_not_reported():
    """With 6 positive objects, drawing 8 positives leaves none to test: no row, a note instead."""
    rng = np.random.default_rng(0)
    n = 60
    labels = np.zeros(n, dtype=np.int64)
    labels[:6] = 1
    emb = rng.normal(size=(n, 8)) + labels[:, None] * 2.0
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    res = measure_fewshot(emb, labels, [f"o{i}" for i in range(n)], shots=(4, 16), learners=("prototype",),
                          seeds=2, name="rare")
    shots = {r["shots"] for r in res["results"]}
    assert shots == {4}, res["results"]  # 4 draws 2 positives (4 left); 16 draws all 6
    assert any("16 shots" in note and "left to test" in note for note in res["notes"])
    assert all(b["shots"] == 4 for b in res["baselines"])  # no constant guess of 1.0 on a one-class test set
