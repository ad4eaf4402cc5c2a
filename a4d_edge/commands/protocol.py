"""``a4d-edge protocol``: the wire protocol reference generated from ``a4d_edge/schema.py``."""

from __future__ import annotations

import argparse
from typing import Any

from .cliutil import add_parser


def register(sub: Any) -> None:
    p = add_parser(sub, "protocol", help="write or check the protocol reference (docs/protocol.md, docs/schemas/) "
                                         "generated from a4d_edge/schema.py")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--write", metavar="DOCS", default=None,
                   help="write protocol.md and schemas/*.schema.json into this folder (e.g. docs/)")
    g.add_argument("--check", metavar="DOCS", default=None,
                   help="exit 2 naming every file in this folder that differs from what would be generated")
    g.add_argument("--example", metavar="SCHEMA", default=None,
                   help="print one message's generated example as JSON, e.g. a4d.discovery_request/v1")
    p.set_defaults(func=_protocol)


def _protocol(args: argparse.Namespace) -> int:
    import json

    from .. import protocol
    from ..errors import UserInputError

    if args.write:
        for path in protocol.write(args.write):
            print(f"wrote {path}")
    elif args.check:
        diff = protocol.differences(args.check)
        if diff:
            raise UserInputError(f"{args.check}: {len(diff)} file(s) differ from a4d_edge/schema.py's reference: "
                                 f"{', '.join(diff)}; regenerate with a4d-edge protocol --write {args.check}")
        print(f"{args.check}: the protocol reference matches a4d_edge/schema.py")
    elif args.example:
        if args.example not in protocol.EXAMPLES:
            raise UserInputError(f"no schema {args.example!r}; one of {', '.join(protocol.EXAMPLES)}")
        print(json.dumps(protocol.example(args.example)))
    else:
        print(protocol.protocol_markdown(), end="")
    return 0
