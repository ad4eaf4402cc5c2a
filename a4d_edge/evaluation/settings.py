"""Section 1: accuracy by setting A–D (the paper's Table 1), with baselines and latency.

Rows: zero-shot axes of the untrained backbone (and of the starting checkpoint when one is
given), the three fine-tuning variants trained here from that starting point, and the
shipped model through its fused graph and bundle. Labels are imbalanced, so each cell also
has the best constant guess and the balanced accuracy (0.5 for any constant).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ..dataset import TEST_SPLITS
from ..evaluate import SETTINGS
from ..metrics import constant_guess
from ..preprocess import load_image, prepare
from . import paper
from .context import VARIANTS, Context, seen_lists
from .metrics import Predictions, decision_summary
from .models import CALIBRATION_FIT, calibrated, graph_predictions, torch_predictions


def _summaries(pred: Predictions, tau: float) -> dict:
    return {s: decision_summary(pred.where([s]), tau) for s in TEST_SPLITS}


def latency(ctx: Context) -> dict:
    """Batch-1 median through the fused graph: all K axes, a one-axis head, and prepare()."""
    from ..runtime.engine import Head

    head, _ = ctx.head()
    eng = ctx.engine()
    rec = next(r for r in ctx.ds.records if r.split.startswith("test"))
    img = load_image(ctx.ds.root / rec.image)
    one = head.axes.select([head.names[0]])
    head1 = Head(one, type(head.tables)(head.tables.x[:1], head.tables.y[:1]))
    x = prepare(img, eng.info.preprocess)[None]
    n = max(3, ctx.cfg.latency_repeats)

    def med(fn) -> tuple[float, float]:
        for _ in range(3):
            fn()
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(ts)), float(np.percentile(ts, 90))

    k_med, k_p90 = med(lambda: eng.run(x, head, ctx.cfg.tau))
    one_med, _ = med(lambda: eng.run(x, head1, ctx.cfg.tau))
    prep_med, _ = med(lambda: prepare(img, eng.info.preprocess))
    return {"k": head.axes.k, "image_ms": k_med, "image_p90_ms": k_p90, "per_affordance_ms": k_med / head.axes.k,
            "one_axis_ms": one_med, "prepare_ms": prep_med, "repeats": n, "threads": ctx.cfg.threads,
            "precision": eng.info.precision, "input_size": eng.info.preprocess.size,
            "image_size": [int(img.shape[1]), int(img.shape[0])]}


def compute(ctx: Context) -> dict:
    names = list(ctx.ds.affordances)
    tau = ctx.cfg.tau
    rows: list[dict[str, Any]] = []
    pred, _, _ = torch_predictions(ctx, None, names, weights=None, key=f"untrained:{ctx.arch}:{ctx.cfg.seed}")
    pred, _ = calibrated(pred, names)
    rows.append({"name": "zero-shot (untrained)", "kind": "zero-shot",
                 "what": f"{ctx.arch}, random initialisation (seed {ctx.cfg.seed}), default prompts",
                 "splits": _summaries(pred, tau)})
    ctx.progress.step(1.0, "zero-shot")
    if ctx.cfg.init_weights:
        pred, _, _ = torch_predictions(ctx, None, names, weights=ctx.cfg.init_weights,
                                       key=f"init:{ctx.init_key}:{ctx.arch}")
        pred, _ = calibrated(pred, names)
        rows.append({"name": "zero-shot (init)", "kind": "zero-shot",
                     "what": f"the starting checkpoint {ctx.cfg.init_weights}, before the A4D loss",
                     "splits": _summaries(pred, tau)})
        ctx.progress.step(1.0, "zero-shot (init)")
    for v in VARIANTS:
        model = ctx.train(ctx.ds.root, v, f"variant {v}")
        pred, _, _ = torch_predictions(ctx, model, names)
        pred, _ = calibrated(pred, names)
        ctx.progress.step(1.0, f"variant {v}")
        rows.append({"name": v, "kind": "variant", "what": f"{v}, {ctx.epochs} epochs from "
                     f"{'the starting checkpoint' if ctx.cfg.init_weights else 'random initialisation'}",
                     "train_seconds": model.seconds, "splits": _summaries(pred, tau)})
    lat = None
    if ctx.model_dir is not None:
        gp, _ = graph_predictions(ctx, TEST_SPLITS)
        head, b = ctx.head()
        rows.append({"name": "shipped model", "kind": "graph",
                     "what": f"{ctx.model_dir}/model.onnx + bundle v{head.version} "
                             f"({b.manifest.get('calibration', {}).get('method', '?')} calibration), "
                             "through onnxruntime",
                     "splits": _summaries(gp, tau),
                     "names": list(head.names)})
        lat = latency(ctx)
        ctx.progress.step(1.0, "shipped model")
    seen, unseen = seen_lists(ctx.ds)
    constant = {}  # the best constant guess over every record of each split
    for s in TEST_SPLITS:
        recs = ctx.ds.split(s)
        if recs:
            guess = constant_guess([r.label for r in recs], [r.affordance for r in recs])
            constant[s] = {"n": len(recs), "accuracy": guess["accuracy"]}
    return {"rows": rows, "constant": constant, "latency": lat, "settings": {s: SETTINGS[s] for s in TEST_SPLITS},
            "tau": tau, "seen_affordances": seen, "unseen_affordances": unseen, "paper": paper.TABLE1,
            "paper_row": paper.TABLE1_ROW}


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "arch": ctx.arch, "init": ctx.init_key, "model": ctx.model_files_key(),
              "params": {v: ctx.train_params(v) for v in VARIANTS}, "tau": ctx.cfg.tau,
              "latency_repeats": ctx.cfg.latency_repeats, "calibration_fit": CALIBRATION_FIT}
    return ctx.cached("settings", inputs, lambda: compute(ctx))
