"""``a4d-edge bench faults``: the reliability campaign of docs/runtime.md, against runtimes it starts.

Phases (each bounded in count and time; ``--quick`` is the short version ``make test`` runs):

1. fuzzed frames: bit-flipped and truncated JPEGs (an end marker appended), other formats
   declared as JPEG/PNG, valid JPEGs with trailing bytes; served or refused, by kind;
2. fuzzed attachments and ROI messages, each followed by a good frame that must be answered;
3. the four amplification inputs (a 65500×2 JPEG, a 16384² PNG of zeros, a raw 65536×2
   frame, a 4096×2160 frame with 64 ROIs 2 px high): the extra delay of a good frame sent
   just after each (stall beyond one normal frame) and the runtime's peak memory above
   steady state (VmHWM after resetting it through ``/proc/PID/clear_refs``), then a 30 Hz
   stream with an amplification input every half second: good frames answered;
4. fuzzed bundles (none may be accepted) and a burst of 40 valid bundles of one lineage
   (the newest must end active and every one must be acked);
5. a mixed flood from two publishers: ``received = served + Σ errors + stale`` must hold;
6. hot-swaps under a 30 Hz stream (no frame lost);
7. ``kill -9`` rounds during swaps (the persisted bundle verifies, nothing acked is lost);
8. a router killed and restarted on the same port (seconds until remote frames are answered
   again, and whether the liveliness token is back);
9. the lines C libraries wrote to stderr, for the same decoder-noisy inputs against a
   runtime with ``native_stderr = "inherit"`` (before) and the default ``"log"`` (after);
10. the discovery peer (``a4d-edge discover``, started as its own process): malformed
    uncertain messages (none stored) and ``kill -9`` while it writes (the store is intact
    and holds every crop it reported);
11. a peer whose VLM oracle (:class:`FlappingVLM`, a chat-completions server of our own)
    goes up, down (connection refused), slow (beyond the client timeout), HTTP 500, HTTP 429
    and malformed JSON while uncertain crops flow in: per mode crops stored, labels, the
    client's errors by kind; the peer must stay up, keep storing, and label again once the
    server is back.

Figures only: the command prints one table (``--json`` adds the raw results); the tests of
``tests/runtime`` assert the structural facts. Every Zenoh session is on 127.0.0.1 with
multicast scouting off. The runtime never imports the discovery package: the peer runs as
a subprocess of the CLI.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
import random
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import zlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from a4d_edge import contract
from a4d_edge.zenoh_config import ZenohSettings, free_loopback_port

from .bench import resolve_model, textured_frame
from .config import ROBOT_RETRY

ROBOT, CAM = "faults", "cam0"
BUDGET_S, QUICK_BUDGET_S = 600.0, 60.0  # default --budget-s (runtime/cli.py's help says the same)
LOG_LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} (DEBUG|INFO|WARNING|ERROR|CRITICAL) ")

# --------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class Input:
    """One camera sample: payload, Zenoh encoding, attachment (JSON-able or raw bytes), ROIs sent first."""

    name: str
    payload: bytes
    encoding: str = ""
    attachment: Mapping[str, Any] | bytes | None = None
    rois: bytes | None = None
    expect: str = ""  # the kind it should be refused under ("" = served)

    def attachment_bytes(self, seq: int | None = None) -> bytes | None:
        if self.attachment is None:
            return None if seq is None else json.dumps({"seq": seq}).encode()
        if isinstance(self.attachment, bytes):
            return self.attachment
        meta = dict(self.attachment)
        if seq is not None and "seq" not in meta:
            meta["seq"] = seq
        return json.dumps(meta).encode()


def scene(w: int = 320, h: int = 240, seed: int = 0) -> np.ndarray:
    """The campaign's camera frame: :func:`.bench.textured_frame` with four blocks."""
    return textured_frame(w, h, seed, blocks=4)


def jpeg(img: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise RuntimeError("OpenCV could not encode a JPEG")
    return buf.tobytes()


def png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return buf.tobytes()


def png_of_zeros(width: int, height: int, rows: int | None = None) -> bytes:
    """An 8-bit RGB PNG of zeros, compressed in blocks of rows (never held decoded): 16384² is ~780 KB.

    ``rows``: only that many rows of image data (a header that promises more than follows).
    """
    def chunk(kind: bytes, data: bytes) -> bytes:
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    comp = zlib.compressobj(9)
    n = height if rows is None else min(rows, height)
    block = bytes(1 + 3 * width) * 256
    parts = [comp.compress(block) for _ in range(n // 256)]
    parts.append(comp.compress(bytes(1 + 3 * width) * (n % 256)))
    idat = b"".join(parts) + comp.flush()
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def jpeg_declaring(width: int, height: int) -> bytes:
    """A JPEG bomb: a 16×16 picture's scan (then EOI) under a frame header declaring ``width``×``height``.

    ~600 bytes; libjpeg would "decode" it whole, filling the missing scan with grey: 20000² is
    a 1.2 GB picture (issue 19). Sides up to 65535 (the SOF field's 16 bits).
    """
    data = bytearray(jpeg(np.full((16, 16, 3), 128, np.uint8)))
    pos = data.find(b"\xff\xc0")
    if pos < 0:  # pragma: no cover - OpenCV writes baseline JPEGs
        raise RuntimeError("no baseline frame header in OpenCV's JPEG")
    data[pos + 5:pos + 7] = int(height).to_bytes(2, "big")
    data[pos + 7:pos + 9] = int(width).to_bytes(2, "big")
    return bytes(data)


@functools.lru_cache(maxsize=1)
def _amplification_inputs() -> tuple[Input, ...]:
    thin = jpeg(np.zeros((2, 65500, 3), np.uint8))
    big = png_of_zeros(16384, 16384)
    raw = bytes(65536 * 2 * 3)
    frame = jpeg(scene(4096, 2160, seed=3), quality=80)
    boxes = [[0, 30 * i, 4096, 30 * i + 2] for i in range(64)]
    return (
        Input("jpeg_65500x2", thin, "image/jpeg", expect="bad_aspect_ratio"),
        Input("png_16384x16384_zeros", big, "image/png", expect="too_many_pixels"),
        Input("raw_65536x2", raw, "image/x-raw;rgb8", {"encoding": "rgb8", "width": 65536, "height": 2},
              expect="bad_aspect_ratio"),
        Input("4096x2160_with_64_rois_2px", frame, "image/jpeg",
              rois=json.dumps({"boxes": boxes}).encode(), expect=""),
    )


def amplification_inputs() -> list[Input]:
    """The four small inputs that made the old runtime do huge work (docs/runtime.md, bounded work).

    The last one is served (the frame is fine); its 64 boxes are refused as ``roi_too_small``.
    Made once per process (the PNG takes seconds to compress).
    """
    return list(_amplification_inputs())


def bit_flipped(base: bytes, rng: random.Random, n: int) -> list[Input]:
    out = []
    for i in range(n):
        data = bytearray(base)
        for _ in range(rng.randint(1, 4)):
            pos = rng.randrange(2, len(data))
            data[pos] ^= 1 << rng.randrange(8)
        out.append(Input(f"bitflip{i}", bytes(data), "image/jpeg"))
    return out


def truncated_with_eoi(base: bytes, rng: random.Random, n: int) -> list[Input]:
    """Cut inside the scan, end-of-image marker appended: libjpeg would fill the rest with grey."""
    out = []
    for i in range(n):
        cut = rng.randrange(len(base) // 4, len(base) - 64)
        out.append(Input(f"truncated{i}", base[:cut] + b"\xff\xd9", "image/jpeg", expect="bad_image"))
    return out


def foreign_formats(img: np.ndarray, n: int) -> list[Input]:
    """BMP, TIFF, WebP, PPM, JP2 (those this OpenCV encodes) declared as JPEG or PNG: unknown_encoding."""
    blobs = []
    for ext in (".bmp", ".tiff", ".webp", ".ppm", ".jp2"):
        with contextlib.suppress(cv2.error):
            ok, buf = cv2.imencode(ext, cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            if ok:
                blobs.append((ext, buf.tobytes()))
    out = []
    for i in range(n):
        ext, data = blobs[i % len(blobs)]
        declared = ("image/jpeg", "image/png")[i % 2]
        out.append(Input(f"{ext[1:]}_as_{declared.split('/')[1]}{i}", data, declared, expect="unknown_encoding"))
    return out


def trailing_bytes(base: bytes, rng: random.Random, n: int) -> list[Input]:
    """Valid JPEGs followed by 65..4096 bytes of junk: must be served."""
    return [Input(f"trailing{i}", base + rng.randbytes(rng.randint(65, 4096)), "image/jpeg") for i in range(n)]


def bad_attachments(good_png: bytes) -> list[Input]:
    deep = b"[" * 100_000 + b"]" * 100_000
    return [
        Input("attachment_nested_100k", good_png, "image/png", deep, expect="bad_attachment"),
        Input("attachment_not_json", good_png, "image/png", b"\xff\xfe not json", expect="bad_attachment"),
        Input("attachment_seq_2^63", good_png, "image/png", {"seq": 1 << 63}, expect="bad_attachment"),
        Input("attachment_seq_1e30", good_png, "image/png", {"seq": 10 ** 30}, expect="bad_attachment"),
        Input("attachment_negative_width", good_png, "image/png", {"width": -4, "height": 2}, expect="bad_attachment"),
        Input("attachment_1MB", good_png, "image/png", b'{"pad": "' + b"x" * (1 << 20) + b'"}',
              expect="bad_attachment"),
        Input("raw_without_size", bytes(300), "image/x-raw;rgb8", {"encoding": "rgb8"}, expect="bad_raw_size"),
        Input("raw_wrong_size", bytes(300), "", {"encoding": "bgr8", "width": 10, "height": 20},
              expect="bad_raw_size"),
        Input("text_plain", b"hello", "text/plain", expect="unknown_encoding"),
        Input("png_16bit", cv2.imencode(".png", np.full((16, 16, 3), 4000, np.uint16))[1].tobytes(), "image/png",
              expect="bad_depth"),
    ]


def bad_rois(seq: int) -> list[bytes]:
    """ROI messages a detector should never send (each is counted; the frame after is still served)."""
    return [
        b"{not json",
        b"[" * 50_000 + b"]" * 50_000,
        json.dumps({"seq": seq, "boxes": "all"}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 10, 10]] * 500}).encode(),
        json.dumps({"seq": 10 ** 30, "boxes": [[0, 0, 10, 10]]}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 10, 10]], "object_ids": [1, 2, 3]}).encode(),
        json.dumps({"seq": seq, "boxes": [[0, 0, 1, 1]], "task": "x" * 200_000}).encode(),
    ]


