"""How accuracy on a new affordance grows with the number of labels (the paper's few-shot curve).

Why: the discovery peer asks an oracle for labels, which costs time and money; the
number it asks for (``learn.min_labels``) should come from a measured curve on the
deployed encoder, not from the paper's CLIP. For each shot count and seed we draw a
stratified sample of labelled crops from distinct objects (half positive, half negative),
fit a learner on it, and measure decisions (λ > ½, ``a4d_edge.method``) on every crop
of the objects not drawn — next to the zero-shot axis and the best constant guess on
the same crops.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np

from a4d_edge.errors import UserInputError
from a4d_edge.method import AxisSet
from a4d_edge.vocabulary import AffordancePrompt

from .learn import (
    Examples,
    LabelledSet,
    PrototypeConfig,
    PrototypeLearner,
    TextLearner,
    TextLearnerConfig,
    axis_metrics,
    constant_guess,
    stratified_sample,
)

log = logging.getLogger("a4d_edge.discovery.fewshot")

MIN_TEST_OBJECTS = 3  # per class among the objects not drawn, for a shot count to be measured


def _learner_spec(spec: str) -> tuple[str, str | None]:
    """``"prototype"``, ``"prototype:lda"`` (a prototype method), or ``"text"``."""
    kind, _, variant = spec.partition(":")
    if kind not in ("prototype", "text"):
        raise UserInputError(f"unknown learner {spec!r}: use 'text', 'prototype' or 'prototype:<method>'")
    return kind, variant or None


def _agg(values: list[float | None]) -> dict:
    v = np.array([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def measure_fewshot(embeddings: np.ndarray, labels: np.ndarray, object_ids: Sequence[str],
                    shots: Sequence[int] = (4, 8, 16, 32), learners: Sequence[str] = ("prototype", "text"),
                    seeds: int = 5, *, name: str = "new_affordance", zero_shot_axes: AxisSet | None = None,
                    backbone=None, prompts: Sequence[AffordancePrompt] | None = None,
                    replay: Examples | None = None, prototype: PrototypeConfig | None = None,
                    text: TextLearnerConfig | None = None, balance: str = "equal") -> dict:
    """Accuracy and balanced accuracy per (learner, shots), mean and std over ``seeds``.

    ``results`` holds the learners, ``baselines`` the constant guess (chosen on each test
    set itself) and the zero-shot axis on the very same test crops.

    ``learners``: ``"prototype"`` (with ``prototype``'s config), ``"prototype:<method>"``
    to compare methods, ``"text"`` (needs ``backbone`` with a text tower and ``prompts``
    that include ``name``; skipped with a note otherwise). ``zero_shot_axes``: an axis
    set holding ``name`` (e.g. the deployed bundle's), measured on the same test crops.
    """
    data = LabelledSet(embeddings, labels, list(object_ids))
    t0 = time.monotonic()
    rows: list[dict] = []
    notes: list[str] = []
    baselines: dict[tuple[str, int], dict[str, list]] = {}
    per_run: dict[tuple[str, int], dict[str, list]] = {}
    specs = [_learner_spec(s) for s in learners]
    if any(k == "text" for k, _ in specs) and (backbone is None or not prompts
                                               or name not in [p.name for p in prompts]):
        notes.append("text learner skipped: needs a backbone with a text tower and prompts including "
                     f"{name!r}")
        specs = [s for s in specs if s[0] != "text"]
    for n_shots in shots:
        for seed in range(seeds):
            idx = stratified_sample(data.labels, data.object_ids, n_shots, seed, balance)
            train = data.subset(idx)
            drawn = set(train.object_ids)
            test = data.subset([i for i, o in enumerate(data.object_ids) if o not in drawn])
            if train.n_pos == 0 or train.n_neg == 0 or test.n == 0:
                notes.append(f"{n_shots} shots, seed {seed}: sample lacks a class or no test crops left")
                continue
            left = {c: len({o for o, y in zip(test.object_ids, test.labels, strict=True) if y == c}) for c in (0, 1)}
            if min(left.values()) < MIN_TEST_OBJECTS:
                # one class (nearly) used up by the draw: balanced accuracy would be read off a handful of crops
                notes.append(f"{n_shots} shots, seed {seed}: only {left[1]} positive and {left[0]} negative "
                             f"object(s) left to test (need {MIN_TEST_OBJECTS} of each): skipped")
                continue
            refs = {"constant": constant_guess(test.labels)}
            if zero_shot_axes is not None and name in zero_shot_axes.names:
                refs["zero_shot"] = axis_metrics(zero_shot_axes, name, test)
            for ref, m in refs.items():
                b = baselines.setdefault((ref, n_shots), {"accuracy": [], "balanced_accuracy": []})
                b["accuracy"].append(m["accuracy"])
                b["balanced_accuracy"].append(m["balanced_accuracy"])
            for kind, variant in specs:
                label = kind if variant is None else f"{kind}:{variant}"
                if kind == "prototype":
                    cfg = prototype or PrototypeConfig()
                    if variant is not None:
                        cfg = PrototypeConfig(**{**cfg.__dict__, "method": variant})
                    axis = PrototypeLearner(cfg, zero_shot=zero_shot_axes).fit_axis(name, train)
                else:
                    tcfg = text or TextLearnerConfig()
                    tcfg = TextLearnerConfig(**{**tcfg.__dict__, "seed": seed})
                    axis = TextLearner(backbone, list(prompts or []), tcfg, replay=replay).fit_axis(name, train)
                m = axis_metrics(axis, name, test)
                acc = per_run.setdefault((label, n_shots), {"accuracy": [], "balanced_accuracy": [],
                                                            "n_train": [], "n_test": []})
                acc["accuracy"].append(m["accuracy"])
                acc["balanced_accuracy"].append(m["balanced_accuracy"])
                acc["n_train"].append(train.n)
                acc["n_test"].append(test.n)
    for (label, n_shots), acc in per_run.items():
        rows.append({"learner": label, "shots": n_shots, "accuracy": _agg(acc["accuracy"]),
                     "balanced_accuracy": _agg(acc["balanced_accuracy"]),
                     "n_train": _agg(acc["n_train"])["mean"], "n_test": _agg(acc["n_test"])["mean"]})
    out = {"name": name, "n": data.n, "n_pos": data.n_pos, "n_objects": len(set(data.object_ids)),
           "seeds": seeds, "balance": balance, "results": rows,
           "baselines": [{"learner": ref, "shots": n_shots, "accuracy": _agg(b["accuracy"]),
                          "balanced_accuracy": _agg(b["balanced_accuracy"])}
                         for (ref, n_shots), b in baselines.items()],
           "notes": notes, "seconds": round(time.monotonic() - t0, 2)}
    log.info("few-shot curve for %s: %d runs in %.1f s", name, sum(len(a["accuracy"]) for a in per_run.values()),
             out["seconds"])
    return out


def format_table(result: dict) -> str:
    """The curve as a small Markdown table (accuracy / balanced accuracy, mean ± std)."""
    shots = sorted({r["shots"] for r in result["results"]})
    learners = list(dict.fromkeys(r["learner"] for r in result["results"]))
    by = {(r["learner"], r["shots"]): r for r in result["results"]}

    def cell(m: dict) -> str:
        return "n/a" if m["mean"] is None else f"{m['mean']:.3f}±{m['std']:.3f}"

    lines = [f"{result['name']}: {result['n']} crops, {result['n_pos']} positive, {result['seeds']} seeds "
             "(accuracy / balanced accuracy on objects not drawn)",
             "| learner | " + " | ".join(f"{s} labels" for s in shots) + " |",
             "|---|" + "---|" * len(shots)]
    for lr in learners:
        cells = [f"{cell(by[(lr, s)]['accuracy'])} / {cell(by[(lr, s)]['balanced_accuracy'])}"
                 if (lr, s) in by else "—" for s in shots]
        lines.append(f"| {lr} | " + " | ".join(cells) + " |")
    base = {(r["learner"], r["shots"]): r for r in result.get("baselines", [])}
    for ref, title in (("constant", "constant guess"), ("zero_shot", "zero-shot axis")):
        if any((ref, s) in base for s in shots):
            cells = [f"{cell(base[(ref, s)]['accuracy'])} / {cell(base[(ref, s)]['balanced_accuracy'])}"
                     if (ref, s) in base else "—" for s in shots]
            lines.append(f"| {title} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
