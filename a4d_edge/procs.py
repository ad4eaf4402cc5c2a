"""The one process harness: start a child, wait until it is alive, query its status, collect its output, stop it.

The demo, the benches, the fault campaign and the tests drive the runtime and the discovery
peer as real processes through these pieces:

- :class:`ManagedProcess` starts a child with its output in files (stdout and stderr in
  one log, or stderr apart) and ends it by its own pid only: :meth:`~ManagedProcess.stop`
  sends SIGTERM, then SIGKILL after a bound (:func:`stop_process` does the same for a bare
  :class:`subprocess.Popen`), so nothing outlives the orchestrator;
- :func:`wait_alive` waits for the child's Zenoh liveliness token, bounded in time, and
  fails early, with the child's last log lines, if the child has died;
- :func:`query_status` is the status query: the first JSON reply of a status queryable
  (``contract.status_key`` of a runtime, ``contract.peer_status_key`` of a peer);
- :func:`wait_for` / :func:`wait_until` are the bounded wait every loop above is made of:
  poll a predicate (or wait on a :class:`threading.Condition` that is notified when the
  predicate may have changed) until it holds or the time is up.

Standard library only: the Zenoh sessions are the caller's.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, overload

T = TypeVar("T")


def a4d_argv(*args: str) -> list[str]:
    """The ``a4d-edge`` command line for this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "a4d_edge.cli", *args]


def runtime_argv(config: str | os.PathLike, *args: str) -> list[str]:
    """``python -m a4d_edge.runtime run -c CONFIG ARGS``: the runtime as a robot starts it."""
    return [sys.executable, "-m", "a4d_edge.runtime", "run", "-c", str(config), *args]


# ----------------------------------------------------------------------------- bounded waits

def wait_for(pred: Callable[[], T], timeout: float, *, interval: float = 0.05,
             cond: threading.Condition | None = None) -> T | None:
    """The first truthy value of ``pred()`` within ``timeout`` seconds, else None.

    With ``cond``, ``pred`` is evaluated holding it and the wait sleeps on it (woken by its
    ``notify_all``, at least every ``interval`` seconds); without, ``pred`` is polled every
    ``interval`` seconds. ``pred`` is evaluated at least once, even with ``timeout`` ≤ 0.
    """
    deadline = time.monotonic() + timeout
    held: contextlib.AbstractContextManager = cond if cond is not None else contextlib.nullcontext()
    pause = cond.wait if cond is not None else time.sleep
    with held:
        while True:
            v = pred()
            left = deadline - time.monotonic()
            if v or left <= 0:
                return v or None
            pause(min(left, interval))


def wait_until(pred: Callable[[], T], timeout: float, what: str, *, interval: float = 0.05,
               cond: threading.Condition | None = None) -> T:
    """:func:`wait_for`, raising ``TimeoutError`` naming ``what`` when the time is up."""
    v = wait_for(pred, timeout, interval=interval, cond=cond)
    if not v:
        raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
    return v


# ----------------------------------------------------------------------------- child processes

def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGTERM, ``timeout`` seconds to exit, then SIGKILL; the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


class ManagedProcess:
    """A child process with stdout (and stderr, unless ``stderr_path``) in ``log_path``.

    ``stdout_pipe``: stdout is a text pipe the caller reads (``proc.stdout``) instead. A child
    run with ``python -m`` from a source tree imports that tree (the working directory comes
    first on ``sys.path``): pass a ``cwd`` outside it to run the installed package.
    """

    def __init__(self, name: str, argv: Sequence[str], log_path: str | os.PathLike, *,
                 stderr_path: str | os.PathLike | None = None, cwd: str | os.PathLike | None = None,
                 env: dict[str, str] | None = None, stdout_pipe: bool = False):
        self.name = name
        self.log_path = Path(log_path)
        self.err_path = Path(stderr_path) if stderr_path is not None else self.log_path
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        # the child keeps its own copies of the descriptors; the parent's are closed at once
        with open(self.log_path, "w") as log:
            err = open(self.err_path, "w") if stderr_path is not None else None  # noqa: SIM115 - closed below
            try:
                self.proc = subprocess.Popen(list(argv), stdout=subprocess.PIPE if stdout_pipe else log,
                                             stderr=err or log, env=full_env,
                                             cwd=None if cwd is None else str(cwd),
                                             text=True if stdout_pipe else None)
            finally:
                if err is not None:
                    err.close()

    @property
    def pid(self) -> int:
        return int(self.proc.pid)

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def log(self) -> str:
        """Everything the child wrote to its log so far."""
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stderr_lines(self) -> list[str]:
        """The lines of its stderr (its log, when stderr was not kept apart)."""
        try:
            return self.err_path.read_text(errors="replace").splitlines()
        except OSError:
            return []

    def tail(self, lines: int = 30) -> str:
        """Its last stderr lines (where a4d-edge processes log)."""
        return "\n".join(self.stderr_lines()[-lines:])

    def kill(self) -> None:
        """SIGKILL (a crash as the child sees it) and reap it."""
        if self.running:
            os.kill(self.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int | None:
        """SIGTERM, ``timeout`` seconds to exit, then SIGKILL; the exit code."""
        return stop_process(self.proc, timeout)

    def __enter__(self) -> ManagedProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def wait_alive(session: Any, key: str, timeout: float, procs: Sequence[ManagedProcess] = ()) -> float:
    """Seconds until a liveliness token on ``key`` is visible; raise with the logs of a dead child.

    ``RuntimeError`` as soon as one of ``procs`` has exited, ``TimeoutError`` after ``timeout``.
    """
    t0 = time.monotonic()

    def alive() -> bool:
        for p in procs:
            if not p.running:
                raise RuntimeError(f"{p.name} exited with {p.proc.returncode}:\n{p.tail()}")
        try:
            return bool(list(session.liveliness().get(key, timeout=0.5)))
        except Exception:  # noqa: BLE001 - not connected yet
            return False

    if not wait_for(alive, timeout, interval=0.05):
        logs = "\n".join(f"--- {p.name}\n{p.tail()}" for p in procs)
        raise TimeoutError(f"nothing alive on {key} after {timeout:g} s\n{logs}")
    return time.monotonic() - t0


@overload
def query_status(session: Any, key: str, timeout: float = ..., *, required: Literal[True] = ...) -> dict[str, Any]: ...
@overload
def query_status(session: Any, key: str, timeout: float = ..., *, required: bool) -> dict[str, Any] | None: ...


def query_status(session: Any, key: str, timeout: float = 3.0, *, required: bool = True) -> dict[str, Any] | None:
    """The first successful reply of the status queryable on ``key``, decoded from JSON.

    No reply within ``timeout``: ``TimeoutError`` (``required``) or None.
    """
    for reply in session.get(key, timeout=timeout):
        if reply.ok is not None:
            msg: dict[str, Any] = json.loads(reply.ok.payload.to_bytes())
            return msg
    if required:
        raise TimeoutError(f"no status reply on {key} within {timeout:g} s")
    return None
