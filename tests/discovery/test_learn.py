import json

import numpy as np
import pytest
from learn_helpers import world

from a4d_edge import bundle
from a4d_edge.discovery.gate import GateConfig
from a4d_edge.discovery.learn import LearnConfig, learn_affordance
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.learning.data import LabelledSet, labelled_sets, object_folds, stratified_sample, stratified_split
from a4d_edge.learning.prototype import PrototypeConfig, PrototypeLearner, endpoints_for_rule
from a4d_edge.learning.text_learner import TextLearnerConfig
from a4d_edge.method import AxisSet, CalibrationTables, decide, l2_normalize, project
from a4d_edge.metrics import axis_metrics, constant_guess


@pytest.fixture(scope="module")
def data():
    return world()


def test_labelled_set_checks_and_normalises():
    z = np.array([[3.0, 4.0], [0.0, 2.0]])
    s = LabelledSet(z, [1, 0], ["a", "b"])
    assert np.allclose(np.linalg.norm(s.embeddings, axis=1), 1.0) and s.embeddings.dtype == np.float32
    with pytest.raises(ValueError, match="0 or 1"):
        LabelledSet(z, [2, 0], ["a", "b"])
    with pytest.raises(ValueError, match="object ids"):
        LabelledSet(z, [1, 0], ["a"])


def test_labelled_sets_from_a_label_matrix():
    z = np.eye(3, dtype=np.float32)
    sets = labelled_sets(z, np.array([[1, -1], [0, 1], [-1, 0]]), ["a", "b", "c"], ["x", "y"])
    assert sets["x"].object_ids == ["a", "b"] and list(sets["x"].labels) == [1, 0]
    assert sets["y"].object_ids == ["b", "c"] and list(sets["y"].labels) == [1, 0]


def test_split_is_by_object_and_stratified(data):
    d = data["new"]
    tr, ho = stratified_split(d.labels, d.object_ids, 0.3, seed=3)
    assert len(tr) + len(ho) == d.n and not set(tr) & set(ho)
    assert not {d.object_ids[i] for i in tr} & {d.object_ids[i] for i in ho}
    for c in (0, 1):
        frac = np.mean(d.labels[ho] == c) / np.mean(d.labels == c)
        assert 0.8 < frac * len(ho) / d.n / 0.3 < 1.25  # each class held out in about the asked share
    tr2, ho2 = stratified_split(d.labels, d.object_ids, 0.3, seed=3)
    assert np.array_equal(tr, tr2) and np.array_equal(ho, ho2)
    # tiny sets still hold out one object per class, never all of a class
    tr, ho = stratified_split(np.array([1, 1, 0, 0]), ["a", "b", "c", "d"], 0.1, seed=0)
    assert sorted(np.array([1, 1, 0, 0])[ho]) == [0, 1] and len(tr) == 2
    folds = object_folds(d.labels, d.object_ids, 3, seed=1)
    for f in range(3):
        inside = {d.object_ids[i] for i in np.flatnonzero(folds == f)}
        outside = {d.object_ids[i] for i in np.flatnonzero(folds != f)}
        assert inside and not inside & outside
        assert 0.2 < d.labels[folds == f].mean() < 0.6


def test_stratified_sample_is_balanced_and_one_crop_per_object(data):
    d = data["new"]
    idx = stratified_sample(d.labels, d.object_ids, 16, seed=0)
    assert len(idx) == 16 and d.labels[idx].sum() == 8
    assert len({d.object_ids[i] for i in idx}) == 16


def test_rule_endpoints_reproduce_the_decision_exactly():
    rng = np.random.default_rng(1)
    d = 24
    w = rng.normal(size=d)
    t, h = 0.17, 0.4
    anchor = rng.normal(size=d)
    pos, neg = endpoints_for_rule(w, t, h, anchor)
    axes = AxisSet(("a",), pos[None], neg[None])  # not unit norm: AxisSet takes them as given
    assert not np.allclose(np.linalg.norm(pos), 1.0)
    z = l2_normalize(rng.normal(size=(2000, d)))
    lam = project(z, axes)[:, 0].astype(np.float64)
    margin = z.astype(np.float64) @ w - t
    want = 0.5 + margin / (2 * h)
    assert np.max(np.abs(lam - want)) < 1e-5
    clear = np.abs(margin) > 1e-4
    assert np.array_equal(decide(lam)[clear], (margin > 0)[clear])
    # λ is 0 and 1 at the endpoints, ½ on the threshold
    ends = project(np.stack([neg, pos]), axes)[:, 0]
    assert np.allclose(ends, [0.0, 1.0], atol=1e-5)
    on = z[:5] - ((z[:5].astype(np.float64) @ w - t) / (w @ w))[:, None] * w
    assert np.allclose(project(on.astype(np.float32), axes)[:, 0], 0.5, atol=1e-5)


