"""``a4d-edge eval``: accuracy, ECE and uncertainty per setting A–D through the fused graph;
``a4d-edge eval report``: the paper's experiments on a dataset, as report.md + results.json."""

from __future__ import annotations

from pathlib import Path

from ..errors import UserInputError
from ..train import VARIANTS
from .cliutil import add_parser, load_engine


def register(sub) -> None:
    p = add_parser(sub, "eval", help="evaluate a fused graph (+ bundle) on a dataset's test splits, per setting A–D")
    p.add_argument("--model", default=None, help="fused graph (.onnx); required unless a subcommand is given")
    p.add_argument("--bundle", default=None,
                   help="axis bundle to feed (default: the graph's built-in head, read from the graph with onnx)")
    p.add_argument("--trusted", action="append", default=None, metavar="KEY.pub",
                   help="a key the --bundle must verify against (a .pub file or folder; repeatable)")
    p.add_argument("--dataset", default=None, help="an a4d.dataset/v1 folder with test_A..test_D splits (required)")
    p.add_argument("--tau", type=float, default=None, help="uncertainty band τ (default: the graph's)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--backend", choices=["onnxruntime", "openvino"], default="onnxruntime",
                   help="inference backend (openvino needs the extra: pip install 'a4d-edge[openvino]')")
    p.add_argument("--json", default=None, help="write the results as JSON too")
    p.add_argument("--compare", default=None, metavar="RESULTS.json",
                   help="an eval report's results.json (or another --json): is each setting within sampling error?")
    p.set_defaults(func=_eval)
    sub_eval = p.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")
    _register_report(sub_eval)
    _register_loops(sub_eval)


def _register_loops(sub) -> None:
    r = add_parser(sub, "loops", help="the real discovery peer learning a new affordance on a labelled world, "
                                      "each push scored on objects it never labelled (verdicts and bounds)")
    r.add_argument("--dataset", required=True, help="an a4d.dataset/v1 folder labelled for --affordance")
    r.add_argument("--model", required=True, help="the robots' fused graph (.onnx)")
    r.add_argument("--bundle", required=True, help="the robots' starting axis bundle (without --affordance)")
    r.add_argument("--trusted", action="append", required=True, metavar="KEY.pub",
                   help="a key the bundle verifies against (repeatable)")
    r.add_argument("--affordance", default="traversable", help="the new affordance the peer learns")
    r.add_argument("--loops", type=int, default=10, help="loops, each with another order of objects")
    r.add_argument("--labelled-fraction", type=float, default=0.5,
                   help="share of the objects the peer may see; the rest are never labelled")
    r.add_argument("--max-objects", type=int, default=0, help="at most this many objects reach the peer (0: all)")
    r.add_argument("--learn-every", type=int, default=4, help="objects between the peer's learning passes")
    r.add_argument("--seed", type=int, default=0, help="seed of the first loop's order (loop i: seed + i)")
    r.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    r.add_argument("--tau", type=float, default=None, help="τ (default: the bundle's)")
    r.add_argument("--json", default=None, help="write every verdict and push as JSON too")
    r.set_defaults(func=_loops)


def _loops(args) -> int:
    import json

    from ..discovery.loops import LoopsOptions, format_loops, run_loops

    opts = LoopsOptions(dataset=args.dataset, model=args.model, bundle=args.bundle, trusted=args.trusted,
                        affordance=args.affordance, loops=args.loops, labelled_fraction=args.labelled_fraction,
                        max_objects=args.max_objects, learn_every=args.learn_every, seed=args.seed,
                        threads=args.threads, tau=args.tau)
    res = run_loops(opts)
    print(format_loops(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=str))
    return 0


def _register_report(sub) -> None:
    from ..evaluation.context import SECTIONS

    r = add_parser(sub, "report", help="the paper's experiments on a dataset: report.md, PNG plots, results.json "
                                       "(resumable; --quick shrinks the trainings, not the data: for trying it)")
    r.add_argument("--dataset", required=True, help="an a4d.dataset/v1 folder (the affordance world or your photos)")
    r.add_argument("--out", required=True, help="report folder (report.md, *.png, results.json, cache/)")
    r.add_argument("--quick", action="store_true",
                   help="shrink every experiment (epochs, draws, label counts); every image is still embedded, "
                        "so the time grows with the dataset (docs/evaluation.md has measured times)")
    r.add_argument("--model", default=None, metavar="DIR",
                   help="a model folder (model.onnx, bundle.a4db, *.pub, model.pt): the shipped row, latency, "
                        "calibration and export fidelity are measured on it")
    r.add_argument("--trusted", action="append", default=[], metavar="KEY.pub",
                   help="keys the model folder's bundle verifies against (default: the folder's *.pub)")
    r.add_argument("--checkpoint", default=None, help="torch weights of the shipped graph (default: DIR/model.pt)")
    r.add_argument("--arch", default=None,
                   help="open_clip architecture (default: the model folder's, else a4d-small-cnn)")
    r.add_argument("--init-weights", default=None,
                   help="weights the variants start from, e.g. a pretrained checkpoint (default: random init)")
    r.add_argument("--variant", choices=VARIANTS, default=None,
                   help="the variant the single-model experiments train (default: the model folder's recipe, "
                        "else frozen_text)")
    r.add_argument("--epochs", type=int, default=None, help="training epochs (default: the recipe's, else 10)")
    r.add_argument("--lr", type=float, default=None, help="learning rate (default: the recipe's, else 1e-3)")
    r.add_argument("--batch-size", type=int, default=None, help="images per step (default: the recipe's, else 32)")
    r.add_argument("--set", dest="train_set", action="append", default=[], metavar="KEY=VALUE",
                   help="another TrainParams field for every training, e.g. --set caption_weight=0.5")
    r.add_argument("--seed", type=int, default=0, help="training and sampling seed")
    r.add_argument("--seeds", type=int, default=5, help="random draws per few-shot point")
    r.add_argument("--threads", type=int, default=2, help="torch and onnxruntime threads")
    r.add_argument("--backend", choices=["onnxruntime", "openvino"], default="onnxruntime",
                   help="backend the shipped graph runs on in the report (openvino needs the extra)")
    r.add_argument("--tau", type=float, default=0.1, help="uncertainty band τ")
    r.add_argument("--alpha", type=float, default=0.1, help="conformal miscoverage level")
    r.add_argument("--loo", type=int, default=0, help="held-out affordances in section 3 (0: every seen one)")
    r.add_argument("--sections", default=",".join(SECTIONS), help="comma-separated sections to run")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_report)


