"""Section 5: incremental learning, three rounds adding one affordance each (the paper's appendix).

A seed model is trained without the three affordances to be added (the paper's: graspable,
movable, supportable, where the dataset has them). Each round fine-tunes the text tower
(frozen vision, the discovery path) on the new affordance only, without revisiting earlier
data, with every training crop of it ("all"), or a stratified 5- or 10-crop sample. After
each round: the seed affordances' accuracy (forgetting) and the new one's, on test crops.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..learning.data import LabelledSet, stratified_sample
from ..learning.text_learner import TextLearner, TextLearnerConfig
from ..metrics import axis_metrics
from . import paper
from .context import INCREMENTAL_ADDED, Context, records_without, seen_lists
from .models import prompts

STRATEGIES = {"all": None, "5-shot": 5, "10-shot": 10}


def added_affordances(ctx: Context) -> list[str]:
    seen, _ = seen_lists(ctx.ds)
    chosen = [a for a in INCREMENTAL_ADDED if a in seen]
    for a in reversed(seen):
        if len(chosen) >= 3 or len(seen) - len(chosen) <= 1:
            break
        if a not in chosen:
            chosen.append(a)
    return chosen[:3]


def _set(recs, z) -> LabelledSet:
    return LabelledSet(np.stack([z[r.image] for r in recs]), np.array([r.label for r in recs]),
                       [r.object_id or r.image for r in recs])


def compute(ctx: Context) -> dict:
    ds, cfg = ctx.ds, ctx.cfg
    added = added_affordances(ctx)
    model = ctx.train(ctx.derived_dataset("seed-" + "-".join(added), records_without(ds, added)), ctx.variant,
                      "seed model")
    bb0 = ctx.backbone(model)
    z = ctx.embeddings(model.key, bb0)
    ctx.progress.step(1.0, "seed model")
    seed_names = [n for n in model.names if n not in added]
    test = {a: [r for r in ds.records if r.affordance == a and r.split in ("test_A", "test_C")]
            for a in seed_names + added}
    evals = {a: _set(rs, z) for a, rs in test.items() if rs}
    pools = {a: _set([r for r in ds.records if r.affordance == a and r.split == "train"], z) for a in added}

    def seed_accuracy(axes) -> float:
        return float(np.mean([axis_metrics(axes, a, evals[a])["accuracy"] for a in seed_names if a in evals]))

    base_axes = bb0.axes(prompts(seed_names))
    seed0 = seed_accuracy(base_axes)
    chains: dict[str, list[dict]] = {}
    for strategy, k in STRATEGIES.items():
        draws = 1 if k is None else cfg.seeds
        per_draw = []
        for d in range(draws):
            bb, names = bb0, list(seed_names)
            rounds: list[dict[str, Any]] = [{"round": 0, "added": None, "seed_accuracy": seed0,
                                             "new_accuracy": None, "n_train": 0}]
            for i, a in enumerate(added, 1):
                pool = pools[a]
                data = pool if k is None else pool.subset(stratified_sample(pool.labels, pool.object_ids, k,
                                                                            cfg.seed * 100 + d * 10 + i))
                names = names + [a]
                tcfg = TextLearnerConfig(steps=cfg.text_steps, seed=cfg.seed + d, replay_per_affordance=0,
                                         threads=cfg.threads)
                fit = TextLearner(bb, prompts(names), tcfg, replay=None).fit(a, data)
                bb = fit.backbone(bb)
                rounds.append({"round": i, "added": a, "seed_accuracy": seed_accuracy(fit.axes),
                               "new_accuracy": axis_metrics(fit.axes, a, evals[a])["accuracy"] if a in evals else None,
                               "n_train": data.n})
                ctx.progress.step(0.02)
            per_draw.append(rounds)
        chains[strategy] = [{"round": i, "added": per_draw[0][i]["added"],
                             "seed_accuracy": float(np.mean([p[i]["seed_accuracy"] for p in per_draw])),
                             "new_accuracy": (None if per_draw[0][i]["new_accuracy"] is None else
                                              float(np.mean([p[i]["new_accuracy"] for p in per_draw]))),
                             "n_train": per_draw[0][i]["n_train"], "draws": draws}
                            for i in range(len(per_draw[0]))]
    return {"variant": ctx.variant, "seed_affordances": seed_names, "added": added, "strategies": chains,
            "text_steps": cfg.text_steps, "paper": paper.INCREMENTAL}


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "arch": ctx.arch, "init": ctx.init_key, "params": ctx.train_params(ctx.variant),
              "added": added_affordances(ctx), "seeds": ctx.cfg.seeds, "text_steps": ctx.cfg.text_steps}
    return ctx.cached("incremental", inputs, lambda: compute(ctx))