# --------------------------------------------------------------------------- processes

def toml_text(data: Mapping[str, Any]) -> str:
    """The small TOML subset the runtime and peer configs need (tables, arrays of tables, scalars, lists)."""
    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise TypeError(f"no TOML for {v!r}")

    lines: list[str] = []

    def table(prefix: str, d: Mapping[str, Any]) -> None:
        subs: list[tuple[str, Any, bool]] = []
        for k, v in d.items():
            if isinstance(v, Mapping):
                subs.append((k, v, False))
            elif isinstance(v, list) and v and all(isinstance(x, Mapping) for x in v):
                subs.append((k, v, True))
            else:
                lines.append(f"{k} = {value(v)}")
        for k, v, many in subs:
            name = f"{prefix}.{k}" if prefix else k
            if many:
                for item in v:
                    lines.append(f"[[{name}]]")
                    table(name, item)
            else:
                lines.append(f"[{name}]")
                table(name, v)

    table("", data)
    return "\n".join(lines) + "\n"


def session(port: int, *, proto: str = "tcp", mode: str = "peer", retry: bool = False) -> Any:
    """A loopback Zenoh session connecting to ``port`` (``retry``: the robot reconnect settings too)."""
    import zenoh

    from a4d_edge.zenoh_config import build_config

    s = ZenohSettings(mode=mode, connect=[f"{proto}/127.0.0.1:{port}"], listen=[], multicast_scouting=False,
                      extra={"connect/retry": json.dumps(ROBOT_RETRY)} if retry else {})
    return zenoh.open(build_config(s))


def _mem_mb(pid: int) -> tuple[float, float]:
    vals = {"VmRSS": 0.0, "VmHWM": 0.0}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            k, _, v = line.partition(":")
            if k in vals:
                vals[k] = int(v.split()[0]) / 1024
    return vals["VmRSS"], vals["VmHWM"]


def _reset_hwm(pid: int) -> bool:
    """Reset the process's peak resident set size to its current size (Linux ≥ 4.0)."""
    try:
        Path(f"/proc/{pid}/clear_refs").write_text("5")
        return True
    except OSError:
        return False


class Proc:
    """A child process with its stdout and stderr in files; ended by its own pid only."""

    def __init__(self, argv: Sequence[str], workdir: Path, name: str):
        self.out_path, self.err_path = workdir / f"{name}.out", workdir / f"{name}.err"
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(list(argv), stdout=out, stderr=err, cwd=str(workdir),
                                         env=dict(os.environ, PYTHONUNBUFFERED="1"))

    @property
    def pid(self) -> int:
        return int(self.proc.pid)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill9(self) -> None:
        if self.alive():
            os.kill(self.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.kill9()

    def stderr_lines(self) -> list[str]:
        with contextlib.suppress(OSError):
            return self.err_path.read_text(errors="replace").splitlines()
        return []


def raw_stderr_lines(lines: Sequence[str]) -> list[str]:
    """Lines that are not our log records (nor a traceback's continuation): written by C libraries."""
    return [ln for ln in lines if ln.strip() and not LOG_LINE.match(ln)]


class Runtime(Proc):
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
        path.write_text(toml_text(cfg))
        super().__init__([sys.executable, "-m", "a4d_edge.runtime", "run", "-c", str(path)], workdir, name)

    def wait_alive(self, s: Any, timeout: float = 60.0) -> float:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if not self.alive():
                raise RuntimeError(f"runtime {self.name} exited:\n" + "\n".join(self.stderr_lines()[-30:]))
            with contextlib.suppress(Exception):
                if list(s.liveliness().get(contract.alive_key(ROBOT), timeout=0.5)):
                    return time.monotonic() - t0
            time.sleep(0.05)
        raise TimeoutError(f"runtime {self.name} not alive after {timeout} s")


def status(s: Any, timeout: float = 3.0) -> dict[str, Any]:
    for r in s.get(contract.status_key(ROBOT), timeout=timeout):
        if r.ok is not None:
            msg: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
            return msg
    raise TimeoutError("no status reply")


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
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(min(left, 0.1))
        return True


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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.img.matching_status.matching and self.rois.matching_status.matching:
                return True
            time.sleep(0.02)
        return False


# --------------------------------------------------------------------------- a flapping VLM server

VLM_CYCLE = ("up", "down", "slow", "http_500", "http_429", "malformed_json", "drip", "negative_usage", "huge_usage")


class FlappingVLM:
    """An OpenAI chat-completions server on 127.0.0.1 whose behaviour the campaign switches.

    The discovery peer's VLM client (``a4d_edge.discovery.oracles.vlm``) meets what a real
    server does when it flaps: ``up`` answers (a label for the label prompt, every base name
    0/1 for a proposal); ``down`` closes the listening socket (connection refused); ``slow``
    answers after ``slow_s``, beyond the client's timeout; ``http_500`` / ``http_429`` reply
    with that status; ``malformed_json`` is HTTP 200 with a body that is not JSON; ``drip``
    sends a good answer 10 bytes every 0.1 s (each read succeeds, the whole takes longer than
    the client's timeout); ``negative_usage`` and ``huge_usage`` answer with usage figures of
    −5,000,000 and 10**30 tokens (issue 19). The port stays the same throughout, as a restarted
    server's would. Standard library only.
    """

    def __init__(self, slow_s: float):
        self.port = free_loopback_port()
        self.slow_s = slow_s
        self.mode = "down"
        self.requests: dict[str, int] = {}
        self._last_mode = "down"
        self._lock = threading.Lock()
        self._httpd: Any = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    def set_mode(self, mode: str) -> None:
        if mode not in VLM_CYCLE:
            raise ValueError(f"mode {mode!r}; expected one of {VLM_CYCLE}")
        with self._lock:
            self.mode = mode
        if mode == "down":
            self.close()
        elif self._httpd is None:
            self._listen()

    def close(self) -> None:
        httpd, self._httpd = self._httpd, None
        if httpd is not None:
            httpd.shutdown()
            httpd.server_close()

    def _reply(self, body: Mapping[str, Any]) -> tuple[int, bytes, bool]:
        status, data = self._answer(body)
        return status, data, self._last_mode == "drip"

    def _answer(self, body: Mapping[str, Any]) -> tuple[int, bytes]:
        with self._lock:
            mode = self._last_mode = self.mode
            self.requests[mode] = self.requests.get(mode, 0) + 1
        if mode == "slow":
            time.sleep(self.slow_s)  # the client has given up by now
        if mode == "http_500":
            return 500, b'{"error": {"message": "internal error", "type": "server_error"}}'
        if mode == "http_429":
            return 429, b'{"error": {"message": "rate limited", "type": "rate_limit"}}'
        if mode == "malformed_json":
            return 200, b'{"id": "cmpl-1", "choices": [{"message": {"content": "{\\"label\\": 1'
        try:
            text = str(body["messages"][1]["content"][0]["text"])
        except (KeyError, IndexError, TypeError):
            text = ""
        if text.startswith("Property:"):  # the label template's user text
            answer: dict[str, Any] = {"main_object": "a block", "definition": "-", "evidence_for": "its shape",
                                      "evidence_against": "none", "evidence": "synthetic", "confidence": "high",
                                      "label": 1}
        else:  # a proposal: every base name, 0/1
            from a4d_edge.vocabulary import BASE_AFFORDANCES

            answer = {n: 0 for n in BASE_AFFORDANCES}
        doc = {"id": "cmpl-1", "object": "chat.completion", "model": "flap",
               "choices": [{"index": 0, "message": {"role": "assistant", "content": json.dumps(answer)},
                            "finish_reason": "stop"}],
               "usage": {"prompt_tokens": 10, "completion_tokens": 5, "total_tokens": 15}}
        if mode in ("negative_usage", "huge_usage"):
            tin, tout = (-5_000_000, -4_994_400) if mode == "negative_usage" else (10 ** 30, 10 ** 30)
            doc["usage"] = {"prompt_tokens": tin, "completion_tokens": tout, "total_tokens": tin + tout}
        return 200, json.dumps(doc).encode()

    def _listen(self) -> None:
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        vlm = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: Any) -> None:
                pass

            def do_POST(self) -> None:
                raw = self.rfile.read(min(int(self.headers.get("Content-Length", "0") or 0), 16 << 20))
                try:
                    body = json.loads(raw)
                except ValueError:
                    body = {}
                status, data, drip = vlm._reply(body if isinstance(body, dict) else {})
                with contextlib.suppress(OSError):  # the client timed out and hung up
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.send_header("Connection", "close")
                    self.end_headers()
                    if not drip:
                        self.wfile.write(data)
                    for i in range(0, len(data) if drip else 0, 10):  # each read succeeds, the whole never in time
                        self.wfile.write(data[i:i + 10])
                        self.wfile.flush()
                        time.sleep(0.1)

        class Server(ThreadingHTTPServer):
            daemon_threads = True
            allow_reuse_address = True  # the same port again right after ``down``

            def handle_error(self, request: Any, client_address: Any) -> None:
                pass

        httpd = Server(("127.0.0.1", self.port), Handler)
        threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True,
                         name="faults-vlm").start()
        self._httpd = httpd


# --------------------------------------------------------------------------- the campaign

QUICK: dict[str, Any] = {
    "bitflip": 40, "truncated": 20, "foreign": 10, "trailing": 10, "bad_bundle_rounds": 1, "burst": 40,
    "flood": 1000, "swaps": 3, "kill_rounds": 2, "router_rounds": 1, "baseline": 10, "stream_s": 2.0,
    "peer_good": 6, "peer_kill_rounds": 1, "vlm_cycles": 1, "vlm_mode_s": 1.0, "vlm_crops_per_s": 6}
FULL: dict[str, Any] = {
    "bitflip": 1000, "truncated": 300, "foreign": 150, "trailing": 50, "bad_bundle_rounds": 100, "burst": 40,
    "flood": 10000, "swaps": 20, "kill_rounds": 20, "router_rounds": 3, "baseline": 30, "stream_s": 6.7,
    "peer_good": 20, "peer_kill_rounds": 3, "vlm_cycles": 2, "vlm_mode_s": 3.0, "vlm_crops_per_s": 8}


