"""The learn pipeline: labelled crops → learner → cross-fitted evidence → calibration → gate → a candidate.

Why this shape: the robots send unit-norm image embeddings from the deployed encoder in
their uncertain messages, and the encoder never changes in discovery (frozen-vision), so
every update is only new axis endpoints — a small axis bundle under the same encoder
fingerprint. The pieces live in ``a4d_edge.learning``: the labelled sets and their
object-level splits (``data``), the two learners (``prototype``: a linear rule on the
embeddings, any encoder; ``text_learner``: the paper's text-tower update), the tables of an
update (``calibration``); the metrics are ``a4d_edge.metrics``.

:func:`learn_affordance` fits the candidate on every labelled crop, makes out-of-sample
evidence by k-fold cross-fitting over objects, fits the isotonic table on the pooled
out-of-fold λ, and asks the gate (:mod:`a4d_edge.discovery.gate`) for a verdict with a
bound; it returns a :class:`Candidate`, and the caller builds and signs the bundle
(``a4d_edge.bundle.build``) only when it is accepted. Every λ, decision and η here comes from
``a4d_edge.method``. See ``docs/discovery.md``.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.learning import LEARNERS
from a4d_edge.learning.calibration import (
    axis_eta,
    fit_row,
    replace_axis,
    replace_tables,
    same_endpoints,
    table_row,
)
from a4d_edge.learning.data import Examples, LabelledSet, stratified_split
from a4d_edge.learning.prototype import AxisLearner, PrototypeConfig, PrototypeLearner
from a4d_edge.learning.text_learner import TextLearner, TextLearnerConfig
from a4d_edge.method import AxisSet, CalibrationTables, decide, project
from a4d_edge.metrics import balanced_by_object
from a4d_edge.vocabulary import AffordancePrompt

from .gate import (
    ACCEPTED,
    INSUFFICIENT,
    GateConfig,
    GateRecorder,
    acting_metrics,
    alpha_for_look,
    best_possible_lower_bound,
    cross_fitted_evidence,
    object_counts,
    paired_lower_bound,
    table_decides,
)

log = logging.getLogger("a4d_edge.discovery.learn")

F32 = np.float32


@dataclass
class LearnConfig:
    """``[learn]`` of the discovery peer: which learner, how many labels, calibration, gate."""

    learner: str = "prototype"          # "text" (the paper's; needs a text tower) or "prototype" (any encoder)
    min_labels: int = 16                # labels of the new affordance before learning is tried (saturates near 16)
    calibration_min_samples: int = 8    # fewer scores (or one class): the axis keeps its previous table
    seed: int = 0
    prototype: PrototypeConfig = field(default_factory=PrototypeConfig)
    text: TextLearnerConfig = field(default_factory=TextLearnerConfig)
    gate: GateConfig = field(default_factory=GateConfig)

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ConfigError(f"learn.learner {self.learner!r}; expected one of {LEARNERS}")
        if self.min_labels < 2 or self.calibration_min_samples < 2:
            raise ConfigError("learn.min_labels ≥ 2 and learn.calibration_min_samples ≥ 2")


@dataclass
class Candidate:
    """A learned update and the gate's verdict on it; the peer signs a bundle only when ``accepted``.

    ``verdict``: ``accepted``, ``rejected`` (a look at this affordance was spent) or
    ``insufficient_evidence`` (nothing was tested: the labelled objects cannot show enough).
    """

    name: str
    learner: str
    verdict: str
    reasons: list[str]
    axes: AxisSet | None = None
    tables: CalibrationTables | None = None
    prompts: list[AffordancePrompt] = field(default_factory=list)
    figures: dict = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    model: Any = None   # text learner: the model with the updated text tower (adopt it on acceptance)
    log: dict = field(default_factory=dict)  # the learner's full training log (per-step losses)
    evidence: str = ""  # one line for people: verdict, counts, figure and bound

    @property
    def accepted(self) -> bool:
        return self.verdict == ACCEPTED

    def bundle_kwargs(self) -> dict:
        """Arguments for ``a4d_edge.bundle.build`` (add fingerprint, version, key, lineage)."""
        if self.axes is None or self.tables is None:
            raise UserInputError(f"candidate for {self.name} has no axes ({'; '.join(self.reasons)})")
        return {"axes": self.axes, "tables": self.tables, "prompts": list(self.prompts),
                "calibration": self.calibration, "extra": {"discovery": self.figures}}



def learn_affordance(name: str, examples: Examples, *, config: LearnConfig | None = None,
                     previous_axes: AxisSet | None = None, previous_tables: CalibrationTables | None = None,
                     previous_prompts: Sequence[AffordancePrompt] | None = None,
                     prompt: AffordancePrompt | None = None, backbone=None,
                     zero_shot_axes: AxisSet | None = None, fixed_axes: Collection[str] = (),
                     tau: float = 0.1, look: int = 1, audit: Examples | None = None) -> Candidate:
    """Labelled crops → learner → cross-fitted evidence → calibration → gate → :class:`Candidate`.

    ``examples``: every affordance's labelled crops (the store's, as arrays); ``audit``: the
    labelled crops the robots forwarded at random while confident (unbiased; a refit is
    judged on them when they hold ``gate.min_objects_per_class`` objects of each class).
    ``look``: which look at this affordance this is (the gate's level halves with each);
    ``tau``: the τ the robots decide with. ``fixed_axes`` (text learner): axes whose
    endpoints are carried over unchanged. See :mod:`a4d_edge.discovery.gate`.
    """
    cfg = config or LearnConfig()
    g = cfg.gate
    audit = audit or {}
    if name not in examples and name not in audit:
        raise UserInputError(f"no labelled crops for {name!r}")
    prompts = _prompts(previous_axes, previous_prompts, name, prompt)
    if previous_tables is not None and previous_axes is not None and previous_tables.k != previous_axes.k:
        raise UserInputError(f"{previous_tables.k} previous tables for {previous_axes.k} previous axes")
    refit = previous_axes is not None and name in previous_axes.names
    own = examples.get(name)
    aud = audit.get(name)
    aud_counts = object_counts(aud.labels, aud.object_ids) if aud is not None and aud.n else (0, 0)
    judge_on_audit = refit and own is not None and own.n > 0 and min(aud_counts) >= g.min_objects_per_class
    if judge_on_audit:
        assert own is not None and aud is not None
        data = own
    else:  # every labelled crop is evidence, cross-fitted
        parts = [s for s in (own, aud) if s is not None and s.n]
        data = parts[0] if len(parts) == 1 else parts[0].concat(parts[1])
    if previous_axes is not None and data.n and data.dim != previous_axes.dim:
        raise UserInputError(f"embeddings are {data.dim}-D, the previous bundle's axes {previous_axes.dim}-D")
    alpha = alpha_for_look(g.alpha, max(1, look))
    needed = 0.5 + g.margin
    n1, n0 = object_counts(data.labels, data.object_ids)
    rec = GateRecorder(name, g, look)
    counts = {"crops": data.n, "positive_crops": data.n_pos, "pos_objects": n1, "neg_objects": n0,
              "judged_on": "audited crops" if judge_on_audit else "cross-fitted labelled crops",
              "audit_objects": list(aud_counts)}
    rec.per[name] = {"evidence": counts, "bound_needed": needed, "alpha": alpha}
    base_fig = {"learner": cfg.learner, "labels": {"n": data.n, "n_pos": data.n_pos}}
    short = []
    if data.n < max(cfg.min_labels, g.min_labels):
        short.append(f"{data.n} labels, learning needs {max(cfg.min_labels, g.min_labels)}")
    if min(n1, n0) < g.min_objects_per_class:
        short.append(f"{n1} objects with a positive label and {n0} with a negative one: "
                     f"the gate needs {g.min_objects_per_class} of each")
    elif not refit and (best := best_possible_lower_bound(n1, n0, alpha)) < needed:
        short.append(f"even a candidate right on all {n1}+{n0} objects would have a lower bound of {best:.3f} "
                     f"at α={alpha:.4g}; the gate needs {needed:.3f}")
    if short:
        for s in short:
            rec.check(name, "evidence", False, s, pos_objects=n1, neg_objects=n0)
        res = rec.result(INSUFFICIENT)
        res.reasons = [f"insufficient_evidence: {name}: {s}" for s in short]
        return Candidate(name, cfg.learner, INSUFFICIENT, res.reasons, prompts=prompts,
                         figures={**base_fig, "gate": res.figures()}, evidence=res.evidence_line())

    # -- the learner: a fit on every labelled crop is the candidate; folds give the evidence
    others: dict[str, LabelledSet] = {}   # text learner: the other affordances' replay parts
    held: dict[str, LabelledSet] = {}     # and their forgetting-check parts
    for a, ex in examples.items():
        if a != name and ex.n >= 2:
            tr, ho = stratified_split(ex.labels, ex.object_ids, g.held_out_fraction, cfg.seed)
            others[a], held[a] = ex.subset(tr), ex.subset(ho)
    model = None
    learner: AxisLearner
    if cfg.learner == "prototype":
        learner = PrototypeLearner(cfg.prototype, zero_shot=zero_shot_axes)
        row, rule = learner.fit_axis_and_rule(name, data)
        axes = replace_axis(previous_axes, row)
        tlog: dict = {"learner": "prototype", "method": cfg.prototype.method, "threshold": cfg.prototype.threshold,
                      "rule": {"t": rule.t, "h": rule.h, "w_norm": float(np.linalg.norm(rule.w))},
                      "examples": {name: {"n": data.n, "n_pos": data.n_pos}}}
    else:
        if backbone is None:
            raise UserInputError("learner 'text' needs the backbone with its text tower")
        learner = TextLearner(backbone, prompts, cfg.text, replay=others)
        fit = learner.fit(name, data)
        axes, tlog, model = fit.axes, fit.log, fit.model
        for a in fixed_axes:
            if previous_axes is not None and a in previous_axes.names and a != name:
                axes = replace_axis(axes, previous_axes.select([a]))

    def fit_lambda(idx: np.ndarray, _y: np.ndarray):
        ax = learner.fit_axis(name, data.subset(idx))
        return lambda z: project(z, ax)[:, ax.names.index(name)]

    def fit_table(lam: np.ndarray, y: np.ndarray) -> CalibrationTables:
        return CalibrationTables.from_knots([fit_row(lam, y, cfg.calibration_min_samples)])

    ev = cross_fitted_evidence(fit_lambda, fit_table, data.embeddings, data.labels, data.object_ids, g.folds,
                               cfg.seed)
    rows = {name: fit_row(ev.lam, ev.labels, cfg.calibration_min_samples)}
    notes = {name: f"isotonic on λ, {ev.note}"}
    if cfg.learner == "text":  # refit the tables of the text axes that moved (held-out crops of both classes)
        for a in axes.names:
            if previous_axes is not None and a in previous_axes.names and same_endpoints(axes, previous_axes, a):
                continue  # bit for bit the running axis (the tokens update leaves other prompts alone): keep its table
            if a != name and a not in fixed_axes and a in held and held[a].n >= cfg.calibration_min_samples \
                    and held[a].n_pos and held[a].n_neg:
                lam_a = project(held[a].embeddings, axes)[:, axes.names.index(a)]
                rows[a] = fit_row(lam_a, held[a].labels, cfg.calibration_min_samples)
                notes[a] = f"isotonic on λ of {held[a].n} held-out crops"
    prev_names = [] if previous_axes is None else list(previous_axes.names)
    tables = replace_tables(axes.names, previous_tables, prev_names, rows)
    k = axes.names.index(name)

    # -- the verdict on the changed affordance: what robots act on, with its bound
    ok, how = table_decides(table_row(tables, k)[1], tau)
    rec.check(name, "never_decides", ok, how)
    if judge_on_audit:  # a refit judged on crops the robots forwarded at random, never trained on
        assert aud is not None
        z_eval, y_eval, oid_eval = aud.embeddings, aud.labels, aud.object_ids
        eta_new = axis_eta(axes, tables, name, z_eval)
        rec.per[name]["evidence"]["judged_on"] = (f"{aud.n} audited crops of {aud_counts[0]}+{aud_counts[1]} "
                                                  "objects the candidate never saw")
    else:  # every crop judged by a learner and a table that never saw its object
        z_eval, y_eval, oid_eval = data.embeddings[ev.index], ev.labels, ev.object_ids
        eta_new = ev.eta
    # the figures are measured even for a table that cannot decide: a person reads why it failed
    act = acting_metrics(eta_new, y_eval, oid_eval, tau, alpha)
    fig = rec.per[name]
    fig.update({"n": act["n"], "n_pos": act["n_pos"], "acting": act, "evidence_note": ev.note,
                "after": {"balanced_accuracy": act["balanced_accuracy"], "coverage": act["coverage"]}})
    if ok:  # a table that cannot decide has failed this already
        rec.check(name, "never_decides", act["coverage"] >= g.min_coverage,
                  f"decides {act['decided']} of {act['n']} held-out crops (coverage {act['coverage']:.2f}; "
                  f"needs {g.min_coverage:.2f})", value=act["coverage"], limit=g.min_coverage)
    if zero_shot_axes is not None and name in zero_shot_axes.names:
        zs = project(z_eval, zero_shot_axes)
        fig["zero_shot"] = balanced_by_object(decide(zs[:, zero_shot_axes.names.index(name)]) == y_eval.astype(bool),
                                             y_eval, oid_eval)
    if refit:
        assert previous_axes is not None and previous_tables is not None
        eta_old = axis_eta(previous_axes, previous_tables, name, z_eval)
        paired = paired_lower_bound((eta_new > F32(0.5)) == y_eval.astype(bool),
                                    (eta_old > F32(0.5)) == y_eval.astype(bool), y_eval, oid_eval, alpha,
                                    g.bootstrap, cfg.seed)
        fig["paired"] = paired
        before = balanced_by_object((eta_old > F32(0.5)) == y_eval.astype(bool), y_eval, oid_eval)
        fig["before"], fig["before_source"] = before, "the running axis (paired, same objects)"
        fig["delta_points"] = _pts(paired["delta"])
        rec.check(name, "paired_gain", paired["lower"] is not None and paired["lower"] > 0,
                  f"balanced accuracy {_signed_pts(paired['delta'])} points vs the running axis on the same "
                  f"objects, lower bound {_signed_pts(paired['lower'])} at α={alpha:.4g} (needs > 0)",
                  value=paired["lower"], limit=0.0)
    else:
        fig["before"] = {"balanced_accuracy": 0.5}
        fig["before_source"] = "best constant guess: the running bundle has no axis for it"
        fig["delta_points"] = _pts(None if act["balanced_accuracy"] is None else act["balanced_accuracy"] - 0.5)
        lower = act["lower"]
        rec.check(name, "bound", lower is not None and lower >= needed,
                  f"balanced accuracy lower bound {_fmt(lower)} at α={alpha:.4g} over "
                  f"{act['pos_objects']}+{act['neg_objects']} objects (needs ≥ {needed:.3f}: the constant "
                  f"guess 0.5 + margin {g.margin})", value=lower, limit=needed)
        rec.check(name, "point", (act["balanced_accuracy"] or 0.0) >= g.min_balanced_accuracy,
                  f"balanced accuracy {_fmt(act['balanced_accuracy'])} (needs ≥ {g.min_balanced_accuracy})",
                  value=act["balanced_accuracy"], limit=g.min_balanced_accuracy)

    # -- nothing else may get worse: every axis the update moved, paired on its own held-out crops
    if previous_axes is not None:
        for a in previous_axes.names:
            if a not in axes.names:
                rec.check(a, "present", False, "the candidate drops this axis")
                continue
            if a == name:
                continue
            same_axis = same_endpoints(axes, previous_axes, a)
            new_row = table_row(tables, axes.names.index(a))
            same_table = previous_tables is not None and all(
                np.array_equal(u, v) for u, v in zip(new_row, table_row(previous_tables, previous_axes.names.index(a)),
                                                      strict=True))
            if same_axis and same_table:  # bit for bit what the robots run: its figure, nothing to check
                ex_a = examples.get(a)
                if ex_a is not None and ex_a.n:
                    ok_a = (axis_eta(axes, tables, a, ex_a.embeddings) > F32(0.5)) == ex_a.labels.astype(bool)
                    fig_a = balanced_by_object(ok_a, ex_a.labels, ex_a.object_ids)
                    rec.per[a] = {"n": ex_a.n, "n_pos": ex_a.n_pos, "before": fig_a, "after": fig_a,
                                  "delta_points": 0.0, "before_source": "the running axis (unchanged, bit for bit)"}
                continue
            held_a = held.get(a)
            if held_a is None or not held_a.n_pos or not held_a.n_neg:
                rec.check(a, "forgetting", False, "this axis moved and there are no held-out crops of both classes "
                          "to show it did not get worse")
                continue
            y_a = held_a.labels.astype(bool)
            new_ok = (axis_eta(axes, tables, a, held_a.embeddings) > F32(0.5)) == y_a
            old_ok = (axis_eta(previous_axes, previous_tables or CalibrationTables.identity(previous_axes.k), a,
                           held_a.embeddings) > F32(0.5)) == y_a
            p = paired_lower_bound(new_ok, old_ok, held_a.labels, held_a.object_ids, alpha, g.bootstrap, cfg.seed)
            rec.per[a] = {"n": held_a.n, "n_pos": held_a.n_pos, "paired": p,
                          "before": balanced_by_object(old_ok, held_a.labels, held_a.object_ids),
                          "after": balanced_by_object(new_ok, held_a.labels, held_a.object_ids),
                          "before_source": "the running axis (paired, same objects)",
                          "delta_points": _pts(p["delta"])}
            lim = -g.max_drop_points / 100.0
            rec.check(a, "forgetting", p["lower"] is not None and p["lower"] >= lim,
                      f"balanced accuracy {_signed_pts(p['delta'])} points, lower bound {_signed_pts(p['lower'])} "
                      f"(may lose at most {g.max_drop_points} points)", value=p["lower"], limit=lim)
    res = rec.result()
    res.per_affordance.setdefault(name, {})["metric"] = "balanced_accuracy"
    figures = {**base_fig, "gate": {**res.figures(), "metric": "balanced_accuracy"}, "calibration": notes,
               "training": _summary(tlog)}
    line = res.evidence_line()
    log.info("candidate for %s (%s learner): %s", name, learner.kind, line)
    calibration = {"method": "isotonic", "input": "lambda", "fit": "cross-fitted labelled crops of the discovery store",
                   "notes": notes}
    return Candidate(name, learner.kind, res.verdict, res.reasons, axes, tables, prompts, figures, calibration,
                     model, tlog, evidence=line)


def _pts(x: float | None) -> float | None:
    return None if x is None else round(100.0 * x, 3)


def _fmt(x: float | None) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _signed_pts(x: float | None) -> str:
    return "n/a" if x is None else f"{100 * x:+.1f}"


def _prompts(previous_axes: AxisSet | None, previous_prompts: Sequence[AffordancePrompt] | None, name: str,
             prompt: AffordancePrompt | None) -> list[AffordancePrompt]:
    if previous_prompts is not None:
        prompts = list(previous_prompts)
        if previous_axes is not None and [p.name for p in prompts] != list(previous_axes.names):
            raise UserInputError("previous prompts must name the previous axes in order")
    elif previous_axes is not None:
        prompts = [AffordancePrompt.default(n) for n in previous_axes.names]
    else:
        prompts = []
    new = prompt or AffordancePrompt.default(name)
    if new.name != name:
        raise UserInputError(f"prompt is for {new.name!r}, not {name!r}")
    names = [p.name for p in prompts]
    if name in names:
        if prompt is not None:
            prompts[names.index(name)] = prompt
    else:
        prompts.append(new)
    return prompts


def _summary(tlog: dict) -> dict:
    """The training log without the per-step losses (those stay in the candidate's log)."""
    out = {k: v for k, v in tlog.items() if k != "loss"}
    if "loss" in tlog:
        out["loss_steps"] = len(tlog["loss"])
    return out
