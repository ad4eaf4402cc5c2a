"""``a4d-edge export`` and ``a4d-edge bench export``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from a4d_edge.cliutil import add_parser
from a4d_edge.errors import UserInputError
from a4d_edge.model_args import add_model_args


def register(sub) -> None:
    p = add_parser(sub, "export", help="fuse encoder + axes + calibration into one ONNX graph and prove parity")
    add_model_args(p)
    _head_args(p)
    p.add_argument("--out", required=True, help="output directory (model.onnx, export_report.json, bundle.a4db), "
                                                "written as a whole; an existing non-empty one needs --force")
    p.add_argument("--force", action="store_true", help="replace an existing --out folder (as a whole, by rename)")
    p.add_argument("--int8", choices=["auto", "off", "force"], default="auto",
                   help="auto: keep a reduced precision only if faster here and within the flip/drift gate")
    p.add_argument("--threads", type=int, default=2, help="threads for the parity and timing runs")
    p.add_argument("--verify-images", type=int, default=32, help="images the parity check runs on")
    p.add_argument("--dedup-objects", type=int, default=64,
                   help="objects of --verify-dataset (all their views, up to 4) whose same-object vs "
                        "different-object cosines set the graph's embedding-dedup threshold a4d.dedup_cosine "
                        "(0: not measured, none stored)")
    _gate_args(p)
    p.add_argument("--weights-fp16", action="store_true",
                   help="round encoder weights to fp16 and store them so (half the file; the report counts flips)")
    p.add_argument("--no-reparameterize", action="store_true",
                   help="export MobileOne/FastViT towers with their train-time branches (slower; for comparison)")
    p.set_defaults(func=_export)


def register_bench(bench_sub) -> None:
    b = add_parser(bench_sub, "export", help="torch eager vs every backend × precision, per batch size, with FLOPs, "
                                             "GFLOP/s, weight bytes and the GEMM peak (random weights are fine)")
    add_model_args(b, random_ok=True)
    _head_args(b)
    b.add_argument("--graph", default=None,
                   help="bench an exported fused graph instead (no torch): its encoder is cut out, quantised and "
                        "fused again with the same head; the fp32 graph is the reference")
    b.add_argument("--threads", type=int, default=2, help="threads for torch and every backend")
    b.add_argument("--repeats", type=int, default=20, help="timed runs per row")
    b.add_argument("--batches", type=int, nargs="+", default=[1, 8], help="batch sizes")
    b.add_argument("--no-int8", action="store_true", help="no int8 graphs (fp32 and bf16 only)")
    b.add_argument("--verify-images", type=int, default=32, help="images the gate runs on")
    _gate_args(b)
    b.add_argument("--no-peak", action="store_true", help="skip measuring the machine's GEMM peak")
    b.add_argument("--cpu-time", action="store_true",
                   help="time CPU seconds, not wall time (needs --threads 1): latency without preemption, for a "
                        "shared, overloaded machine")
    b.add_argument("--no-reparameterize", action="store_true",
                   help="keep MobileOne/FastViT train-time branches on both sides (to see what folding buys)")
    b.add_argument("--save-graphs", default=None, metavar="DIR",
                   help="also write every candidate graph (<graph>.onnx) and the chosen one (model.onnx) here")
    b.add_argument("--sensitivity", default=None, metavar="PNG",
                   help="print the per-block int8 sensitivity scan (a transformer, with calibration crops) and plot "
                        "it here: which blocks move η, and so why int8 failed the gate and what int8-mixed keeps float")
    b.add_argument("--json", default=None, help="also write rows, gate and peak as JSON")
    b.add_argument("--png", default=None, help="also plot latency against batch size per backend (PNG)")
    b.set_defaults(func=_bench)


def _gate_args(p) -> None:
    g = p.add_argument_group("candidates and gate")
    g.add_argument("--backends", nargs="+", default=["auto"], metavar="BACKEND",
                   help="onnxruntime and/or openvino (default auto: every one installed here)")
    g.add_argument("--calib-dataset", default=None,
                   help="dataset whose calib split calibrates static and NNCF int8 (default: --verify-dataset)")
    g.add_argument("--calib-images", type=int, default=64, help="calibration crops")
    g.add_argument("--max-flip-rate", type=float, default=0.01,
                   help="gate: at most this share of decisions may flip against the fp32 reference")
    g.add_argument("--max-prob-drift", type=float, default=0.05, help="gate: at most this max |Δη|")


def _head_args(p) -> None:
    g = p.add_argument_group("head")
    g.add_argument("--train-report", default=None, help="train_report.json: model, weights and prompts")
    g.add_argument("--bundle", default=None, help="axis bundle for the built-in head (from a4d-edge calibrate)")
    g.add_argument("--trusted", action="append", default=None, metavar="KEY.pub",
                   help="a key the --bundle must verify against (a .pub file or folder; repeatable)")
    g.add_argument("--affordances", nargs="+", default=None,
                   help="zero-shot axes for these names (no bundle; default: the base vocabulary)")
    g.add_argument("--key", default=None, help="sign the head as base bundle out/bundle.a4db with this key")
    g.add_argument("--tau", type=float, default=0.1, help="the graph's default uncertainty band τ")
    g.add_argument("--verify-dataset", default=None,
                   help="dataset whose images prove parity (default: synthetic shapes)")


def _backbone_and_head(args):
    from a4d_edge import bundle as B
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.method import CalibrationTables
    from a4d_edge.model_args import backbone_and_prompts
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    if args.bundle:
        if not args.trusted:
            raise UserInputError("--bundle needs --trusted keys to verify it against")
        head = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted))
        bb, _ = backbone_and_prompts(args, head.names, "export a graph")
        if head.fingerprint != bb.encoder_fingerprint():
            raise UserInputError(f"{args.bundle} was made for encoder {head.fingerprint[:12]}, this model is "
                             f"{bb.encoder_fingerprint()[:12]}")
        return bb, head.axes, head.tables, head.prompts, head
    names = args.affordances or list(BASE_AFFORDANCES)
    bb, prompts = backbone_and_prompts(args, names, "export a graph")
    axes = bb.axes(prompts)
    return bb, axes, CalibrationTables.identity(axes.k), prompts, None


def _verification_images(args, cfg) -> np.ndarray:
    """Real crops from the dataset's non-calib splits (never the crops int8 was calibrated on), or shapes."""
    from a4d_edge.preprocess import prepare
    from a4d_edge.synthetic import shape_images

    from .crops import verification_crops

    n = getattr(args, "verify_images", 32)
    if args.verify_dataset:
        return verification_crops(args.verify_dataset, cfg, n)
    return np.stack([prepare(im, cfg) for im in shape_images(n, 64)])


