"""``a4d-edge fewshot``: how a new affordance's accuracy grows with labels, on the deployed encoder.

Embeddings come from the fused graph (what robots send in their uncertain messages), the
labels from an ``a4d.dataset/v1`` folder; each affordance is learned as if it were new
(``a4d_edge/discovery/fewshot.py``). With ``--weights`` the model's text tower is loaded
too, for the ``text`` learner and the text zero-shot axis.
"""

from __future__ import annotations

import argparse
import json
from typing import Any


def register(sub) -> None:
    p = sub.add_parser("fewshot", help="accuracy of a new affordance learned from 4, 8, 16, 32 labels",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", required=True, help="an a4d.dataset/v1 folder (e.g. a generated world)")
    p.add_argument("--model", required=True, help="the fused graph whose embeddings the robots send")
    p.add_argument("--affordance", action="append", required=True, metavar="NAME", help="repeatable")
    p.add_argument("--shots", default="4,8,16,32", help="comma-separated label counts")
    p.add_argument("--learners", default="prototype,text", help="comma-separated: prototype, text")
    p.add_argument("--seeds", type=int, default=5, help="random draws per shot count")
    p.add_argument("--arch", default=None, help="open_clip architecture of the model (for the text learner)")
    p.add_argument("--weights", default=None, help="the model's checkpoint with its text tower")
    p.add_argument("--bundle", default=None, help="a bundle whose axis is the zero-shot reference, if it has one")
    p.add_argument("--trusted", action="append", default=[], help="keys --bundle verifies against (repeatable)")
    p.add_argument("--splits", default="", help="comma-separated splits to use (default: all)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.set_defaults(func=_fewshot)


def _fewshot(args) -> int:
    import numpy as np

    from ..dataset import load_dataset
    from ..discovery.fewshot import format_table, measure_fewshot
    from ..errors import UserInputError
    from ..preprocess import load_image, prepare
    from ..runtime.engine import InferenceEngine
    from ..vocabulary import AffordancePrompt

    ds = load_dataset(args.dataset)
    eng = InferenceEngine(args.model, threads=args.threads)
    splits = [s for s in args.splits.split(",") if s]
    recs = [r for r in (ds.split(*splits) if splits else ds.records) if r.affordance in args.affordance]
    if not recs:
        raise UserInputError(f"{args.dataset}: no labels for {args.affordance}")
    images = sorted({r.image for r in recs})
    idx = {im: i for i, im in enumerate(images)}
    emb = np.zeros((len(images), eng.info.embedding_dim), np.float32)
    for i in range(0, len(images), 32):
        batch = np.stack([prepare(load_image(ds.root / im), eng.info.preprocess) for im in images[i:i + 32]])
        emb[i:i + len(batch)] = eng.run(batch, None, eng.info.tau_default)["embedding"]
    backbone = None
    if args.weights:
        from ..backbone import ModelSpec, load_backbone

        backbone = load_backbone(ModelSpec(arch=args.arch or "a4d-small-cnn", weights=args.weights))
    ref = None
    if args.bundle:
        from .. import bundle as B
        from ..keys import TrustedKeys

        ref = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted))
    out: dict[str, Any] = {"dataset": str(args.dataset), "model": str(args.model),
                           "synthetic": bool(ds.meta.get("synthetic")), "affordances": {}}
    shots = [int(s) for s in args.shots.split(",") if s]
    learners = [s for s in args.learners.split(",") if s]
    for name in args.affordance:
        rows = [r for r in recs if r.affordance == name]
        sel = np.array([idx[r.image] for r in rows])
        zero_shot = None
        if ref is not None and name in ref.names:
            zero_shot = ref.axes.select([name])
        elif backbone is not None:
            zero_shot = backbone.axes([AffordancePrompt.default(name)])
        prompts = [AffordancePrompt.default(name)]
        res = measure_fewshot(emb[sel], np.array([r.label for r in rows]), [r.object_id for r in rows],
                              shots=shots, learners=learners if backbone is not None else
                              [x for x in learners if x != "text"], seeds=args.seeds, name=name,
                              zero_shot_axes=zero_shot, backbone=backbone, prompts=prompts)
        out["affordances"][name] = res
        print(f"\n## {name} ({len(rows)} labelled crops, {len({r.object_id for r in rows})} objects)")
        print(format_table(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2, default=str)
    return 0
