"""Shared pieces of the runtime tests: frames, bundles, configs, the runtime process, a collector.

Every Zenoh session here is loopback-only (explicit tcp/127.0.0.1 endpoints, multicast
scouting off), every loop is bounded in count and time, and sessions close in finally.
Key expressions come from :mod:`a4d_edge.contract`; configs are written with ``tomli_w``.
"""

from __future__ import annotations

import contextlib
import functools
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w
import zenoh

from a4d_edge import bundle as B
from a4d_edge import contract
from a4d_edge.keys import SigningKey, public_line
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.procs import ManagedProcess, query_status, runtime_argv, wait_for, wait_until
from a4d_edge.procs import stop_process as stop_process  # the tests' helper processes end the same way
from a4d_edge.procs import wait_alive as wait_alive_key
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.zenoh_config import ZenohSettings, build_config, free_loopback_port

from .toy import TESTS, TOY_GRAPH

TOY_DIM = 16
PY = sys.executable
free_port = free_loopback_port
# Test publishers block rather than drop under congestion: a test must not lose an ROI
# message right after a burst of large payloads (Zenoh's default for put is to drop).
BLOCK = zenoh.CongestionControl.BLOCK

Item = tuple[str, bytes, bytes | None]  # (key, payload, attachment)


def client_session(port: int) -> zenoh.Session:
    return zenoh.open(build_config(ZenohSettings(mode="peer", connect=[f"tcp/127.0.0.1:{port}"],
                                                 multicast_scouting=False)))


@functools.lru_cache(maxsize=1)
def toy_fingerprint() -> str:
    return InferenceEngine(TOY_GRAPH).info.fingerprint


# ---------------------------------------------------------------- helper processes

def helper_command(name: str, *args: object) -> list[str]:
    """``python -m helpers.<name> ARGS``: run it with ``cwd=TESTS``, where ``helpers`` is importable."""
    return [PY, "-m", f"helpers.{name}", *(str(a) for a in args)]


def run_helper(name: str, *args: object, **kw: Any) -> subprocess.CompletedProcess[str]:
    """Run a helper process to its end (``kw`` as for :func:`subprocess.run`, text mode)."""
    return subprocess.run(helper_command(name, *args), cwd=TESTS, text=True, **kw)


def start_helper(name: str, *args: object, **kw: Any) -> subprocess.Popen[str]:
    """Start a helper process (``kw`` as for :class:`subprocess.Popen`, text mode); the caller ends it."""
    return subprocess.Popen(helper_command(name, *args), cwd=TESTS, text=True, **kw)


# ---------------------------------------------------------------- frames

def run_json_script(script: str, cwd: Path, timeout: float = 180) -> tuple[Any, str]:
    """``python -c script`` in a fresh process (its own fd 2, threads, native state) →
    (its last stdout line as JSON, its stderr)."""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=timeout, cwd=cwd)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stderr


def ros_sdk_available() -> bool:
    """zenoh-ros2-sdk (the ros extra's peer-side SDK) importable here."""
    try:
        import zenoh_ros2_sdk  # noqa: F401
        return True
    except ImportError:
        return False


