"""One inference thread for every camera (``inference = "shared"``, docs/runtime.md).

With one worker per camera each running ``engine.run`` itself, two cameras on two cores
means two onnxruntime runs at once, each wanting every core. Here camera workers decode,
wait for ROIs and prepare their crops as before, then hand the crop batch to one thread
that takes every pending request (at most one per camera), runs them as ONE batch with
the active head and τ, and gives each camera back its own rows. While one batch runs,
the other cameras' workers decode and prepare their next frames.

A camera worker waits for its own result before it takes its next frame, so it never has
more than one request here; frames that arrive meanwhile replace each other in the
camera's inbox and are counted ``stale_skipped`` there, exactly as with per-camera runs.

The active bundle is read once per batch, under a claim on :class:`~.active.ActiveSlot`
that is released only when the last camera of the batch has published its message: a
hot-swap waits for it, so a message is wholly of one bundle version and the swap's ack
still follows every message of the old version.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from a4d_edge.preprocess import PreprocessCfg

from .active import Active, ActiveSlot

log = logging.getLogger("a4d_edge.runtime")


class _BatchHold:
    """One batch's claim on the active slot; released by the last of its cameras to publish."""

    def __init__(self, slot: ActiveSlot, name: str, users: int):
        self._cm: contextlib.AbstractContextManager[Active] = slot.use(name)
        self.active = self._cm.__enter__()
        self._left = users
        self._lock = threading.Lock()

    def release(self) -> None:
        with self._lock:
            self._left -= 1
            last = self._left == 0
        if last:
            self._cm.__exit__(None, None, None)


@dataclass
class InferResult:
    """A camera's rows of one batch, the bundle they were computed with, and the claim to release."""

    outputs: dict[str, np.ndarray]
    active: Active
    inference_ms: float  # the whole batch's engine.run
    batch_cameras: int  # how many cameras' frames shared that run
    _release: Callable[[], None]
    _released: bool = False

    def release(self) -> None:
        """Once this camera's message is published (or given up): a pending hot-swap may proceed."""
        if not self._released:
            self._released = True
            self._release()


@dataclass
class _Request:
    camera: str
    batch: np.ndarray
    pcfg: PreprocessCfg
    done: threading.Event = field(default_factory=threading.Event)
    result: InferResult | None = None
    error: BaseException | None = None
    retry: bool = False  # prepared for another preprocess config than the active engine's


class PreprocessChanged(Exception):
    """The active engine's preprocess config is not the one the crops were prepared with (a model swap)."""


class SharedInference:
    """The inference thread: pending requests of all cameras → one ``engine.run`` → rows back."""

    def __init__(self, slot: ActiveSlot, on_batch: Callable[[np.ndarray], None] | None = None,
                 max_buffers: int = 8):
        self.slot = slot
        self._on_batch = on_batch
        self._cond = threading.Condition()
        self._pending: dict[str, _Request] = {}  # camera → its one request, in arrival order
        self._closed = False
        self._thread: threading.Thread | None = None
        self._buffers: dict[tuple[int, ...], np.ndarray] = {}  # concatenation buffers by shape, reused
        self._max_buffers = max_buffers
        self.batches = 0  # engine runs so far
        self.frames = 0  # requests served so far (batches < frames: cameras shared runs)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="a4d-infer", daemon=True)
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def active_preprocess(self) -> PreprocessCfg:
        return self.slot.active.engine.info.preprocess

    def run(self, camera: str, batch: np.ndarray, pcfg: PreprocessCfg, wait_s: float = 30.0) -> InferResult:
        """Queue ``batch`` (crops prepared with ``pcfg``) for the next run and wait for this camera's rows.

        Raises :class:`PreprocessChanged` if a model swap changed the preprocess config in
        between (prepare again with :meth:`active_preprocess`), RuntimeError when closing.
        """
        req = _Request(camera, batch, pcfg)
        with self._cond:
            if self._closed:
                raise RuntimeError("the inference thread is closing")
            if camera in self._pending:  # a camera worker waits for its result before its next frame
                raise RuntimeError(f"camera {camera} already has a frame waiting for inference")
            self._pending[camera] = req
            self._cond.notify_all()
        deadline = time.monotonic() + wait_s
        while not req.done.wait(0.25):
            if time.monotonic() > deadline or (self._closed and not req.done.is_set()):
                with self._cond:
                    if self._pending.get(camera) is req:
                        del self._pending[camera]
                        raise RuntimeError("the inference thread is closing" if self._closed else
                                           f"no inference result after {wait_s:g} s")
                # taken by a batch already: its result is coming
        if req.retry:
            raise PreprocessChanged(camera)
        if req.error is not None:
            raise req.error
        if req.result is None:  # pragma: no cover - done is set only with a result, an error or retry
            raise RuntimeError("inference finished without a result")
        return req.result

    # ------------------------------------------------------------ the thread

    def _loop(self) -> None:
        n = 0
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if self._closed:
                    for r in self._pending.values():
                        r.error = RuntimeError("the inference thread is closing")
                        r.done.set()
                    self._pending.clear()
                    return
                reqs = list(self._pending.values())
                self._pending.clear()
            try:
                self._serve(reqs, n)
            except BaseException as e:  # noqa: BLE001 - never leave a camera waiting
                log.debug("inference batch failed", exc_info=True)
                for r in reqs:
                    if not r.done.is_set():
                        r.error = e
                        r.done.set()
            n += 1

    def _concat(self, batches: list[np.ndarray]) -> np.ndarray:
        if len(batches) == 1:
            return batches[0]
        shape = (sum(len(b) for b in batches), *batches[0].shape[1:])
        buf = self._buffers.get(shape)
        if buf is None:
            if len(self._buffers) >= self._max_buffers:
                self._buffers.clear()
            buf = self._buffers[shape] = np.empty(shape, np.uint8)
        np.concatenate(batches, out=buf)
        return buf

    def _serve(self, reqs: list[_Request], n: int) -> None:
        hold = _BatchHold(self.slot, f"a4d-infer-{n}", len(reqs))
        active = hold.active
        pcfg = active.engine.info.preprocess
        ok: list[_Request] = []
        for r in reqs:
            if r.pcfg == pcfg:
                ok.append(r)
            else:  # prepared for the engine before a model swap: the camera prepares it again
                r.retry = True
                hold.release()
                r.done.set()
        if not ok:
            return
        try:
            batch = self._concat([r.batch for r in ok])
            t0 = time.perf_counter()
            out = active.engine.run(batch, active.head, active.tau)
            ms = (time.perf_counter() - t0) * 1e3
            if self._on_batch is not None:
                self._on_batch(batch)
        except BaseException as e:  # noqa: BLE001 - every camera of the batch gets the error
            for r in ok:
                r.error = e
                hold.release()
                r.done.set()
            return
        self.batches += 1
        self.frames += len(ok)
        off = 0
        for r in ok:
            k = len(r.batch)
            r.result = InferResult({name: v[off:off + k] for name, v in out.items()}, active, ms, len(ok),
                                   hold.release)
            off += k
            r.done.set()


@contextlib.contextmanager
def released(result: InferResult) -> Iterator[InferResult]:
    """``with released(res):`` publish, then let a pending hot-swap proceed, whatever happened."""
    try:
        yield result
    finally:
        result.release()
