"""``a4d-edge bench dedup``: a pass of crops with object ids through the forwarder's Dedup, per rule."""

import json

import cv2
import numpy as np
import pytest

from a4d_edge.bench.dedup import run_dedup_bench, run_rule
from a4d_edge.cli import main
from a4d_edge.dataset import Record, append_records, write_meta
from helpers.toy import TOY_GRAPH

pytestmark = pytest.mark.lean


def dataset(root, n_objects=8, views=2, same_pixels=False):
    (root / "images").mkdir(parents=True)
    recs = []
    for o in range(n_objects):
        for v in range(views):
            rng = np.random.default_rng(0 if same_pixels else 100 * o + v)
            img = cv2.GaussianBlur(rng.integers(0, 256, (48, 64, 3), dtype=np.uint8), (0, 0), 2)
            name = f"images/o{o}_v{v}.png"
            cv2.imwrite(str(root / name), img)
            recs.append(Record(image=name, affordance="graspable", label=0, object_class="thing",
                               split="calib" if o < 2 else "test_A", object_id=f"o{o}"))
    write_meta(root, {"affordances": ["graspable"], "split_letters": "paper", "seen_affordances": ["graspable"],
                      "unseen_affordances": [], "seen_classes": ["thing"], "unseen_classes": []})
    append_records(root, recs)
    return root


def test_merges_are_counted_against_the_object_actually_matched():
    ids = [f"o{i // 2}" for i in range(8)]  # four objects, two views each
    same = [np.zeros((8, 8, 3), np.uint8)] * 8  # every crop the same pixels
    emb = np.ones((8, 4), np.float32)
    kw = dict(window_s=10.0, max_items=256, interval_s=0.1)
    px = run_rule(ids, same, emb, use_ids=False, threshold=None, graph_cosine=None, **kw)
    assert (px["forwarded"], px["dropped_duplicate"], px["merges"], px["objects_lost"]) == (1, 7, 6, 3)
    assert px["dropped_by_rule"] == {"image_hash": 7} and px["embedding_threshold"] is None
    by_id = run_rule(ids, same, emb, use_ids=True, threshold=None, graph_cosine=None, **kw)
    assert (by_id["forwarded"], by_id["dropped_duplicate"], by_id["merges"], by_id["objects_lost"]) == (4, 4, 0, 0)
    short = run_rule(ids, same, emb, use_ids=True, threshold=None, graph_cosine=None, window_s=0.05,
                     max_items=256, interval_s=0.1)
    assert short["forwarded"] == 8  # every earlier crop left the window before the next came


def test_bench_dedup_on_a_dataset_with_the_toy_graph(tmp_path, capsys):
    ds = dataset(tmp_path / "ds")
    r = run_dedup_bench(TOY_GRAPH, ds, window_s=10.0, max_items=256, interval_s=0.1, measure_split="calib")
    assert r["left_out_objects"] == 2 and r["graph_dedup_cosine"] is None
    for name, x in r["rules"].items():
        assert x["crops"] == 12 and x["objects"] == 6, name
        assert x["forwarded"] + x["dropped_duplicate"] == x["crops"] and 0 <= x["merges"] <= x["dropped_duplicate"]
        assert sum(x["dropped_by_rule"].values()) == x["dropped_duplicate"]
    assert r["rules"]["ids"]["forwarded"] == 6 and r["rules"]["ids"]["merges"] == 0
    assert r["rules"]["pixels"]["dropped_duplicate"] == 0  # no embedding rule without the graph's threshold
    assert r["rules"]["old"]["embedding_threshold"] == 0.97
    assert main(["bench", "dedup", "--dataset", str(ds), "--model", str(TOY_GRAPH), "--json"]) == 0
    out = capsys.readouterr().out
    assert "merges" in out and json.loads(out[out.index("{"):])["rules"]["ids"]["merges"] == 0
