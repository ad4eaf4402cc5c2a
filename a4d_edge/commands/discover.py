"""``a4d-edge discover``: run the discovery peer; ``discover export``: its labels as a dataset."""

from __future__ import annotations

import argparse


def register(sub) -> None:
    p = sub.add_parser("discover", help="run the discovery peer (uncertain crops in, signed bundles out)",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("-c", "--config", default=None, help="discovery TOML (see docs/discovery.md)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set learn.learner='\"text\"' (repeatable)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.add_argument("--console", default=None, metavar="HOST:PORT",
                   help="serve the web console there (e.g. 127.0.0.1:8080; needs console.token or "
                        "console.password_env; see docs/console.md); default: console.bind, empty = off")
    p.set_defaults(func=_discover)
    ps = p.add_subparsers(dest="discover_command", metavar="ACTION")
    e = ps.add_parser("export", help="write the store's labelled crops as an a4d.dataset/v1 folder",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    e.add_argument("--store", required=True, help="the peer's SQLite store")
    e.add_argument("--out", required=True, help="new dataset folder")
    e.add_argument("--affordance", action="append", default=None, metavar="NAME",
                   help="export only these affordances (repeatable); default: every labelled one")
    e.add_argument("--calib-fraction", type=float, default=0.25, help="objects held out as the calib split")
    e.add_argument("--seed", type=int, default=0, help="seed of the train/calib split")
    e.set_defaults(func=_export)
    s = ps.add_parser("status", help="print a running peer's status (a Zenoh query)",
                      formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument("-c", "--config", default=None, help="the peer's TOML (for its name and Zenoh endpoints)")
    s.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (TOML value), e.g. --set peer='\"lab\"'")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="reach the peer here instead (repeatable, tried in order); default: the config's "
                        "listen endpoints, then its connect endpoints (this command never listens)")
    s.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for the reply")
    s.set_defaults(func=_status)


def register_bench(bench_sub) -> None:
    """``bench console`` (docs/console.md), ``bench fleet`` (docs/discovery.md); their modules import only
    the standard library until they run."""
    from ..discovery.console.bench import register_bench as console_bench
    from ..discovery.fleet_bench import register_bench as fleet_bench

    console_bench(bench_sub)
    fleet_bench(bench_sub)


def _discover(args) -> int:
    import dataclasses
    import json

    from ..config import load_config
    from ..discovery.config import DiscoveryConfig
    from ..discovery.peer import run_peer

    cfg = load_config(DiscoveryConfig, args.config, args.set)
    if args.console is not None:  # replace() re-runs the checks: a console needs a login secret
        cfg.console = dataclasses.replace(cfg.console, bind=args.console)
    if args.print_config:
        data = dataclasses.asdict(cfg)
        if data["console"]["token"]:
            data["console"]["token"] = "<set>"  # a login secret is never printed
        print(json.dumps(data, indent=2, default=str))
        return 0
    return run_peer(cfg)


def _export(args) -> int:
    from pathlib import Path

    from ..discovery.store import DiscoveryStore, is_database_url
    from ..errors import UserInputError

    if not is_database_url(args.store) and not Path(args.store).is_file():
        raise UserInputError(f"no discovery store at {args.store}")
    with DiscoveryStore(args.store, create=False) as store:
        out = store.export_dataset(args.out, affordances=args.affordance, calib_fraction=args.calib_fraction,
                                   seed=args.seed)
    print(f"wrote {out}")
    return 0


def _status(args) -> int:
    import json

    from .. import contract
    from ..config import load_config
    from ..discovery.config import DiscoveryConfig
    from ..errors import UserInputError
    from ..zenoh_config import open_client, reach_endpoints

    cfg = load_config(DiscoveryConfig, args.config, args.set)
    # a client session: the peer's own listen port is taken while it runs (docs/discovery.md)
    connect = list(args.connect) or reach_endpoints(cfg.zenoh)
    with open_client(connect, like=cfg.zenoh, what=f"discovery peer {cfg.peer!r}") as session:
        for reply in session.get(contract.peer_status_key(cfg.peer), timeout=args.timeout):
            if reply.ok is not None:
                print(json.dumps(json.loads(reply.ok.payload.to_bytes()), indent=2))
                return 0
    raise UserInputError(f"no discovery peer {cfg.peer!r} answered within {args.timeout} s")
