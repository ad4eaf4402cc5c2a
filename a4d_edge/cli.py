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
import traceback

from .errors import UserInputError, without_source_locations

# (module, register function); order is the order in --help.
SUBCOMMAND_MODULES = [
    "a4d_edge.commands.keys",
    "a4d_edge.commands.model",
    "a4d_edge.commands.bundle",
    "a4d_edge.commands.train",
    "a4d_edge.commands.pretrain",
    "a4d_edge.commands.calibrate",
    "a4d_edge.commands.evaluate",
    "a4d_edge.commands.demo",
    "a4d_edge.apps.recipe",
    "a4d_edge.export.cli",
    "a4d_edge.world.cli",
    "a4d_edge.commands.record",  # the sink beside the world's camera sources
    "a4d_edge.runtime.cli",
    "a4d_edge.bench.cli",
    "a4d_edge.reliability.cli",
    "a4d_edge.commands.monitor",
    "a4d_edge.commands.protocol",
    "a4d_edge.commands.label",
    "a4d_edge.commands.discover",
    "a4d_edge.commands.fewshot",
]


def build_parser() -> argparse.ArgumentParser:
    from importlib.metadata import PackageNotFoundError, version

    try:
        ours = version("a4d-edge")
    except PackageNotFoundError:  # a source tree that was never installed
        ours = "unknown"
    parser = argparse.ArgumentParser(prog="a4d-edge", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (-vv for debug); also accepted after the command")
    parser.add_argument("--version", action="version", version=f"a4d-edge {ours}")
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
    _verbose_everywhere(parser)
    return parser


def _verbose_everywhere(parser: argparse.ArgumentParser) -> None:
    """``-v`` after any (sub)command too (absent there, it leaves the count given before the
    command), and every ``--help`` with the options' defaults, whoever registered the command."""
    from .cliutil import HelpFormatter, add_verbose

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sp in action.choices.values():
                add_verbose(sp)
                sp.formatter_class = HelpFormatter
                _verbose_everywhere(sp)


def setup_logging(verbosity: int) -> None:
    """Our own INFO by default; other libraries' INFO (open_clip, the quantiser) from -vv."""
    logging.basicConfig(level=logging.DEBUG if verbosity >= 2 else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("a4d_edge").setLevel(logging.DEBUG if verbosity >= 1 else logging.INFO)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    return run_handler(args)


def run_handler(args: argparse.Namespace) -> int:
    """Run ``args.func``: bad input is one line and exit 2; a bug says so (traceback under -v), exit 1."""
    log = logging.getLogger("a4d_edge")
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        log.warning("interrupted")
        return 130
    except BrokenPipeError:  # e.g. piped into head: the reader has what it wanted
        sys.stderr.close()
        return 141
    except USER_ERRORS as e:
        # The user's input was wrong: one clear line, no traceback (it is under -v).
        log.debug("user error", exc_info=True)
        print(f"a4d-edge: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except Exception as e:  # noqa: BLE001 - the last line of defence: a bug, said to be one
        from .extras import missing_extra

        extra = missing_extra(e, _command_name(args))
        if extra is not None:  # a module of an extra this install lacks: not a bug
            log.debug("missing extra", exc_info=True)
            print(f"a4d-edge: error: {extra}", file=sys.stderr)
            return 2
        if args.verbose:
            traceback.print_exc(file=sys.stderr)
        print(f"a4d-edge: internal error (a bug, please report it): {type(e).__name__}: {_one_line(e)}"
              + ("" if args.verbose else " [run with -v for the traceback]"), file=sys.stderr)
        return 1
    return int(rc or 0)


# Errors that mean "your input was wrong". OSErrors about paths the user named count too;
# anything else escaping a command is a bug in a4d-edge.
USER_ERRORS = (UserInputError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
               PermissionError)


def _command_name(args: argparse.Namespace) -> str:
    """``a4d-edge world generate`` for the parsed ``args`` (the command and its sub-command)."""
    words = [str(getattr(args, "command", "") or "")]
    words += [str(v) for k, v in sorted(vars(args).items()) if k.endswith("_command") and isinstance(v, str)]
    return "`a4d-edge " + " ".join(w for w in words if w) + "`"


def _one_line(e: BaseException) -> str:
    """The error as one line, without a native library's source locations (the full text is under -v)."""
    return " ".join(without_source_locations(str(e)).split()) or type(e).__name__


if __name__ == "__main__":
    sys.exit(main())
