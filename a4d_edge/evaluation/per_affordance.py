"""Section 2: per-affordance accuracy on an 80/20 image-level split (the paper's appendix table).

The paper splits images, not objects, 80/20: views of one object can land on both sides,
which is easier than the object-disjoint settings of section 1. Reproduced as stated on the
seen classes × seen affordances records (train, calib and test_A), with the zero-shot
axes of the starting point beside it (the paper's "Base CLIP" column).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import paper
from .context import Context, seen_lists
from .metrics import constant_accuracy, decision_summary
from .models import torch_predictions


def compute(ctx: Context) -> dict:
    seen, _ = seen_lists(ctx.ds)
    recs = [r for r in ctx.ds.records if r.split in ("train", "calib", "test_A") and r.affordance in seen]
    images = sorted({r.image for r in recs})
    rng = np.random.default_rng(ctx.cfg.seed)
    test_images = set(np.array(images)[rng.permutation(len(images))[: int(round(0.2 * len(images)))]].tolist())
    split_recs = [dataclasses.replace(r, split="test_A" if r.image in test_images else "train") for r in recs]
    data = ctx.derived_dataset("split80", split_recs)
    model = ctx.train(data, ctx.variant, "80/20 image-level split")
    test = [r for r in split_recs if r.split == "test_A"]
    pred, _, _ = torch_predictions(ctx, model, seen)
    pred = pred.where(affordances=seen)
    # torch_predictions reads the original dataset's records; take the split's test images instead
    pred = pred.select(np.isin(pred.image, sorted(test_images)))
    zs, _, _ = torch_predictions(ctx, None, seen, weights=ctx.cfg.init_weights,
                                 key=(f"init:{ctx.init_key}:{ctx.arch}" if ctx.cfg.init_weights
                                      else f"untrained:{ctx.arch}:{ctx.cfg.seed}"))
    zs = zs.select(np.isin(zs.image, sorted(test_images)))
    ctx.progress.step(1.0, "80/20 split")
    ours = decision_summary(pred)
    base = decision_summary(zs)
    per = {a: {"n": int(np.sum(pred.affordance == a)), "accuracy": ours["per_affordance"].get(a),
               "zero_shot": base["per_affordance"].get(a),
               "constant": constant_accuracy(pred.where(affordances=[a]))} for a in seen}
    return {"variant": ctx.variant, "images": len(images), "test_images": len(test_images), "n_test": len(test),
            "overall": {"accuracy": ours.get("accuracy"), "balanced_accuracy": ours.get("balanced_accuracy"),
                        "constant": ours.get("constant_accuracy"), "zero_shot": base.get("accuracy"),
                        "n": ours.get("n")},
            "per_affordance": per, "paper": paper.PER_AFFORDANCE,
            "zero_shot_of": "the starting checkpoint" if ctx.cfg.init_weights else "the untrained backbone"}


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "arch": ctx.arch, "init": ctx.init_key, "params": ctx.train_params(ctx.variant)}
    return ctx.cached("per_affordance", inputs, lambda: compute(ctx))
