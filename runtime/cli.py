"""``a4d-edge run`` and the runtime benchmark (``a4d-edge bench-runtime``).

The benchmark is ``a4d-edge bench runtime`` (``a4d_edge.cli`` owns the ``bench`` group and
calls :func:`register_bench`) and, for scripts, the same command as ``bench-runtime``.
Nothing here imports more than the runtime needs; heavy work happens in the handlers.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from types import FrameType

log = logging.getLogger("a4d_edge.runtime")


Subparsers = argparse._SubParsersAction  # what add_subparsers() returns (argparse has no public name)


def _run(args: argparse.Namespace) -> int:
    from .config import load
    from .node import RuntimeNode

    overrides = list(args.set or [])
    for flag, key in (("robot", "robot"), ("model", "model"), ("state_dir", "state_dir"), ("tau", "tau"),
                      ("threads", "threads")):
        v = getattr(args, flag, None)
        if v is not None:
            overrides.append(f"{key}={v!r}" if isinstance(v, str) else f"{key}={v}")
    for flag in ("connect", "listen"):
        eps = getattr(args, flag) or []
        if eps:
            overrides.append(f"zenoh.{flag}=" + json.dumps(eps))
    cfg = load(args.config, overrides)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    node = RuntimeNode(cfg)
    node.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        node.close()
        log.info("stopped: %s", node.stats.snapshot())
    return 0


def _bench(args: argparse.Namespace) -> int:
    from .bench import main as bench_main

    return bench_main(args)


def _add_run(sub: Subparsers[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("run", help="run the edge runtime (onnxruntime on Eclipse Zenoh)",
                       description="Serve affordances for camera frames on Zenoh; see docs/runtime.md.")
    p.add_argument("--config", "-c", metavar="FILE.toml", help="runtime config (configs/runtime.example.toml)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help='override any config key, TOML value syntax: --set tau=0.2 '
                        '--set zenoh.connect=["tcp/127.0.0.1:7447"] (repeatable)')
    p.add_argument("--robot", help="= --set robot=NAME")
    p.add_argument("--model", help="= --set model=PATH (fused .onnx)")
    p.add_argument("--state-dir", dest="state_dir", help="= --set state_dir=DIR")
    p.add_argument("--tau", type=float, help="= --set tau=T")
    p.add_argument("--threads", type=int, help="= --set threads=N")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="= --set zenoh.connect=[ENDPOINT]")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="= --set zenoh.listen=[ENDPOINT]")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_run)


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx, else the toy test graph)")
    p.add_argument("--frames", type=int, default=300, help="frames for the latency phase")
    p.add_argument("--saturation-s", type=float, default=5.0, help="seconds of the saturation phase")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--crops", type=int, default=1, help="ROIs per frame (0 = whole frame)")
    p.add_argument("--threads", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.set_defaults(func=_bench)


def register_bench(bench_sub: Subparsers[argparse.ArgumentParser]) -> None:
    """Add ``runtime`` to another module's ``bench`` group."""
    p = bench_sub.add_parser("runtime", help="end-to-end runtime latency vs bare inference, fps, CPU, memory")
    _bench_args(p)


def register(subparsers: Subparsers[argparse.ArgumentParser]) -> None:
    """``run`` and ``bench-runtime``; ``a4d_edge.cli`` calls :func:`register_bench` for ``bench runtime``."""
    _add_run(subparsers)
    p = subparsers.add_parser("bench-runtime", help="benchmark the runtime end to end (= bench runtime)")
    _bench_args(p)


def main(argv: list[str] | None = None) -> int:
    """``python -m a4d_edge.runtime``: only the runtime's commands (no other module imported)."""
    from a4d_edge.cli import run_handler, setup_logging

    parser = argparse.ArgumentParser(prog="a4d-edge-runtime", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="count", default=0)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    register(sub)
    bench = sub.add_parser("bench", help="benchmarks")
    bench_sub = bench.add_subparsers(dest="bench_command", metavar="WHAT")
    bench_sub.required = True
    register_bench(bench_sub)
    args = parser.parse_args(argv)
    setup_logging(args.verbose)
    return run_handler(args)


if __name__ == "__main__":
    sys.exit(main())
