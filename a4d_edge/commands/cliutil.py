"""Pieces the workstation commands share beyond :mod:`a4d_edge.cliutil` (re-exported here): client
sessions that never listen, and engines loaded from user-given paths.

Standard library only at import time.
"""

from __future__ import annotations

import argparse
import os
from typing import Any

from ..cliutil import (
    DEFAULT_ENDPOINT,
    HelpFormatter,
    add_endpoint_args,
    add_parser,
    add_verbose,
    check_model_path,
    endpoints,
    is_onnxruntime_error,
    quiet_open_clip,
    wait_for_match,
)
from ..errors import UserInputError

__all__ = ["DEFAULT_ENDPOINT", "HelpFormatter", "add_connect_args", "add_endpoint_args", "add_parser", "add_verbose",
           "check_model_path", "connect_endpoints", "endpoints", "is_onnxruntime_error", "load_engine", "open_zenoh",
           "quiet_open_clip", "wait_for_match"]


def add_connect_args(p: argparse.ArgumentParser, what: str = "the runtime") -> None:
    """``--connect`` only, for commands that talk to running processes (they never listen)."""
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint of {what} or a router (repeatable, tried in order; this command "
                        f"never listens); without it: {DEFAULT_ENDPOINT}, where `a4d-edge run` listens by default")


def connect_endpoints(args: argparse.Namespace) -> list[str]:
    """``--connect`` from :func:`add_connect_args`, with the default applied."""
    return list(args.connect or []) or [DEFAULT_ENDPOINT]


def open_zenoh(connect: list[str], what: str = "a running runtime or peer") -> Any:
    """A client session on ``connect`` that never listens (:func:`a4d_edge.zenoh_config.open_client`)."""
    from ..zenoh_config import open_client

    return open_client(connect, what=what)


# ---------------------------------------------------------------- fused graphs

def load_engine(path: str | os.PathLike[str], threads: int = 0, backend: str = "onnxruntime") -> Any:
    """An :class:`InferenceEngine` for a user-given path; a missing, folder or non-ONNX file is one line."""
    from ..runtime.engine import InferenceEngine

    p = check_model_path(path)
    try:
        return InferenceEngine(p, threads=threads, backend=backend)
    except Exception as e:
        if is_onnxruntime_error(e):
            raise UserInputError(f"model {p} is not a loadable ONNX graph ({type(e).__name__})") from None
        raise
