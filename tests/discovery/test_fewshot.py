import json

import numpy as np
from learn_helpers import world

from a4d_edge.discovery.fewshot import format_table, measure_fewshot
from a4d_edge.discovery.learn import PrototypeLearner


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
