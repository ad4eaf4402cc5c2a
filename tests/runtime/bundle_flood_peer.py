"""A discovery peer that puts a large bundle again and again until it is killed (test helper).

    python bundle_flood_peer.py PORT MB

Prints "sending" before the first put, so the test can kill it mid-transfer.
"""

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rt_helpers import client_session  # noqa: E402


def main() -> int:
    port, mb = int(sys.argv[1]), int(sys.argv[2])
    session = client_session(port)
    payload = b"A4DBNDL1" + os.urandom(mb << 20)
    pub = session.declare_publisher("a4d/discovery/flood/bundle/base")
    print("sending", flush=True)
    for _ in range(1000):
        pub.put(payload)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
