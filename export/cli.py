"""``a4d-edge export`` and ``a4d-edge bench export``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from a4d_edge.commands.common import add_model_args
from a4d_edge.errors import UserInputError


def register(sub) -> None:
    p = sub.add_parser("export", help="fuse encoder + axes + calibration into one ONNX graph and prove parity")
    add_model_args(p)
    _head_args(p)
    p.add_argument("--out", required=True, help="output directory (model.onnx, export_report.json, bundle.a4db)")
    p.add_argument("--int8", choices=["auto", "off", "force"], default="auto",
                   help="auto: keep int8 only if faster here and within the flip/drift gate")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--verify-images", type=int, default=32)
    p.add_argument("--max-flip-rate", type=float, default=0.01)
    p.add_argument("--max-prob-drift", type=float, default=0.05)
    p.add_argument("--weights-fp16", action="store_true",
                   help="round encoder weights to fp16 and store them so (half the file; the report counts flips)")
    p.set_defaults(func=_export)


def register_bench(bench_sub) -> None:
    b = bench_sub.add_parser("export", help="torch eager vs onnxruntime fp32 / int8 latency, batch 1 and 8")
    add_model_args(b)
    _head_args(b)
    b.add_argument("--threads", type=int, default=2)
    b.add_argument("--repeats", type=int, default=20)
    b.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    b.add_argument("--no-int8", action="store_true")
    b.add_argument("--json", default=None, help="also write the rows as JSON")
    b.set_defaults(func=_bench)


def _head_args(p) -> None:
    g = p.add_argument_group("head")
    g.add_argument("--train-report", default=None, help="train_report.json: model, weights and prompts")
    g.add_argument("--bundle", default=None, help="axis bundle for the built-in head (from a4d-edge calibrate)")
    g.add_argument("--trusted", nargs="+", default=None, help="keys the --bundle must verify against")
    g.add_argument("--affordances", nargs="+", default=None, help="zero-shot axes for these names (no bundle)")
    g.add_argument("--key", default=None, help="sign the head as base bundle out/bundle.a4db with this key")
    g.add_argument("--tau", type=float, default=0.1)
    g.add_argument("--verify-dataset", default=None,
                   help="dataset whose images prove parity (default: synthetic shapes)")


def _backbone_and_head(args):
    from a4d_edge import bundle as B
    from a4d_edge.commands.calibrate import backbone_and_prompts
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.method import CalibrationTables
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    if args.bundle:
        if not args.trusted:
            raise UserInputError("--bundle needs --trusted keys to verify it against")
        head = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted))
        bb, _ = backbone_and_prompts(args, head.names)
        if head.fingerprint != bb.encoder_fingerprint():
            raise UserInputError(f"{args.bundle} was made for encoder {head.fingerprint[:12]}, this model is "
                             f"{bb.encoder_fingerprint()[:12]}")
        return bb, head.axes, head.tables, head.prompts, head
    names = args.affordances or list(BASE_AFFORDANCES)
    bb, prompts = backbone_and_prompts(args, names)
    axes = bb.axes(prompts)
    return bb, axes, CalibrationTables.identity(axes.k), prompts, None


def _verification_images(args, bb) -> np.ndarray:
    from a4d_edge.preprocess import load_image, prepare
    from a4d_edge.synthetic import shape_images

    n = getattr(args, "verify_images", 32)
    if args.verify_dataset:
        from a4d_edge.dataset import load_dataset

        ds = load_dataset(args.verify_dataset)
        paths = sorted({r.image for r in ds.records})
        rng = np.random.default_rng(0)
        pick = rng.choice(len(paths), size=min(n, len(paths)), replace=False)
        return np.stack([prepare(load_image(ds.root / paths[i]), bb.preprocess) for i in sorted(pick)])
    return np.stack([prepare(im, bb.preprocess) for im in shape_images(n, 64)])


def _export(args) -> int:
    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey

    from .pipeline import ExportOptions, export_fused

    bb, axes, tables, prompts, head = _backbone_and_head(args)
    opts = ExportOptions(out=args.out, int8=args.int8, tau=args.tau, verify_images=args.verify_images,
                         threads=args.threads, max_flip_rate=args.max_flip_rate, max_prob_drift=args.max_prob_drift,
                         weights_fp16=args.weights_fp16)
    base = head
    if head is None and args.key:
        base = B.build(axes, tables, prompts=prompts, encoder_fingerprint=bb.encoder_fingerprint(), version=1,
                       key=SigningKey.load(args.key), tau_default=args.tau,
                       calibration={"method": "identity", "note": "zero-shot axes, not calibrated"})
    version, bid = (base.version, base.bundle_id) if base else (1, "")
    report = export_fused(bb, axes, tables, opts, _verification_images(args, bb), bundle_version=version, bundle_id=bid)
    if base is not None:  # only once the graph exists and has passed verification
        B.write(base, Path(args.out) / "bundle.a4db")
    for k, p in report["parity"].items():
        print(f"parity {k:>4}: max|Δ| embedding {p['max_abs_embedding']:.2e}  λ {p['max_abs_lambda']:.2e}  "
              f"η {p['max_abs_prob']:.2e}  decision flips {p['decision_flips']}/{p['decisions']}  "
              f"uncertain flips {p['uncertain_flips']}")
    for k, t in report["timing_batch1"].items():
        print(f"ORT {k:>4} batch 1: median {t['median_ms']:.2f} ms, p90 {t['p90_ms']:.2f} ms ({args.threads} threads)")
    if report["fp16_weight_rounding"]:
        r = report["fp16_weight_rounding"]
        print(f"fp16 weight rounding vs the unrounded model: {r['decision_flips']}/{r['decisions']} decision flips, "
              f"max |Δη| {r['max_abs_prob']:.2e}")
    print(f"int8 gate: {report['int8_decision']}")
    print(f"chosen: {report['chosen']} -> {Path(args.out) / 'model.onnx'}")
    return 0


def _bench(args) -> int:
    from .bench import bench_export, format_table
    from .encoder import export_encoder
    from .graph import build_fused

    bb, axes, tables, _, _ = _backbone_and_head(args)
    enc = export_encoder(bb.model, bb.preprocess.size)
    fp = bb.encoder_fingerprint()
    graphs = {"fp32": build_fused(enc, bb.preprocess, axes, tables, fingerprint=fp).SerializeToString()}
    if not args.no_int8:
        from .quantize import quantize_encoder_dynamic

        graphs["int8"] = build_fused(quantize_encoder_dynamic(enc), bb.preprocess, axes, tables, fingerprint=fp,
                                     precision="int8").SerializeToString()
    rows = bench_export(bb, axes, tables, graphs, threads=args.threads, repeats=args.repeats, batches=args.batches)
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0
