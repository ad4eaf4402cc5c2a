"""Command-line pieces every package's commands share: help that shows defaults, ``-v`` anywhere, the
default Zenoh endpoint, endpoint flags, user-given graph paths.

Standard library only: the robot's ``a4d-edge run`` (``a4d_edge/runtime/cli.py``), the export
and the world commands import this, and so does every workstation command
(``a4d_edge/commands/cliutil.py`` adds what only those need).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .errors import UserInputError

# Where `a4d-edge run` listens without a config and where `a4d-edge camera`, `record` and
# `bundle push` connect by default: the two meet on one machine with nothing set.
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in ``--help``, except where there is nothing to show (None, False, [])."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if (d is None or d is False or d == [] or d is argparse.SUPPRESS
                or not action.option_strings) or "(default" in text:
            return text
        return text + " (default: %(default)s)"


def add_verbose(p: argparse.ArgumentParser) -> None:
    """``-v`` after the command too (``a4d-edge run -v``); absent, it leaves the top-level count alone."""
    if "-v" not in p._option_string_actions:
        p.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                       help="more logging (-vv for debug); also accepted before the command")


def add_parser(sub: Any, name: str, **kw: Any) -> argparse.ArgumentParser:
    """``sub.add_parser`` with :class:`HelpFormatter` and ``-v``."""
    kw.setdefault("formatter_class", HelpFormatter)
    if "help" in kw:
        kw.setdefault("description", kw["help"])
    p: argparse.ArgumentParser = sub.add_parser(name, **kw)
    add_verbose(p)
    return p


def add_endpoint_args(p: argparse.ArgumentParser) -> None:
    """``--connect`` / ``--listen``; with neither, the command connects to :data:`DEFAULT_ENDPOINT`."""
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help=f"Zenoh endpoint to connect to (repeatable); with neither --connect nor --listen: "
                        f"{DEFAULT_ENDPOINT}, where `a4d-edge run` listens by default")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable)")


def endpoints(args: argparse.Namespace) -> tuple[list[str], list[str]]:
    """(connect, listen) from :func:`add_endpoint_args`, with the default applied."""
    connect, listen = list(args.connect or []), list(getattr(args, "listen", None) or [])
    if not connect and not listen:
        connect = [DEFAULT_ENDPOINT]
    return connect, listen


def wait_for_match(publisher: Any, timeout_s: float) -> bool:
    """True once a subscriber matches ``publisher`` (bounded by ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


# ---------------------------------------------------------------- fused graphs

def check_model_path(path: str | os.PathLike[str], what: str = "model") -> Path:
    """A fused-graph path the user gave: it must be a file (a folder gets a hint)."""
    p = Path(path)
    if p.is_dir():
        inside = p / "model.onnx"
        hint = f"; did you mean {inside}?" if inside.is_file() else " (give the .onnx file inside it)"
        raise UserInputError(f"{what} {p} is a folder{hint}")
    if not p.is_file():
        raise UserInputError(f"{what} {p} does not exist")
    return p


def is_onnxruntime_error(e: BaseException) -> bool:
    """onnxruntime's own exception types (NoSuchFile, InvalidProtobuf, Fail, ...), told by their module."""
    return type(e).__module__.startswith("onnxruntime")


# ---------------------------------------------------------------- open_clip's misleading warning

class _NoRandomInitWarning(logging.Filter):
    """open_clip says "initialized randomly" for every ``create_model(pretrained=None)``, even when
    our loader puts local weights in next; backbone's own log line says which weights loaded."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("No pretrained weights loaded")


@contextlib.contextmanager
def quiet_open_clip() -> Iterator[None]:
    logger = logging.getLogger("open_clip.factory")
    f = _NoRandomInitWarning()
    logger.addFilter(f)
    try:
        yield
    finally:
        logger.removeFilter(f)
