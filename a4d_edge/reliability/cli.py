"""The ``bench faults`` subcommand; ``a4d_edge.cli`` owns the ``bench`` group and calls :func:`register_bench`."""

from __future__ import annotations

import argparse

Subparsers = argparse._SubParsersAction  # what add_subparsers() returns (argparse has no public name)


def _bench_faults(args: argparse.Namespace) -> int:
    from .faults import main

    return main(args)


def faults_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true", help="a short campaign (the one `make test` runs)")
    p.add_argument("--model", help="fused .onnx (default: models/default/model.onnx of the working directory, "
                                   "else the copy installed with a4d-edge)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fuzzed inputs (default 0)")
    p.add_argument("--budget-s", type=float, default=None,
                   help="stop starting new phases after this many seconds (default: 600, with --quick 60)")
    p.add_argument("--no-discovery", action="store_true", help="leave out the discovery peer phases")
    p.add_argument("--json", action="store_true", help="print the results as JSON too")
    p.set_defaults(func=_bench_faults)


def register_bench(bench_sub: Subparsers[argparse.ArgumentParser]) -> None:
    f = bench_sub.add_parser("faults", help="the fault campaign against a runtime it starts (malformed and "
                             "amplifying inputs, bundle bursts, hot-swaps, kill -9, router restart), one table",
                             description="Replays the reliability campaign of docs/runtime.md against runtimes "
                                         "(and a discovery peer) it starts on loopback; bounded in count and time.")
    faults_args(f)


def register(subparsers: Subparsers[argparse.ArgumentParser]) -> None:
    """No top-level command: the campaign is ``bench faults`` only."""
