"""Child processes for orchestration (the demo, end-to-end tests): start, log, stop, wait.

Every process writes to its own log file; ``stop`` sends SIGTERM, then SIGKILL after a
bound, so nothing outlives the orchestrator. Waiting for a service is waiting for its
Zenoh liveliness token, bounded in time, and fails early if the child has died.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any


def a4d_argv(*args: str) -> list[str]:
    """The ``a4d-edge`` command line for this interpreter (works without the console script on PATH)."""
    return [sys.executable, "-m", "a4d_edge.cli", *args]


class ManagedProcess:
    def __init__(self, name: str, argv: Sequence[str], log_path: str | os.PathLike, *, cwd: str | None = None,
                 env: dict[str, str] | None = None, stdout_pipe: bool = False):
        self.name = name
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(list(argv), stdout=subprocess.PIPE if stdout_pipe else self._log,
                                     stderr=self._log, env=full_env, cwd=cwd, text=stdout_pipe or None)

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def tail(self, lines: int = 30) -> str:
        self._log.flush()
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if not self._log.closed:
            self._log.close()
        return self.proc.returncode


def wait_alive(session: Any, key: str, timeout: float, procs: Sequence[ManagedProcess] = ()) -> None:
    """Block until a liveliness token on ``key`` is visible; raise with the logs of any dead child."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for p in procs:
            if not p.running:
                raise RuntimeError(f"{p.name} exited with {p.proc.returncode}:\n{p.tail()}")
        try:
            if list(session.liveliness().get(key, timeout=0.5)):
                return
        except Exception:  # noqa: BLE001 - not connected yet
            pass
        time.sleep(0.1)
    logs = "\n".join(f"--- {p.name}\n{p.tail()}" for p in procs)
    raise TimeoutError(f"nothing alive on {key} after {timeout} s\n{logs}")
