"""``a4d-edge model random|list|install-default``: random weights for an architecture (tests, smoke runs);
the architectures; the shipped default model and example configs written into a folder."""

from __future__ import annotations

from .cliutil import add_parser


def register(sub) -> None:
    p = add_parser(sub, "model", help="model utilities: random weights, the known architectures")
    ms = p.add_subparsers(dest="model_command", metavar="ACTION")
    ms.required = True
    r = add_parser(ms, "random", help="save random weights for an open_clip architecture to a local file")
    r.add_argument("--arch", required=True, help="architecture name (see `a4d-edge model list`)")
    r.add_argument("--out", required=True, help="the weights file to write")
    r.add_argument("--layout", choices=["state_dict", "a4d"], default="state_dict",
                   help="a4d: the A4D checkpoint layout (state_dict key, module. prefix)")
    r.add_argument("--quick-gelu", action="store_true", help="build the QuickGELU variant")
    r.add_argument("--seed", type=int, default=0, help="seed of the random initialisation")
    r.set_defaults(func=_random)
    ls = add_parser(ms, "list", help="list the architectures --arch accepts (the project's own first)")
    ls.set_defaults(func=_list)
    d = add_parser(ms, "install-default",
                   help="write the default model (models/default) and the example configs (configs/) "
                        "installed with a4d-edge into a folder")
    d.add_argument("--dir", default=".", help="folder to write models/default/ and configs/ into")
    d.add_argument("--force", action="store_true", help="overwrite files that exist")
    d.set_defaults(func=_install_default)


def _random(args) -> int:
    from ..backbone import save_random_weights

    path = save_random_weights(args.arch, args.out, seed=args.seed, layout=args.layout, quick_gelu=args.quick_gelu)
    print(path)
    return 0


def _list(args) -> int:
    import open_clip

    from ..backbone import CONFIG_DIR, register_configs

    register_configs(None)
    own = sorted(p.stem for p in CONFIG_DIR.glob("*.json"))
    print("project architectures (a4d_edge/model_configs):")
    for name in own:
        print(f"  {name}")
    print("open_clip architectures:")
    for name in open_clip.list_models():
        if name not in own:
            print(f"  {name}")
    return 0


def _install_default(args) -> int:
    from ..shipped import install_default

    for path in install_default(args.dir, force=args.force):
        print(path)
    return 0