def _dedup_crops(args, cfg):
    """(crops, object ids) of the verify dataset for the dedup threshold; None without one (said so)."""
    import logging

    from .dedup import object_crops

    if not args.verify_dataset or args.dedup_objects <= 0:
        if args.dedup_objects > 0:
            logging.getLogger("a4d_edge.export").info("no --verify-dataset: no embedding-dedup threshold measured")
        return None
    try:
        return object_crops(args.verify_dataset, cfg, args.dedup_objects)
    except UserInputError as e:
        logging.getLogger("a4d_edge.export").warning("no embedding-dedup threshold: %s", e)
        return None


def _calibration_images(args, cfg) -> np.ndarray | None:
    """The calib split's crops; None (static and NNCF int8 not built, said so) if there is none."""
    import logging

    from .crops import calibration_crops

    root = args.calib_dataset or args.verify_dataset
    if not root:
        return None
    try:
        return calibration_crops(root, cfg, args.calib_images)
    except UserInputError as e:
        if args.calib_dataset:  # asked for explicitly: a dataset without a calib split is an error
            raise
        logging.getLogger("a4d_edge.export").warning("no calibration crops (%s): static and NNCF int8 not built", e)
        return None


def _print_decision(rep: dict) -> None:
    for line in rep["decision"]["candidates"]:
        print(f"  {line}")
    for k, note in rep.get("graph_notes", {}).items():
        if note.startswith("not built"):
            print(f"  {k}: {note}")
    print(f"chosen: {rep['decision']['why']}")