@dataclass
class Campaign:
    model: Path
    quick: bool = False
    seed: int = 0
    budget_s: float | None = None  # None or 0: BUDGET_S, or QUICK_BUDGET_S with quick
    discovery: bool = True
    log: Callable[[str], None] = lambda msg: print(msg, file=sys.stderr, flush=True)
    results: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.n: dict[str, Any] = QUICK if self.quick else FULL
        self.rng = random.Random(self.seed)
        self.budget = self.budget_s or (QUICK_BUDGET_S if self.quick else BUDGET_S)
        self.work = Path(tempfile.mkdtemp(prefix="a4d-faults-"))
        self.t0 = time.monotonic()
        self.seq = 1000

    # ------------------------------------------------------------ helpers

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def over_budget(self) -> bool:
        return time.monotonic() - self.t0 > self.budget

    def phase(self, name: str, fn: Callable[[], None]) -> None:
        if self.over_budget():
            self.results.setdefault("skipped", []).append(name)
            self.log(f"[faults] {name}: skipped (over the {self.budget:.0f} s budget)")
            return
        t = time.monotonic()
        self.log(f"[faults] {name} ...")
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - one phase failing is a figure, not the end of the campaign
            self.results.setdefault("failed", {})[name] = f"{type(e).__name__}: {e}"
            self.log(f"[faults] {name}: FAILED {type(e).__name__}: {e}")
        self.results.setdefault("phase_s", {})[name] = round(time.monotonic() - t, 1)

    def good_frame(self, seed: int = 0) -> Input:
        """A 320×240 JPEG with its detector's ROI message (two boxes): what a camera and detector send."""
        rois = json.dumps({"boxes": [[20, 20, 140, 160], [150, 60, 300, 220]]}).encode()
        return Input("good", jpeg(scene(seed=seed % 7)), "image/jpeg", rois=rois)

    def outcome(self, s: Any, cam: Camera, inp: Input, before: dict[str, Any], timeout: float = 5.0) -> tuple[
            str, dict[str, Any]]:
        """Send one input and wait until the worker has finished with it: ("served" | kind, new counts)."""
        cam.send(inp, self.next_seq())
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            c = cam_counts(status(s))
            done = c["frames_out"] + sum(c["frame_errors"].values())
            if c["frames_in"] > before.get("frames_in", 0) and done == c["frames_in"]:
                if c["frames_out"] > before.get("frames_out", 0):
                    return "served", c
                for k, v in c["frame_errors"].items():
                    if v > before.get("frame_errors", {}).get(k, 0):
                        return k, c
            time.sleep(0.003)
        return "timeout", cam_counts(status(s))

    def ping(self, listener: Listener, cam: Camera, inp: Input, timeout: float = 5.0) -> float | None:
        """Publish a good frame and wait for its answer: latency in ms, None if none came."""
        seq = self.next_seq()
        t = time.perf_counter()
        cam.send(inp, seq)
        if not listener.wait(lambda: seq in listener.served, timeout):
            return None
        return (listener.served[seq] - t) * 1e3

    # ------------------------------------------------------------ phases against the main runtime

    def run(self) -> dict[str, Any]:
        from a4d_edge.keys import SigningKey, public_line

        self.key = SigningKey.generate("faults")
        self.pub = self.work / "faults.pub"
        self.pub.write_text(public_line(self.key.public, "faults"))
        r = self.results
        r["mode"] = "quick" if self.quick else "full"
        r["model"] = str(self.model)
        port = free_loopback_port()
        rt = Runtime(self.work, "main", self.model, port, keys=[self.pub])
        s = session(port)
        try:
            r["startup_s"] = round(rt.wait_alive(s), 2)
            self.rt, self.s = rt, s
            self.cam = Camera(s)
            self.listener = Listener(s)
            if not self.cam.matched():
                raise RuntimeError("the runtime does not subscribe to its camera")
            self.phase("fuzzed frames", self.phase_frames)
            self.phase("attachments and ROIs", self.phase_attachments_rois)
            self.phase("amplification", self.phase_amplification)
            self.phase("amplification stream", self.phase_amplification_stream)
            self.phase("bundles", self.phase_bundles)
            self.phase("flood", self.phase_flood)
            self.phase("hot-swap under load", self.phase_swaps)
            r["main_stderr_raw_lines"] = len(raw_stderr_lines(rt.stderr_lines()))
            st = status(s)
            r["main_native_stderr"] = st.get("native_stderr", {})
        finally:
            s.close()
            rt.stop()
        r["main_exit"] = rt.proc.returncode
        r["main_tracebacks"] = sum("Traceback" in ln for ln in rt.stderr_lines())
        self.phase("stderr before/after", self.phase_stderr)
        self.phase("kill -9 rounds", self.phase_kill9)
        self.phase("router restart", self.phase_router)
        if self.discovery:
            self.phase("discovery peer", self.phase_peer)
            self.phase("discovery peer: flapping VLM", self.phase_peer_vlm)
            self.phase("discovery peer: console attacks", self.phase_peer_console)
        else:
            r["peer"] = r["peer_vlm"] = r["peer_console"] = {"skipped": "--no-discovery"}
        r["total_s"] = round(time.monotonic() - self.t0, 1)
        return r

    def phase_frames(self) -> None:
        base = jpeg(scene(seed=1))
        groups = {
            "bitflip": bit_flipped(base, self.rng, self.n["bitflip"]),
            "truncated_eoi": truncated_with_eoi(base, self.rng, self.n["truncated"]),
            "foreign_declared": foreign_formats(scene(160, 120, seed=2), self.n["foreign"]),
            "trailing_bytes": trailing_bytes(base, self.rng, self.n["trailing"]),
        }
        before = cam_counts(status(self.s))
        out: dict[str, Any] = {}
        for name, inputs in groups.items():
            outcomes: dict[str, int] = {}
            for inp in inputs:
                kind, before = self.outcome(self.s, self.cam, inp, before)
                outcomes[kind] = outcomes.get(kind, 0) + 1
            out[name] = {"n": len(inputs), "served": outcomes.get("served", 0), "outcomes": outcomes}
        out["good_frame_after_ms"] = self.ping(self.listener, self.cam, self.good_frame())
        self.results["frames"] = out

    def phase_attachments_rois(self) -> None:
        good = png(scene(160, 120, seed=4))
        before = cam_counts(status(self.s))
        att: dict[str, str] = {}
        for inp in bad_attachments(good):
            kind, before = self.outcome(self.s, self.cam, inp, before)
            att[inp.name] = kind if kind == inp.expect else f"{kind} (expected {inp.expect})"
        errors_before = status(self.s)["errors"]
        answered = 0
        rois_sent = 0
        for _ in range(2):
            seq = self.seq + 1
            for data in bad_rois(seq):
                self.cam.rois.put(data)
                rois_sent += 1
            answered += self.ping(self.listener, self.cam, self.good_frame()) is not None
        errors = status(self.s)["errors"]
        roi_kinds = {k: errors.get(k, 0) - errors_before.get(k, 0) for k in ("bad_rois", "rois_too_large",
                                                                               "roi_queue_full")}
        self.results["attachments"] = att
        self.results["rois"] = {"sent": rois_sent, "counted": roi_kinds, "good_frames_answered": answered}

    def phase_amplification(self) -> None:
        """Each input, then a good frame 5 ms later: how much longer that frame waits than a normal one.

        For the frame that is served (the 4096×2160 one), the same frame with one ordinary ROI is
        measured too: the difference is what its 64 thin ROIs cost, apart from decoding 9 Mpx.
        """
        listener, cam = self.listener, self.cam
        good = self.good_frame()
        base = [lat for lat in (self.ping(listener, cam, good) for _ in range(self.n["baseline"])) if lat is not None]
        normal = float(np.median(base)) if base else float("nan")
        rows: dict[str, Any] = {}
        for inp in amplification_inputs():
            row = self._amplified(inp, good, normal)
            if inp.rois is not None:
                plain = Input(inp.name + "_one_roi", inp.payload, inp.encoding, inp.attachment,
                              rois=json.dumps({"boxes": [[100, 100, 400, 300]]}).encode())
                ref = self._amplified(plain, good, normal)
                row["same_frame_one_roi_stall_ms"] = ref.get("stall_ms")
                if row.get("stall_ms") is not None and ref.get("stall_ms") is not None:
                    row["stall_beyond_same_frame_ms"] = round(max(0.0, row["stall_ms"] - ref["stall_ms"]), 1)
            rows[inp.name] = row
        self.results["amplification"] = {"normal_frame_ms": round(normal, 2), "inputs": rows}

    def _amplified(self, inp: Input, good: Input, normal: float, gap: float = 0.005) -> dict[str, Any]:
        listener, cam, s, pid = self.listener, self.cam, self.s, self.rt.pid
        row: dict[str, Any] = {"payload_kb": round(len(inp.payload) / 1024, 1)}
        for _attempt in range(3):
            time.sleep(0.2)
            st0 = status(s)
            rss0, _ = _mem_mb(pid)
            hwm_reset = _reset_hwm(pid)
            seq = self.next_seq()
            t_in = time.perf_counter()
            cam.send(inp, seq)
            time.sleep(gap)
            gseq = self.next_seq()
            t_good = time.perf_counter()
            cam.send(good, gseq)
            ok = listener.wait(_has(listener.served, gseq), 30.0)
            _, hwm = _mem_mb(pid)
            st1 = status(s)
            c0, c1 = cam_counts(st0), cam_counts(st1)
            if c1["stale_skipped"] > c0["stale_skipped"]:
                continue  # the input was replaced before the worker took it: not measured, try again
            kinds = {k: v - c0["frame_errors"].get(k, 0) for k, v in c1["frame_errors"].items()
                     if v > c0["frame_errors"].get(k, 0)}
            box_kinds = {k: v - st0["errors"].get(k, 0) for k, v in st1["errors"].items()
                         if v > st0["errors"].get(k, 0) and k not in kinds}
            row.update({
                "refused_as": ",".join(kinds) or "served",
                "boxes_refused": box_kinds,
                "input_served": seq in listener.served,
                "good_frame_answered": ok,
                "stall_ms": round(max(0.0, (listener.served[gseq] - t_good) * 1e3 - normal), 1) if ok else None,
                "input_to_answer_ms": round((listener.served[gseq] - t_in) * 1e3, 1) if ok else None,
                "peak_mb_above_steady": round(hwm - rss0, 1) if hwm_reset else None,
            })
            return row
        row["refused_as"] = "not measured (replaced unread three times)"
        return row

    def phase_amplification_stream(self) -> None:
        good = self.good_frame()
        # a 30 Hz stream of good frames, alone and with an amplification input every half second
        self.results["amplification_stream"] = {"without": self._stream(good, []),
                                                "with": self._stream(good, amplification_inputs())}

    def _stream(self, good: Input, amps: Sequence[Input]) -> dict[str, int]:
        listener, cam = self.listener, self.cam
        sent: list[int] = []
        t_start = time.monotonic()
        k = 0
        while time.monotonic() - t_start < self.n["stream_s"]:
            i = len(sent)
            if amps and i and i % 15 == 0:
                cam.send(amps[k % len(amps)], self.next_seq())
                k += 1
            seq = self.next_seq()
            cam.send(good, seq)
            sent.append(seq)
            time.sleep(max(0.0, t_start + (i + 1) / 30 - time.monotonic()))
        listener.wait(_has(listener.served, sent[-1]), 5.0)
        time.sleep(0.2)
        return {"good_sent": len(sent), "good_answered": sum(q in listener.served for q in sent),
                "amplification_inputs": k}

    def _bundle(self, version: int, **kw: Any) -> Any:
        from a4d_edge import bundle as B
        from a4d_edge.method import AxisSet, CalibrationTables

        from .engine import InferenceEngine

        if not hasattr(self, "_fp"):
            info = InferenceEngine(self.model).info
            self._fp, self._dim = info.fingerprint, info.embedding_dim
        rng = np.random.default_rng(version)
        k = 4
        names = [f"aff{i}" for i in range(k)]
        dim = kw.pop("dim", self._dim)
        axes = AxisSet.from_text_embeddings(names, rng.normal(size=(k, dim)), rng.normal(size=(k, dim)))
        tables = CalibrationTables.from_knots([(np.array([0.3, 0.5, 0.7]), np.array([0.05, 0.5, 0.95]))] * k)
        return B.build(axes, tables, prompts=None, encoder_fingerprint=kw.pop("fingerprint", self._fp),
                       version=version, key=kw.pop("key", self.key), **kw)

    def bad_bundles(self, version: int, salt: int = 0) -> list[tuple[str, bytes]]:
        """One of each kind of bad bundle; ``salt`` makes every round's bytes new (identical bytes are
        decided once and not acked again)."""
        from a4d_edge import bundle as B
        from a4d_edge.keys import SigningKey

        extra = {"salt": salt}
        nested = b"[" * 100_000 + str(salt).encode() + b"]" * 100_000
        good = self._bundle(version, extra=extra)
        f = dict(good.files)
        packed = B.pack(f)
        flipped = dict(f)
        flipped[B.SIGNATURE] = bytes([f[B.SIGNATURE][0] ^ 1]) + f[B.SIGNATURE][1:]
        return [
            ("garbage", os.urandom(self.rng.randint(1, 4096))),
            ("truncated", packed[: self.rng.randrange(8, len(packed) - 1)]),
            ("bit_flip", _flip(packed, self.rng.randrange(12, len(packed)), 1 << self.rng.randrange(8))),
            ("bad_signature", B.pack(flipped)),
            ("untrusted_key", self._bundle(version, key=SigningKey.generate(), extra=extra).pack()),
            ("dim_mismatch", self._bundle(version, dim=self._dim + 3, extra=extra).pack()),
            ("fingerprint_mismatch", self._bundle(version, fingerprint="0" * 64, extra=extra).pack()),
            ("manifest_nested", B.MAGIC + (1).to_bytes(4, "little") + len(B.MANIFEST).to_bytes(2, "little")
             + B.MANIFEST.encode() + len(nested).to_bytes(8, "little") + nested),
        ]

    def phase_bundles(self) -> None:
        import zenoh

        listener, s = self.listener, self.s
        pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        active0 = status(s)["active"]["version"]
        n_acks = len(listener.acks)
        sent = 0
        for i in range(self.n["bad_bundle_rounds"]):
            for _name, data in self.bad_bundles(active0 + 1, salt=i):
                pub.put(data)
                sent += 1
                listener.wait(_at_least(listener.acks, n_acks + sent), 5.0)
        bad_acks = listener.acks[n_acks:]
        st = status(s)
        self.results["bad_bundles"] = {"sent": sent, "acked": len(bad_acks),
                                       "accepted": sum(a["accepted"] for a in bad_acks),
                                       "reasons": _count(a["reason"] for a in bad_acks),
                                       "active_unchanged": st["active"]["version"] == active0}
        # a burst of valid bundles of one lineage, back to back
        v0 = st["active"]["version"]
        burst = [self._bundle(v0 + 1 + i).pack() for i in range(self.n["burst"])]
        n_acks = len(listener.acks)
        for data in burst:
            pub.put(data)
        listener.wait(lambda: len(listener.acks) >= n_acks + len(burst), 30.0)
        time.sleep(0.3)
        acks = listener.acks[n_acks:]
        versions = {a["version"] for a in acks}
        newest = v0 + len(burst)
        self.results["burst"] = {
            "sent": len(burst), "acked": len(acks), "unacked": len(set(range(v0 + 1, newest + 1)) - versions),
            "accepted": sum(a["accepted"] for a in acks), "reasons": _count(a["reason"] for a in acks if a["reason"]),
            "newest_active": status(s)["active"]["version"] == newest}
        pub.undeclare()

    def phase_flood(self) -> None:
        """Mixed inputs from two publishers, in small bursts as fast as the runtime takes them; the identity."""
        s2 = session(self.rt.port)
        try:
            cam2 = Camera(s2)
            cam2.matched()
            self.results["flood"] = flood([self.cam, cam2], lambda: status(self.s), self.n["flood"], self.rng)
        finally:
            s2.close()

    def phase_swaps(self) -> None:
        import zenoh

        listener, s, cam = self.listener, self.s, self.cam
        pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        st0 = status(s)
        v0 = st0["active"]["version"]
        c0 = cam_counts(st0)
        stop = threading.Event()
        sent: list[int] = []
        good = self.good_frame()

        def stream() -> None:
            t = time.monotonic()
            for i in range(100_000):
                if stop.is_set() or time.monotonic() - t > 120:
                    return
                seq = self.next_seq()
                cam.send(good, seq)
                sent.append(seq)
                time.sleep(max(0.0, t + (i + 1) / 30 - time.monotonic()))

        th = threading.Thread(target=stream, daemon=True)
        n_acks = len(listener.acks)
        th.start()
        try:
            for i in range(self.n["swaps"]):
                pub.put(self._bundle(v0 + 1 + i).pack())
                listener.wait(_at_least(listener.acks, n_acks + i + 1), 10.0)
                time.sleep(0.25)
        finally:
            stop.set()
            th.join(5)
        time.sleep(0.5)
        c = cam_counts(status(s))
        acks = listener.acks[n_acks:]
        lost = (c["frames_in"] - c0["frames_in"]) - (c["frames_out"] - c0["frames_out"])
        self.results["swaps"] = {"swaps": self.n["swaps"], "accepted": sum(a["accepted"] for a in acks),
                                 "frames_sent": len(sent), "frames_lost": lost,
                                 "frames_answered": sum(q in listener.served for q in sent)}
        pub.undeclare()

    # ------------------------------------------------------------ phases with their own processes

    def phase_stderr(self) -> None:
        """The same decoder-noisy inputs against native_stderr = inherit (before) and log (after)."""
        base = jpeg(scene(seed=8))
        noisy = truncated_with_eoi(base, random.Random(1), 20) + bit_flipped(base, random.Random(2), 40)
        good_png = png(scene(160, 120, seed=9))
        noisy += [Input(f"png_crc{i}", good_png[:60] + bytes([good_png[60] ^ 0xFF]) + good_png[61:], "image/png")
                  for i in range(5)]
        out = {}
        for mode in ("inherit", "log"):
            port = free_loopback_port()
            rt = Runtime(self.work, f"stderr-{mode}", self.model, port, settings={"native_stderr": mode})
            s = session(port)
            try:
                rt.wait_alive(s)
                cam = Camera(s)
                cam.matched()
                before = cam_counts(status(s))
                for inp in noisy:
                    _, before = self.outcome(s, cam, inp, before)
                native = status(s).get("native_stderr", {})
            finally:
                s.close()
                rt.stop()
            lines = rt.stderr_lines()
            out[mode] = {"inputs": len(noisy), "raw_stderr_lines": len(raw_stderr_lines(lines)),
                         "native_lines_logged": native.get("lines", 0),
                         "native_log_records": sum("a4d_edge.runtime.native" in ln for ln in lines)}
        self.results["stderr"] = out

    def phase_kill9(self) -> None:
        """kill -9 during swaps: the persisted bundle always verifies, and no acked bundle is lost."""
        import zenoh

        state = self.work / "kill9-state"
        port = free_loopback_port()
        rounds, corrupt, lost, acked = self.n["kill_rounds"], 0, 0, 0
        version = 1
        last_acked = 0
        for i in range(rounds):
            rt = Runtime(self.work, f"kill9-{i}", self.model, port, keys=[self.pub], state_dir=state)
            s = session(port)
            try:
                rt.wait_alive(s)
                st = status(s)
                if st["errors"].get("persisted_bundle_rejected"):
                    corrupt += 1
                if st["active"]["version"] < last_acked:
                    lost += 1
                listener = Listener(s)
                pub = s.declare_publisher(contract.bundle_key("faults", "base"),
                                          congestion_control=zenoh.CongestionControl.BLOCK)
                version = max(version, st["active"]["version"]) + 1
                pub.put(self._bundle(version).pack())
                time.sleep(self.rng.uniform(0.0, 0.3))  # sometimes before the decision, sometimes after
                with listener.cond:
                    if any(a["accepted"] and a["version"] == version for a in listener.acks):
                        last_acked = version
                        acked += 1
            finally:
                rt.kill9()
                s.close()
        rt = Runtime(self.work, "kill9-final", self.model, port, keys=[self.pub], state_dir=state)
        s = session(port)
        try:
            rt.wait_alive(s)
            st = status(s)
            corrupt += bool(st["errors"].get("persisted_bundle_rejected"))
            lost += st["active"]["version"] < last_acked
        finally:
            s.close()
            rt.stop()
        self.results["kill9"] = {"rounds": rounds, "acked_before_kill": acked, "corrupt_state": corrupt,
                                 "acked_but_lost": lost}

    def phase_router(self) -> None:
        """A router-mode session killed and restarted on the same port; the runtime and camera reconnect."""
        rport = free_loopback_port()
        router_code = ("import json, sys, time, zenoh\n"
                       "c = zenoh.Config()\n"
                       "c.insert_json5('mode', '\"router\"')\n"
                       f"c.insert_json5('listen/endpoints', json.dumps(['tcp/127.0.0.1:{rport}']))\n"
                       "c.insert_json5('scouting/multicast/enabled', 'false')\n"
                       "s = zenoh.open(c)\nprint('up', flush=True)\ntime.sleep(3600)\n")

        def start_router(i: int) -> tuple[Proc, float]:
            p = Proc([sys.executable, "-c", router_code], self.work, f"router-{i}")
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                if "up" in p.out_path.read_text():
                    return p, time.perf_counter()
                time.sleep(0.01)
            raise TimeoutError("router did not start")

        router, _ = start_router(0)
        rt = Runtime(self.work, "routed", self.model, free_loopback_port(), listen=False,
                     connect=[f"tcp/127.0.0.1:{rport}"])
        s = session(rport, mode="client", retry=True)
        rounds: list[dict[str, Any]] = []
        try:
            rt.wait_alive(s)
            listener, cam = Listener(s), Camera(s)
            cam.matched()
            good = self.good_frame()
            for i in range(self.n["router_rounds"]):
                if self.ping(listener, cam, good) is None:
                    raise RuntimeError("no answer through the router before the restart")
                router.kill9()
                time.sleep(1.0)
                router, t_up = start_router(i + 1)
                answered_at = None
                deadline = time.perf_counter() + 20
                while time.perf_counter() < deadline:
                    seq = self.next_seq()
                    with contextlib.suppress(Exception):
                        cam.send(good, seq)
                    if listener.wait(_has(listener.served, seq), 0.05):
                        answered_at = listener.served[seq]
                        break
                alive = False
                with contextlib.suppress(Exception):
                    alive = bool(list(s.liveliness().get(contract.alive_key(ROBOT), timeout=2.0)))
                rounds.append({"reconnect_s": None if answered_at is None else round(answered_at - t_up, 3),
                               "liveliness_back": alive})
        finally:
            s.close()
            rt.stop()
            router.kill9()
        worst = [r["reconnect_s"] for r in rounds]
        self.results["router"] = {"rounds": rounds,
                                  "worst_reconnect_s": None if None in worst or not worst else max(worst)}

    def phase_peer(self) -> None:
        """The discovery peer as its own process: malformed uncertain messages; kill -9 while it writes."""
        import zenoh

        from a4d_edge import bundle as B

        block = zenoh.CongestionControl.BLOCK  # a 5 MB refused crop must not push the next ones out
        work = self.work / "peer"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        port = free_loopback_port()
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.05,
               "vlm": {"base_url": f"http://127.0.0.1:{free_loopback_port()}/v1", "model": "none"},
               "labeling": {"propose": False, "label_uncertain": False},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}}
        (work / "peer.toml").write_text(toml_text(cfg))
        argv = [sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")]
        s = session(port)
        res: dict[str, Any] = {}
        try:
            peer = Proc(argv, work, "peer0")
            st = self._peer_status(s, peer)
            if st is None:
                self.results["peer"] = {"skipped": "the discovery peer did not start: "
                                        + " | ".join(peer.stderr_lines()[-3:])[-300:]}
                peer.stop()
                return
            dim = self._dim
            ok_meta = self._uncertain_meta(0, dim)
            crop = jpeg(scene(48, 40, seed=11))
            bad = [("no_attachment", crop, None),
                   ("bad_attachment", crop, b"{not json"),
                   ("nested_attachment", crop, b"[" * 100_000 + b"]" * 100_000),
                   ("wrong_dim", crop, json.dumps({**ok_meta, "embedding": [0.1] * (dim + 3)}).encode()),
                   ("wrong_encoder", crop, json.dumps({**ok_meta, "encoder": "f" * 64}).encode()),
                   ("bad_jpeg", b"\xff\xd8\xff" + os.urandom(400), json.dumps(ok_meta).encode()),
                   ("truncated_jpeg", crop[: len(crop) // 2], json.dumps(ok_meta).encode()),
                   ("key_mismatch", crop, json.dumps({**ok_meta, "robot": "other"}).encode()),
                   ("too_large", os.urandom(5 << 20), json.dumps(ok_meta).encode())]
            key = contract.uncertain_key(ROBOT, CAM)
            for _name, payload, att in bad:
                s.put(key, payload, attachment=att, congestion_control=block)
            for i in range(self.n["peer_good"]):
                s.put(key, jpeg(scene(48, 40, seed=100 + i)),
                      attachment=json.dumps(self._uncertain_meta(i + 1, dim)).encode(), congestion_control=block)
            deadline = time.monotonic() + 15
            st = None
            while time.monotonic() < deadline:
                st = self._peer_status(s, peer, timeout=2.0)
                intake = (st or {}).get("intake", {})
                rejected = sum(v for k, v in intake.items() if k.startswith("rejected_"))
                if st and rejected >= len(bad) and st["store"]["crops"] >= self.n["peer_good"]:
                    break
                time.sleep(0.1)
            intake = (st or {}).get("intake", {})
            res["malformed"] = {"sent": len(bad), "rejected": sum(v for k, v in intake.items()
                                                                  if k.startswith("rejected_")),
                                "stored": (st or {}).get("store", {}).get("crops", 0), "good_sent": self.n["peer_good"],
                                "by_kind": {k: v for k, v in intake.items() if k.startswith("rejected_")}}
            res["attacks"] = self._peer_attacks(s, peer, key, dim)
            peer.kill9()
            # kill -9 while it writes: every crop it reported stored is in an intact store
            rounds = []
            for i in range(self.n["peer_kill_rounds"]):
                peer = Proc(argv, work, f"peer{i + 1}")
                if self._peer_status(s, peer) is None:
                    raise RuntimeError("the peer did not restart")
                reported, t = 0, time.monotonic()
                j = 0
                while time.monotonic() - t < 3.0:
                    j += 1
                    s.put(key, jpeg(scene(48, 40, seed=1000 * (i + 1) + j)),
                          attachment=json.dumps(self._uncertain_meta(1000 * (i + 1) + j, dim)).encode(),
                          congestion_control=block)
                    if j % 5 == 0:
                        st = self._peer_status(s, peer, timeout=1.0)
                        reported = max(reported, (st or {}).get("store", {}).get("crops", 0))
                peer.kill9()
                with contextlib.closing(sqlite3.connect(work / "store.sqlite")) as db:
                    integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
                    rows = db.execute("SELECT COUNT(*) FROM crops").fetchone()[0]
                rounds.append({"reported": reported, "in_store": rows, "integrity": integrity,
                               "lost": max(0, reported - rows)})
            res["kill9"] = rounds
        finally:
            s.close()
        self.results["peer"] = res

    def phase_peer_vlm(self) -> None:
        """A peer whose oracle is a VLM server that flaps: up, down, slow, 500, 429, malformed JSON, up.

        Uncertain crops flow in at a steady rate throughout. Per mode: crops stored, labels
        stored, requests the server saw, and the client's failures by kind (the peer's
        status). Then the server stays up: the seconds until labels are stored again.
        """
        if "skipped" in self.results.get("peer", {}):
            self.results["peer_vlm"] = {"skipped": self.results["peer"]["skipped"]}
            return
        import zenoh

        from a4d_edge import bundle as B

        work = self.work / "peer-vlm"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        timeout_s = 0.4
        vlm = FlappingVLM(slow_s=3 * timeout_s)
        port = free_loopback_port()
        # 2 of the crop's 4 uncertain names labelled per crop; no proposals, no refits: the
        # phase is about the client and the peer, not about learning
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.05, "refit_every": 0, "learn_interval_s": 60.0,
               "vlm": {"base_url": vlm.url, "model": "flap", "api_key_env": "", "timeout_s": timeout_s,
                       "max_retries": 1, "backoff_s": 0.05, "backoff_max_s": 0.2, "retry_after_max_s": 1.0,
                       "max_concurrency": 2, "hourly_budget": 0},
               # the peer backs off an unavailable oracle (1, 2, 4 … s by default); here it probes
               # every 0.25 s, so that each failure mode of the server reaches the client
               "labeling": {"propose": False, "label_uncertain": True, "max_labels_per_crop": 2,
                            "resolution": False, "retry_max_s": 0.25},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False}}
        (work / "peer.toml").write_text(toml_text(cfg))
        argv = [sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")]
        block = zenoh.CongestionControl.BLOCK
        key = contract.uncertain_key(ROBOT, CAM)
        s = session(port)
        peer: Proc | None = None
        modes = [*(VLM_CYCLE * self.n["vlm_cycles"])]
        res: dict[str, Any] = {"modes": [], "timeout_s": timeout_s, "slow_s": vlm.slow_s,
                               "mode_s": self.n["vlm_mode_s"], "crops_per_s": self.n["vlm_crops_per_s"]}
        sent = 0

        def snapshot() -> dict[str, Any]:
            st = self._peer_status(s, peer, timeout=3.0) if peer is not None else None
            if st is None:
                return {"alive": False}
            ora: dict[str, Any] = next(iter(st.get("oracles", {}).values()), {})
            return {"alive": True, "crops": st["store"].get("crops", 0), "labels": st["store"].get("labels", 0),
                    "labelled_crops": st["store"].get("labelled_crops", 0), "failures": ora.get("failures", {}),
                    "outcomes": ora.get("outcomes", {}), "intake": st.get("intake", {}),
                    "tokens": int(ora.get("tokens_in", 0)) + int(ora.get("tokens_out", 0)),
                    "usage_clamped": int(ora.get("usage_clamped", 0))}

        def send_for(seconds: float) -> int:
            nonlocal sent
            n, t0 = 0, time.monotonic()
            period = 1.0 / self.n["vlm_crops_per_s"]
            while time.monotonic() - t0 < seconds:
                seq = 50_000 + sent
                s.put(key, jpeg(scene(48, 40, seed=seq)), attachment=json.dumps(self._uncertain_meta(seq, self._dim))
                      .encode(), congestion_control=block)
                sent += 1
                n += 1
                time.sleep(max(0.0, t0 + n * period - time.monotonic()))
            return n

        def diff(a: Mapping[str, int], b: Mapping[str, int]) -> dict[str, int]:
            return {k: v - a.get(k, 0) for k, v in b.items() if v > a.get(k, 0)}

        try:
            vlm.set_mode("up")
            peer = Proc(argv, work, "peer-vlm")
            if self._peer_status(s, peer) is None:
                res["skipped"] = "the peer did not start: " + " | ".join(peer.stderr_lines()[-3:])[-300:]
                return
            before = snapshot()
            for mode in modes:
                vlm.set_mode(mode)
                requests0 = vlm.requests.get(mode, 0)
                n = send_for(self.n["vlm_mode_s"])
                time.sleep(0.2)  # the peer's status is refreshed every 50 ms: let this mode's last errors in
                after = snapshot()
                if not after["alive"]:
                    res["modes"].append({"mode": mode, "sent": n, "peer_alive": False})
                    break
                res["modes"].append({"mode": mode, "sent": n, "stored": after["crops"] - before["crops"],
                                     "labels": after["labels"] - before["labels"],
                                     "server_requests": vlm.requests.get(mode, 0) - requests0,
                                     "client_failures": diff(before["failures"], after["failures"]),
                                     "tokens": after["tokens"] - before["tokens"],
                                     "usage_clamped": after["usage_clamped"] - before["usage_clamped"]})
                before = after
            # the server is back for good: how long until labels are stored again
            vlm.set_mode("up")
            t_back, labels_back = time.monotonic(), before.get("labels", 0)
            recovered_s = None
            while time.monotonic() - t_back < 15.0 and recovered_s is None:
                send_for(0.25)
                now = snapshot()
                if not now["alive"]:
                    break
                if now["labels"] > labels_back:
                    recovered_s = round(time.monotonic() - t_back, 2)
            if recovered_s is not None:  # one more window up: crops sent now are labelled as in the first
                first = snapshot()
                requests0 = vlm.requests.get("up", 0)
                n = send_for(self.n["vlm_mode_s"])
                time.sleep(0.2)
                last = snapshot()
                if first["alive"] and last["alive"]:
                    res["back"] = {"mode": "up again", "sent": n, "stored": last["crops"] - first["crops"],
                                   "labels": last["labels"] - first["labels"],
                                   "server_requests": vlm.requests.get("up", 0) - requests0,
                                   "client_failures": diff(first["failures"], last["failures"])}
            # every crop sent is stored (intake does not wait for the oracle)
            deadline = time.monotonic() + 10.0
            final = snapshot()
            while final["alive"] and final["crops"] < sent and time.monotonic() < deadline:
                time.sleep(0.1)
                final = snapshot()
            res.update({"sent": sent, "peer_alive": final["alive"] and peer.alive(),
                        "recovered_s": recovered_s, "recovered": recovered_s is not None})
            if final["alive"]:
                res.update({"stored": final["crops"], "labels": final["labels"],
                            "labelled_crops": final["labelled_crops"], "oracle_failures": final["failures"],
                            "oracle_outcomes": final["outcomes"],
                            "peer_counters": {k: v for k, v in final["intake"].items()
                                              if k in ("stored", "labels", "oracle_unavailable",
                                                       "label_unanswered", "label_failed", "intake_failed",
                                                       "label_queue_full")},
                            "stored_in_every_mode": all(m.get("stored", 0) > 0 for m in res["modes"]),
                            "server_requests": dict(vlm.requests)})
        finally:
            s.close()
            vlm.close()
            if peer is not None:
                res["peer_tracebacks"] = sum("Traceback" in ln for ln in peer.stderr_lines())
                peer.stop()
                res["peer_exit"] = peer.proc.returncode
            self.results["peer_vlm"] = res

    def _peer_attacks(self, s: Any, peer: Proc, key: str, dim: int) -> dict[str, Any]:
        """Issue 19's inputs against the running peer: JPEG bombs, forged acks, an ack flood, 10**30 numbers."""
        import zenoh

        block = zenoh.CongestionControl.BLOCK
        out: dict[str, Any] = {}
        seeds = iter(range(50_000, 60_000))

        def good() -> tuple[bytes, bytes]:
            i = next(seeds)
            return jpeg(scene(48, 40, seed=i)), json.dumps(self._uncertain_meta(i, dim)).encode()

        def settle(pred: Callable[[dict[str, Any]], bool], timeout: float = 20.0) -> dict[str, Any]:
            deadline = time.monotonic() + timeout
            st: dict[str, Any] = {}
            while time.monotonic() < deadline:
                st = self._peer_status(s, peer, timeout=2.0) or {}
                if st and pred(st):
                    break
                time.sleep(0.05)
            return st

        def count(st: dict[str, Any], k: str) -> int:
            return int(st.get("intake", {}).get(k, 0))

        st0 = settle(lambda st: True)
        crops0 = st0.get("store", {}).get("crops", 0)
        # JPEG bombs: 629 bytes each, declaring 20000² and 65500² pixels (a decoded 20000² is 1.2 GB)
        hwm_ok = _reset_hwm(peer.pid)
        hwm0 = _mem_mb(peer.pid)[1]
        t0 = time.monotonic()
        meta = json.dumps(self._uncertain_meta(next(seeds), dim)).encode()
        for side in (20000, 65500):
            s.put(key, jpeg_declaring(side, side), attachment=meta, congestion_control=block)
        jp, at = good()
        s.put(key, jp, attachment=at, congestion_control=block)
        st = settle(lambda st: st["store"]["crops"] >= crops0 + 1
                    and count(st, "rejected_too_large") >= count(st0, "rejected_too_large") + 2)
        out["bombs"] = {"sent": 2, "rejected_too_large": count(st, "rejected_too_large")
                        - count(st0, "rejected_too_large"),
                        "good_crop_stored_after_s": round(time.monotonic() - t0, 3),
                        "peak_rss_delta_mb": round(_mem_mb(peer.pid)[1] - hwm0, 1) if hwm_ok else None}
        # forged acks: another robot's name on this robot's key, and a bundle this peer never made
        def ack(robot: str, bundle_id: str, version: int) -> bytes:
            return json.dumps({"schema": contract.SCHEMA_ACK, "robot": robot, "accepted": True, "bundle_id": bundle_id,
                               "version": version, "kind": "axis", "reason": None, "detail": "forged",
                               "active": {"id": bundle_id, "version": version, "kind": "axis"},
                               "stamp_ns": time.time_ns()}).encode()

        st0 = settle(lambda st: True)
        s.put(contract.ack_key(ROBOT), ack("other", "f" * 16, 999), congestion_control=block)
        s.put(contract.ack_key(ROBOT), ack(ROBOT, "f" * 16, 999), congestion_control=block)
        st = settle(lambda st: count(st, "rejected_key_mismatch") > count(st0, "rejected_key_mismatch")
                    and count(st, "rejected_unknown_bundle") > count(st0, "rejected_unknown_bundle"))
        out["forged_acks"] = {"sent": 2, "refused": sum(count(st, k) - count(st0, k) for k in
                                                        ("rejected_key_mismatch", "rejected_unknown_bundle")),
                              "fleet_unchanged": st.get("fleet") == st0.get("fleet")}
        # an ack flood with crops among it: crops keep their own queue
        st0 = st
        crops0 = st0.get("store", {}).get("crops", 0)
        flood, crops = 2000, 20
        for i in range(flood):
            s.put(contract.ack_key(ROBOT), ack(ROBOT, "f" * 16, 999))
            if i % (flood // crops) == 0:
                jp, at = good()
                s.put(key, jp, attachment=at, congestion_control=block)
        st = settle(lambda st: st["store"]["crops"] >= crops0 + crops)
        out["ack_flood"] = {"acks": flood, "crops_sent": crops,
                            "crops_stored": st.get("store", {}).get("crops", 0) - crops0,
                            "intake_queue_full": count(st, "intake_queue_full") - count(st0, "intake_queue_full"),
                            "ack_queue_full": count(st, "ack_queue_full") - count(st0, "ack_queue_full")}
        # numbers beyond 63 bits: named refusals, not a failed insert
        st0 = st
        huge = 10 ** 30
        for name in ("seq", "stamp_ns", "object_id", "bundle"):
            jp, at = good()
            m = json.loads(at)
            if name == "bundle":
                m["bundle"]["version"] = huge
            else:
                m[name] = huge
            s.put(key, jp, attachment=json.dumps(m).encode(), congestion_control=block)
        st = settle(lambda st: count(st, "rejected_bad_attachment") >= count(st0, "rejected_bad_attachment") + 4)
        out["huge_numbers"] = {"sent": 4, "rejected_bad_attachment": count(st, "rejected_bad_attachment")
                               - count(st0, "rejected_bad_attachment"),
                               "intake_failed": count(st, "intake_failed") - count(st0, "intake_failed")}
        return out

    def phase_peer_console(self) -> None:
        """The peer's web console under issue 19's attacks: slowloris, parallel guesses, a chunked body, huge ids."""
        import concurrent.futures
        import http.client
        import re
        import socket
        from urllib.parse import urlencode

        from a4d_edge import bundle as B

        if "skipped" in self.results.get("peer", {}):
            self.results["peer_console"] = {"skipped": self.results["peer"]["skipped"]}
            return
        work = self.work / "peer_console"
        work.mkdir(exist_ok=True)
        self.key.save(work / "peer")
        B.write(self._bundle(1, lineage="base"), work / "base.a4db")
        token = "faults-console-secret-0123"
        web = free_loopback_port()
        cfg = {"peer": "lab", "store": str(work / "store.sqlite"), "key": str(work / "peer"),
               "base_bundle": str(work / "base.a4db"), "trusted_keys": [str(work / "peer.pub")],
               "oracles": ["vlm"], "status_interval_s": 0.2,
               "vlm": {"base_url": f"http://127.0.0.1:{free_loopback_port()}/v1", "model": "none"},
               "labeling": {"propose": False, "label_uncertain": False},
               "console": {"bind": f"127.0.0.1:{web}", "token": token, "header_timeout_s": 2.0},
               "zenoh": {"listen": [f"tcp/127.0.0.1:{free_loopback_port()}"], "multicast_scouting": False}}
        (work / "peer.toml").write_text(toml_text(cfg))
        peer = Proc([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(work / "peer.toml")], work, "peer")
        res: dict[str, Any] = {}

        def login(secret: str, source: str = "127.0.0.1") -> tuple[int, str]:
            c = http.client.HTTPConnection("127.0.0.1", web, timeout=20, source_address=(source, 0))
            try:
                c.request("GET", "/login")
                r = c.getresponse()
                body = r.read()
                cookie = (r.getheader("set-cookie") or "").split(";")[0]
                m = re.search(rb'<meta name="csrf" content="([^"]+)"', body)
                c.request("POST", "/login", body=urlencode({"who": "faults", "secret": secret, "next": "/label",
                                                            "csrf": m.group(1).decode() if m else ""}),
                          headers={"Cookie": cookie, "Content-Type": "application/x-www-form-urlencoded"})
                r = c.getresponse()
                r.read()
                return r.status, (r.getheader("set-cookie") or cookie).split(";")[0]
            finally:
                c.close()

        def get(path: str, cookie: str) -> tuple[int, bytes]:
            c = http.client.HTTPConnection("127.0.0.1", web, timeout=20)
            try:
                c.request("GET", path, headers={"Cookie": cookie})
                r = c.getresponse()
                return r.status, r.read()
            finally:
                c.close()

        try:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and peer.alive():
                try:
                    if get("/login", "")[0] == 200:
                        break
                except OSError:
                    time.sleep(0.1)
            if not peer.alive() or time.monotonic() >= deadline:
                res["skipped"] = "the console did not start: " + " | ".join(peer.stderr_lines()[-3:])[-300:]
                return
            status_ok, cookie = login(token, "127.0.0.9")
            page = get("/label", cookie)[1]
            m = re.search(rb'<meta name="csrf" content="([^"]+)"', page)
            csrf = m.group(1).decode() if m else ""
            # slowloris: 300 sockets with half a request head, then 20 logged-in requests
            slow = []
            try:
                for _ in range(300):
                    sk = socket.create_connection(("127.0.0.1", web))
                    sk.sendall(b"GET /label HTTP/1.1\r\nHost: x\r\n")
                    slow.append(sk)
                codes = [get(p, cookie)[0] for p in ("/api/vocabulary", "/bundles/fleet", "/api/queue?n=4",
                                                     "/label") * 5]
                t0 = time.monotonic()
                open_ = len(slow)
                while open_ and time.monotonic() - t0 < 20:
                    open_ = 0
                    for sk in slow:
                        try:
                            while sk.recv(65536, socket.MSG_DONTWAIT):
                                pass
                        except BlockingIOError:
                            open_ += 1
                        except OSError:
                            pass
                    time.sleep(0.1)
                res["slowloris"] = {"half_open": len(slow), "real_requests": len(codes),
                                    "real_ok": codes.count(200), "dropped_by_server": len(slow) - open_,
                                    "dropped_within_s": round(time.monotonic() - t0, 2), "header_timeout_s": 2.0}
            finally:
                for sk in slow:
                    sk.close()
            # 100 parallel wrong guesses from one address, then the right secret from another
            t0 = time.monotonic()
            with concurrent.futures.ThreadPoolExecutor(50) as pool:
                got = [st for st, _ in pool.map(lambda i: login(f"wrong-{i:04d}-guess"), range(100))]
            res["guesses"] = {"sent": 100, "checked_401": got.count(401), "refused_429": got.count(429),
                              "s": round(time.monotonic() - t0, 2),
                              "right_secret_elsewhere": login(token, "127.0.0.2")[0]}
            # a chunked 150 MB body, logged in
            hwm_ok = _reset_hwm(peer.pid)
            hwm0 = _mem_mb(peer.pid)[1]
            sk = socket.create_connection(("127.0.0.1", web), timeout=20)
            sk.sendall(b"POST /api/label HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                       + f"Cookie: {cookie}\r\nX-CSRF-Token: {csrf}\r\nTransfer-Encoding: chunked\r\n\r\n".encode())
            chunk = b"2000\r\n" + b"[" * 8192 + b"\r\n"
            sent, reply = 0, b""
            sk.settimeout(0.0)
            try:
                while sent < 150 << 20 and b"\r\n\r\n" not in reply:
                    with contextlib.suppress(BlockingIOError, BrokenPipeError, ConnectionResetError):
                        sk.sendall(chunk)
                        sent += 8192
                    try:
                        reply += sk.recv(65536)
                    except BlockingIOError:
                        pass
                    except OSError:
                        break
            finally:
                sk.close()
            res["chunked"] = {"status": int(reply[9:12]) if reply[:5] == b"HTTP/" else None,
                              "client_sent_mb": round(sent / 2 ** 20, 1),
                              "peak_rss_delta_mb": round(_mem_mb(peer.pid)[1] - hwm0, 1) if hwm_ok else None}
            # ids beyond 63 bits
            res["huge_ids"] = {"GET /crop/10^26.jpg": get("/crop/99999999999999999999999999.jpg", cookie)[0]}
            for name, raw in (("crop_id 10^30", json.dumps({"crop_id": 10 ** 30, "affordance": "movable",
                                                            "value": "y"})),
                              ("crop_id 1e400", '{"crop_id": 1e400, "affordance": "movable", "value": "y"}')):
                c = http.client.HTTPConnection("127.0.0.1", web, timeout=20)
                try:
                    c.request("POST", "/api/label", body=raw, headers={"Cookie": cookie, "X-CSRF-Token": csrf,
                                                                       "Content-Type": "application/json"})
                    r = c.getresponse()
                    r.read()
                    res["huge_ids"][f"POST /api/label {name}"] = r.status
                finally:
                    c.close()
            res["login_ok"] = status_ok
            res["peer_alive"] = peer.alive()
        finally:
            peer.stop()
            res["peer_tracebacks"] = sum("Traceback" in ln for ln in peer.stderr_lines())
            self.results["peer_console"] = res

    def _peer_status(self, s: Any, peer: Proc, timeout: float = 60.0) -> dict[str, Any] | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not peer.alive():
                return None
            for r in s.get(contract.peer_status_key("lab"), timeout=0.5):
                if r.ok is not None:
                    msg: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                    return msg
            time.sleep(0.1)
        return None

    def _uncertain_meta(self, seq: int, dim: int) -> dict[str, Any]:
        emb = np.random.default_rng(seq).normal(size=dim)
        emb = (emb / np.linalg.norm(emb)).tolist()
        return {"schema": contract.SCHEMA_UNCERTAIN, "reason": "uncertain", "robot": ROBOT, "camera": CAM, "seq": seq,
                "stamp_ns": time.time_ns(), "object_id": seq, "detector_label": "thing", "box": [0, 0, 48, 40],
                "task": None, "names": ["aff0", "aff1", "aff2", "aff3"], "probs": [0.5] * 4, "uncertain": [True] * 4,
                "embedding": emb, "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": self._fp,
                "encoding": "jpeg"}


def _flip(data: bytes, pos: int, mask: int) -> bytes:
    out = bytearray(data)
    out[pos] ^= mask
    return bytes(out)


def _has(d: Mapping[int, Any], key: int) -> Callable[[], bool]:
    return lambda: key in d


def _at_least(items: Sequence[Any], n: int) -> Callable[[], bool]:
    return lambda: len(items) >= n


def _count(items: Iterator[Any] | Sequence[Any]) -> dict[str, int]:
    out: dict[str, int] = {}
    for x in items:
        out[str(x)] = out.get(str(x), 0) + 1
    return out


def flood_inputs() -> list[Input]:
    """Good and bad frames for the mixed flood (cheap to refuse, so the flood stays short)."""
    good_png, good_jpeg = png(scene(160, 120, seed=5)), jpeg(scene(160, 120, seed=6))
    raw = scene(160, 120, seed=7)
    return [Input("png", good_png, "image/png"), Input("jpeg", good_jpeg, "image/jpeg"),
            Input("raw", raw.tobytes(), "", {"encoding": "rgb8", "width": 160, "height": 120}),
            Input("trunc", good_jpeg[: len(good_jpeg) // 2], "image/jpeg"),
            Input("trunc_eoi", good_jpeg[: len(good_jpeg) // 2] + b"\xff\xd9", "image/jpeg"),
            Input("bmp", cv2.imencode(".bmp", raw)[1].tobytes(), "image/jpeg"),
            Input("nested", good_png, "image/png", b"[" * 20_000 + b"]" * 20_000),
            Input("text", b"hi", "text/plain"),
            Input("raw_size", bytes(99), "", {"encoding": "rgb8", "width": 10, "height": 10}),
            Input("huge_header", png_of_zeros(9000, 9000, rows=16), "image/png"),
            Input("thin", jpeg(np.zeros((2, 4000, 3), np.uint8)), "image/jpeg"),
            Input("big_seq", good_png, "image/png", {"seq": 10 ** 30})]


def flood(cams: Sequence[Camera], get_status: Callable[[], Mapping[str, Any]], n: int, rng: random.Random,
          time_limit_s: float = 120.0) -> dict[str, Any]:
    """``n`` mixed inputs from the publishers ``cams`` in turn (any seq: none, 0, repeated, 2^63 − 1), in
    bursts of 1–12 with a wait for the runtime to be idle after each, plus an ROI message every 50;
    then the counters: ``received = served + Σ errors + stale`` must hold and every input be received."""
    mix = flood_inputs()
    seqs: list[int | None] = [None, 0, 1, 7, 1 << 40, (1 << 63) - 1]

    def idle(at_least: int, timeout: float = 10.0, finished: bool = False) -> dict[str, Any]:
        """Wait until every input sent has arrived and the last one was taken (``finished``: and served/refused)."""
        deadline = time.monotonic() + timeout
        while True:
            c = cam_counts(get_status())
            if (c["frames_received"] - base["frames_received"] >= at_least
                    and c["frames_in"] + c["stale_skipped"] == c["frames_received"]
                    and (not finished or c["frames_in"] == c["frames_out"] + sum(c["frame_errors"].values()))) \
                    or time.monotonic() > deadline:
                return c
            time.sleep(0.0005)

    base = cam_counts(get_status())
    t, sent = time.monotonic(), 0
    while sent < n and time.monotonic() - t < time_limit_s:
        for _ in range(min(rng.randint(1, 12), n - sent)):
            cams[sent % len(cams)].send(mix[rng.randrange(len(mix))], seqs[rng.randrange(len(seqs))])
            sent += 1
            if sent % 50 == 0:
                cams[0].rois.put(json.dumps({"seq": sent, "boxes": [[0, 0, 40, 40]]}).encode())
        idle(sent)
    c = idle(sent, 30.0, finished=True)
    d = {k: c[k] - base[k] for k in ("frames_received", "frames_in", "frames_out", "stale_skipped")}
    errs = sum(c["frame_errors"].values()) - sum(base["frame_errors"].values())
    kinds = {k: v - base["frame_errors"].get(k, 0) for k, v in c["frame_errors"].items()
             if v > base["frame_errors"].get(k, 0)}
    return {"sent": sent, "publishers": len(cams), "send_s": round(time.monotonic() - t, 1),
            "received": d["frames_received"], "served": d["frames_out"], "errors": errs, "error_kinds": kinds,
            "stale": d["stale_skipped"],
            "identity": d["frames_received"] == d["frames_out"] + errs + d["stale_skipped"],
            "all_received": d["frames_received"] == sent}


# --------------------------------------------------------------------------- the table

def format_table(r: Mapping[str, Any]) -> str:
    rows: list[tuple[str, str]] = [("mode / model", f"{r.get('mode')} / {r.get('model')}")]

    def add(name: str, value: Any) -> None:
        rows.append((name, str(value)))

    fr = r.get("frames", {})
    for g in ("bitflip", "truncated_eoi", "foreign_declared", "trailing_bytes"):
        if g in fr:
            x = fr[g]
            add(f"frames: {g}", f"{x['served']}/{x['n']} served; {x['outcomes']}")
    if "attachments" in r:
        wrong = {k: v for k, v in r["attachments"].items() if "expected" in v}
        add("attachments (nested 100k, seq 2^63/1e30, ...)",
            f"{len(r['attachments']) - len(wrong)}/{len(r['attachments'])} refused as expected" + (
                f"; {wrong}" if wrong else ""))
    if "rois" in r:
        x = r["rois"]
        add("ROI messages fuzzed", f"{x['sent']} sent, counted {x['counted']}, "
                                   f"good frames after: {x['good_frames_answered']}/2 answered")
    amp = r.get("amplification", {})
    if amp:
        add("normal frame (publish → answer)", f"{amp['normal_frame_ms']} ms")
        for name, x in amp.get("inputs", {}).items():
            same = (f" ({x['stall_beyond_same_frame_ms']} ms beyond the same frame with one ordinary ROI)"
                    if "stall_beyond_same_frame_ms" in x else "")
            add(f"amplification: {name}",
                f"{x.get('refused_as')}{' ' + str(x['boxes_refused']) if x.get('boxes_refused') else ''}; "
                f"stall {x.get('stall_ms')} ms beyond a normal frame{same}, "
                f"peak +{x.get('peak_mb_above_steady')} MB")
    st = r.get("amplification_stream")
    if st:
        w, wo = st["with"], st["without"]
        add("30 Hz stream of good frames: answered", f"{w['good_answered']}/{w['good_sent']} with an "
            f"amplification input every 0.5 s ({w['amplification_inputs']} inputs), "
            f"{wo['good_answered']}/{wo['good_sent']} without")
    if "bad_bundles" in r:
        x = r["bad_bundles"]
        add("malformed bundles", f"{x['accepted']} accepted of {x['sent']} ({x['acked']} acked: {x['reasons']})")
    if "burst" in r:
        x = r["burst"]
        add(f"burst of {x['sent']} valid bundles", f"{x['acked']} acked ({x['accepted']} accepted, {x['reasons']}), "
                                                  f"{x['unacked']} without ack; newest active: {x['newest_active']}")
    if "flood" in r:
        x = r["flood"]
        add(f"mixed flood of {x['sent']} inputs", f"received {x['received']} = served {x['served']} + errors "
                                                  f"{x['errors']} + stale {x['stale']}: "
                                                  f"{'holds' if x['identity'] else 'BROKEN'}")
    if "swaps" in r:
        x = r["swaps"]
        add(f"hot-swaps under 30 Hz ({x['swaps']})", f"{x['accepted']} accepted, {x['frames_lost']} frames lost, "
                                                     f"{x['frames_answered']}/{x['frames_sent']} answered")
    if "kill9" in r:
        x = r["kill9"]
        add(f"kill -9 rounds ({x['rounds']})", f"{x['corrupt_state']} corrupt state, {x['acked_but_lost']} "
                                               f"acked-but-lost ({x['acked_before_kill']} acked before a kill)")
    if "router" in r:
        x = r["router"]
        add("router restart: answered again after",
            ", ".join(f"{q['reconnect_s']} s (liveliness {'back' if q['liveliness_back'] else 'MISSING'})"
                      for q in x["rounds"]))
    if "stderr" in r:
        x = r["stderr"]
        add("stderr lines, decoder-noisy inputs", f"before (inherit) {x['inherit']['raw_stderr_lines']} raw lines; "
                                                  f"after (log) {x['log']['raw_stderr_lines']} raw, "
                                                  f"{x['log']['native_lines_logged']} through logging "
                                                  f"({x['log']['native_log_records']} records at INFO+)")
    if "main_stderr_raw_lines" in r:
        add("stderr lines, whole campaign (main runtime)",
            f"{r['main_stderr_raw_lines']} raw; {r.get('main_native_stderr', {})} through logging; "
            f"{r.get('main_tracebacks', 0)} tracebacks")
    peer = r.get("peer", {})
    if "skipped" in peer:
        add("discovery peer", f"not run: {peer['skipped']}")
    if "malformed" in peer:
        x = peer["malformed"]
        add("discovery peer: malformed uncertain", f"{x['rejected']}/{x['sent']} refused, "
                                                   f"{x['stored']} stored of {x['good_sent']} good")
    att = peer.get("attacks", {})
    if "bombs" in att:
        x = att["bombs"]
        add("discovery peer: JPEG bombs (20000², 65500²)",
            f"{x['rejected_too_large']}/{x['sent']} rejected_too_large, peak RSS +{x['peak_rss_delta_mb']} MB, "
            f"next crop stored {x['good_crop_stored_after_s']} s after the first bomb was sent")
    if "forged_acks" in att:
        x = att["forged_acks"]
        add("discovery peer: forged acks", f"{x['refused']}/{x['sent']} refused, fleet unchanged: "
                                           f"{x['fleet_unchanged']}")
    if "ack_flood" in att:
        x = att["ack_flood"]
        add(f"discovery peer: flood of {x['acks']} acks", f"{x['crops_stored']}/{x['crops_sent']} crops among them "
                                                           f"stored, crop queue full {x['intake_queue_full']}, "
                                                           f"ack queue full {x['ack_queue_full']}")
    if "huge_numbers" in att:
        x = att["huge_numbers"]
        add("discovery peer: 10^30 in seq/stamp/object/version", f"{x['rejected_bad_attachment']}/{x['sent']} "
                                                                 f"rejected_bad_attachment, {x['intake_failed']} "
                                                                 "intake_failed")
    for i, x in enumerate(peer.get("kill9", [])):
        add(f"discovery peer: kill -9 mid-write #{i + 1}", f"{x['reported']} reported, {x['in_store']} in store, "
                                                           f"integrity {x['integrity']}, {x['lost']} lost")
    pv = r.get("peer_vlm", {})
    if "skipped" in pv:
        add("discovery peer: flapping VLM", f"not run: {pv['skipped']}")
    for x in [*pv.get("modes", []), *([pv["back"]] if "back" in pv else [])]:
        add(f"flapping VLM: {x['mode']} ({x['sent']} crops sent)",
            "peer DOWN" if x.get("peer_alive") is False else
            f"{x['stored']} stored, {x['labels']} labels, {x['server_requests']} requests reached the server, "
            f"client errors {x['client_failures'] or 'none'}"
            + (f"; tokens counted {x['tokens']}, usage clamped {x['usage_clamped']}" if "tokens" in x else ""))
    if "sent" in pv:
        recovered = (f"labels resumed {pv['recovered_s']} s after the server came back" if pv.get("recovered")
                     else "labels did NOT resume")
        add("flapping VLM: overall",
            f"peer {'up' if pv.get('peer_alive') else 'DOWN'} (exit {pv.get('peer_exit')}, "
            f"{pv.get('peer_tracebacks', 0)} tracebacks); {pv.get('stored')}/{pv['sent']} crops stored "
            f"(in every mode: {pv.get('stored_in_every_mode')}), {pv.get('labels')} labels on "
            f"{pv.get('labelled_crops')} crops; oracle errors {pv.get('oracle_failures')}; {recovered}")
    pc = r.get("peer_console", {})
    if "skipped" in pc:
        add("discovery console", f"not run: {pc['skipped']}")
    if "slowloris" in pc:
        x = pc["slowloris"]
        add(f"console: {x['half_open']} half-open sockets", f"{x['real_ok']}/{x['real_requests']} logged-in requests "
                                                            f"200; {x['dropped_by_server']} dropped by the server "
                                                            f"within {x['dropped_within_s']} s (head timeout "
                                                            f"{x['header_timeout_s']} s)")
    if "guesses" in pc:
        x = pc["guesses"]
        add(f"console: {x['sent']} parallel wrong secrets", f"{x['checked_401']} checked (401), {x['refused_429']} "
                                                            f"429 in {x['s']} s; right secret from another address: "
                                                            f"HTTP {x['right_secret_elsewhere']}")
    if "chunked" in pc:
        x = pc["chunked"]
        add("console: chunked 150 MB body", f"HTTP {x['status']} after the client sent {x['client_sent_mb']} MB; "
                                            f"peak RSS +{x['peak_rss_delta_mb']} MB")
    if "huge_ids" in pc:
        add("console: ids beyond 63 bits", ", ".join(f"{k} → {v}" for k, v in pc["huge_ids"].items()))
    if r.get("failed"):
        add("phases that failed", r["failed"])
    if r.get("skipped"):
        add("phases skipped (budget)", r["skipped"])
    add("campaign time", f"{r.get('total_s')} s ({r.get('phase_s')})")
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def run_campaign(model: Path | None = None, *, quick: bool = False, seed: int = 0, budget_s: float | None = None,
                 discovery: bool = True, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the campaign; its work folder (configs, logs, stores) is removed unless a phase failed."""
    camp = Campaign(resolve_model(model), quick=quick, seed=seed, budget_s=budget_s, discovery=discovery)
    if log is not None:
        camp.log = log
    try:
        r = camp.run()
    except BaseException:
        camp.log(f"[faults] logs kept in {camp.work}")
        raise
    if r.get("failed"):
        r["work_dir"] = str(camp.work)
    else:
        shutil.rmtree(camp.work, ignore_errors=True)
    return r


def main(args: argparse.Namespace) -> int:
    r = run_campaign(Path(args.model) if args.model else None, quick=args.quick, seed=args.seed,
                     budget_s=args.budget_s, discovery=not args.no_discovery)
    print(format_table(r))
    if args.json:
        print(json.dumps(r, indent=2, default=str))
    return 0
