"""What C libraries write to stderr (libjpeg, libpng, OpenCV, onnxruntime, Zenoh) goes through logging.

libjpeg reports a corrupt or truncated JPEG only as a warning printed with ``fprintf(stderr)``
("Corrupt JPEG data: premature end of data segment") and still returns an image with the
rest filled in; OpenCV does not expose that warning. So :func:`install` points file
descriptor 2 at a pipe (Python's own ``sys.stderr`` and the log handlers keep the real
stderr), and:

- :meth:`NativeStderr.decoding` holds one process-wide lock around a decode and returns the
  *decoder* lines written during it (:func:`decoder_source`: libjpeg's, libpng's and
  OpenCV imgcodecs' own message formats): the runtime refuses a JPEG its decoder warned
  about. fd 2 is shared by every thread, so anything else written meanwhile (onnxruntime,
  OpenVINO, Zenoh, another library) is not the decode's and never refuses a frame;
- every other line becomes a log record on ``a4d_edge.runtime.native``, rate-limited per
  source (a few per minute at WARNING, the rest at DEBUG), and is counted.

The write end is non-blocking: if nobody drains the pipe, C writers lose lines instead of
stalling. Only the runtime process installs this (``native_stderr = "log"``, the default);
anything that merely imports the runtime (tests, benchmarks) keeps its stderr as it was.
"""

from __future__ import annotations

import collections
import contextlib
import fcntl
import io
import logging
import os
import re
import select
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

log = logging.getLogger("a4d_edge.runtime.native")

PIPE_BYTES = 1 << 20  # F_SETPIPE_SZ: room for bursts between two reads
WARN_PER_MINUTE = 5  # per source; further lines in the same minute are DEBUG
_F_SETPIPE_SZ = 1031  # Linux fcntl; absent elsewhere (then the default pipe size applies)

# The formats the decoders OpenCV bundles print, read off their sources and checked by
# provoking them (truncated, bit-flipped and re-marked JPEGs, PNGs with CRC and zlib errors:
# tests/runtime/test_native_log.py). Searched anywhere in a line, not anchored: another
# thread's unterminated write can land in front of a decoder's line, and libpng writes its
# newline separately. libjpeg(-turbo): every JWRN_* message of jerror.h (its errors go to
# OpenCV's error_exit, which prints nothing and makes the decode fail).
_LIBJPEG = re.compile(r"Corrupt JPEG data: |Premature end of JPEG file|Invalid SOS parameters for sequential JPEG"
                      r"|Warning: unknown JFIF revision number|Unknown Adobe color transform code"
                      r"|Inconsistent progression sequence for component|Application transferred too many scanlines")
# libpng's default handlers: "libpng warning: <chunk>: <text>", "libpng error: <text>".
_LIBPNG = re.compile(r"libpng (?:warning|error): ")
# OpenCV's logger, "[ WARN:0@1.234] global grfmt_png.cpp:695 readHeader ..." (older builds
# print the source path, .../modules/imgcodecs/src/loadsave.cpp (1234)): imgcodecs files only.
_OPENCV = re.compile(r"\[\s*(?:WARN|ERROR|FATAL)[^\]]*\].*?(?:imgcodecs|grfmt_\w+\.cpp|loadsave\.cpp|bitstrm\.cpp"
                     r"|exif\.cpp)")
DECODER_SOURCES = ("libjpeg", "libpng", "opencv")


def decoder_source(line: str) -> str | None:
    """``libjpeg``, ``libpng`` or ``opencv`` if ``line`` is in one of their message formats, else None."""
    if _LIBJPEG.search(line):
        return "libjpeg"
    if _LIBPNG.search(line):
        return "libpng"
    if _OPENCV.search(line):
        return "opencv"
    return None


_installed: NativeStderr | None = None
_guard = threading.Lock()


class _RateLimit:
    """At most ``per_minute`` lines per source at WARNING in any minute, the rest at DEBUG."""

    def __init__(self, per_minute: int = WARN_PER_MINUTE) -> None:
        self.per_minute = per_minute
        self._seen: dict[str, collections.deque[float]] = collections.defaultdict(collections.deque)

    def level(self, source: str, now: float) -> tuple[int, bool]:
        """(log level, whether this is the last WARNING of the minute)."""
        q = self._seen[source]
        while q and now - q[0] > 60.0:
            q.popleft()
        if len(q) < self.per_minute:
            q.append(now)
            return logging.WARNING, len(q) == self.per_minute
        return logging.DEBUG, False


