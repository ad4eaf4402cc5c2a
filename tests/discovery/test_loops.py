"""`a4d-edge eval loops`: the real peer learning on a labelled dataset, pushes scored on objects never labelled.

A dataset of random images through the toy fused graph (real onnxruntime), labels from a
hidden linear rule on its embeddings (signal) or from a coin (no signal); the base bundle
is the toy graph's head without the new affordance.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from a4d_edge import bundle as B
from a4d_edge.dataset import Record, append_records, write_meta
from a4d_edge.keys import SigningKey
from a4d_edge.method import l2_normalize
from a4d_edge.preprocess import load_image, prepare
from a4d_edge.runtime.engine import InferenceEngine
from helpers.toy import TOY_GRAPH, toy_head

pytest.importorskip("sklearn")

NEW = "traversable"


def _world(root, labels_from, n_objects=120, views=2, seed=0):
    """Objects as random images (views: the same image with a little noise); labels by ``labels_from``."""
    rng = np.random.default_rng(seed)
    eng = InferenceEngine(TOY_GRAPH, threads=1)
    (root / "images").mkdir(parents=True)
    recs, embs = [], []
    for o in range(n_objects):
        base = rng.integers(0, 256, (32, 32, 3), dtype=np.uint8)
        for v in range(views):
            img = np.clip(base.astype(int) + rng.integers(-6, 7, base.shape), 0, 255).astype(np.uint8)
            rel = f"images/o{o:03d}_v{v}.png"
            cv2.imwrite(str(root / rel), img[:, :, ::-1])
            if v == 0:
                x = prepare(load_image(root / rel), eng.info.preprocess)[None]
                embs.append(eng.run(x, None, 0.1)["embedding"][0])
    labels = labels_from(np.stack(embs), rng)
    for o in range(n_objects):
        recs += [Record(f"images/o{o:03d}_v{v}.png", NEW, int(labels[o]), "thing", "train", f"o{o:03d}")
                 for v in range(views)]
    write_meta(root, {"affordances": [NEW], "synthetic": True})
    append_records(root, recs)
    return root


def _base(tmp_path):
    key = SigningKey.generate("loops test")
    key.save(tmp_path / "k")
    axes, tables = toy_head()
    fp = InferenceEngine(TOY_GRAPH, threads=1).info.fingerprint
    b = B.build(axes, tables, prompts=None, encoder_fingerprint=fp, version=1, key=key, lineage="base")
    B.write(b, tmp_path / "base.a4db")
    return tmp_path / "base.a4db", tmp_path / "k.pub"


def _rule(z, rng):
    w = l2_normalize(np.random.default_rng(42).normal(size=z.shape[1]))
    s = z @ w
    return (s > np.quantile(s, 0.6)).astype(int)


def test_pushes_are_scored_on_objects_the_peer_never_labelled(tmp_path):
    from a4d_edge.discovery.loops import LoopsOptions, format_loops, run_loops

    ds = _world(tmp_path / "world", _rule)
    bundle, pub = _base(tmp_path)
    res = run_loops(LoopsOptions(dataset=str(ds), model=str(TOY_GRAPH), bundle=str(bundle), trusted=[str(pub)],
                                 affordance=NEW, loops=2, threads=1), progress=False)
    assert len(res["loops"]) == 2
    for r in res["loops"]:
        assert r["seen_objects"] + r["never_labelled_objects"] == 120 and r["verdicts"]
        for p in r["pushes"]:
            nl = p["never_labelled"]
            assert nl["pos_objects"] + nl["neg_objects"] == r["never_labelled_objects"]
            assert nl["balanced_accuracy"] >= p["gate_lower"], p  # the bound holds where nobody labelled
    assert any(r["pushes"] for r in res["loops"]), res["loops"]
    table = format_loops(res)
    assert "| 0 |" in table and "of 2 loops pushed" in table


def test_labels_without_signal_are_not_pushed(tmp_path):
    from a4d_edge.discovery.loops import LoopsOptions, run_loops

    ds = _world(tmp_path / "world", lambda z, rng: rng.integers(0, 2, len(z)))
    bundle, pub = _base(tmp_path)
    res = run_loops(LoopsOptions(dataset=str(ds), model=str(TOY_GRAPH), bundle=str(bundle), trusted=[str(pub)],
                                 affordance=NEW, loops=3, threads=1), progress=False)
    assert not any(r["pushes"] for r in res["loops"])
    assert any(v["verdict"] == "rejected" for r in res["loops"] for v in r["verdicts"])
