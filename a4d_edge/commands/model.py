"""``a4d-edge model random``: write random weights for an architecture (tests, smoke runs)."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("model", help="model utilities")
    ms = p.add_subparsers(dest="model_command", metavar="ACTION")
    ms.required = True
    r = ms.add_parser("random", help="save random weights for an open_clip architecture to a local file")
    r.add_argument("--arch", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--layout", choices=["state_dict", "a4d"], default="state_dict",
                   help="a4d: the A4D checkpoint layout (state_dict key, module. prefix)")
    r.add_argument("--quick-gelu", action="store_true")
    r.add_argument("--seed", type=int, default=0)
    r.set_defaults(func=_random)


def _random(args) -> int:
    from ..backbone import save_random_weights

    path = save_random_weights(args.arch, args.out, seed=args.seed, layout=args.layout, quick_gelu=args.quick_gelu)
    print(path)
    return 0
