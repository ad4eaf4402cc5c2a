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
from a4d_edge.fewshot_harness import FEW_TEST_OBJECTS, ONE_CLASS, fewshot_draws, reference_figures
from a4d_edge.learning import LEARNERS, PROTOTYPE, TEXT
from a4d_edge.learning.data import Examples, LabelledSet, stratified_sample
from a4d_edge.learning.prototype import PrototypeConfig, PrototypeLearner
from a4d_edge.learning.text_learner import TextLearner, TextLearnerConfig
from a4d_edge.method import AxisSet
from a4d_edge.metrics import axis_metrics
from a4d_edge.vocabulary import AffordancePrompt

log = logging.getLogger("a4d_edge.discovery.fewshot")

MIN_TEST_OBJECTS = 3  # per class among the objects not drawn, for a shot count to be measured


def _learner_spec(spec: str) -> tuple[str, str | None]:
    """``"prototype"``, ``"prototype:lda"`` (a prototype method), or ``"text"``."""
    kind, _, variant = spec.partition(":")
    if kind not in LEARNERS:
        raise UserInputError(f"unknown learner {spec!r}: use 'text', 'prototype' or 'prototype:<method>'")
    return kind, variant or None


def _agg(values: list[float | None]) -> dict:
    v = np.array([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(v.mean()), "std": float(v.std()), "n": int(v.size)}


def measure_fewshot(embeddings: np.ndarray, labels: np.ndarray, object_ids: Sequence[str],
                    shots: Sequence[int] = (4, 8, 16, 32), learners: Sequence[str] = (PROTOTYPE, TEXT),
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

    def sample(n_shots: int, seed: int) -> np.ndarray:
        return stratified_sample(data.labels, data.object_ids, n_shots, seed, balance)

    # one class (nearly) used up by a draw: balanced accuracy would be read off a handful of crops
    for draw in fewshot_draws(data.labels, data.object_ids, shots, seeds, sample,
                              min_objects_per_class=MIN_TEST_OBJECTS):
        n_shots, seed = draw.shots, draw.draw
        if draw.skipped == ONE_CLASS:
            notes.append(f"{n_shots} shots, seed {seed}: sample lacks a class or no test crops left")
            continue
        if draw.skipped == FEW_TEST_OBJECTS:
            left = draw.test_objects
            notes.append(f"{n_shots} shots, seed {seed}: only {left[1]} positive and {left[0]} negative "
                         f"object(s) left to test (need {MIN_TEST_OBJECTS} of each): skipped")
            continue
        train, test = data.subset(draw.train), data.subset(draw.test)
        refs = reference_figures(test.embeddings, test.labels, name, zero_shot_axes)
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


# ----------------------------------------------------------------------------- the foundation probe

PROBE_SHOTS: tuple[int, ...] = (4, 8, 16, 32)


def model_embedder(model: str, arch: str | None = None, threads: int = 2):
    """``(embed, preprocess, description)`` for a fused graph (``.onnx``) or a torch checkpoint.

    ``embed`` maps uint8 ``[B, S, S, 3]`` to embeddings. A checkpoint written by
    ``a4d-edge pretrain foundation`` names its architecture; any other one needs ``arch``.
    """
    from pathlib import Path

    path = Path(model)
    if not path.is_file():
        raise UserInputError(f"model {model} does not exist")
    if path.suffix == ".onnx":
        from a4d_edge.runtime.engine import InferenceEngine

        eng = InferenceEngine(str(path), threads=threads)
        return (lambda x: eng.run(x)["embedding"]), eng.info.preprocess, {"kind": "onnx"}
    import torch

    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.train.trainer import image_embeddings

    torch.set_num_threads(threads)
    if arch is None:
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:
            raise UserInputError(f"{path}: not a torch checkpoint ({type(e).__name__})") from None
        arch = (obj.get("config", {}).get("model", {}) or {}).get("arch") if isinstance(obj, dict) else None
        step = obj.get("step") if isinstance(obj, dict) else None
        del obj
        if arch is None:
            raise UserInputError(f"{path}: the checkpoint does not name its architecture; pass --arch")
    else:
        step = None
    bb = load_backbone(ModelSpec(arch=arch, weights=str(path)))
    return (lambda x: image_embeddings(bb, x)), bb.preprocess, {"kind": "torch", "arch": arch, "step": step}


def type_probe(z: np.ndarray, types: Sequence[str] | np.ndarray, object_ids: Sequence[str] | np.ndarray,
               seed: int = 0) -> dict:
    """Object type from a linear probe: objects split in halves, fit on one, scored on the other, both ways.

    Logistic regression on standardised unit embeddings; accuracy per crop of the
    scoring half; a type must be in both halves to count.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    oid = np.asarray(object_ids)
    kind = np.asarray(types)
    objs = sorted(set(oid))
    half = set(np.asarray(objs)[np.random.default_rng(seed).permutation(len(objs))[: len(objs) // 2]])
    in_a = np.array([o in half for o in oid])
    accs, n_test = [], 0
    for fit, score in ((in_a, ~in_a), (~in_a, in_a)):
        keep = score & np.isin(kind, kind[fit])
        if len(set(kind[fit])) < 2 or not keep.any():
            continue
        clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=3000, C=0.5))
        clf.fit(z[fit], kind[fit])
        accs.append(float((clf.predict(z[keep]) == kind[keep]).mean()))
        n_test += int(keep.sum())
    return {"accuracy": float(np.mean(accs)) if accs else None, "n_crops": n_test,
            "n_objects": len(objs), "n_types": len(set(types))}


def probe_world(world, models: Sequence[str], affordances: Sequence[str] | None = None,
                shots: Sequence[int] = PROBE_SHOTS, draws: int = 20, seed: int = 0, arch: str | None = None,
                threads: int = 2) -> dict:
    """The foundation probe on a labelled world folder (``a4d-edge world generate``), per model.

    - ``type_seen``: object type of the world's seen-class objects (types a foundation
      trained on, objects it never saw), linear probe over object halves
      (:func:`type_probe`); ``type_all``: the same over every object.
    - ``fewshot``: prototype axis from ``n`` labelled objects (half positive, one crop
      each; :func:`a4d_edge.train.probe.fewshot_curve`), balanced accuracy on every crop of
      the objects not drawn, ``draws`` draws per ``n``; default affordances: the world's
      unseen ones (held out of every training).
    """
    import json
    from pathlib import Path

    from a4d_edge.train.probe import embed_crops, fewshot_curve, world_crops
    from a4d_edge.world.folder import is_world

    root = Path(world)
    meta_path = root / "dataset.json"
    if not meta_path.is_file() or not is_world(root):
        raise UserInputError(f"{root}: not a labelled world folder (a4d-edge world generate)")
    meta = json.loads(meta_path.read_text())
    names = list(affordances or meta.get("unseen_affordances") or [])
    if not names:
        raise UserInputError(f"{root}: name the affordances to probe (--affordance)")
    try:
        crops = world_crops(root, None, names)
    except ValueError as e:
        raise UserInputError(str(e)) from None
    if crops.n < 8:
        raise UserInputError(f"{root}: {crops.n} crops; the probe needs a world of some objects")
    unseen = set(meta.get("unseen_classes", []))
    seen_rows = np.array([t not in unseen for t in crops.object_types])
    out: dict = {"world": str(root), "synthetic": bool(meta.get("synthetic")), "crops": crops.n,
                 "objects": len(set(crops.object_ids)), "seen_class_crops": int(seen_rows.sum()),
                 "unseen_classes": sorted(unseen), "affordances": names, "shots": list(shots), "draws": draws,
                 "models": []}
    for m in models:
        t0 = time.monotonic()
        embed, pp, desc = model_embedder(m, arch, threads)
        z = embed_crops(crops, embed, int(pp.size), pp)
        t_embed = time.monotonic() - t0
        ids = np.asarray(crops.object_ids)
        types = np.asarray(crops.object_types)
        res = {"model": str(m), **desc, "embed_s": round(t_embed, 1),
               "type_seen": type_probe(z[seen_rows], types[seen_rows], ids[seen_rows], seed),
               "type_all": type_probe(z, types, ids, seed),
               "fewshot": {n: fewshot_curve(n, z, crops.labels[n], crops.object_ids, shots, draws, seed)
                           for n in names}}
        res["seconds"] = round(time.monotonic() - t0, 1)
        log.info("probe %s: type (seen classes) %s, %.0f s", m, res["type_seen"]["accuracy"], res["seconds"])
        out["models"].append(res)
    return out


def format_probe(result: dict) -> str:
    """Markdown: type accuracy and few-shot balanced accuracy (mean ± std over draws) per model."""
    names, shots = result["affordances"], result["shots"]

    def f(v):
        return "—" if v is None else f"{v:.3f}"

    head = ["model", "type (seen classes)", "type (all)"] + [f"{n} @{s}" for n in names for s in shots]
    lines = [f"Probe on {result['world']} ({result['objects']} objects, {result['crops']} crops; few-shot: "
             f"{result['draws']} object-level draws per label count, balanced accuracy on the objects not drawn)",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in result["models"]:
        cells = [r["model"], f(r["type_seen"]["accuracy"]), f(r["type_all"]["accuracy"])]
        for n in names:
            by = {row["shots"]: row for row in r["fewshot"][n]["rows"]}
            for s in shots:
                b = by.get(s, {}).get("balanced_accuracy")
                cells.append("—" if b is None else f"{b['mean']:.3f}±{b['std']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
