"""What the benches share: the model they run, synthetic camera frames, a runtime process, /proc figures.

A bench runs ``python -m a4d_edge.runtime run`` as its own process on loopback
(:func:`spawn_runtime`, :func:`wait_alive`, :func:`stop_runtime`, through the process harness
:mod:`a4d_edge.procs`) and reads the process's CPU and memory from ``/proc``. Without
``--model`` it runs the shipped default model, ``models/default/model.onnx`` of the working
directory, else the copy installed with a4d-edge or the checkout's
(:func:`a4d_edge.shipped.default_model_dir`; :func:`resolve_model`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from a4d_edge import contract
from a4d_edge.errors import UserInputError
from a4d_edge.procs import ManagedProcess, runtime_argv
from a4d_edge.procs import wait_alive as wait_alive_key
from a4d_edge.shipped import DEFAULT_MODEL_REL, default_model_dir

DEFAULT_MODEL = DEFAULT_MODEL_REL  # relative to the working directory


def resolve_model(model: str | Path | None = None) -> Path:
    """``model`` if given (it must exist); else models/default/model.onnx of the working directory,
    else the default model installed with a4d-edge (or the checkout's)."""
    if model:
        if not Path(model).is_file():
            raise UserInputError(f"model {model} does not exist (pass --model FILE.onnx)")
        return Path(model)
    if (Path.cwd() / DEFAULT_MODEL).is_file():
        return Path.cwd() / DEFAULT_MODEL
    installed = default_model_dir()
    if installed is not None:
        return installed / "model.onnx"
    raise UserInputError(f"no --model given, no {DEFAULT_MODEL} in the working directory and no default model "
                         "installed with a4d-edge: pass --model FILE.onnx")


def proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_mem_mb(pid: int) -> tuple[float, float]:
    vals = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            vals[k] = int(v.split()[0]) / 1024
    return vals.get("VmRSS", 0.0), vals.get("VmHWM", 0.0)


def textured_frame(w: int, h: int, seed: int = 0, blocks: int = 6) -> np.ndarray:
    """A textured RGB frame (blurred noise and flat blocks): what a camera would send."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    for _ in range(blocks):
        x0, y0 = int(rng.integers(0, w - w // 4)), int(rng.integers(0, h - h // 4))
        img[y0:y0 + h // 4, x0:x0 + w // 4] = rng.integers(0, 256, 3)
    return img


def roi_boxes(w: int, h: int, n: int) -> list[list[int]]:
    return [[(i * w) // (n + 1), h // 6, (i * w) // (n + 1) + w // 3, h // 6 + h // 2] for i in range(n)]


def pct(x: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if len(x) else float("nan")




def spawn_runtime(cfg_path: Path, tmp: Path) -> ManagedProcess:
    """``a4d-edge run`` as its own process in ``tmp``, logging to ``tmp/runtime.log``."""
    return ManagedProcess("runtime", runtime_argv(cfg_path), tmp / "runtime.log", cwd=tmp)


def wait_alive(session: Any, proc: ManagedProcess, timeout_s: float = 60.0) -> float:
    """Seconds until the bench runtime's liveliness token shows (bounded); its log if it died or never came up."""
    return wait_alive_key(session, contract.alive_key("bench"), timeout_s, [proc])


def stop_runtime(session: Any, proc: ManagedProcess) -> None:
    """Close the bench's session, then the runtime process it started (killed after 10 s)."""
    session.close()
    proc.stop()


def two_columns(rows: Sequence[tuple[str, str]]) -> str:
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)
