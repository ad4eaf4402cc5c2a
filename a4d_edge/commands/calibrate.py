"""``a4d-edge calibrate``: isotonic tables on the held-out split → a signed axis bundle."""

from __future__ import annotations

import json
from pathlib import Path

from .common import add_model_args, spec_from_args


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="fit per-axis isotonic calibration and write a signed axis bundle")
    add_model_args(p)
    p.add_argument("--dataset", required=True)
    p.add_argument("--train-report", default=None, help="train_report.json: takes model, weights and prompts from it")
    p.add_argument("--key", required=True, help="private signing key (a4d-edge keys new)")
    p.add_argument("--out", required=True, help="bundle path (.a4db file or directory)")
    p.add_argument("--version", type=int, default=1)
    p.add_argument("--lineage", default="base")
    p.add_argument("--tau", type=float, default=0.1, help="default uncertainty band τ carried by the bundle")
    p.add_argument("--plot", default=None, help="reliability diagram PNG (default: next to the bundle)")
    p.set_defaults(func=_calibrate)


def backbone_and_prompts(args, names):
    from ..backbone import ModelSpec, load_backbone
    from ..train.trainer import load_report, prompts_for
    from ..vocabulary import PROMPT_TEMPLATE, AffordancePrompt

    prompts = None
    spec = spec_from_args(args)
    if getattr(args, "train_report", None):
        rep = load_report(args.train_report)
        spec = ModelSpec(**rep["model"])
        spec.weights = args.weights or rep["weights"]
        trained = {d["name"]: AffordancePrompt.from_dict(d) for d in rep["prompts"]}
        prompts = [trained.get(n) or prompts_for([n], PROMPT_TEMPLATE)[0] for n in names]
    bb = load_backbone(spec)
    if prompts is None:
        prompts = prompts_for(names, PROMPT_TEMPLATE)
    return bb, prompts


def _calibrate(args) -> int:
    from .. import bundle
    from ..calibrate import calibrate, reliability_diagram
    from ..dataset import load_dataset
    from ..keys import SigningKey
    from ..train.trainer import embed_dataset

    key = SigningKey.load(args.key)
    ds = load_dataset(args.dataset)
    bb, prompts = backbone_and_prompts(args, ds.affordances)
    axes = bb.axes(prompts)
    z = embed_dataset(bb, ds)
    res = calibrate(z, ds, axes)
    b = bundle.build(axes, res.tables, prompts=prompts, encoder_fingerprint=bb.encoder_fingerprint(),
                     version=args.version, key=key, lineage=args.lineage, tau_default=args.tau,
                     calibration={**res.provenance(), "dataset": str(args.dataset),
                                  "synthetic": bool(ds.meta.get("synthetic"))})
    out = bundle.write(b, args.out)
    plot = Path(args.plot) if args.plot else Path(str(out).removesuffix(".a4db") + "_reliability.png")
    reliability_diagram(z, ds, axes, res.tables, plot)
    print(json.dumps({"bundle": str(out), "summary": b.summary(), "ece_before": res.ece_before,
                      "ece_after": res.ece_after, "reliability_png": str(plot)}, indent=2))
    return 0
