"""Section 3: acquiring a new affordance (the paper's leave-one-out figure).

For each held-out affordance: train the model without its labels, then reintroduce it
from 0, 4, 8, … labelled crops with both discovery learners — ``text`` (the paper's:
frozen-vision fine-tuning of the text tower with a small replay of the other
affordances) and ``prototype`` (endpoints from the embeddings alone). The labels come
from objects the model never trained on; accuracy is measured on the crops of the objects
not drawn, and the earlier affordances' accuracy on their own test crops after each
update (the paper's forgetting panel). 0 labels is the held-out affordance's zero-shot axis.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from ..fewshot_harness import fewshot_draws, reference_figures
from ..learning import LEARNERS
from ..learning.data import LabelledSet, stratified_sample
from ..learning.prototype import PrototypeLearner
from ..learning.text_learner import TextLearner, TextLearnerConfig
from ..metrics import axis_metrics, constant_guess
from . import paper
from .context import Context, records_without, seen_lists
from .models import prompts

MIN_EVAL_OBJECTS = 2


def _set(recs, z) -> LabelledSet:
    if not recs:
        return LabelledSet(np.zeros((0, next(iter(z.values())).shape[0]), np.float32), np.zeros(0), [])
    return LabelledSet(np.stack([z[r.image] for r in recs]), np.array([r.label for r in recs]),
                       [r.object_id or r.image for r in recs])


def held_out_affordances(ctx: Context) -> list[str]:
    seen, _ = seen_lists(ctx.ds)
    return seen[: ctx.cfg.loo] if ctx.cfg.loo else seen


def compute(ctx: Context) -> dict:
    ds, cfg = ctx.ds, ctx.cfg
    runs: list[dict] = []
    notes: list[str] = []
    per_affordance: dict[str, dict] = {}
    for a in held_out_affordances(ctx):
        model = ctx.train(ctx.derived_dataset(f"loo-{a}", records_without(ds, [a])), ctx.variant, f"without {a}")
        bb = ctx.backbone(model)
        z = ctx.embeddings(model.key, bb)
        ctx.progress.step(1.0, f"without {a}")
        earlier = [n for n in model.names if n != a]
        prm = prompts(earlier + [a])
        base = bb.axes(prm)
        pool = _set([r for r in ds.records if r.affordance == a and r.split != "train"], z)
        evals = {e: _set([r for r in ds.records if r.affordance == e and r.split in ("test_A", "test_C")], z)
                 for e in earlier}
        evals = {e: s for e, s in evals.items() if s.n}
        before = {e: axis_metrics(base, e, s)["accuracy"] for e, s in evals.items()}
        replay = {e: _set([r for r in ds.records if r.affordance == e and r.split == "train"], z) for e in earlier}
        n_objects = len(set(pool.object_ids))
        per_affordance[a] = {"pool_crops": pool.n, "pool_objects": n_objects, "pool_positive": pool.n_pos,
                             "earlier_before": before, "trained_on": model.names}
        for shots in cfg.shots:
            if shots and n_objects - shots < MIN_EVAL_OBJECTS:
                notes.append(f"{a}: {shots} labels skipped ({n_objects} objects outside training)")
                continue
            if shots == 0:
                m = axis_metrics(base, a, pool)
                for learner in LEARNERS:
                    runs.append({"affordance": a, "learner": learner, "shots": 0, "seed": 0,
                                 "accuracy": m["accuracy"], "balanced_accuracy": m["balanced_accuracy"],
                                 "constant": constant_guess(pool.labels)["accuracy"], "n_eval": pool.n,
                                 "earlier": float(np.mean(list(before.values()))) if before else None,
                                 "earlier_before": float(np.mean(list(before.values()))) if before else None})
                continue

            def sample(n: int, seed: int, pool=pool) -> np.ndarray:
                return stratified_sample(pool.labels, pool.object_ids, n, cfg.seed * 1000 + seed)

            for draw in fewshot_draws(pool.labels, pool.object_ids, [shots], cfg.seeds, sample,
                                      min_objects=MIN_EVAL_OBJECTS):
                seed = draw.draw
                if draw.skipped:
                    notes.append(f"{a}: {shots} labels, draw {seed}: one class only or too few objects left")
                    continue
                train, test = pool.subset(draw.train), pool.subset(draw.test)
                const = reference_figures(test.embeddings, test.labels, a)["constant"]["accuracy"]
                for learner in LEARNERS:
                    if learner == "prototype":
                        axes = PrototypeLearner().fit_axis(a, train)
                        after = dict(before)  # only the new axis exists: the others are untouched
                    else:
                        tcfg = TextLearnerConfig(steps=cfg.text_steps, seed=seed, threads=cfg.threads)
                        axes = TextLearner(bb, prm, tcfg, replay=replay).fit(a, train).axes
                        after = {e: axis_metrics(axes, e, s)["accuracy"] for e, s in evals.items()}
                    m = axis_metrics(axes, a, test)
                    runs.append({"affordance": a, "learner": learner, "shots": shots, "seed": seed,
                                 "accuracy": m["accuracy"], "balanced_accuracy": m["balanced_accuracy"],
                                 "constant": const, "n_train": train.n, "n_eval": test.n,
                                 "earlier": float(np.mean(list(after.values()))) if after else None,
                                 "earlier_before": float(np.mean(list(before.values()))) if before else None})
                ctx.progress.step(0.02)
    return {"variant": ctx.variant, "held_out": list(per_affordance), "per_affordance": per_affordance,
            "runs": runs, "curve": curve(runs), "notes": notes, "text_steps": cfg.text_steps, "seeds": cfg.seeds,
            "paper": paper.ACQUISITION}


def curve(runs: list[dict]) -> dict:
    """Per learner and label count: the mean over held-out affordances of each one's mean over draws."""
    by: dict[tuple[str, int], dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in runs:
        by[(r["learner"], r["shots"])][r["affordance"]].append(r)
    out: dict[str, dict] = {}
    for (learner, shots), per in sorted(by.items()):
        def mean(key: str, per=per) -> tuple[float | None, float | None]:
            vals = [float(np.mean([x[key] for x in rs if x[key] is not None])) for rs in per.values()
                    if any(x[key] is not None for x in rs)]
            return (float(np.mean(vals)), float(np.std(vals))) if vals else (None, None)

        acc, acc_sd = mean("accuracy")
        bal, _ = mean("balanced_accuracy")
        const, _ = mean("constant")
        earlier, _ = mean("earlier")
        earlier0, _ = mean("earlier_before")
        out.setdefault(learner, {})[str(shots)] = {
            "shots": shots, "accuracy": acc, "accuracy_sd_affordances": acc_sd, "balanced_accuracy": bal,
            "constant": const, "earlier": earlier, "earlier_before": earlier0,
            "earlier_change": None if earlier is None or earlier0 is None else earlier - earlier0,
            "affordances": len(per), "runs": sum(len(v) for v in per.values())}
    return out


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "arch": ctx.arch, "init": ctx.init_key, "params": ctx.train_params(ctx.variant),
              "held": held_out_affordances(ctx), "shots": list(ctx.cfg.shots), "seeds": ctx.cfg.seeds,
              "text_steps": ctx.cfg.text_steps}
    return ctx.cached("acquisition", inputs, lambda: compute(ctx))