def _export(args) -> int:
    from a4d_edge.fsutil import refuse_existing, staged_dir

    refuse_existing(args.out, args.force, "a model folder")  # before any slow work
    bb, axes, tables, prompts, head = _backbone_and_head(args)
    with staged_dir(args.out) as tmp:  # written aside, renamed into place at the end: Ctrl-C leaves nothing
        report = _export_into(args, tmp, bb, axes, tables, prompts, head)
    _print_export(args, report)
    return 0


def _export_into(args, tmp: Path, bb, axes, tables, prompts, head) -> dict:
    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey

    from .pipeline import ExportOptions, export_fused

    opts = ExportOptions(out=str(tmp), int8=args.int8, tau=args.tau, verify_images=args.verify_images,
                         threads=args.threads, max_flip_rate=args.max_flip_rate, max_prob_drift=args.max_prob_drift,
                         weights_fp16=args.weights_fp16, backends=tuple(args.backends),
                         reparameterize=not args.no_reparameterize)
    base = head
    if head is None and args.key:
        base = B.build(axes, tables, prompts=prompts, encoder_fingerprint=bb.encoder_fingerprint(), version=1,
                       key=SigningKey.load(args.key), tau_default=args.tau,
                       calibration={"method": "identity", "note": "zero-shot axes, not calibrated"})
    version, bid = (base.version, base.bundle_id) if base else (1, "")
    report = export_fused(bb, axes, tables, opts, _verification_images(args, bb.preprocess), bundle_version=version,
                          bundle_id=bid, calib=_calibration_images(args, bb.preprocess),
                          dedup_set=_dedup_crops(args, bb.preprocess))
    if base is not None:  # only once the graph exists and has passed verification
        B.write(base, tmp / "bundle.a4db")
    return report


def _print_export(args, report: dict) -> None:
    for k, p in report["parity"].items():
        print(f"parity {k:>4}: max|Δ| embedding {p['max_abs_embedding']:.2e}  λ {p['max_abs_lambda']:.2e}  "
              f"η {p['max_abs_prob']:.2e}  decision flips {p['decision_flips']}/{p['decisions']}  "
              f"uncertain flips {p['uncertain_flips']}")
    if report["reparameterized_blocks"]:
        print(f"reparameterised {report['reparameterized_blocks']} blocks before export (parity is against the "
              "unfolded torch model)")
    for k, t in report["timing_batch1"].items():
        print(f"{k:>20} batch 1: median {t['median_ms']:.2f} ms, p90 {t['p90_ms']:.2f} ms ({args.threads} threads)")
    if report["fp16_weight_rounding"]:
        r = report["fp16_weight_rounding"]
        print(f"fp16 weight rounding vs the unrounded model: {r['decision_flips']}/{r['decisions']} decision flips, "
              f"max |Δη| {r['max_abs_prob']:.2e}")
    print("gate (each candidate against the fp32 torch reference):")
    _print_decision(report)
    d = report.get("dedup")
    if d:
        print(f"dedup on {d['crops']} crops of {d['objects']} objects: " + (
            f"cosine {d['threshold']} (different-object pairs at or above it {d['different_pairs_merged']:.2%}, "
            f"same-object pairs caught {d['same_pairs_caught']:.2%}; a crop merged into a window of {d['window']} "
            f"other objects' crops: {_share(d['window_merge_rate'])}) -> a4d.dedup_cosine"
            if d["threshold"] is not None else f"no threshold stored ({d['why']})"))
    print(f"wrote {report['chosen']} -> {Path(args.out) / 'model.onnx'}"
          + (f' (run it with backend = "{report["backend"]}")' if report["backend"] != "onnxruntime" else ""))


