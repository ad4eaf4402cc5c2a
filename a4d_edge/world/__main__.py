"""``python -m a4d_edge.world ...``: the world's subcommands alone (same as ``a4d-edge world ...``/``camera``).

Useful where the full ``a4d-edge`` CLI is not installed; tests use it to run streams in a subprocess.
"""

import argparse
import sys

from ..cli import setup_logging
from .cli import register


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m a4d_edge.world")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register(sub)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ValueError, FileNotFoundError) as e:
        print(f"a4d-edge: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
