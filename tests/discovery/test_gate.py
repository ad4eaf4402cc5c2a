"""The gate's statistics and verdicts (a4d_edge/discovery/gate.py), on synthetic embeddings.

The claims under test are the gate's promises, each checked from outside: a candidate
learnt from labels that carry no signal is never pushed, however many times it is
tried; a refit that is worse on objects it never saw is refused; a table that can never
leave the uncertain band is refused as ``never_decides``; too few objects is a verdict
of its own.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from learn_helpers import world

from a4d_edge.discovery.gate import (
    ACCEPTED,
    INSUFFICIENT,
    REJECTED,
    GateConfig,
    alpha_for_look,
    balanced_lower_bound,
    balanced_with_bound,
    best_possible_lower_bound,
    paired_lower_bound,
    table_decides,
    wilson_bounds,
    z_value,
)
from a4d_edge.discovery.learn import LearnConfig, learn_affordance
from a4d_edge.errors import ConfigError
from a4d_edge.learning.data import LabelledSet, stratified_sample
from a4d_edge.learning.prototype import PrototypeLearner
from a4d_edge.method import AxisSet, CalibrationTables, calibrate, project


@pytest.fixture(scope="module")
def data():
    return world(n_obj=400)


def _draw(d: LabelledSet, n: int, seed: int) -> LabelledSet:
    return d.subset(stratified_sample(d.labels, d.object_ids, n, seed, balance="proportional"))


def _fresh_balanced(axes: AxisSet, tables: CalibrationTables, name: str, d: LabelledSet, keep) -> float:
    """Balanced accuracy of η > ½ on the objects in ``keep`` (never labelled for the candidate)."""
    idx = [i for i, o in enumerate(d.object_ids) if o in keep]
    eta = calibrate(project(d.embeddings[idx], axes), tables)[:, axes.names.index(name)]
    y = d.labels[idx].astype(bool)
    pred = eta > 0.5
    return 0.5 * (pred[y].mean() + (~pred[~y]).mean())


# ---------------------------------------------------------------- bounds

def test_wilson_and_balanced_bounds_behave_like_bounds():
    z = z_value(0.05)
    assert z == pytest.approx(1.6449, abs=1e-4)
    lo, hi = wilson_bounds(0.8, 20, z)
    assert 0.6 < lo < 0.8 < hi < 0.95
    # all right on n objects: the bound grows with n but never reaches 1
    bounds = [best_possible_lower_bound(n, n, 0.05) for n in (3, 6, 12, 48)]
    assert bounds == sorted(bounds) and bounds[-1] < 1.0 and bounds[0] < 0.75
    # below the point figure, above Bonferroni's sum of one-sided bounds
    l1, _ = wilson_bounds(0.85, 12, z_value(0.025))
    l0, _ = wilson_bounds(0.8, 15, z_value(0.025))
    mover = balanced_lower_bound(0.85, 12, 0.8, 15, z)
    assert (l1 + l0) / 2 < mover < 0.825
    # by object: ten crops of one object count once
    correct = np.array([1] * 10 + [0, 1, 0, 1])
    labels = np.array([1] * 10 + [1, 1, 0, 0])
    objs = ["a"] * 10 + ["b", "c", "d", "e"]
    r = balanced_with_bound(correct, labels, objs, 0.05)
    assert r["pos_objects"] == 3 and r["neg_objects"] == 2
    assert r["pos_recall"] == pytest.approx(2 / 3) and r["neg_recall"] == pytest.approx(0.5)


def test_looks_together_spend_at_most_alpha():
    levels = [alpha_for_look(0.05, j) for j in range(1, 40)]
    assert sum(levels) < 0.05 and levels == sorted(levels, reverse=True)
    with pytest.raises(ValueError):
        alpha_for_look(0.05, 0)


def test_paired_bound_is_zero_for_identical_decisions_and_positive_for_a_clear_gain():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, 200)
    objs = [f"o{i}" for i in range(200)]
    same = rng.random(200) < 0.7
    p = paired_lower_bound(same, same, labels, objs, 0.05)
    assert p["delta"] == 0.0 and p["lower"] == 0.0
    better = same | (rng.random(200) < 0.6)
    p = paired_lower_bound(better, same, labels, objs, 0.05, seed=3)
    assert p["delta"] > 0.1 and p["lower"] > 0
    assert p == paired_lower_bound(better, same, labels, objs, 0.05, seed=3)  # seeded: the same bound every time
    worse = paired_lower_bound(same, better, labels, objs, 0.05)
    assert worse["lower"] < 0 and worse["upper"] < 0


def test_tables_that_never_decide_are_recognised():
    assert not table_decides(np.array([0.212, 0.212], np.float32), 0.1)[0]  # flat
    ok, why = table_decides(np.array([0.125, 0.5, 0.556], np.float32), 0.1)  # a table that looks decisive and is not
    assert not ok and "present" in why and "absent" in why
    ok, why = table_decides(np.array([0.0, 0.6], np.float32), 0.1)
    assert not ok and "present" in why and "absent" not in why
    assert table_decides(np.array([0.05, 0.5, 0.95], np.float32), 0.1)[0]


def test_gate_config_names_the_bad_key():
    with pytest.raises(ConfigError, match="learn.gate.alpha"):
        GateConfig(alpha=0.7)
    with pytest.raises(ConfigError, match="min_balanced_accuracy"):
        GateConfig(min_balanced_accuracy=0.3)


# ---------------------------------------------------------------- verdicts

def test_signal_is_accepted_and_holds_on_objects_never_labelled(data):
    d = data["new"]
    few = _draw(d, 48, seed=1)
    cand = learn_affordance("new", {"new": few}, tau=0.1)
    assert cand.verdict == ACCEPTED, cand.reasons
    act = cand.figures["gate"]["per_affordance"]["new"]["acting"]
    fresh = set(d.object_ids) - set(few.object_ids)
    assert len(fresh) > 300
    assert _fresh_balanced(cand.axes, cand.tables, "new", d, fresh) >= act["lower"]
    json.dumps(cand.figures)


def test_labels_without_signal_are_never_pushed_in_20_tries(data):
    d = data["new"]
    rng = np.random.default_rng(11)
    verdicts = []
    for draw in range(20):
        few = _draw(d, 16 + 4 * draw, seed=100 + draw)
        noise = LabelledSet(few.embeddings, rng.integers(0, 2, few.n), few.object_ids)
        verdicts.append(learn_affordance("new", {"new": noise}, tau=0.1, look=1 + draw % 4).verdict)
    assert ACCEPTED not in verdicts
    assert set(verdicts) <= {REJECTED, INSUFFICIENT} and REJECTED in verdicts


def test_too_few_objects_is_insufficient_evidence_and_spends_no_look(data):
    d = data["new"]
    pos = [i for i in range(d.n) if d.labels[i] == 1][:6]   # 3 objects (2 views each)
    neg = [i for i in range(d.n) if d.labels[i] == 0][:30]
    cand = learn_affordance("new", {"new": d.subset(pos + neg)}, tau=0.1)
    assert cand.verdict == INSUFFICIENT and cand.axes is None
    assert cand.figures["gate"]["look"] == 0
    assert any("3 objects with a positive label" in r for r in cand.reasons), cand.reasons
    # enough objects per class, but too few for even a perfect candidate to clear the bound at look 8
    few = _draw(d, 16, seed=2)
    late = learn_affordance("new", {"new": few}, tau=0.1, config=LearnConfig(), look=8)
    assert late.verdict == INSUFFICIENT and "even a candidate right on all" in late.reasons[0]


def test_a_table_that_never_decides_is_refused_with_never_decides(data):
    d = data["new"]
    few = _draw(d, 32, seed=3)
    same = LabelledSet(np.repeat(few.embeddings[:1], few.n, 0) + 0.0, few.labels, few.object_ids)
    cand = learn_affordance("new", {"new": same}, tau=0.1)
    assert cand.verdict == REJECTED
    assert any(r.startswith("never_decides: new:") for r in cand.reasons), cand.reasons


def test_each_look_is_stricter(data):
    d = data["new"]
    few = _draw(d, 40, seed=5)
    first = learn_affordance("new", {"new": few}, tau=0.1, look=1).figures["gate"]["per_affordance"]["new"]
    third = learn_affordance("new", {"new": few}, tau=0.1, look=3).figures["gate"]["per_affordance"]["new"]
    assert third["alpha"] == first["alpha"] / 4
    assert third["acting"]["lower"] < first["acting"]["lower"]
    assert third["acting"]["balanced_accuracy"] == first["acting"]["balanced_accuracy"]


def test_a_refit_worse_on_fresh_objects_is_refused_and_a_better_one_accepted(data):
    d = data["new"]
    strong = PrototypeLearner().fit_axis("new", d.subset(np.arange(0, 400)))  # 200 objects
    t = CalibrationTables.from_knots([(np.array([0.3, 0.7], np.float32), np.array([0.0, 1.0], np.float32))])
    refit_data = _draw(LabelledSet(d.embeddings[400:], d.labels[400:], d.object_ids[400:]), 96, seed=7)
    rng = np.random.default_rng(0)
    flip = rng.random(refit_data.n) < 0.3
    noisy = LabelledSet(refit_data.embeddings, np.where(flip, 1 - refit_data.labels, refit_data.labels),
                        refit_data.object_ids)
    worse = learn_affordance("new", {"new": noisy}, previous_axes=strong, previous_tables=t, tau=0.1)
    assert worse.verdict == REJECTED
    assert any(r.startswith("paired_gain: new:") for r in worse.reasons), worse.reasons
    fig = worse.figures["gate"]["per_affordance"]["new"]
    assert fig["before_source"].startswith("the running axis") and fig["paired"]["lower"] <= 0
    # the running axis was a poor one: a clean refit improves it with a positive lower bound
    weak = AxisSet(("new",), strong.axis_neg + 0.0, strong.axis_pos + 0.0)  # the rule upside down
    better = learn_affordance("new", {"new": refit_data}, previous_axes=weak, previous_tables=t, tau=0.1)
    assert better.verdict == ACCEPTED, better.reasons
    assert better.figures["gate"]["per_affordance"]["new"]["paired"]["lower"] > 0


def test_a_refit_is_judged_on_audited_crops_when_there_are_enough(data):
    d = data["new"]
    weak = PrototypeLearner().fit_axis("new", _draw(d, 8, seed=9))
    t = CalibrationTables.identity(1)
    pool = LabelledSet(d.embeddings[400:], d.labels[400:], d.object_ids[400:])
    train = _draw(pool, 64, seed=1)
    rest = [i for i, o in enumerate(pool.object_ids) if o not in set(train.object_ids)]
    audit = pool.subset(rest[:80])
    cand = learn_affordance("new", {"new": train}, audit={"new": audit}, previous_axes=weak, previous_tables=t,
                            tau=0.1)
    ev = cand.figures["gate"]["per_affordance"]["new"]["evidence"]
    assert ev["judged_on"].startswith("80 audited crops") and ev["crops"] == train.n