class NativeStderr:
    """fd 2 → pipe → logging; one instance per process (see :func:`install`)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()  # held by a decode, or by the reader while it drains
        self._emit_lock = threading.Lock()  # counters and the rate limiter
        self._buf = b""
        self.counts: collections.Counter[str] = collections.Counter()
        self._limit = _RateLimit()
        self._stop = threading.Event()
        sys.stderr.flush()
        self.saved_fd = os.dup(2)  # the real stderr, for Python's own output
        r, w = os.pipe()
        with contextlib.suppress(OSError):
            fcntl.fcntl(w, _F_SETPIPE_SZ, PIPE_BYTES)
        os.set_blocking(w, False)
        os.set_blocking(r, False)
        self._r = r
        self._poll = select.poll()  # "is there anything to read?" without a read that raises
        self._poll.register(r, select.POLLIN)
        self._old_stderr = sys.stderr
        self.stream = io.TextIOWrapper(io.FileIO(self.saved_fd, "w", closefd=False), line_buffering=True,
                                       encoding=getattr(sys.stderr, "encoding", None) or "utf-8",
                                       errors="backslashreplace")
        self._retarget_handlers(self._old_stderr, self.stream)
        sys.stderr = self.stream
        os.dup2(w, 2)
        os.close(w)
        self._thread = threading.Thread(target=self._reader, name="a4d-native-stderr", daemon=True)
        self._thread.start()

    @staticmethod
    def _retarget_handlers(old: Any, new: Any) -> None:
        """Log handlers writing to the old ``sys.stderr`` object write to the real stderr instead."""
        loggers = [logging.getLogger(), *(lg for lg in logging.Logger.manager.loggerDict.values()
                                          if isinstance(lg, logging.Logger))]
        for lg in loggers:
            for h in lg.handlers:
                if isinstance(h, logging.StreamHandler) and h.stream in (old, sys.__stderr__):
                    h.setStream(new)

    # ------------------------------------------------------------ reading

    def _read_lines(self) -> list[str]:
        """Every complete line in the pipe now (caller holds the lock)."""
        try:
            if not self._poll.poll(0):  # the usual case around a decode: nothing written
                return []  # (the partial line in _buf, if any, stays there)
        except (OSError, ValueError):
            return []
        chunks = [self._buf]
        while True:
            try:
                chunk = os.read(self._r, 65536)
            except BlockingIOError:
                break
            except OSError:
                break
            if not chunk:
                break
            chunks.append(chunk)
        data = b"".join(chunks)
        *lines, self._buf = data.split(b"\n")
        if len(self._buf) > 65536:  # a line without end: flush it as it is
            lines.append(self._buf)
            self._buf = b""
        return [ln.decode("utf-8", "backslashreplace").rstrip("\r") for ln in lines if ln.strip()]

    def _emit(self, source: str, lines: list[str]) -> None:
        if not lines:
            return
        now = time.monotonic()
        out = []
        with self._emit_lock:
            for line in lines:
                self.counts[source] += 1
                level, last = self._limit.level(source, now)
                out.append((level, line, last))
        for level, line, last in out:
            log.log(level, "[%s] %s%s", source, line,
                    " (further lines from this source are logged at DEBUG for a minute)" if last else "")

    def _reader(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._r], [], [], 0.2)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            with self._lock:
                lines = self._read_lines()
            self._emit("native", lines)

    @contextlib.contextmanager
    def decoding(self, source: str) -> Iterator[list[str]]:
        """Hold the lock around a decode; the list gets the decoder lines written while it ran.

        ``source`` is the decoder the caller runs (``libjpeg``, ``libpng``); each line is
        logged under the decoder its own format names (:func:`decoder_source`). Decodes are
        serialised by the lock, so a decoder-format line written meanwhile is this decode's;
        every other line (another thread's library) is logged as ``native`` and not returned.
        """
        lines: list[str] = []
        by_source: dict[str, list[str]] = {}  # decoder → its lines; "native" for everyone else's
        with self._lock:
            earlier = self._read_lines()  # not ours: someone else's, before we started
            try:
                yield lines
            finally:
                for line in self._read_lines():
                    src = decoder_source(line)
                    if src is not None:
                        lines.append(line)
                    by_source.setdefault(src or "native", []).append(line)
        self._emit("native", earlier + by_source.pop("native", []))
        for src, group in by_source.items():
            self._emit(src, group)

    def snapshot(self) -> dict[str, Any]:
        with self._emit_lock:
            return {"lines": sum(self.counts.values()), "by_source": dict(self.counts)}

    def close(self) -> None:
        """Give fd 2 back to the real stderr and log what is left in the pipe."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        sys.stderr.flush()
        os.dup2(self.saved_fd, 2)
        with self._lock:
            lines = self._read_lines()
        if self._buf:
            lines.append(self._buf.decode("utf-8", "backslashreplace"))
            self._buf = b""
        self._emit("native", lines)
        os.close(self._r)


def install() -> NativeStderr:
    """Capture fd 2 for this process (idempotent); also sets OpenCV's own log level to WARNING."""
    global _installed
    with _guard:
        if _installed is None:
            try:
                import cv2

                cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING)
            except (ImportError, AttributeError):  # pragma: no cover - an OpenCV without utils.logging
                pass
            _installed = NativeStderr()
        return _installed


def uninstall() -> None:
    global _installed
    with _guard:
        if _installed is not None:
            _installed.close()
            _installed = None


def current() -> NativeStderr | None:
    """The capture if this process installed it, else None (decoders then cannot see warnings)."""
    return _installed


@contextlib.contextmanager
def decoding(source: str) -> Iterator[list[str]]:
    """:meth:`NativeStderr.decoding` if installed, else an empty list (no lock, no capture)."""
    cap = _installed
    if cap is None:
        yield []
        return
    with cap.decoding(source) as lines:
        yield lines


__all__ = ["NativeStderr", "DECODER_SOURCES", "decoder_source", "install", "uninstall", "current", "decoding"]
