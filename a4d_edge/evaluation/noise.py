"""Section 4: robustness to label noise (the paper injects flipped labels into training).

A fraction of the training records' labels is flipped (chosen by seed, the same records
at every level's prefix), the model is trained again, and accuracy is measured on the
clean test labels of the seen affordances (settings A and C).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from . import paper
from .context import Context, seen_lists
from .metrics import decision_summary
from .models import torch_predictions


def noisy_records(ctx: Context, percent: int) -> tuple[list, int]:
    recs = list(ctx.ds.records)
    train_idx = [i for i, r in enumerate(recs) if r.split == "train"]
    order = np.random.default_rng(ctx.cfg.seed + 7).permutation(len(train_idx))
    flip = {train_idx[j] for j in order[: int(round(percent / 100 * len(train_idx)))]}
    return [dataclasses.replace(r, label=1 - r.label) if i in flip else r for i, r in enumerate(recs)], len(flip)


def compute(ctx: Context) -> dict:
    seen, _ = seen_lists(ctx.ds)
    rows = []
    for pct in ctx.cfg.noise_levels:
        if pct == 0:
            data, flipped = ctx.ds.root, 0  # the clean dataset: the same training as section 1's variant
        else:
            recs, flipped = noisy_records(ctx, pct)
            data = ctx.derived_dataset(f"noise{pct}", recs)
        model = ctx.train(data, ctx.variant, f"{pct} % label noise")
        pred, _, _ = torch_predictions(ctx, model, seen)
        ctx.progress.step(1.0, f"{pct} % noise")
        row: dict[str, Any] = {"noise_percent": pct, "flipped": flipped}
        for s in ("test_A", "test_C"):
            d = decision_summary(pred.where([s]))
            row[s] = {k: d.get(k) for k in ("n", "accuracy", "se", "balanced_accuracy", "constant_accuracy")}
        both = decision_summary(pred.where(["test_A", "test_C"]))
        row["seen_affordances"] = {k: both.get(k) for k in ("n", "accuracy", "se", "balanced_accuracy")}
        rows.append(row)
    return {"variant": ctx.variant, "rows": rows, "train_records": len(ctx.ds.split("train")), "paper": paper.NOISE}


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "arch": ctx.arch, "init": ctx.init_key, "params": ctx.train_params(ctx.variant),
              "levels": list(ctx.cfg.noise_levels)}
    return ctx.cached("noise", inputs, lambda: compute(ctx))
