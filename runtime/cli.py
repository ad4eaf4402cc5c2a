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
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from a4d_edge.errors import BundleRejected, ConfigError

if TYPE_CHECKING:
    from .config import RuntimeConfig
    from .node import RuntimeNode

log = logging.getLogger("a4d_edge.runtime")


Subparsers = argparse._SubParsersAction  # what add_subparsers() returns (argparse has no public name)


def _run(args: argparse.Namespace) -> int:
    from a4d_edge.commands.cliutil import DEFAULT_ENDPOINT

    from .config import load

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
    if args.config is None and not any(o.strip().startswith("zenoh.") for o in overrides):
        # No config and no endpoints: listen where `a4d-edge camera` connects by default.
        overrides.insert(0, f"zenoh.listen={json.dumps([DEFAULT_ENDPOINT])}")
    cfg = load(args.config, overrides)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    check_paths(cfg)
    warn_if_unreachable(cfg)
    if cfg.native_stderr == "log":  # libjpeg/libpng/OpenCV stderr → logging; decoder warnings refuse frames
        from . import native_log

        native_log.install()
    stop = threading.Event()

    def on_signal(signum: int, _frame: FrameType | None) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    node = _make_node(cfg)
    node.start()
    try:
        while not stop.wait(0.5):
            pass
    finally:
        node.close()
        log.info("stopped: %s", node.stats.snapshot())
        from . import native_log

        native_log.uninstall()
    return 0


def _make_node(cfg: RuntimeConfig) -> RuntimeNode:
    from a4d_edge.commands.cliutil import is_onnxruntime_error

    from .node import RuntimeNode

    try:
        return RuntimeNode(cfg)
    except Exception as e:
        if is_onnxruntime_error(e):
            raise ConfigError(f"model {cfg.model} is not a loadable ONNX graph ({type(e).__name__})") from None
        raise


def check_paths(cfg: RuntimeConfig) -> None:
    """Every file the config names must be there at start: the model, each trusted key, the ``bundle``.

    A missing or unreadable one is a config error (exit 2), the same for all three; a bundle
    that reads but fails verification is a rejected bundle, acked with its reason.
    """
    from a4d_edge import bundle as B
    from a4d_edge.commands.cliutil import check_model_path

    check_model_path(cfg.model)
    for k in cfg.trusted_keys:
        if not Path(k).exists():
            raise ConfigError(f"trusted_keys: {k} does not exist (make a key pair with `a4d-edge keys new "
                              f"keys/ops` and trust keys/ops.pub, or copy the signer's .pub here)")
    if cfg.bundle:
        if not Path(cfg.bundle).exists():
            raise ConfigError(f"bundle: {cfg.bundle} does not exist (bundle = \"\" applies none at start)")
        try:
            B.read(cfg.bundle)
        except BundleRejected as e:
            raise ConfigError(f"bundle: {cfg.bundle} is not a bundle file ({e.reason.value}: {e.detail})") from None


def unreachable(cfg: RuntimeConfig) -> bool:
    """No Zenoh config file, no listen and no connect endpoint: nothing can reach this runtime."""
    z = cfg.zenoh
    return not z.config_file and not z.listen and not z.connect


def warn_if_unreachable(cfg: RuntimeConfig) -> None:
    if unreachable(cfg):
        log.warning("zenoh: listen = [] and connect = [] with multicast scouting off: nothing can reach this "
                    "runtime; set zenoh.listen (e.g. --listen tcp/127.0.0.1:7447, where `a4d-edge camera` connects "
                    "by default) or zenoh.connect (a router)")


def _bench(args: argparse.Namespace) -> int:
    from .bench import main as bench_main

    return bench_main(args)


def _bench_cameras(args: argparse.Namespace) -> int:
    from .bench import main_cameras

    return main_cameras(args)


def _bench_decode(args: argparse.Namespace) -> int:
    from .bench import main_decode

    return main_decode(args)


def _engine_and_json_args(p: argparse.ArgumentParser,
                          backend_help: str = "inference backend (openvino needs the extra)") -> None:
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (default 0: its choice)")
    p.add_argument("--backend", choices=["onnxruntime", "openvino"], default="onnxruntime", help=backend_help)
    p.add_argument("--json", action="store_true", help="print the results as JSON too")


def _cameras_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx, else the toy test graph)")
    p.add_argument("--cameras", default="1,2,4", help="camera counts to run, comma-separated (default 1,2,4)")
    p.add_argument("--variants", default="per_camera,shared",
                   help="runtime settings to compare: per_camera, shared, per_camera+reduced, shared+reduced "
                        "(inference mode, +reduced = decode_reduced on); default per_camera,shared")
    p.add_argument("--hz", type=float, default=30.0, help="frames per second per camera (default 30)")
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per run (default 10)")
    p.add_argument("--width", type=int, default=640, help="frame width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="frame height in pixels (default 480)")
    p.add_argument("--crops", type=int, default=2, help="ROIs per frame (0 = whole frame; default 2)")
    _engine_and_json_args(p)
    p.set_defaults(func=_bench_cameras)


def _decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx, else the toy test graph)")
    p.add_argument("--frames", type=int, default=40, help="world-like frames (default 40)")
    p.add_argument("--width", type=int, default=1280, help="frame width (default 1280)")
    p.add_argument("--height", type=int, default=720, help="frame height (default 720)")
    p.add_argument("--min-side", type=int, default=200, help="shortest ROI side in pixels (default 200)")
    p.add_argument("--images", help="object renders to paste (default build/default/data/images; else synthetic)")
    _engine_and_json_args(p)
    p.set_defaults(func=_bench_decode)


