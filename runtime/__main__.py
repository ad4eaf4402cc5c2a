"""``python -m a4d_edge.runtime run --config FILE.toml``: the runtime's ``run`` command without the full CLI.

The entry point of the robot process; it alone imports ``a4d_edge.cli`` (the logging setup
and the exit codes every command shares), so the runtime's modules never import the CLI.
"""

from __future__ import annotations

import argparse
import sys

from a4d_edge.cli import run_handler, setup_logging

from . import cli


def main(argv: list[str] | None = None) -> int:
    """Only the runtime's command (no other command module imported)."""
    parser = argparse.ArgumentParser(prog="a4d-edge-runtime", description=(cli.__doc__ or "").splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    cli.register(sub)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    return run_handler(args)


if __name__ == "__main__":
    sys.exit(main())
