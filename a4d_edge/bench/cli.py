"""The ``bench runtime``, ``cameras``, ``decode`` and ``dedup`` subcommands (and ``bench-runtime``).

``a4d_edge.cli`` owns the ``bench`` group and calls :func:`register_bench`; the handlers
import their bench only when run.
"""

from __future__ import annotations

import argparse

Subparsers = argparse._SubParsersAction  # what add_subparsers() returns (argparse has no public name)
MODEL_HELP = ("fused .onnx (default: models/default/model.onnx of the working directory, else the copy installed "
              "with a4d-edge)")


def _bench(args: argparse.Namespace) -> int:
    from .runtime_latency import main

    return main(args)


def _bench_cameras(args: argparse.Namespace) -> int:
    from .cameras import main_cameras

    return main_cameras(args)


def _bench_decode(args: argparse.Namespace) -> int:
    from .decode import main_decode

    return main_decode(args)


def _bench_dedup(args: argparse.Namespace) -> int:
    from .dedup import main_dedup

    return main_dedup(args)


def engine_and_json_args(p: argparse.ArgumentParser,
                         backend_help: str = "inference backend (openvino needs the extra)") -> None:
    p.add_argument("--threads", type=int, default=0, help="onnxruntime threads (default 0: its choice)")
    p.add_argument("--backend", choices=["onnxruntime", "openvino"], default="onnxruntime", help=backend_help)
    p.add_argument("--json", action="store_true", help="print the results as JSON too")


def _frame_args(p: argparse.ArgumentParser, crops: int, crops_help: str) -> None:
    """The camera frame a runtime bench publishes: its size and ROIs per frame."""
    p.add_argument("--width", type=int, default=640, help="frame width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="frame height in pixels (default 480)")
    p.add_argument("--crops", type=int, default=crops, help=crops_help)


def _bench_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--frames", type=int, default=300, help="frames for the latency phase (default 300)")
    p.add_argument("--saturation-s", type=float, default=5.0, help="seconds of the saturation phase")
    _frame_args(p, crops=1, crops_help="ROIs per frame (0 = whole frame)")
    engine_and_json_args(p, backend_help="inference backend of both the runtime and the bare-inference side")
    p.set_defaults(func=_bench)


def _cameras_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--cameras", default="1,2,4", help="camera counts to run, comma-separated (default 1,2,4)")
    p.add_argument("--variants", default="per_camera,shared",
                   help="runtime settings to compare: per_camera, shared, per_camera+reduced, shared+reduced "
                        "(inference mode, +reduced = decode_reduced on); default per_camera,shared")
    p.add_argument("--hz", type=float, default=30.0, help="frames per second per camera (default 30)")
    p.add_argument("--seconds", type=float, default=10.0, help="measured seconds per run (default 10)")
    _frame_args(p, crops=2, crops_help="ROIs per frame (0 = whole frame; default 2)")
    engine_and_json_args(p)
    p.set_defaults(func=_bench_cameras)


def _decode_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", help=MODEL_HELP)
    p.add_argument("--frames", type=int, default=40, help="world-like frames (default 40)")
    p.add_argument("--width", type=int, default=1280, help="frame width (default 1280)")
    p.add_argument("--height", type=int, default=720, help="frame height (default 720)")
    p.add_argument("--min-side", type=int, default=200, help="shortest ROI side in pixels (default 200)")
    p.add_argument("--images", help="object renders to paste (default build/default/data/images; else synthetic)")
    engine_and_json_args(p)
    p.set_defaults(func=_bench_decode)


def _dedup_args(p: argparse.ArgumentParser) -> None:
    from a4d_edge.runtime.config import Limits

    lim = Limits()
    p.add_argument("--dataset", required=True,
                   help="dataset folder whose labels.jsonl has object ids (a4d-edge world generate)")
    p.add_argument("--model", help=MODEL_HELP)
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
    engine_and_json_args(p)
    p.set_defaults(func=_bench_dedup)


def register_bench(bench_sub: Subparsers[argparse.ArgumentParser]) -> None:
    """Add ``runtime``, ``cameras``, ``decode`` and ``dedup`` to ``a4d_edge.cli``'s ``bench`` group."""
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
    dd = bench_sub.add_parser("dedup", help="a world pass through the forwarder's dedup with the model's embeddings: "
                              "forwarded, duplicates, merges of different objects, old rule vs new",
                              description="Crops of a dataset with object ids through runtime/forward.py's Dedup on a "
                                          "simulated clock, per rule (old cosine 0.97, detector ids, pixel hash, "
                                          "pixel hash + a cosine measured on held-out objects). In process.")
    _dedup_args(dd)


def register(subparsers: Subparsers[argparse.ArgumentParser]) -> None:
    """``bench-runtime``, the same command as ``bench runtime`` for scripts."""
    p = subparsers.add_parser("bench-runtime", help="benchmark the runtime end to end (= bench runtime)")
    _bench_args(p)