def _parse_set(items: list[str]) -> dict:
    import json

    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise UserInputError(f"--set {item!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def _report(args) -> int:
    import sys

    from ..evaluation import ReportConfig, run_report

    cfg = ReportConfig(dataset=args.dataset, out=args.out, quick=args.quick, model=args.model, trusted=args.trusted,
                       checkpoint=args.checkpoint, arch=args.arch, init_weights=args.init_weights, variant=args.variant,
                       epochs=args.epochs, lr=args.lr, batch_size=args.batch_size, train_set=_parse_set(args.train_set),
                       seed=args.seed, seeds=args.seeds, threads=args.threads, backend=args.backend, tau=args.tau,
                       alpha=args.alpha,
                       loo=args.loo, sections=tuple(s for s in args.sections.split(",") if s),
                       progress=not args.no_progress)
    res = run_report(cfg, argv=sys.argv[1:])
    print(f"{Path(args.out) / 'report.md'} ({res['meta']['wall_s'] / 60:.1f} min; every number in "
          f"{Path(args.out) / 'results.json'})")
    return 0


def _reference_settings(path: str) -> dict:
    """split → {accuracy, se, n} from an eval report's results.json (its shipped-model row) or an --json file."""
    import json

    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise UserInputError(f"--compare {path}: not readable JSON ({e})") from None
    if isinstance(data, dict) and "sections" in data:
        rows = data["sections"].get("settings", {}).get("rows", [])
        row = next((r for r in rows if r.get("kind") == "graph"), None)
        if row is None:
            raise UserInputError(f"--compare {path}: the report has no shipped-model row (it was run without --model)")
        return row["splits"]
    return data


def builtin_head(path: str | Path, engine):
    """The graph's own head: its ``axis_*``/``calib_*`` initializers (needs onnx, the train extra)."""
    from ..contract import HEAD_INPUTS
    from ..method import AxisSet, CalibrationTables
    from ..runtime.engine import Head

    try:
        import onnx
        from onnx import numpy_helper
    except ImportError:
        raise UserInputError("reading the graph's built-in head needs onnx (pip install 'a4d-edge[train]'); "
                             "or pass --bundle with --trusted") from None
    model = onnx.load(str(path), load_external_data=False)
    arrays = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer if t.name in HEAD_INPUTS}
    missing = sorted(set(HEAD_INPUTS) - set(arrays))
    if missing:
        raise UserInputError(f"{path}: the graph has no built-in {missing}; pass --bundle with --trusted")
    info = engine.info
    return Head(AxisSet(info.affordances, arrays["axis_pos"], arrays["axis_neg"]),
                CalibrationTables(arrays["calib_x"], arrays["calib_y"]), info.bundle_version, info.bundle_id)


def _eval(args) -> int:
    if not args.model or not args.dataset:
        raise UserInputError("a4d-edge eval needs --model and --dataset (or a subcommand: a4d-edge eval report ...)")
    from .. import bundle as B
    from ..dataset import load_dataset
    from ..evaluate import evaluate_graph, format_results, results_json
    from ..keys import TrustedKeys
    from ..runtime.engine import Head

    eng = load_engine(args.model, threads=args.threads, backend=args.backend)
    if args.bundle:
        if not args.trusted:
            raise UserInputError("--bundle needs --trusted keys")
        b = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted), expect_fingerprint=eng.info.fingerprint,
                     expect_dim=eng.info.embedding_dim)
        head = Head(b.axes, b.tables, b.version, b.bundle_id)
        which = f"bundle v{head.version}"
    else:
        head = builtin_head(args.model, eng)
        which = f"its built-in head v{head.version}"
    ds = load_dataset(args.dataset)
    res = evaluate_graph(eng, head, ds, tau=args.tau)
    synthetic = " (synthetic data)" if ds.meta.get("synthetic") else ""
    print(format_results(res, f"{args.model} + {which} on {args.dataset}{synthetic}"))
    if args.json:
        Path(args.json).write_text(results_json(res))
    if args.compare:
        from ..evaluate import compare_settings, format_comparison

        print()
        print(f"against {args.compare}:")
        print(format_comparison(compare_settings({k: vars(v) for k, v in res.items()},
                                                 _reference_settings(args.compare))))
    return 0
