"""``a4d-edge calibrate``: isotonic tables (or conformal sets folded into them) on the held-out split →
a signed axis bundle."""

from __future__ import annotations

import json
from pathlib import Path

from ..errors import UserInputError
from ..model_args import add_model_args, backbone_and_prompts
from .cliutil import add_parser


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
    p.add_argument("--parent", default=None, metavar="BUNDLE",
                   help="the bundle this calibration follows (e.g. the one the robots run, at another path): "
                        "this one takes its lineage and its version + 1")
    p.add_argument("--version", type=int, default=None,
                   help="the bundle's version; a robot accepts only a version above its active one (default: 1, "
                        "or the --parent's / the replaced --out bundle's version + 1 in the same lineage)")
    p.add_argument("--lineage", default=None,
                   help="the bundle's lineage (its key: a4d/discovery/<peer>/bundle/<lineage>); default: the "
                        "--parent's, else the replaced --out bundle's, else base")
    p.add_argument("--tau", type=float, default=0.1, help="default uncertainty band τ carried by the bundle")
    p.add_argument("--plot", default=None, help="reliability diagram PNG (default: next to the bundle)")
    p.add_argument("--calibration", choices=["isotonic", "conformal"], default="isotonic",
                   help="conformal: uncertain means the split-conformal set at level --alpha holds both labels "
                        "(folded into the tables for --tau; the graph and runtime are unchanged)")
    p.add_argument("--alpha", type=float, default=0.1, help="conformal miscoverage level (each class ≥ 1 − alpha)")
    p.set_defaults(func=_calibrate)


def _version_and_lineage(path: str | Path) -> tuple[int, str]:
    from .. import bundle

    manifest = json.loads(bundle.read(path)[bundle.MANIFEST])
    return int(manifest["version"]), str(manifest.get("lineage", "base"))


def next_version(out: str | Path, force: bool, lineage: str | None, asked: int | None,
                 parent: str | Path | None = None) -> tuple[int, str, int | None]:
    """(version, lineage, parent version) of a bundle about to be written at ``out``.

    An existing bundle there is refused without ``force``. The bundle it follows — ``parent``, else
    the one it replaces — fixes the lineage (unless given) and, in the same lineage, the version:
    its version + 1 (a robot that took it refuses a second bundle with its version as not_newer);
    an explicit version must be above it."""
    import logging

    from ..errors import BundleRejected
    from ..fsutil import refuse_existing

    refuse_existing(out, force, "a signed bundle")
    ref, where = None, None
    if parent is not None:
        try:
            ref, where = _version_and_lineage(parent), parent
        except (KeyError, ValueError, TypeError) as e:
            raise UserInputError(f"--parent {parent}: not a readable bundle ({e})") from None
        if lineage is not None and lineage != ref[1]:
            raise UserInputError(f"--parent {parent} is lineage {ref[1]!r}, --lineage says {lineage!r}")
    elif Path(out).exists():
        try:
            ref, where = _version_and_lineage(out), out
        except (BundleRejected, KeyError, ValueError, TypeError) as e:
            logging.getLogger("a4d_edge.calibrate").warning("replacing %s, which is not a readable bundle (%s)",
                                                            out, e)
    lin = lineage or (ref[1] if ref else "base")
    if ref is None or ref[1] != lin:
        return asked or 1, lin, None
    old_version = ref[0]
    if asked is not None and asked <= old_version:
        raise UserInputError(f"--version {asked} is not above v{old_version} of lineage {lin!r} at {where}: a robot "
                             f"that took that bundle would refuse this one (not_newer); leave --version out to "
                             f"get v{old_version + 1}")
    return asked or old_version + 1, lin, old_version


def _calibrate(args) -> int:
    from .. import bundle
    from ..calibrate import calibrate, reliability_diagram
    from ..dataset import load_dataset
    from ..keys import SigningKey
    from ..train.trainer import embed_dataset

    version, lineage, parent_version = next_version(args.out, args.force, args.lineage, args.version,
                                                    args.parent)  # before any slow work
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
                     version=version, key=key, lineage=lineage, parent_version=parent_version,
                     tau_default=args.tau,
                     calibration={**prov, "dataset": str(args.dataset),
                                  "synthetic": bool(ds.meta.get("synthetic"))})
    out = bundle.write(b, args.out)
    plot = Path(args.plot) if args.plot else Path(str(out).removesuffix(".a4db") + "_reliability.png")
    reliability_diagram(z, ds, axes, res.tables, plot)
    print(json.dumps({"bundle": str(out), "summary": b.summary(), "ece_before": res.ece_before,
                      "ece_after": res.ece_after, "reliability_png": str(plot)}, indent=2))
    return 0