def write_msg_files(msg_dir: Path, msgs: Mapping[str, str]) -> Path:
    """The .msg definitions a ROS 2 install would have, under ``msg_dir`` (for the SDK's registry)."""
    for rel, text in msgs.items():
        (msg_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        (msg_dir / rel).write_text(text)
    return msg_dir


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
    if fmt == "rgb8":
        return img.tobytes()
    ok, buf = cv2.imencode(".png" if fmt == "png" else ".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {img.shape} frame as {fmt}")
    return buf.tobytes()


def meta(seq: int, fmt: str, img: np.ndarray | None = None) -> bytes:
    m: dict[str, Any] = {"seq": seq, "stamp_ns": time.time_ns(), "encoding": fmt}
    if img is not None:
        m.update(width=int(img.shape[1]), height=int(img.shape[0]))
    return json.dumps(m).encode()


def put_frame(session: zenoh.Session, robot: str, cam: str, seq: int, fmt: str = "png", rois: bool = True,
              img: np.ndarray | None = None) -> None:
    """One camera frame (and, with ``rois``, the detector's ROI message for it first)."""
    img = scene(seq) if img is None else img
    if rois:
        boxes = boxes_for(seq)
        session.put(contract.rois_key(robot, cam),
                    json.dumps({"seq": seq, "boxes": boxes, "object_ids": list(range(len(boxes))),
                                "task": "tidy the table"}).encode(), congestion_control=BLOCK)
    enc = {"png": zenoh.Encoding.IMAGE_PNG, "jpeg": zenoh.Encoding.IMAGE_JPEG}.get(fmt, zenoh.Encoding("image/x-raw"))
    session.put(contract.image_key(robot, cam), encode(img, fmt), encoding=enc, attachment=meta(seq, fmt, img),
                congestion_control=BLOCK)


# ---------------------------------------------------------------- bundles

def toy_axes(k: int = 8, seed: int = 0, dim: int = TOY_DIM) -> tuple[AxisSet, CalibrationTables]:
    rng = np.random.default_rng(seed)
    names = [f"aff{i}" for i in range(k)]
    axes = AxisSet.from_text_embeddings(names, rng.normal(size=(k, dim)), rng.normal(size=(k, dim)))
    tables = CalibrationTables.from_knots([(np.array([0.3, 0.5, 0.7]), np.array([0.05, 0.5, 0.95]))] * k)
    return axes, tables


def make_bundle(key: SigningKey, version: int, *, k: int = 8, seed: int = 0, fingerprint: str | None = None,
                dim: int = TOY_DIM, **kw: Any) -> B.Bundle:
    """A signed axis bundle for the toy graph's encoder (unless ``fingerprint`` says otherwise)."""
    axes, tables = toy_axes(k, seed, dim)
    return B.build(axes, tables, prompts=None, encoder_fingerprint=fingerprint or toy_fingerprint(),
                   version=version, key=key, **kw)


def resign(files: Mapping[str, bytes], key: SigningKey, replace: Mapping[str, bytes]) -> dict[str, bytes]:
    """Swap some files and sign the manifest again: valid signature, bad content."""
    out = {**files, **replace}
    manifest = json.loads(out[B.MANIFEST])
    for name, data in replace.items():
        manifest["files"][name] = B.file_entry(data)
    out.update(B.sign_manifest(manifest, key))
    return out


def npy(a: Any) -> bytes:
    return B.npy_bytes(np.asarray(a, np.float32))


def save_pub(key: SigningKey, path: Path) -> Path:
    path.write_text(public_line(key.public, "test"))
    return path


# ---------------------------------------------------------------- the runtime process

def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``, tables merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def runtime_config(tmp: Path, port: int, *, robot: str = "r1", cameras: Iterable[str] = ("cam0",),
                   keys: Iterable[Path] = (), settings: Mapping[str, Any] | None = None,
                   state_dir: Path | None = None, connect_to: int | None = None) -> dict[str, Any]:
    """A loopback runtime config on the toy graph; ``settings`` go on top (nested tables merged).

    ``cameras=()`` writes no camera table, so the runtime's default camera applies.
    """
    cfg: dict[str, Any] = {
        "robot": robot,
        "model": str(TOY_GRAPH),
        "state_dir": str(state_dir or tmp / "state"),
        "trusted_keys": [str(k) for k in keys],
        "query_timeout_s": 0.5,
        "zenoh": {"mode": "peer", "listen": [f"tcp/127.0.0.1:{port}"],
                  "connect": [f"tcp/127.0.0.1:{connect_to}"] if connect_to else [], "multicast_scouting": False},
    }
    cams = [{"name": c} for c in cameras]
    if cams:
        cfg["cameras"] = cams
    return _merge(cfg, settings or {})


def write_config(tmp: Path, port: int, **kw: Any) -> Path:
    """:func:`runtime_config` as a TOML file next to the test's other files."""
    path = tmp / f"runtime-{port}.toml"
    path.write_text(tomli_w.dumps(runtime_config(tmp, port, **kw)))
    return path


class RuntimeProc(ManagedProcess):
    """``python -m a4d_edge.runtime run`` in a subprocess (:class:`a4d_edge.procs.ManagedProcess`), its log in a file.

    It runs in the log's folder, not the source tree: ``python -m`` puts the working
    directory first on ``sys.path``, and the lean env must import the installed package.
    """

    def __init__(self, config: Path, log_path: Path, args: Iterable[str] = ()):
        super().__init__("runtime", runtime_argv(config, *args), log_path, cwd=log_path.parent)

    def wait_alive(self, session: zenoh.Session, robot: str, timeout: float = 20.0) -> None:
        wait_alive_key(session, contract.alive_key(robot), timeout, [self])


def status(session: zenoh.Session, robot: str, timeout: float = 3.0) -> dict[str, Any]:
    return query_status(session, contract.status_key(robot), timeout)


class Collector:
    """One wildcard subscriber: every message of a robot in arrival order (camera inputs left out)."""

    def __init__(self, session: zenoh.Session, robot: str, cameras: Iterable[str] = ("cam0",)):
        self.items: list[Item] = []
        self._inputs = {k for c in cameras for k in (contract.image_key(robot, c), contract.rois_key(robot, c))}
        self._cond = threading.Condition()
        self.sub = session.declare_subscriber(contract.robot_keys(robot), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key in self._inputs:
            return
        att = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._cond:
            self.items.append((key, sample.payload.to_bytes(), att))
            self._cond.notify_all()

    def of(self, key: str) -> list[Item]:
        """Every message received on exactly ``key``."""
        with self._cond:
            return [i for i in self.items if i[0] == key]

    def json_of(self, key: str) -> list[dict[str, Any]]:
        return [json.loads(p) for _, p, _ in self.of(key)]

    def wait(self, pred: Callable[[], bool], timeout: float = 10.0) -> bool:
        """``pred()`` (evaluated under the collector's lock) came true within ``timeout`` seconds."""
        return bool(wait_for(pred, timeout, interval=0.2, cond=self._cond))


def wait_for_subscribers(session: zenoh.Session, keys: Iterable[str], timeout_s: float = 10.0) -> None:
    """Start only once the runtime subscribes to every key: a frame whose ROIs were not yet
    routed would be served as a whole frame (a start-up race, not a runtime fault)."""
    keys = list(keys)
    pubs = [session.declare_publisher(k) for k in keys]
    try:
        wait_until(lambda: all(p.matching_status.matching for p in pubs), timeout_s, f"a subscriber on {keys}",
                   interval=0.02)
    finally:
        for p in pubs:
            p.undeclare()


@contextlib.contextmanager
def running(tmp: Path, port: int, robot: str = "r1", name: str = "rt",
            **cfg_kw: Any) -> Iterator[tuple[RuntimeProc, zenoh.Session]]:
    """A runtime process plus a connected session; both torn down in finally."""
    cfg = write_config(tmp, port, robot=robot, **cfg_kw)
    rt = RuntimeProc(cfg, tmp / f"{name}.log")
    session = None
    try:
        session = client_session(port)
        rt.wait_alive(session, robot)
        wait_for_subscribers(session, [contract.image_key(robot, "cam0"), contract.rois_key(robot, "cam0")])
        yield rt, session
    finally:
        if session is not None:
            session.close()
        rt.stop()


# ---------------------------------------------------------------- TLS certificates (cryptography)

def make_ca(tmp: Path, name: str = "a4d test CA") -> tuple[Path, Any, Any]:
    """A self-signed CA: (its PEM file, certificate, private key)."""
    import datetime

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    path = tmp / f"{name.replace(' ', '_')}.pem"
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return path, cert, key


def make_cert(tmp: Path, ca: tuple[Path, Any, Any], common_name: str, *, server: bool) -> tuple[Path, Path]:
    """A certificate signed by ``ca`` for 127.0.0.1 / localhost: (cert PEM, key PEM)."""
    import datetime
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    _, ca_cert, ca_key = ca
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
                                                 if server else [usage]), critical=False)
            .sign(ca_key, hashes.SHA256()))
    stem = f"{ca[0].stem}-{common_name}".replace(" ", "_").replace(".", "_")
    cert_path, key_path = tmp / f"{stem}.crt", tmp / f"{stem}.key"
    cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    key_path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                           serialization.NoEncryption()))
    return cert_path, key_path


