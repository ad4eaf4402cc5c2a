"""The transport's floor for ``a4d-edge bench runtime``: a plain Zenoh echo in its own process.

``python -m a4d_edge.bench.echo PORT`` listens on ``tcp/127.0.0.1:PORT`` (multicast scouting
off), and answers every sample on :data:`PING` with one on :data:`PONG`: the same attachment
and a payload of the attachment's ``reply_bytes`` zero bytes (the size of the message the
runtime answers a frame with), put from the subscriber's callback, the way the runtime takes a
frame in (``indirect=False``). Nothing else: what a Python process on Zenoh costs per round
trip without any work. Prints ``ready`` once it subscribes; SIGTERM ends it.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
from typing import Any

from a4d_edge import contract

PING = contract.BENCH_ECHO_PING
PONG = contract.BENCH_ECHO_PONG


def serve(port: int, stop: threading.Event) -> None:
    import zenoh

    from a4d_edge.zenoh_config import ZenohSettings, build_config

    session = zenoh.open(build_config(ZenohSettings(mode="peer", listen=[f"tcp/127.0.0.1:{port}"],
                                                    multicast_scouting=False)))
    pong = session.declare_publisher(PONG)
    replies: dict[int, bytes] = {}

    def on_ping(sample: Any) -> None:  # a zenoh.Sample
        att = sample.attachment.to_bytes() if sample.attachment is not None else b"{}"
        n = int(json.loads(att).get("reply_bytes", 0))
        reply = replies.get(n)
        if reply is None:
            reply = replies[n] = bytes(n)
        pong.put(reply, attachment=att)

    sub = session.declare_subscriber(PING, zenoh.handlers.Callback(on_ping, indirect=False))
    print("ready", flush=True)
    try:
        stop.wait()
    finally:
        sub.undeclare()
        session.close()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    serve(int(args[0]), stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
