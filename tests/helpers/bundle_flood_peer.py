"""A discovery peer that puts a large bundle again and again until it is killed (test helper).

    cd tests && python -m helpers.bundle_flood_peer PORT MB

Prints "sending" before the first put, so the test can kill it mid-transfer.
"""

from __future__ import annotations

import os
import sys

from a4d_edge import contract

from .runtime import client_session


def main(argv: list[str]) -> int:
    port, mb = int(argv[0]), int(argv[1])
    session = client_session(port)
    payload = b"A4DBNDL1" + os.urandom(mb << 20)
    pub = session.declare_publisher(contract.bundle_key("flood", "base"))
    print("sending", flush=True)
    for _ in range(1000):
        pub.put(payload)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
