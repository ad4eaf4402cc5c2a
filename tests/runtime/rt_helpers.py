"""Shared pieces of the runtime tests: ports, configs, processes, bundles, frames.

Every Zenoh session here is loopback-only (explicit tcp/127.0.0.1 endpoints, multicast
scouting off), every loop is bounded in count and time, and sessions close in finally.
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
from pathlib import Path

import cv2
import numpy as np

from a4d_edge import bundle as B
from a4d_edge.keys import SigningKey, public_line
from a4d_edge.zenoh_config import ZenohSettings, build_config
from a4d_edge.zenoh_config import free_loopback_port as free_port  # noqa: F401 - the tests import it from here

ROOT = Path(__file__).resolve().parents[2]
TOY_GRAPH = ROOT / "tests" / "fixtures" / "toy_fused.onnx"
TOY_DIM = 16
PY = sys.executable



def client_session(port: int):
    import zenoh

    return zenoh.open(build_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                 multicast_scouting=False)))


def toy_fingerprint() -> str:
    from a4d_edge.runtime.engine import InferenceEngine

    return InferenceEngine(TOY_GRAPH).info.fingerprint


# ---------------------------------------------------------------- frames

def scene(seq: int, w: int = 160, h: int = 120) -> np.ndarray:
    """A deterministic RGB frame per seq: background gradient + coloured blocks."""
    rng = np.random.default_rng(1000 + seq)
    yy, xx = np.mgrid[0:h, 0:w]
    base = rng.integers(0, 256, 3)
    img = np.stack([(xx * 255 // w + base[0]) % 256, (yy * 255 // h + base[1]) % 256,
                    np.full_like(xx, base[2])], axis=-1).astype(np.uint8)
    for _ in range(3):
        x0, y0 = int(rng.integers(0, w - 40)), int(rng.integers(0, h - 40))
        img[y0:y0 + 40, x0:x0 + 40] = rng.integers(0, 256, 3)
    return img


def boxes_for(seq: int, w: int = 160, h: int = 120) -> list[list[int]]:
    rng = np.random.default_rng(5000 + seq)
    n = 1 + seq % 3
    out = []
    for _ in range(n):
        x0, y0 = int(rng.integers(0, w // 2)), int(rng.integers(0, h // 2))
        out.append([x0, y0, x0 + int(rng.integers(20, w // 2)), y0 + int(rng.integers(20, h // 2))])
    return out


def encode(img: np.ndarray, fmt: str) -> bytes:
    if fmt in ("rgb8",):
        return img.tobytes()
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def meta(seq: int, fmt: str, img: np.ndarray | None = None) -> bytes:
    m = {"seq": seq, "stamp_ns": time.time_ns(), "encoding": fmt}
    if img is not None:
        m.update(width=int(img.shape[1]), height=int(img.shape[0]))
    return json.dumps(m).encode()


def BLOCK():
    """Test publishers block rather than drop under congestion: a test must not lose an ROI
    message right after a burst of large payloads (Zenoh's default for put is to drop)."""
    import zenoh

    return zenoh.CongestionControl.BLOCK


def put_frame(session, robot: str, cam: str, seq: int, fmt: str = "png", rois: bool = True, img=None):
    import zenoh

    img = scene(seq) if img is None else img
    if rois:
        session.put(f"a4d/{robot}/camera/{cam}/rois",
                    json.dumps({"seq": seq, "boxes": boxes_for(seq), "object_ids": list(range(len(boxes_for(seq)))),
                                "task": "tidy the table"}).encode(), congestion_control=BLOCK())
    enc = {"png": zenoh.Encoding.IMAGE_PNG, "jpeg": zenoh.Encoding.IMAGE_JPEG}.get(fmt, zenoh.Encoding("image/x-raw"))
    session.put(f"a4d/{robot}/camera/{cam}/image", encode(img, fmt), encoding=enc, attachment=meta(seq, fmt, img),
                congestion_control=BLOCK())


# ---------------------------------------------------------------- bundles

def toy_axes(k: int = 8, seed: int = 0, dim: int = TOY_DIM):
    from a4d_edge.method import AxisSet, CalibrationTables

    rng = np.random.default_rng(seed)
    names = [f"aff{i}" for i in range(k)]
    axes = AxisSet.from_text_embeddings(names, rng.normal(size=(k, dim)), rng.normal(size=(k, dim)))
    tables = CalibrationTables.from_knots([(np.array([0.3, 0.5, 0.7]), np.array([0.05, 0.5, 0.95]))] * k)
    return axes, tables


def make_bundle(key: SigningKey, version: int, *, k: int = 8, seed: int = 0, fingerprint: str | None = None,
                dim: int = TOY_DIM, **kw) -> B.Bundle:
    axes, tables = toy_axes(k, seed, dim)
    return B.build(axes, tables, prompts=None, encoder_fingerprint=fingerprint or toy_fingerprint(),
                   version=version, key=key, **kw)


def resign(files: dict[str, bytes], key: SigningKey, replace: dict[str, bytes]) -> dict[str, bytes]:
    """Swap some files and sign the manifest again: valid signature, bad content."""
    files = dict(files)
    files.update(replace)
    manifest = json.loads(files[B.MANIFEST])
    for name, data in replace.items():
        manifest["files"][name] = {"sha256": B._sha256(data), "size": len(data)}
    mbytes = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    files[B.MANIFEST] = mbytes
    files[B.SIGNATURE] = key.sign(mbytes)
    return files


def npy(a) -> bytes:
    return B._npy_bytes(np.asarray(a, np.float32))


def save_pub(key: SigningKey, path: Path) -> Path:
    path.write_text(public_line(key.public, "test"))
    return path


# ---------------------------------------------------------------- the runtime process

def write_config(tmp: Path, port: int, *, robot: str = "r1", cameras=("cam0",), keys=(), extra: str = "",
                 state_dir: Path | None = None, connect_to: int | None = None) -> Path:
    cams = "\n".join(f'[[cameras]]\nname = "{c}"\n' for c in cameras)
    text = f"""
robot = "{robot}"
model = "{TOY_GRAPH}"
state_dir = "{state_dir or tmp / 'state'}"
trusted_keys = {json.dumps([str(k) for k in keys])}
{extra if "query_timeout_s" in extra else "query_timeout_s = 0.5"}
{extra if "query_timeout_s" not in extra else ""}
{cams}
[zenoh]
mode = "peer"
listen = ["tcp/127.0.0.1:{port}"]
connect = {json.dumps([f"tcp/127.0.0.1:{connect_to}"] if connect_to else [])}
multicast_scouting = false
"""
    path = tmp / f"runtime-{port}.toml"
    path.write_text(text)
    return path


class RuntimeProc:
    """``python -m a4d_edge.runtime run`` in a subprocess, its log in a file."""

    def __init__(self, config: Path, log_path: Path, args=()):
        self.log_path = log_path
        self._log = open(log_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen([PY, "-m", "a4d_edge.runtime", "run", "-c", str(config), *args],
                                     stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     # not the source tree: `python -m` puts cwd first on sys.path,
                                     # and the lean env must import the installed package
                                     cwd=str(log_path.parent))

    def wait_alive(self, session, robot: str, timeout: float = 20.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"runtime exited with {self.proc.returncode}:\n{self.log()}")
            try:
                if list(session.liveliness().get(f"a4d/{robot}/runtime/alive", timeout=0.5)):
                    return
            except Exception:  # noqa: BLE001 - not connected yet
                pass
            time.sleep(0.1)
        raise TimeoutError(f"runtime not alive after {timeout} s:\n{self.log()}")

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode


def status(session, robot: str, timeout: float = 3.0) -> dict:
    for r in session.get(f"a4d/{robot}/runtime/status", timeout=timeout):
        if r.ok is not None:
            return json.loads(r.ok.payload.to_bytes())
    raise TimeoutError("no status reply")


class Collector:
    """One wildcard subscriber: every message of a robot in arrival order."""

    def __init__(self, session, robot: str):
        self.items: list[tuple[str, bytes, bytes | None]] = []
        self._cond = threading.Condition()
        self.sub = session.declare_subscriber(f"a4d/{robot}/**", self._on)

    def _on(self, sample) -> None:
        key = str(sample.key_expr)
        if "/camera/" in key:
            return
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._cond:
            self.items.append((key, sample.payload.to_bytes(), att))
            self._cond.notify_all()

    def of(self, part: str) -> list:
        with self._cond:
            return [i for i in self.items if f"/{part}" in i[0]]

    def json_of(self, part: str) -> list[dict]:
        return [json.loads(p) for _, p, _ in self.of(part)]

    def wait(self, pred, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.2))
            return True


def wait_for_subscribers(session, keys, timeout_s: float = 10.0) -> None:
    """Start only once the runtime subscribes to every key: a frame whose ROIs were not yet
    routed would be served as a whole frame (a start-up race, not a runtime fault)."""
    pubs = [session.declare_publisher(k) for k in keys]
    deadline = time.monotonic() + timeout_s
    while not all(p.matching_status.matching for p in pubs):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no subscriber on {keys} after {timeout_s} s")
        time.sleep(0.02)
    for p in pubs:
        p.undeclare()


@contextlib.contextmanager
def running(tmp: Path, port: int, robot: str = "r1", name: str = "rt", **cfg_kw):
    """A runtime process plus a connected session; both torn down in finally."""
    cfg = write_config(tmp, port, robot=robot, **cfg_kw)
    rt = RuntimeProc(cfg, tmp / f"{name}.log")
    session = None
    try:
        session = client_session(port)
        rt.wait_alive(session, robot)
        wait_for_subscribers(session, [f"a4d/{robot}/camera/cam0/image", f"a4d/{robot}/camera/cam0/rois"])
        yield rt, session
    finally:
        if session is not None:
            session.close()
        rt.stop()
