"""a4d-edge: A4D affordance reasoning on CPU-only robots.

Each subcommand lives in the module that owns it and registers itself through a
``register(subparsers)`` function; those modules import heavy libraries only inside
their handlers, so ``a4d-edge run`` on a robot never touches torch.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# (module, register function); order is the order in --help.
SUBCOMMAND_MODULES = [
    "a4d_edge.commands.keys",
    "a4d_edge.commands.model",
    "a4d_edge.commands.bundle",
    "a4d_edge.commands.train",
    "a4d_edge.commands.calibrate",
    "a4d_edge.commands.evaluate",
    "a4d_edge.commands.demo",
    "a4d_edge.recipe",
    "a4d_edge.export.cli",
    "a4d_edge.world.cli",
    "a4d_edge.runtime.cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="a4d-edge", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    bench = sub.add_parser("bench", help="benchmarks: figures printed on demand, never timed tests")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bench_sub.required = True
    for name in SUBCOMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            # A subcommand whose module is missing from this install is simply absent.
            if e.name and name.startswith(e.name):
                continue
            raise
        mod.register(sub)
        if hasattr(mod, "register_bench"):
            mod.register_bench(bench_sub)
    return parser


def setup_logging(verbosity: int) -> None:
    """Our own INFO by default; other libraries' INFO (open_clip, the quantiser) from -vv."""
    logging.basicConfig(level=logging.DEBUG if verbosity >= 2 else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("a4d_edge").setLevel(logging.DEBUG if verbosity >= 1 else logging.INFO)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        logging.getLogger("a4d_edge").warning("interrupted")
        return 130
    except (ValueError, FileNotFoundError, PermissionError) as e:
        # User errors: a clear message, no traceback.
        logging.getLogger("a4d_edge").debug("error", exc_info=True)
        print(f"a4d-edge: error: {e}", file=sys.stderr)
        return 2
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