def tls_session(port: int, ca: Path | None, cert: tuple[Path, Path] | None, mtls: bool = True,
                **extra: str) -> zenoh.Session:
    """A peer session connecting to ``tls/127.0.0.1:port`` (``cert``: its client certificate and key)."""
    from a4d_edge.zenoh_config import TlsSettings

    tls = TlsSettings(root_ca_certificate=str(ca) if ca else "", enable_mtls=mtls,
                      connect_certificate=str(cert[0]) if cert else "",
                      connect_private_key=str(cert[1]) if cert else "")
    return zenoh.open(build_config(ZenohSettings(mode="peer", connect=[f"tls/127.0.0.1:{port}"], listen=[],
                                                 multicast_scouting=False, tls=tls, extra=dict(extra))))


# ---------------------------------------------------------------- a Zenoh router in its own process

ROUTER_CODE = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:" + sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
print("up", flush=True)
time.sleep(600)
"""


def start_router(port: int, timeout: float = 30.0) -> subprocess.Popen[str]:
    """A router-mode Zenoh session on ``tcp/127.0.0.1:port``, returned once it listens (the caller kills it)."""
    proc = subprocess.Popen([PY, "-c", ROUTER_CODE, str(port)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True)
    if proc.stdout is None:
        raise RuntimeError("no stdout pipe")
    box: list[str] = []
    reader = threading.Thread(target=lambda: box.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    reader.start()
    reader.join(timeout)
    if not box or box[0].strip() != "up":
        proc.kill()
        proc.wait(5)
        raise TimeoutError(f"router on port {port} did not start")
    return proc