def _share(x) -> str:
    return "n/a" if x is None else f"{x:.1%}"


def _bench(args) -> int:
    import onnx

    from a4d_edge import method as m
    from a4d_edge.preprocess import normalize
    from a4d_edge.runtime.engine import Head

    from . import candidates as cand
    from .bench import bench_export, format_peak, format_table, plot_latency, torch_pipeline
    from .flops import graph_flops, matmul_peak
    from .pipeline import candidate_weight_bytes
    from .quantize import encoder_input_name
    from .sensitivity import calib_score
    from .verify import verify_against

    backends = cand.resolve_backends(args.backends)
    if args.cpu_time and args.threads != 1:
        raise UserInputError("--cpu-time measures a latency only with --threads 1")
    torch_fn, folded = None, 0
    if args.graph:
        from .surgery import encoder_of, head_of, refuse

        if args.train_report or args.bundle or args.arch or args.weights:
            raise UserInputError("--graph benches that graph: no --train-report, --bundle, --arch or --weights")
        src = onnx.load(args.graph)
        info = _graph_info(src, args.graph)
        if info.precision != "fp32":
            raise UserInputError(f"{args.graph} is {info.precision}; bench the fp32 graph (model.fp32.onnx)")
        cfg, arch = info.preprocess, Path(args.graph).parent.name or "graph"
        axes, tables, tau = head_of(src)
        enc = encoder_of(src)
        src_blob = src.SerializeToString()

        def wrap(e: onnx.ModelProto, precision: str) -> bytes:
            if precision == "fp32" and e is enc:  # the graph itself, as shipped
                return src_blob
            data: bytes = refuse(src, e, precision).SerializeToString()
            return data
    else:
        import torch

        from a4d_edge.train.trainer import image_embeddings

        from .encoder import export_encoder
        from .graph import build_fused
        from .reparam import reparameterizable

        torch.set_num_threads(args.threads)
        bb, axes, tables, _, _ = _backbone_and_head(args)
        cfg, arch, tau = bb.preprocess, bb.spec.arch, args.tau
        rep = not args.no_reparameterize
        folded = reparameterizable(bb.model.visual) if rep else 0
        enc = export_encoder(bb.model, cfg.size, reparameterize=rep)
        fp = bb.encoder_fingerprint()
        torch_fn = torch_pipeline(bb, axes, reparameterize=rep)

        def wrap(e: onnx.ModelProto, precision: str) -> bytes:
            data: bytes = build_fused(e, cfg, axes, tables, fingerprint=fp, tau_default=tau,
                                      precision=precision).SerializeToString()
            return data
    images = _verification_images(args, cfg)
    calib = _calibration_images(args, cfg)
    flops = graph_flops(enc, {encoder_input_name(enc): normalize(images[:1], cfg)})
    if args.sensitivity and (args.no_int8 or calib is None or not len(calib) or flops["conv_share"] >= 0.5):
        raise UserInputError("--sensitivity scans a transformer's blocks in int8: it needs int8 on, calibration crops "
                             f"(--verify-dataset or --calib-dataset) and an encoder that is not convolutional (Conv is "
                             f"{flops['conv_share']:.0%} of this one's FLOPs)")
    head = Head(axes, tables)
    limits = cand.Limits(args.max_flip_rate, args.max_prob_drift)
    fp32 = wrap(enc, "fp32")  # the baseline candidate and the int8 scan's reference: serialised once
    score = None if calib is None or not len(calib) else calib_score(wrap, fp32, calib, head, tau, args.threads)
    scanned: list = []
    graphs, notes = cand.build_graphs(enc, wrap, int8="off" if args.no_int8 else "auto", conv_share=flops["conv_share"],
                                      calib_pixels=None if calib is None else normalize(calib, cfg), backends=backends,
                                      score=score, limits=limits, sensitivity_out=scanned, baseline=fp32)
    cands = cand.candidates(graphs, backends, notes)
    engines = cand.engines(cands, args.threads)
    if torch_fn is not None:
        ref = m.predict(image_embeddings(bb, images), axes, tables, tau)
    else:
        ref = m.predict(engines["fp32"].run(images, head, tau)["embedding"], axes, tables, tau)
    parity = {k: verify_against(e, images, ref, head, tau) for k, e in engines.items()}
    wbytes = candidate_weight_bytes(cands, graphs)
    rows = bench_export(engines, cfg.size, axes.k, torch_fn=torch_fn, arch=arch, threads=args.threads,
                        repeats=args.repeats, batches=args.batches, tau=tau, gflops_per_image=flops["gflops"],
                        weight_bytes=wbytes, clock="cpu" if args.cpu_time else "wall")
    batch1 = {r["backend"]: r for r in rows if r["batch"] == min(args.batches)}
    decision = cand.choose(cands, parity, batch1, limits)
    peak = None if args.no_peak else matmul_peak(args.threads, openvino=cand.OV in backends)
    print(format_table(rows))
    print(f"{arch}: {flops['gflops']:.3f} GFLOPs per image ("
          + ", ".join(f"{k} {v:.3f}" for k, v in flops["by_op"].items()) + ")"
          + (f"; {folded} blocks reparameterised on both sides" if folded else ""))
    if peak:
        print(format_peak(peak))
    print(f"gate ({len(images)} images × {axes.k} axes, against the fp32 "
          f"{'torch model' if torch_fn else 'graph'}; ratios at batch {min(args.batches)}):")
    _print_decision({"decision": decision.to_dict(), "graph_notes": notes})
    if args.sensitivity:
        from .sensitivity import format_sensitivity, plot_sensitivity

        print(f"int8 sensitivity, one block at a time against the float graph ({scanned[0].decisions // axes.k} "
              f"calib crops × {axes.k} axes):")
        print(format_sensitivity(scanned))
        plot_sensitivity(scanned, args.sensitivity, f"{arch}: int8 one block at a time", args.max_prob_drift)
        print(f"wrote {args.sensitivity}")
    if args.json:
        Path(args.json).write_text(json.dumps({
            "arch": arch, "rows": rows, "gflops_per_image": flops["gflops"], "gflops_by_op": flops["by_op"],
            "weight_bytes": wbytes, "peak_gflops_s": peak, "parity": {k: p.to_dict() for k, p in parity.items()},
            "decision": decision.to_dict(), "graph_notes": notes, "backends": list(backends),
            "reparameterized_blocks": folded, "verify_images": len(images),
            "calibration_crops": 0 if calib is None else len(calib),
            "int8_sensitivity": [r.to_dict() for r in scanned]}, indent=2))
    if args.png:
        plot_latency(rows, args.png, f"{arch}, K={axes.k}, {args.threads} threads")
    if args.save_graphs:
        from a4d_edge.fsutil import atomic_write_bytes

        d = Path(args.save_graphs)
        d.mkdir(parents=True, exist_ok=True)
        for key, blob in graphs.items():
            atomic_write_bytes(d / f"{key}.onnx", blob)
        chosen = next(c for c in cands if c.name == decision.chosen)
        atomic_write_bytes(d / "model.onnx", chosen.blob)
        print(f"wrote {len(graphs)} candidate graphs and the chosen {decision.chosen} (model.onnx) to {d}")
    return 0


def _graph_info(model, where: str):
    from a4d_edge.runtime.engine import GraphInfo

    from .graph import metadata

    return GraphInfo.from_metadata(metadata(model), where)
