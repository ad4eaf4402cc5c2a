"""Section 6: calibration and uncertainty — ECE and reliability before and after isotonic
calibration, risk–coverage and AURC, and the uncertainty-guided fallback to an oracle.

The model under test is the shipped graph + bundle when a model folder is given (η from
the graph), else the single-model variant trained here with isotonic tables fitted on
``calib``. Only affordances with calibration records are read here (the others keep
identity tables). The oracle answers with the dataset's label: in the affordance world
that *is* the simulator's physics label, which a sample of deferred cases re-checks by
running the simulator oracle (``a4d_edge.world.oracle``). A monotone calibration cannot
change the ranking within one axis, but the tables differ per axis, so deferring by
|η − ½| and by |λ − ½| are compared.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import paper
from .context import Context
from .metrics import (
    Predictions,
    accuracy_at,
    decision_summary,
    deferred_for_accuracy,
    fallback_curve,
    reliability,
    risk_coverage,
    tau_sweep,
)
from .models import CALIBRATION_FIT, calibrated, graph_predictions, torch_predictions

SPLITS = {"A": ("test_A",), "C": ("test_C",), "A+C": ("test_A", "test_C")}
FRACTIONS = tuple(round(0.02 * i, 2) for i in range(26))
TAUS = (0.01, 0.02, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.49)


def model_under_test(ctx: Context) -> tuple[Predictions, str]:
    """Calibrated predictions on calib, test_A and test_C of the affordances that have calib records."""
    cached = getattr(ctx, "_under_test", None)
    if cached is not None:
        return cached
    calib_names = sorted({r.affordance for r in ctx.ds.split("calib")}, key=ctx.ds.affordances.index)
    if ctx.model_dir is not None:
        pred, _ = graph_predictions(ctx, ("calib", "test_A", "test_C"))
        head, b = ctx.head()
        source = (f"the shipped model: {ctx.model_dir}/model.onnx + bundle v{head.version} "
                  f"({b.manifest.get('calibration', {}).get('method', '?')} tables), through onnxruntime")
    else:
        model = ctx.train(ctx.ds.root, ctx.variant, f"variant {ctx.variant}")
        pred, _, _ = torch_predictions(ctx, model, calib_names)
        pred, _ = calibrated(pred, calib_names)
        source = f"the {ctx.variant} variant trained here, isotonic tables fitted on calib (numpy reference)"
    pred = pred.where(("calib", "test_A", "test_C"), calib_names)
    ctx._under_test = (pred, source)  # type: ignore[attr-defined]
    return pred, source


def oracle_check(ctx: Context, p: Predictions, n: int) -> dict[str, Any]:
    """Re-run the simulator's physics test on ``n`` deferred records: does it give the dataset's label?"""
    from ..world.folder import is_world, progress_path

    root = ctx.ds.root
    if n <= 0 or not is_world(root):
        return {"checked": 0, "note": f"not a generated world ({progress_path(root).name} missing): the oracle is the "
                                      "dataset's label"}
    try:
        from ..world.oracle import SimulatorOracle
    except ImportError as e:  # pybullet missing
        return {"checked": 0, "note": f"simulator not importable ({e}): the oracle is the dataset's label"}
    order = np.argsort(np.abs(p.eta.astype(np.float64) - 0.5) if p.eta is not None else np.abs(p.lam - 0.5))
    seen: set[tuple[str, str]] = set()
    picks = []
    for i in order:
        key = (str(p.object_id[i]), str(p.affordance[i]))
        if key not in seen:
            seen.add(key)
            picks.append(int(i))
        if len(picks) >= n:
            break
    oracle = SimulatorOracle.from_dataset(root)
    agree = sum(int(oracle.label(p.object_id[i], p.affordance[i]).label) == int(p.y[i]) for i in picks)
    return {"checked": len(picks), "agree": int(agree), "note": "the simulator oracle re-ran the physics test on "
            "the least certain (object, affordance) pairs"}


def compute(ctx: Context) -> dict:
    pred, source = model_under_test(ctx)
    out: dict[str, Any] = {"source": source, "tau": ctx.cfg.tau, "splits": {}, "paper": paper.FALLBACK,
                           "affordances": sorted(set(pred.affordance), key=ctx.ds.affordances.index)}
    for name, splits in SPLITS.items():
        p = pred.where(splits)
        if not len(p):
            continue
        assert p.eta is not None
        fb = {by: fallback_curve(p, by, FRACTIONS) for by in ("eta", "lambda")}
        out["splits"][name] = {
            "n": len(p), "summary": decision_summary(p, ctx.cfg.tau),
            "reliability": {"before": reliability(p.r, p.y), "after": reliability(p.eta, p.y)},
            "risk_coverage": {by: risk_coverage(p, by) for by in ("eta", "lambda")},
            "fallback": fb, "tau_sweep": tau_sweep(p, TAUS),
            "at_20": {by: accuracy_at(fb[by], 0.20) for by in fb},
            "deferred_for_93": {by: deferred_for_accuracy(fb[by], 0.93) for by in fb},
            "deferred_for_971": {by: deferred_for_accuracy(fb[by], 0.971) for by in fb},
        }
    c = pred.where(("test_C",)) if len(pred.where(("test_C",))) else pred.where(("test_A",))
    ctx.progress.note("simulator oracle check")
    out["oracle_check"] = oracle_check(ctx, c, ctx.cfg.oracle_checks)
    return out


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "model": ctx.model_files_key(), "arch": ctx.arch, "init": ctx.init_key,
              "params": ctx.train_params(ctx.variant), "tau": ctx.cfg.tau, "oracle_checks": ctx.cfg.oracle_checks,
              "calibration_fit": CALIBRATION_FIT}
    return ctx.cached("uncertainty", inputs, lambda: compute(ctx))