@pytest.mark.parametrize("method", ["centroid_unit", "centroid", "lda", "logreg"])
def test_prototype_lambda_is_its_decision_function(data, method):
    d = data["new"]
    train = d.subset(stratified_sample(d.labels, d.object_ids, 16, seed=2))
    learner = PrototypeLearner(PrototypeConfig(method=method))
    rule = learner.fit_rule(train, "new")
    axes = learner.fit_axis("new", train)
    lam = project(d.embeddings, axes)[:, 0]
    f = rule.decision_function(d.embeddings)
    clear = np.abs(f) > 1e-5 * max(1.0, rule.h)
    assert clear.mean() > 0.99
    assert np.array_equal(decide(lam)[clear], (f > 0)[clear])
    assert np.max(np.abs(lam - rule.expected_lambda(d.embeddings))) < 1e-4


def _mean_ba(data, method, shots, seeds=12):
    d = data["new"]
    out = []
    for s in range(seeds):
        idx = stratified_sample(d.labels, d.object_ids, shots, seed=s)
        drawn = {d.object_ids[i] for i in idx}
        test = d.subset([i for i, o in enumerate(d.object_ids) if o not in drawn])
        ax = PrototypeLearner(PrototypeConfig(method=method)).fit_axis("new", d.subset(idx))
        out.append(axis_metrics(ax, "new", test))
    return np.mean([m["balanced_accuracy"] for m in out]), np.mean([m["accuracy"] for m in out]), test


def test_sixteen_labels_beat_a_constant_guess_by_far(data):
    ba, acc, test = _mean_ba(data, PrototypeConfig().method, 16)
    const = constant_guess(test.labels)
    assert ba > 0.78 and acc > const["accuracy"] + 0.15


def test_default_method_beats_the_plain_centroids(data):
    # on anisotropic embeddings the regularised direction pays off, more so with more labels
    for shots, margin in ((16, 0.0), (32, 0.01)):
        ba_default, _, _ = _mean_ba(data, PrototypeConfig().method, shots)
        ba_plain, _, _ = _mean_ba(data, "centroid_unit", shots)
        assert ba_default > ba_plain + margin, (shots, ba_default, ba_plain)


def test_shrinking_toward_a_good_zero_shot_axis_helps_with_four_labels(data):
    d = data["new"]
    prior = PrototypeLearner().fit_axis("new", d)  # stands in for a text axis that already points the right way
    plain, shrunk = [], []
    for s in range(12):
        idx = stratified_sample(d.labels, d.object_ids, 4, seed=s)
        drawn = {d.object_ids[i] for i in idx}
        test = d.subset([i for i, o in enumerate(d.object_ids) if o not in drawn])
        for out, k in ((plain, 0.0), (shrunk, 8.0)):
            cfg = PrototypeConfig(method="centroid", prior_strength=k)
            ax = PrototypeLearner(cfg, zero_shot=prior).fit_axis("new", d.subset(idx))
            out.append(axis_metrics(ax, "new", test)["balanced_accuracy"])
    assert np.mean(shrunk) > np.mean(plain) + 0.02


def _previous(data):
    old = data["old"]
    ax = PrototypeLearner().fit_axis("old", old)
    return ax, CalibrationTables.identity(1)


def test_learn_affordance_prototype_end_to_end_and_bundle(data, tmp_path):
    prev_axes, prev_tables = _previous(data)
    d = data["new"]
    few = d.subset(stratified_sample(d.labels, d.object_ids, 32, seed=4))
    old = data["old"].subset(np.arange(0, 200))
    cfg = LearnConfig(learner="prototype", min_labels=16)
    cand = learn_affordance("new", {"new": few, "old": old}, config=cfg, previous_axes=prev_axes,
                            previous_tables=prev_tables)
    assert cand.accepted, cand.reasons
    assert cand.verdict == "accepted" and "accepted" in cand.evidence
    assert cand.axes.names == ("old", "new") and cand.tables.k == 2
    assert np.array_equal(cand.axes.axis_pos[0], prev_axes.axis_pos[0])  # the old axis is untouched
    assert [p.name for p in cand.prompts] == ["old", "new"]
    f = json.loads(json.dumps(cand.figures))
    ev = f["gate"]["per_affordance"]["new"]["evidence"]
    assert ev["crops"] == few.n and ev["pos_objects"] + ev["neg_objects"] == len(set(few.object_ids))
    act = f["gate"]["per_affordance"]["new"]["acting"]
    assert act["balanced_accuracy"] >= act["lower"] >= 0.6  # the bound the gate needed, below the point figure
    assert f["gate"]["per_affordance"]["new"]["after"]["balanced_accuracy"] == act["balanced_accuracy"]
    # the table was fitted on λ (unclipped), so every robot computes η = iso(λ) the same way
    assert cand.calibration["input"] == "lambda"
    key = SigningKey.generate("test")
    b = bundle.build(**cand.bundle_kwargs(), encoder_fingerprint="f" * 64, version=2, key=key, lineage="disc")
    trusted = TrustedKeys([key.public])
    back = bundle.verify(b.pack(), trusted, expect_fingerprint="f" * 64, expect_dim=32, active_version=1)
    assert np.array_equal(back.axes.axis_pos, cand.axes.axis_pos)
    assert back.manifest["discovery"]["gate"]["accepted"] is True
    # too few labels: no learning, a reason instead
    tiny = learn_affordance("new", {"new": few.subset(np.arange(10))}, config=cfg)
    assert tiny.verdict == "insufficient_evidence" and tiny.axes is None and "10 labels" in tiny.reasons[0]


