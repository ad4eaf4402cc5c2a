"""``a4d-edge calibrate``: isotonic tables (or conformal sets folded into them) on the held-out split →
a signed axis bundle."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserInputError
from .cliutil import add_parser, quiet_open_clip
from .common import add_model_args, refuse_random, spec_from_args


def register(sub) -> None:
    p = add_parser(sub, "calibrate", help="fit per-axis isotonic calibration and write a signed axis bundle")
    add_model_args(p)
    p.add_argument("--dataset", required=True, help="an a4d.dataset/v1 folder; its calib split is used")
    p.add_argument("--train-report", default=None,
                   help="train_report.json: takes model, weights and prompts from it (the model flags may only "
                        "repeat what it says; --weights overrides its weights)")
    p.add_argument("--key", required=True, help="private signing key (a4d-edge keys new)")
    p.add_argument("--out", required=True, help="bundle path (.a4db file or directory); an existing one is "
                                                "refused unless --force")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --out bundle (of the same lineage: this one takes its version + 1)")
    p.add_argument("--version", type=int, default=None,
                   help="the bundle's version; a robot accepts only a version above its active one (default: 1, "
                        "or the replaced --out bundle's version + 1 when it has the same lineage)")
    p.add_argument("--lineage", default="base",
                   help="the bundle's lineage (its key: a4d/discovery/<peer>/bundle/<lineage>)")
    p.add_argument("--tau", type=float, default=0.1, help="default uncertainty band τ carried by the bundle")
    p.add_argument("--plot", default=None, help="reliability diagram PNG (default: next to the bundle)")
    p.add_argument("--calibration", choices=["isotonic", "conformal"], default="isotonic",
                   help="conformal: uncertain means the split-conformal set at level --alpha holds both labels "
                        "(folded into the tables for --tau; the graph and runtime are unchanged)")
    p.add_argument("--alpha", type=float, default=0.1, help="conformal miscoverage level (each class ≥ 1 − alpha)")
    p.set_defaults(func=_calibrate)


def report_path(report: str | Path, value: str | None) -> str | None:
    """A path from a train report: absolute, else relative to the report's folder, else (reports
    written before paths were stored so) relative to where train ran, else the report's folder by name."""
    if value is None:
        return None
    p = Path(value)
    if p.is_absolute():
        return str(p)
    base = Path(report).resolve().parent
    for cand in (base / p, Path.cwd() / p, base / p.name):
        if cand.exists():
            return str(cand)
    return str(base / p)


def _conflicts(args, model: dict) -> list[str]:
    """Model flags that contradict the train report's model."""
    out = []
    if args.arch is not None and args.arch != model.get("arch"):
        out.append(f"--arch {args.arch} (the report says {model.get('arch')})")
    if args.quick_gelu is not None and model.get("quick_gelu") is not None and args.quick_gelu != model["quick_gelu"]:
        out.append(f"--{'' if args.quick_gelu else 'no-'}quick-gelu (the report says {model['quick_gelu']})")
    if args.model_config is not None and args.model_config != model.get("config_file"):
        out.append(f"--model-config {args.model_config} (the report says {model.get('config_file')})")
    return out


def backbone_and_prompts(args, names, what: str = "sign a bundle"):
    from ..backbone import ModelSpec, load_backbone
    from ..train.trainer import load_report, prompts_for
    from ..vocabulary import PROMPT_TEMPLATE, AffordancePrompt

    prompts = None
    spec = spec_from_args(args)
    if getattr(args, "train_report", None):
        try:
            rep = load_report(args.train_report)
        except ValueError as e:
            raise UserInputError(str(e)) from None
        bad = _conflicts(args, rep["model"])
        if bad:
            raise UserInputError(f"{args.train_report} fixes the model; conflicting flags: {', '.join(bad)}")
        model = dict(rep["model"])
        model["config_file"] = report_path(args.train_report, model.get("config_file"))
        spec = ModelSpec(**model)
        spec.weights = args.weights or report_path(args.train_report, rep["weights"])
        trained = {d["name"]: AffordancePrompt.from_dict(d) for d in rep["prompts"]}
        prompts = [trained.get(n) or prompts_for([n], PROMPT_TEMPLATE)[0] for n in names]
    refuse_random(spec, args, what)
    with quiet_open_clip():
        bb = load_backbone(spec)
    if prompts is None:
        prompts = prompts_for(names, PROMPT_TEMPLATE)
    return bb, prompts


def next_version(out: str | Path, force: bool, lineage: str, asked: int | None) -> int:
    """The version of a bundle about to be written at ``out``: an existing bundle there is refused
    without ``force``; replacing one of the same lineage takes its version + 1 (a robot that took it
    refuses a second bundle with its version as not_newer), and an explicit version must be above it."""
    import logging

    from .. import bundle
    from ..errors import BundleRejected
    from ..fsutil import refuse_existing

    refuse_existing(out, force, "a signed bundle")
    if not Path(out).exists():
        return asked or 1
    try:
        manifest = json.loads(bundle.read(out)[bundle.MANIFEST])
        old_version, old_lineage = int(manifest["version"]), str(manifest.get("lineage", "base"))
    except (BundleRejected, KeyError, ValueError, TypeError) as e:
        logging.getLogger("a4d_edge.calibrate").warning("replacing %s, which is not a readable bundle (%s)", out, e)
        return asked or 1
    if old_lineage != lineage:
        return asked or 1
    if asked is not None and asked <= old_version:
        raise UserInputError(f"--version {asked} is not above v{old_version} of lineage {lineage!r} at {out}: a robot "
                             f"that took that bundle would refuse this one (not_newer); leave --version out to "
                             f"get v{old_version + 1}")
    return asked or old_version + 1


def _calibrate(args) -> int:
    from .. import bundle
    from ..calibrate import calibrate, reliability_diagram
    from ..dataset import load_dataset
    from ..keys import SigningKey
    from ..train.trainer import embed_dataset

    version = next_version(args.out, args.force, args.lineage, args.version)  # before any slow work
    key = SigningKey.load(args.key)
    ds = load_dataset(args.dataset)
    bb, prompts = backbone_and_prompts(args, ds.affordances)
    axes = bb.axes(prompts)
    z = embed_dataset(bb, ds)
    res = calibrate(z, ds, axes)
    tables, prov = res.tables, res.provenance()
    if args.calibration == "conformal":
        from ..calibrate import conformal_tables

        tables, prov = conformal_tables(z, ds, axes, res, args.alpha, args.tau)
    b = bundle.build(axes, tables, prompts=prompts, encoder_fingerprint=bb.encoder_fingerprint(),
                     version=version, key=key, lineage=args.lineage, tau_default=args.tau,
                     calibration={**prov, "dataset": str(args.dataset),
                                  "synthetic": bool(ds.meta.get("synthetic"))})
    out = bundle.write(b, args.out)
    plot = Path(args.plot) if args.plot else Path(str(out).removesuffix(".a4db") + "_reliability.png")
    reliability_diagram(z, ds, axes, res.tables, plot)
    print(json.dumps({"bundle": str(out), "summary": b.summary(), "ece_before": res.ece_before,
                      "ece_after": res.ece_after, "reliability_png": str(plot)}, indent=2))
    return 0
