"""Predictions of a model on the dataset: torch + the numpy reference, or the shipped fused graph.

Trained variants are evaluated with their torch embeddings and ``a4d_edge.method`` (the
graph's arithmetic, proven equal to the graph in tests/export and, for the shipped model,
in the fidelity section); the shipped model goes through its fused graph and bundle,
exactly as ``a4d-edge eval`` does.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..calibrate import fit_tables
from ..evaluate import graph_outputs
from ..method import AxisSet, CalibrationTables
from ..vocabulary import PROMPT_TEMPLATE, AffordancePrompt
from .context import Context, TrainedModel
from .metrics import Predictions, from_embeddings, from_graph_outputs

#: how tables and conformal sets are fitted; part of the cache key of every section that fits them
CALIBRATION_FIT = "lambda"  # unclipped λ (graph contract a4d.fused/v2); before: r = clip(λ, 0, 1)
LETTER = {"test_A": "A", "test_B": "B", "test_C": "C", "test_D": "D"}


def prompts(names: Sequence[str]) -> list[AffordancePrompt]:
    return [AffordancePrompt.default(n, PROMPT_TEMPLATE) for n in names]


def axes_for(bb: Any, names: Sequence[str]) -> AxisSet:
    axes: AxisSet = bb.axes(prompts(names))
    return axes


def torch_predictions(ctx: Context, model: TrainedModel | None, names: Sequence[str], *,
                      weights: str | None = None, key: str | None = None) -> tuple[Predictions, AxisSet, Any]:
    """λ of every record of ``names`` (all splits) from the model's embeddings and default-prompt axes."""
    bb = ctx.backbone(model, weights)
    z = ctx.embeddings(key or (model.key if model is not None else f"init:{weights}:{ctx.arch}:{ctx.cfg.seed}"), bb)
    axes = axes_for(bb, names)
    return from_embeddings(ctx.ds.records, z, axes), axes, bb


def fit_isotonic(pred: Predictions, names: Sequence[str], split: str = "calib") -> tuple[CalibrationTables, dict]:
    """Per-axis isotonic tables fitted on the ``split`` rows' λ (identity where an axis has too few), and notes."""
    cal = pred.where([split])
    knots, notes = [], {}
    for n in names:
        m = cal.affordance == n
        t, note = fit_tables(cal.lam[m][:, None], cal.y[m][:, None].astype(np.float32),
                             np.ones((int(m.sum()), 1), bool))
        x, y = t.x[0], t.y[0]
        knots.append((x, y))
        notes[n] = note[0]
    return CalibrationTables.from_knots(knots), notes


def calibrated(pred: Predictions, names: Sequence[str]) -> tuple[Predictions, dict]:
    tables, notes = fit_isotonic(pred, names)
    return pred.with_tables(names, tables), notes


def graph_predictions(ctx: Context, splits: Sequence[str] | None = None, engine_name: str = "model.onnx",
                      tau: float | None = None) -> tuple[Predictions, Any]:
    """The shipped graph + bundle on the dataset's records of the bundle's names (λ and η from the graph)."""
    head, bundle = ctx.head()
    eng = ctx.engine(engine_name)
    recs = [r for r in ctx.ds.records if (splits is None or r.split in splits) and r.affordance in head.names]
    outs = graph_outputs(eng, head, ctx.ds, {r.image for r in recs}, ctx.cfg.tau if tau is None else tau)
    lam = {im: o["lambda"] for im, o in outs.items()}
    prob = {im: o["prob"] for im, o in outs.items()}
    return from_graph_outputs(recs, list(head.names), lam, prob), outs
