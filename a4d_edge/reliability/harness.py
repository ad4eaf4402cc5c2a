"""The fault campaign's processes and sessions, all on 127.0.0.1 with multicast scouting off.

Children are :class:`a4d_edge.procs.ManagedProcess` (stdout and stderr in files, ended by
their own pid only; :func:`start_proc`), :class:`Runtime` is ``python -m a4d_edge.runtime
run`` on a TOML config written here, :func:`status` the runtime's status query
(:func:`a4d_edge.procs.query_status`), a :class:`Listener` of affordance messages and acks,
and a :class:`Camera` publishing campaign inputs. The campaign's robot is :data:`ROBOT`,
its camera :data:`CAM`.
"""

from __future__ import annotations

import contextlib
import json
import re
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from a4d_edge import contract
from a4d_edge.extras import require
from a4d_edge.procs import ManagedProcess, query_status, runtime_argv, wait_alive, wait_for
from a4d_edge.runtime.config import ROBOT_RETRY
from a4d_edge.zenoh_config import ZenohSettings

from .inputs import Input

ROBOT, CAM = "faults", "cam0"
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR|CRITICAL) ")


def write_toml(path: Path, data: Mapping[str, Any]) -> Path:
    """``data`` as the TOML file ``path`` (the config of a process the campaign starts)."""
    tomli_w = require("tomli_w", "`a4d-edge bench faults` (writing its processes' configs)", extra="bench")
    path.write_text(tomli_w.dumps(dict(data)))
    return path


def session(port: int, *, proto: str = "tcp", mode: str = "peer", retry: bool = False) -> Any:
    """A loopback Zenoh session connecting to ``port`` (``retry``: the robot reconnect settings too)."""
    import zenoh

    from a4d_edge.zenoh_config import build_config

    s = ZenohSettings(mode=mode, connect=[f"{proto}/127.0.0.1:{port}"], listen=[], multicast_scouting=False,
                      extra={"connect/retry": json.dumps(ROBOT_RETRY)} if retry else {})
    return zenoh.open(build_config(s))


def mem_mb(pid: int) -> tuple[float, float]:
    vals = {"VmRSS": 0.0, "VmHWM": 0.0}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in vals:
                vals[k] = int(v.split()[0]) / 1024
    return vals["VmRSS"], vals["VmHWM"]


def reset_hwm(pid: int) -> bool:
    """Reset the process's peak resident set size to its current size (Linux ≥ 4.0)."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def start_proc(argv: Sequence[str], workdir: Path, name: str) -> ManagedProcess:
    """A child running in ``workdir`` with its stdout in ``name.out`` and its stderr in ``name.err``."""
    return ManagedProcess(name, argv, workdir / f"{name}.out", stderr_path=workdir / f"{name}.err", cwd=workdir)


def raw_stderr_lines(lines: Sequence[str]) -> list[str]:
    """Lines that are not our log records (nor a traceback's continuation): written by C libraries."""
    return [ln for ln in lines if ln.strip() and not LOG_LINE.match(ln)]


class Runtime(ManagedProcess):
    """``python -m a4d_edge.runtime run`` on a loopback port (or connecting to a router)."""

    def __init__(self, workdir: Path, name: str, model: Path, port: int, *, keys: Sequence[Path] = (),
                 settings: Mapping[str, Any] | None = None, connect: Sequence[str] = (), listen: bool = True,
                 state_dir: Path | None = None):
        self.port, self.name = port, name
        cfg: dict[str, Any] = {
            "robot": ROBOT, "model": str(model.resolve()), "state_dir": str(state_dir or workdir / f"{name}-state"),
            "trusted_keys": [str(k) for k in keys], "query_bundles_at_start": False, "threads": 1,
            "cameras": [{"name": CAM}],
            "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"] if listen else [],
                      "connect": list(connect), "multicast_scouting": False},
            "limits": {"uncertain_rate": 0.0, "uncertain_burst": 0, "audit_fraction": 0.0, "roi_wait_ms": 50.0},
        }
        for k, v in (settings or {}).items():
            cfg[k] = {**cfg[k], **v} if isinstance(v, Mapping) and isinstance(cfg.get(k), dict) else v
        path = workdir / f"{name}.toml"
        write_toml(path, cfg)
        super().__init__(name, runtime_argv(path), workdir / f"{name}.out", stderr_path=workdir / f"{name}.err",
                         cwd=workdir)

    def wait_alive(self, s: Any, timeout: float = 60.0) -> float:
        """Seconds until the runtime's liveliness token shows (its log lines if it died first)."""
        return wait_alive(s, contract.alive_key(ROBOT), timeout, [self])


def status(s: Any, timeout: float = 3.0) -> dict[str, Any]:
    """The campaign robot's status (:func:`a4d_edge.procs.query_status`); ``TimeoutError`` without a reply."""
    return query_status(s, contract.status_key(ROBOT), timeout)


def cam_counts(st: Mapping[str, Any]) -> dict[str, Any]:
    c: dict[str, Any] = st["cameras"].get(CAM, {})
    return c


class Listener:
    """Affordance messages (by seq, with arrival time) and acks of the campaign's robot."""

    def __init__(self, s: Any):
        self.cond = threading.Condition()
        self.served: dict[int, float] = {}
        self.versions: list[tuple[float, int]] = []
        self.acks: list[dict[str, Any]] = []
        self._subs = [s.declare_subscriber(contract.affordance_key(ROBOT, CAM), self._on_msg),
                      s.declare_subscriber(contract.ack_key(ROBOT), self._on_ack)]

    def _on_msg(self, sample: Any) -> None:
        t = time.perf_counter()
        msg = json.loads(sample.payload.to_bytes())
        with self.cond:
            self.served[int(msg["seq"])] = t
            self.versions.append((t, int(msg["bundle"]["version"])))
            self.cond.notify_all()

    def _on_ack(self, sample: Any) -> None:
        ack = json.loads(sample.payload.to_bytes())
        with self.cond:
            self.acks.append(ack)
            self.cond.notify_all()

    def wait(self, pred: Callable[[], bool], timeout: float) -> bool:
        """``pred()`` (evaluated under the listener's lock) came true within ``timeout`` seconds."""
        return bool(wait_for(pred, timeout, interval=0.1, cond=self.cond))


class Camera:
    """Publishes campaign inputs on the robot's camera (and ROI) keys, blocking under congestion."""

    def __init__(self, s: Any):
        import zenoh

        self.zenoh = zenoh
        self.img = s.declare_publisher(contract.image_key(ROBOT, CAM), congestion_control=zenoh.CongestionControl.BLOCK)
        self.rois = s.declare_publisher(contract.rois_key(ROBOT, CAM), congestion_control=zenoh.CongestionControl.BLOCK)

    def send(self, inp: Input, seq: int | None) -> None:
        if inp.rois is not None:
            msg = json.loads(inp.rois)
            msg["seq"] = seq
            self.rois.put(json.dumps(msg).encode())
        kw: dict[str, Any] = {}
        if inp.encoding:
            kw["encoding"] = self.zenoh.Encoding(inp.encoding)
        att = inp.attachment_bytes(seq)
        if att is not None:
            kw["attachment"] = att
        self.img.put(inp.payload, **kw)

    def matched(self, timeout: float = 10.0) -> bool:
        """The runtime subscribes to both keys (within ``timeout`` seconds)."""
        return bool(wait_for(lambda: self.img.matching_status.matching and self.rois.matching_status.matching,
                             timeout, interval=0.02))
