"""Section 8: export fidelity — the test splits through the shipped fused graph(s) against torch.

torch embeddings of the shipped checkpoint, with the bundle's head applied by the numpy
reference, against the graph's own outputs on the same prepared crops: accuracy of each,
decision and uncertainty flips, the largest |Δη| and |Δλ|, and the closest call. fp32 is
``model.onnx`` (or ``model.fp32.onnx`` when int8 shipped); int8 is read where it was built.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .. import method as m
from ..dataset import TEST_SPLITS
from ..evaluate import graph_outputs
from ..preprocess import load_image, prepare
from .context import Context
from .models import LETTER


def compute(ctx: Context) -> dict:
    if ctx.model_dir is None:
        return {"skipped": "no model folder (--model): nothing exported to compare"}
    ck = ctx.checkpoint_path()
    if ck is None:
        return {"skipped": f"{ctx.model_dir} has no model.pt (--checkpoint): no torch weights to compare with"}
    from ..backbone import ModelSpec, load_backbone
    from ..train.trainer import image_embeddings

    head, _ = ctx.head()
    tau = ctx.cfg.tau
    bb = load_backbone(ModelSpec(arch=ctx.arch, weights=str(ck)))
    graphs = {}
    for name in ("model.onnx", "model.fp32.onnx"):
        if (ctx.model_dir / name).is_file():
            eng = ctx.engine(name)
            graphs[eng.info.precision if name == "model.onnx" else "fp32"] = (name, eng)
    fp_graph = next(iter(graphs.values()))[1].info.fingerprint
    fp_torch = bb.encoder_fingerprint()
    recs = [r for r in ctx.ds.records if r.split in TEST_SPLITS and r.affordance in head.names]
    images = sorted({r.image for r in recs})
    eng0 = next(iter(graphs.values()))[1]
    ctx.progress.note("torch embeddings of the test images")
    z: dict[str, np.ndarray] = {}
    for i in range(0, len(images), 128):
        part = images[i:i + 128]
        x = np.stack([prepare(load_image(ctx.ds.root / im), eng0.info.preprocess) for im in part])
        z.update(zip(part, image_embeddings(bb, x), strict=True))
    ref = m.predict(np.stack([z[im] for im in images]), head.axes, head.tables, tau)
    idx = {im: i for i, im in enumerate(images)}
    names = list(head.names)
    out: dict[str, Any] = {"checkpoint": str(ck), "fingerprint_graph": fp_graph, "fingerprint_torch": fp_torch,
                           "same_encoder": fp_graph == fp_torch, "tau": tau, "graphs": {}}
    rows = np.array([idx[r.image] for r in recs])
    ks = np.array([names.index(r.affordance) for r in recs])
    y = np.array([r.label for r in recs]).astype(bool)
    splits = np.array([r.split for r in recs])
    torch_correct = ref.label[rows, ks] == y
    for precision, (fname, eng) in graphs.items():
        ctx.progress.note(f"graph {precision}")
        go = graph_outputs(eng, head, ctx.ds, images, tau)
        lab = np.stack([go[im]["label"] for im in images])
        unc = np.stack([go[im]["uncertain"] for im in images])
        prob = np.stack([go[im]["prob"] for im in images])
        lam = np.stack([go[im]["lambda"] for im in images])
        g_correct = lab[rows, ks] == y
        per = {}
        for s in TEST_SPLITS:
            msk = splits == s
            if msk.any():
                per[LETTER[s]] = {"n": int(msk.sum()), "torch": float(np.mean(torch_correct[msk])),
                                  "graph": float(np.mean(g_correct[msk])),
                                  "difference": float(np.mean(g_correct[msk]) - np.mean(torch_correct[msk])),
                                  "flips": int(np.sum(lab[rows, ks][msk] != ref.label[rows, ks][msk]))}
        out["graphs"][precision] = {
            "file": fname, "images": len(images), "decisions": int(lab.size),
            "decision_flips": int(np.sum(lab != ref.label)), "uncertain_flips": int(np.sum(unc != ref.uncertain)),
            "max_abs_prob": float(np.max(np.abs(prob - ref.prob))),
            "max_abs_lambda": float(np.max(np.abs(lam - ref.lam))),
            "closest_call": float(np.min(np.abs(ref.lam - 0.5))), "per_setting": per}
    return out


def run(ctx: Context) -> dict:
    inputs = {"data": ctx.dataset_key, "model": ctx.model_files_key(), "arch": ctx.arch, "tau": ctx.cfg.tau}
    return ctx.cached("fidelity", inputs, lambda: compute(ctx))
