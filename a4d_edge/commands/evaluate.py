"""``a4d-edge eval``: accuracy, ECE and uncertainty per setting A–D through the fused graph."""

from __future__ import annotations

from pathlib import Path

from ..errors import UserInputError


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a fused graph (+ bundle) on a dataset's test splits, per setting A–D")
    p.add_argument("--model", required=True, help="fused graph (.onnx)")
    p.add_argument("--bundle", default=None, help="axis bundle to feed (default: the graph's built-in head)")
    p.add_argument("--trusted", nargs="+", default=None, help="keys the bundle must verify against")
    p.add_argument("--dataset", required=True)
    p.add_argument("--tau", type=float, default=None)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None, help="write the results as JSON too")
    p.set_defaults(func=_eval)


def _eval(args) -> int:
    from .. import bundle as B
    from ..dataset import load_dataset
    from ..evaluate import evaluate_graph, format_results, results_json
    from ..keys import TrustedKeys
    from ..runtime.engine import Head, InferenceEngine

    eng = InferenceEngine(args.model, threads=args.threads)
    if args.bundle:
        if not args.trusted:
            raise UserInputError("--bundle needs --trusted keys")
        b = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted), expect_fingerprint=eng.info.fingerprint,
                     expect_dim=eng.info.embedding_dim)
        head = Head(b.axes, b.tables, b.version, b.bundle_id)
    else:
        raise UserInputError("pass --bundle (with --trusted): the built-in head's arrays are not readable without onnx")
    ds = load_dataset(args.dataset)
    res = evaluate_graph(eng, head, ds, tau=args.tau)
    synthetic = " (synthetic data)" if ds.meta.get("synthetic") else ""
    print(format_results(res, f"{args.model} + bundle v{head.version} on {args.dataset}{synthetic}"))
    if args.json:
        Path(args.json).write_text(results_json(res))
    return 0