def _bench_dedup(args: argparse.Namespace) -> int:
    from .bench_dedup import main_dedup

    return main_dedup(args)


def _dedup_args(p: argparse.ArgumentParser) -> None:
    from .config import Limits

    lim = Limits()
    p.add_argument("--dataset", required=True,
                   help="dataset folder whose labels.jsonl has object ids (a4d-edge world generate)")
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx, else the toy test graph)")
    p.add_argument("--window-s", type=float, default=lim.dedup_window_s,
                   help=f"dedup window in seconds (default {lim.dedup_window_s}, limits.dedup_window_s)")
    p.add_argument("--max", type=int, default=lim.dedup_max,
                   help=f"crops the window holds (default {lim.dedup_max}, limits.dedup_max)")
    p.add_argument("--interval-s", type=float, default=0.1,
                   help="simulated seconds between two crops of the pass (default 0.1)")
    p.add_argument("--measure-split", default="calib",
                   help="split whose objects measure the validated cosine and are left out of the pass "
                        "(default calib; '' = no measured rule)")
    p.add_argument("--seed", type=int, default=0, help="seed of the pass's object order (default 0)")
    _engine_and_json_args(p)
    p.set_defaults(func=_bench_dedup)


def _bench_faults(args: argparse.Namespace) -> int:
    from .faults import main as faults_main

    return faults_main(args)


def _faults_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a short campaign (the one `make test` runs)")
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx of the working directory or "
                                   "of the checkout, else the toy test graph)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fuzzed inputs (default 0)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="stop starting new phases after this many seconds (default: 600, with --quick 60)")
    p.add_argument("--no-discovery", action="store_true", help="leave out the discovery peer phases")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.set_defaults(func=_bench_faults)


def _add_run(sub: Subparsers[argparse.ArgumentParser]) -> None:
    from a4d_edge.commands.cliutil import DEFAULT_ENDPOINT, HelpFormatter, add_verbose

    p = sub.add_parser("run", help="run the edge runtime (onnxruntime on Eclipse Zenoh)",
                       description="Serve affordances for camera frames on Zenoh; see docs/runtime.md. Without "
                                   f"--config it serves robot 'robot', camera 'cam0' and listens on "
                                   f"{DEFAULT_ENDPOINT}, where `a4d-edge camera` connects by default.",
                       formatter_class=HelpFormatter)
    add_verbose(p)
    p.add_argument("--config", "-c", metavar="FILE.toml", help="runtime config (configs/runtime.example.toml)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help='override any config key, TOML value syntax: --set tau=0.2 '
                        '--set zenoh.connect=["tcp/127.0.0.1:7447"] (repeatable; all keys: --print-config)')
    p.add_argument("--robot", help="= --set robot=NAME")
    p.add_argument("--model", help="= --set model=PATH (fused .onnx)")
    p.add_argument("--state-dir", dest="state_dir", help="= --set state_dir=DIR")
    p.add_argument("--tau", type=float, help="= --set tau=T")
    p.add_argument("--threads", type=int, help="= --set threads=N")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="= --set zenoh.connect=[ENDPOINT]")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"= --set zenoh.listen=[ENDPOINT] (without --config or any zenoh key: {DEFAULT_ENDPOINT})")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_run)


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx, else the toy test graph)")
    p.add_argument("--frames", type=int, default=300, help="frames for the latency phase (default 300)")
    p.add_argument("--saturation-s", type=float, default=5.0, help="seconds of the saturation phase")
    p.add_argument("--width", type=int, default=640, help="frame width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="frame height in pixels (default 480)")
    p.add_argument("--crops", type=int, default=1, help="ROIs per frame (0 = whole frame)")
    _engine_and_json_args(p, backend_help="inference backend of both the runtime and the bare-inference side")
    p.set_defaults(func=_bench)


def register_bench(bench_sub: Subparsers[argparse.ArgumentParser]) -> None:
    """Add ``runtime``, ``cameras``, ``decode``, ``faults`` and ``dedup`` to another module's ``bench`` group."""
    p = bench_sub.add_parser("runtime", help="end-to-end runtime latency vs bare inference, fps, CPU, memory")
    _bench_args(p)
    c = bench_sub.add_parser("cameras", help="N cameras at a rate against one runtime: fps, latency, stale skips, "
                             "CPU, per inference mode",
                             description="Starts one runtime per (camera count, variant) on loopback; every camera "
                                         "publishes JPEG frames with ROIs at --hz for --seconds. Bounded in time.")
    _cameras_args(c)
    d = bench_sub.add_parser("decode", help="JPEG decode at full vs reduced scale on world-like frames: ms and "
                             "decision flips (in process)")
    _decode_args(d)
    f = bench_sub.add_parser("faults", help="the fault campaign against a runtime it starts (malformed and "
                             "amplifying inputs, bundle bursts, hot-swaps, kill -9, router restart), one table",
                             description="Replays the reliability campaign of docs/runtime.md against runtimes "
                                         "(and a discovery peer) it starts on loopback; bounded in count and time.")
    _faults_args(f)
    dd = bench_sub.add_parser("dedup", help="a world pass through the forwarder's dedup with the model's embeddings: "
                              "forwarded, duplicates, merges of different objects, old rule vs new",
                              description="Crops of a dataset with object ids through runtime/forward.py's Dedup on a "
                                          "simulated clock, per rule (old cosine 0.97, detector ids, pixel hash, "
                                          "pixel hash + a cosine measured on held-out objects). In process.")
    _dedup_args(dd)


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
