"""``a4d-edge label``: a person labels stored uncertain crops yes/no in the terminal."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("label", help="answer yes/no for the discovery store's uncertain crops (the human oracle)")
    p.add_argument("--store", required=True, help="the discovery peer's SQLite store")
    p.add_argument("--affordance", action="append", default=None, metavar="NAME",
                   help="ask about this affordance (repeatable); "
                        "default: every vocabulary entry short of --need labels")
    p.add_argument("--limit", type=int, default=None, help="ask at most N questions")
    p.add_argument("--need", type=int, default=20, help="labels wanted per affordance when none is named (default 20)")
    p.add_argument("--who", default=None, help="your name: labels are stored as oracle human:<who> (default: $USER)")
    p.add_argument("--out-dir", default=None, help="where the crops are saved as PNG (default: a new temp folder)")
    p.set_defaults(func=_label)


def _label(args) -> int:
    from ..discovery.human import run_label

    run_label(args.store, affordances=args.affordance, limit=args.limit, who=args.who, out_dir=args.out_dir,
              need=args.need)
    return 0
