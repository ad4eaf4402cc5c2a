"""``a4d-edge run``: the runtime's command line.

Nothing here imports more than the runtime needs; heavy work happens in the handler. The
benchmarks of the runtime (``a4d-edge bench runtime`` …) are ``a4d_edge.bench``.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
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
    from a4d_edge.cliutil import DEFAULT_ENDPOINT
    from a4d_edge.config import load_config

    from .config import RuntimeConfig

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
    cfg = load_config(RuntimeConfig, args.config, overrides)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    from a4d_edge.shipped import resolve_model

    cfg.model = resolve_model(cfg.model)  # models/default/model.onnx missing here: the installed copy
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
    from a4d_edge.cliutil import is_onnxruntime_error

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
    from a4d_edge.cliutil import check_model_path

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
        return
    z = cfg.zenoh
    if z.config_file:
        return  # its own file: Zenoh's rules, not ours to second-guess
    mode, scouting = z.mode or "peer", bool(z.multicast_scouting)
    if mode == "client" and not z.connect and not scouting:
        log.warning("zenoh: mode = \"client\" with no zenoh.connect and multicast scouting off: a client only "
                    "talks through a router it connects to, and there is none; set zenoh.connect to the router")
    elif mode == "peer" and z.connect and z.gossip is False:
        log.warning("zenoh: peer mode with gossip = false: this runtime reaches %s, but peers behind that router "
                    "(a discovery peer, a planner) are never discovered and miss its messages; set zenoh.gossip = "
                    "true or zenoh.mode = \"client\"", z.connect)
    elif mode == "peer" and not z.connect and not scouting:
        log.info("zenoh: peer mode, listening on %s, no zenoh.connect and multicast scouting off: only sessions "
                 "that connect to it reach this runtime; a router (and the peers behind it) never will unless it is "
                 "in zenoh.connect", z.listen)


def _add_run(sub: Subparsers[argparse.ArgumentParser]) -> None:
    from a4d_edge.cliutil import DEFAULT_ENDPOINT, HelpFormatter, add_verbose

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
    p.add_argument("--model", help="= --set model=PATH (fused .onnx; a missing models/default/model.onnx falls "
                                   "back to the copy installed with a4d-edge)")
    p.add_argument("--state-dir", dest="state_dir", help="= --set state_dir=DIR")
    p.add_argument("--tau", type=float, help="= --set tau=T")
    p.add_argument("--threads", type=int, help="= --set threads=N")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="= --set zenoh.connect=[ENDPOINT]")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help=f"= --set zenoh.listen=[ENDPOINT] (without --config or any zenoh key: {DEFAULT_ENDPOINT})")
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    p.set_defaults(func=_run)


def register(subparsers: Subparsers[argparse.ArgumentParser]) -> None:
    """``run``."""
    _add_run(subparsers)