# ---------------------------------------------------------------- text learner (torch)

def _prompts(names):
    from a4d_edge.vocabulary import AffordancePrompt

    return [AffordancePrompt.default(n) for n in names]


@pytest.mark.torch
def test_text_learner_trains_only_the_text_tower(tiny_backbone):
    import torch

    from a4d_edge.learning.text_learner import TextLearner

    bb = tiny_backbone()
    sets = world(n_obj=80, d=bb.embed_dim, seed=5, views=1)
    new = sets["new"].subset(stratified_sample(sets["new"].labels, sets["new"].object_ids, 16, 0))
    prompts = _prompts(["graspable", "traversable"])
    before = {k: v.clone() for k, v in bb.model.state_dict().items()}
    cfg = TextLearnerConfig(steps=12, lr=2e-3, replay_per_affordance=8, seed=7)
    learner = TextLearner(bb, prompts, cfg, replay={"graspable": sets["old"]})
    fit = learner.fit("traversable", new)
    assert fit.log["loss_end"] < fit.log["loss_start"]
    assert fit.log["loss"][-1] < fit.log["loss"][0]
    assert fit.log["examples"] == {"traversable": {"n": 16, "n_pos": 8}, "graspable": {"n": 8, "n_pos": 4}}
    after = fit.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(not k.startswith("visual.") for k in changed)
    assert "logit_scale" not in changed
    assert all(torch.equal(before[k], after[k]) for k in before if k.startswith("visual."))
    assert fit.log["encoder_fingerprint"] == bb.encoder_fingerprint()
    # the backbone handed in is untouched; the trained copy gives different text axes
    assert all(torch.equal(before[k], v) for k, v in bb.model.state_dict().items())
    assert fit.axes.names == ("graspable", "traversable")
    assert not np.allclose(fit.axes.axis_pos, bb.axes(prompts).axis_pos)
    assert np.allclose(np.linalg.norm(fit.axes.axis_pos, axis=1), 1.0, atol=1e-5)
    # same seed, same result, bit for bit
    again = TextLearner(bb, prompts, cfg, replay={"graspable": sets["old"]}).fit("traversable", new)
    assert again.log["loss"] == fit.log["loss"]
    assert np.array_equal(again.axes.axis_pos, fit.axes.axis_pos)
    assert np.array_equal(again.axes.axis_neg, fit.axes.axis_neg)


@pytest.mark.torch
def test_learn_affordance_with_the_text_learner(tiny_backbone):
    bb = tiny_backbone()
    sets = world(n_obj=120, d=bb.embed_dim, seed=6, views=1)
    prompts = _prompts(["graspable"])
    prev_axes = bb.axes(prompts)
    new = sets["new"].subset(stratified_sample(sets["new"].labels, sets["new"].object_ids, 24, 0))
    cfg = LearnConfig(learner="text", min_labels=16, text=TextLearnerConfig(steps=25, lr=3e-3, seed=1),
                      gate=GateConfig(max_drop_points=100.0, min_objects_per_class=3)
                      )  # a random text tower: forgetting is not the point here
    cand = learn_affordance("traversable", {"traversable": new, "graspable": sets["old"]}, config=cfg,
                            previous_axes=prev_axes, previous_tables=CalibrationTables.identity(1),
                            previous_prompts=prompts, backbone=bb)
    assert cand.learner == "text" and cand.model is not None
    assert cand.axes.names == ("graspable", "traversable") and cand.tables.k == 2
    g = cand.figures["gate"]["per_affordance"]
    assert set(g) == {"graspable", "traversable"} and "after" in g["graspable"]
    assert cand.figures["training"]["encoder_fingerprint"] == bb.encoder_fingerprint()
    assert "cross-fitting" in cand.figures["calibration"]["traversable"]
    json.dumps(cand.figures)
    # the tokens update leaves graspable bit for bit: its table is kept and no forgetting check can fail
    assert cfg.text.update == "tokens"
    np.testing.assert_array_equal(cand.axes.axis_pos[0], prev_axes.axis_pos[0])
    assert "graspable" not in cand.figures["calibration"]
    assert g["graspable"]["before_source"].startswith("the running axis (unchanged")
    assert not any(r.startswith("forgetting") for r in cand.reasons), cand.reasons
