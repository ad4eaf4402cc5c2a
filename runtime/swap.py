"""Hot-swap of signed bundles between two frames, never dropping one.

What a camera worker uses for a frame is one immutable :class:`~.active.Active` (engine,
head, τ, which bundle). A swap builds the next ``Active`` on this module's thread —
verify, for a model bundle a new session, a smoke inference — and then replaces the
reference in the :class:`~.active.ActiveSlot`. Workers read the reference once per frame, so a frame is served
wholly by the old or wholly by the new bundle; the ack is published only after every
frame that started on the old one has been published, so each message after an ack
carries the new version. Any failure leaves the old ``Active`` in place.

No bundle is dropped without an ack. Bundles wait for the swap thread in a small queue
that coalesces per lineage: a newer version of a lineage (by a manifest signed with a
trusted key, checked when it arrives) replaces the queued older one, which is acked
``superseded``; a bundle that finds the queue full is acked ``queue_full``. So a burst of
40 versions ends with the newest active, one decision per version that got as far as the
swap thread, and an ack for every other one.
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import struct
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from a4d_edge import bundle as bundle_mod
from a4d_edge.bundle import Bundle, BundleRejected
from a4d_edge.errors import RejectReason
from a4d_edge.keys import TrustedKeys
from a4d_edge.method import predict
from a4d_edge.preprocess import prepare

from .active import Active, ActiveSlot, active_from_bundle
from .engine import InferenceEngine
from .status import Stats

log = logging.getLogger("a4d_edge.runtime.swap")

ACTIVE_FILE = "active.a4db"
SMOKE_FAILED = RejectReason.SMOKE_FAILED
MAX_MANIFEST_BYTES = 1 << 20  # a claim is read only from a manifest this small

# (bundle_id, version, kind) of a bundle, as far as it is known
Ident = tuple[str | None, int | None, str | None]
# ack(accepted, bundle_id, version, kind, reason, detail): publishes the ack message
AckFn = Callable[[bool, str | None, int | None, str | None, str | None, str], None]


def smoke_images(engine: InferenceEngine, extra: np.ndarray | None = None) -> np.ndarray:
    """A fixed synthetic scene (gradients and blocks) plus the last real crops if any."""
    h, w = 96, 128
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([xx * 255 // w, yy * 255 // h, (xx + yy) * 255 // (w + h)], axis=-1).astype(np.uint8)
    img[20:60, 30:70] = (200, 40, 40)
    img[50:90, 80:120] = (30, 160, 220)
    batch = [prepare(img, engine.info.preprocess), prepare(img, engine.info.preprocess, (30, 20, 70, 60))]
    out = np.stack(batch)
    if extra is not None and extra.ndim == 4 and extra.shape[1:] == out.shape[1:]:
        out = np.concatenate([out, extra[:4]])
    return out


def smoke_test(active: Active, extra: np.ndarray | None = None) -> None:
    """Raise ValueError unless the candidate gives finite, consistent outputs."""
    images = smoke_images(active.engine, extra)
    out = active.engine.run(images, active.head, active.tau)
    k = len(active.names)
    n = images.shape[0]
    for name in ("sim_pos", "sim_neg", "lambda", "prob", "label", "uncertain"):
        if out[name].shape != (n, k):
            raise ValueError(f"output {name} has shape {out[name].shape}, expected {(n, k)}")
    if out["embedding"].shape[0] != n:
        raise ValueError(f"embedding has shape {out['embedding'].shape}")
    for name in ("embedding", "sim_pos", "sim_neg", "lambda", "prob"):
        if not np.isfinite(out[name]).all():
            raise ValueError(f"output {name} is not finite")
    if out["prob"].min() < 0 or out["prob"].max() > 1:
        raise ValueError("prob outside [0, 1]")
    if active.head is not None:
        # the graph must really be using the fed head: compare with the numpy reference
        ref = predict(out["embedding"], active.head.axes, active.head.tables, active.tau)
        if not np.isfinite(ref.prob).all() or np.max(np.abs(ref.prob - out["prob"])) > 2e-3:
            raise ValueError("graph outputs disagree with the numpy reference for this head")


@dataclass(frozen=True)
class Claim:
    """What a packed bundle's manifest says about itself, read without unpacking its files.

    ``signed``: the manifest's signature verifies with a trusted key, so its lineage and
    version may decide which queued bundle supersedes which (nothing else is trusted yet).
    """

    bundle_id: str | None = None
    version: int | None = None
    kind: str | None = None
    lineage: str | None = None
    rollback: bool = False
    signed: bool = False

    @property
    def ident(self) -> Ident:
        return (self.bundle_id, self.version, self.kind)


def read_claim(data: bytes, trusted: TrustedKeys | None = None) -> Claim:
    """The manifest's claim from the container headers (cheap: no file but the manifest is copied)."""
    try:
        mv = memoryview(data)
        if bytes(mv[:8]) != bundle_mod.MAGIC:
            return Claim()
        (count,) = struct.unpack_from("<I", mv, 8)
        if count > bundle_mod.MAX_FILES:
            return Claim()
        pos, found = 12, {}
        for _ in range(count):
            (nlen,) = struct.unpack_from("<H", mv, pos)
            name = bytes(mv[pos + 2:pos + 2 + nlen])
            (size,) = struct.unpack_from("<Q", mv, pos + 2 + nlen)
            pos += 10 + nlen
            if name in (bundle_mod.MANIFEST.encode(), bundle_mod.SIGNATURE.encode()) and size <= MAX_MANIFEST_BYTES:
                if pos + size > len(mv):
                    return Claim()
                found[name.decode()] = bytes(mv[pos:pos + size])
            pos += size
        mbytes = found.get(bundle_mod.MANIFEST)
        if mbytes is None:
            return Claim()
        m = json.loads(mbytes)
        bid, ver, kind, lineage = m.get("bundle_id"), m.get("version"), m.get("kind"), m.get("lineage")
        sig, kid = found.get(bundle_mod.SIGNATURE), m.get("key_id")
        signed = bool(trusted is not None and sig is not None and isinstance(kid, str) and kid in trusted
                      and len(sig) == 64 and trusted.verify(kid, sig, mbytes))
        return Claim(bundle_id=bid[:128] if isinstance(bid, str) else None,
                     version=ver if isinstance(ver, int) and not isinstance(ver, bool) else None,
                     kind=kind[:16] if isinstance(kind, str) else None,
                     lineage=lineage[:64] if isinstance(lineage, str) else None,
                     rollback=m.get("rollback") is True, signed=signed)
    except Exception:  # noqa: BLE001 - garbage claims nothing
        return Claim()


@dataclass
class _Pending:
    data: bytes
    source: str
    claim: Claim


@dataclass(frozen=True)
class _Decision:
    """The ack that decided a bundle's bytes: what a resender of the same bytes is told again."""

    accepted: bool
    ident: Ident
    reason: str | None
    detail: str


class BundleManager:
    """Receives bundle bytes (from callbacks), decides on its own thread, installs, acks."""

    def __init__(self, slot: ActiveSlot, trusted: TrustedKeys, stats: Stats, *, state_dir: str | Path,
                 tau: float | None, threads: int, ack: AckFn, max_bytes: int, queue_size: int = 4,
                 backend: str = "onnxruntime",
                 last_crops: Callable[[], np.ndarray | None] = lambda: None, max_pending_bytes: int | None = None):
        self.slot = slot
        self.trusted = trusted
        self.stats = stats
        self.state_dir = Path(state_dir)
        self.tau = tau
        self.threads = threads
        self.backend = backend  # a model bundle's encoder runs on the backend the runtime was started with
        self._ack = ack  # (accepted, bundle_id, version, kind, reason, detail) -> None
        self.max_bytes = max_bytes
        self.queue_size = max(1, queue_size)
        self.max_pending_bytes = max_pending_bytes if max_pending_bytes is not None else 2 * max_bytes
        self._cond = threading.Condition()
        self._pending: list[_Pending] = []  # waiting for the swap thread, in arrival order
        self._pending_bytes = 0
        self._acks: list[tuple[Ident, RejectReason, str, str]] = []  # (ident, reason, detail, source) to publish
        # sha256 of recently decided bundle bytes → the ack that decided them (repeated to a resender)
        self._decided: collections.OrderedDict[str, _Decision] = collections.OrderedDict()
        self._last_crops = last_crops
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._startup_tasks: list[Callable[[], object]] = []

    # ------------------------------------------------------------ start and persistence

    @property
    def active_path(self) -> Path:
        return self.state_dir / ACTIVE_FILE

    def resume(self) -> Active:
        """The persisted bundle, verified again, or the graph's built-in head."""
        base = self.slot.active
        path = self.active_path
        if not path.exists():
            log.info("no persisted bundle at %s; serving the graph's built-in head", path)
            return base
        try:
            data = path.read_bytes()
            b = self._verify(data, active_version=None)
            cand = self._candidate(b)
            smoke_test(cand)
        except (BundleRejected, ValueError, OSError) as e:
            self.stats.error("persisted_bundle_rejected", f"{path}: {e}; serving the graph's built-in head")
            return base
        self._remember(hashlib.sha256(data).hexdigest(),
                       _Decision(True, (b.bundle_id, b.version, b.kind), None, f"active: {cand.describe()} (resumed)"))
        self.slot.install(cand)
        log.info("resumed persisted %s", cand.describe())
        return cand

    def persist(self, b: Bundle) -> None:
        try:
            bundle_mod.write(b, self.active_path)
        except OSError as e:
            self.stats.error("persist_failed", f"could not persist the active bundle to {self.active_path}: {e}")

    # ------------------------------------------------------------ intake (any thread)

    def offer(self, data: bytes, source: str = "") -> None:
        """Queue bundle bytes for a decision; cheap (reads the manifest only), never blocks the caller.

        Coalesces per lineage: of two queued bundles of one lineage (both signed by a trusted
        key) the later arrival stays if it is newer or a rollback, the other is acked
        ``superseded``; the same bundle twice is queued once. A bundle that does not fit
        (``limits.bundle_queue`` entries, twice ``max_bundle_bytes``) is acked ``queue_full``.
        """
        claim = read_claim(data, self.trusted)
        item = _Pending(data, source, claim)
        with self._cond:
            if claim.signed and claim.lineage is not None and claim.version is not None:
                for i, p in enumerate(self._pending):
                    pc = p.claim
                    if not (pc.signed and pc.lineage == claim.lineage and pc.version is not None):
                        continue
                    if (pc.bundle_id, pc.version) == (claim.bundle_id, claim.version):
                        return  # the same bundle again (a peer's cache replayed): one decision, one ack
                    if claim.rollback or claim.version > pc.version:
                        self._pending[i] = item
                        self._pending_bytes += len(data) - len(p.data)
                        self._acks.append((pc.ident, RejectReason.SUPERSEDED,
                                           f"v{claim.version} of lineage {claim.lineage} (from {source or '?'}) "
                                           f"arrived before v{pc.version} was decided", p.source))
                    else:
                        self._acks.append((claim.ident, RejectReason.SUPERSEDED,
                                           f"v{pc.version} of lineage {claim.lineage} was already waiting for a "
                                           "decision", source))
                    self._cond.notify_all()
                    return
            if len(self._pending) >= self.queue_size or self._pending_bytes + len(data) > self.max_pending_bytes:
                self._acks.append((claim.ident, RejectReason.QUEUE_FULL,
                                   f"{len(self._pending)} bundles ({self._pending_bytes} bytes) are waiting for a "
                                   "decision; send it again later", source))
            else:
                self._pending.append(item)
                self._pending_bytes += len(data)
            self._cond.notify_all()

    def refuse(self, claim: Claim, reason: RejectReason, detail: str, source: str = "") -> None:
        """Ack a bundle that never reaches a decision (too large to read, ...), from the swap thread."""
        with self._cond:
            self._acks.append((claim.ident, reason, detail, source))
            self._cond.notify_all()

    @property
    def pending(self) -> int:
        with self._cond:
            return len(self._pending)

    def start(self, startup_tasks: Iterable[Callable[[], object]] = ()) -> None:
        self._startup_tasks = list(startup_tasks)
        self._thread = threading.Thread(target=self._loop, name="a4d-swap", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _loop(self) -> None:
        for task in self._startup_tasks:
            if self._stop.is_set():
                return
            try:
                task()
            except Exception as e:  # noqa: BLE001 - a start-up query must not kill the swap thread
                self.stats.error("bundle_query_failed", f"start-up bundle task failed: {e}")
        while not self._stop.is_set():
            with self._cond:
                while not self._pending and not self._acks and not self._stop.is_set():
                    self._cond.wait(1.0)
                acks, self._acks = self._acks, []
                item = self._pending.pop(0) if self._pending else None
                if item is not None:
                    self._pending_bytes -= len(item.data)
            for ident, reason, detail, source in acks:
                self._reject(None, reason, detail, source, claimed=ident)
            if item is not None and not self._stop.is_set():
                self.consider(item.data, item.source)

    # ------------------------------------------------------------ decision (swap thread)

    def _remember(self, digest: str, decision: _Decision) -> None:
        """The decision on these bytes, for a resender; the last 64 are kept."""
        self._decided[digest] = decision
        self._decided.move_to_end(digest)
        while len(self._decided) > 64:
            self._decided.popitem(last=False)

    def _send_ack(self, digest: str, accepted: bool, ident: Ident, reason: str | None, detail: str) -> None:
        """Publish an ack and remember it for these bytes: a resender gets the same decision."""
        self._remember(digest, _Decision(accepted, ident, reason, detail))
        self._ack(accepted, *ident, reason, detail)

    def _verify(self, data: bytes, active_version: int | None) -> Bundle:
        info = self.slot.active.engine.info
        return bundle_mod.verify(data, self.trusted, expect_fingerprint=info.fingerprint,
                                 expect_dim=info.embedding_dim, active_version=active_version)

    def _candidate(self, b: Bundle) -> Active:
        engine = self.slot.active.engine
        if b.kind == "model":
            # a new encoder: a new session, built here, off the camera workers' path
            model = b.model_onnx
            try:
                if model is None:
                    raise ValueError("the bundle has no model.onnx")
                engine = InferenceEngine(model, threads=self.threads, backend=self.backend)
            except Exception as e:  # noqa: BLE001 - onnxruntime raises several kinds
                raise ValueError(f"model.onnx does not load: {e}") from None
            if engine.info.fingerprint != b.fingerprint:
                raise BundleRejected(RejectReason.FINGERPRINT_MISMATCH,
                                     f"model.onnx is encoder {engine.info.fingerprint[:16]}, "
                                     f"manifest says {b.fingerprint[:16]}")
            if engine.info.embedding_dim != b.axes.dim:
                raise BundleRejected(RejectReason.DIM_MISMATCH, f"model.onnx gives {engine.info.embedding_dim}-D, "
                                     f"bundle axes are {b.axes.dim}-D")
        return active_from_bundle(engine, b, self.tau)

    def consider(self, data: bytes, source: str = "") -> bool:
        """Verify, smoke-test, install, persist, ack. True if the bundle became active.

        Whatever goes wrong, the bundle is acked (an unexpected error as ``malformed``,
        counted as ``swap_internal`` too) and the old one keeps serving.
        """
        try:
            return self._consider(data, source)
        except Exception as e:  # noqa: BLE001 - a bundle our checks did not foresee is still acked
            log.exception("unexpected error while considering a bundle from %s", source or "?")
            self.stats.error("swap_internal", f"{type(e).__name__}: {e}")
            return self._reject(None, RejectReason.MALFORMED, f"{type(e).__name__}: {e}", source,
                                claimed=read_claim(data).ident)

    def _consider(self, data: bytes, source: str) -> bool:
        if len(data) > self.max_bytes:
            return self._reject(None, "malformed", f"{len(data)} bytes from {source} is over the bundle size limit")
        digest = hashlib.sha256(data).hexdigest()
        earlier = self._decided.get(digest)
        if earlier is not None:
            # the same bytes again (a peer's cache, a second push): not decided again, but answered,
            # so that whoever sent them learns what happened; nothing is counted twice
            log.debug("bundle from %s already decided on; repeating the decision", source)
            self._ack(earlier.accepted, *earlier.ident, earlier.reason, "already decided: " + earlier.detail)
            return False
        current = self.slot.active
        try:
            b = self._verify(data, active_version=current.version)
        except BundleRejected as e:
            if e.reason is RejectReason.NOT_NEWER:
                try:  # the same bundle as the active one (e.g. after a restart): not news, but acked
                    b2 = self._verify(data, active_version=None)
                    if b2.bundle_id == current.bundle_id:
                        self._send_ack(digest, True, (b2.bundle_id, b2.version, b2.kind), None,
                                       f"already active: {current.describe()}")
                        return False
                except BundleRejected:
                    pass
            return self._reject(None, e.reason, e.detail, source, claimed=read_claim(data).ident, digest=digest)
        try:
            cand = self._candidate(b)
        except BundleRejected as e:
            return self._reject(b, e.reason, e.detail, source, digest=digest)
        except ValueError as e:
            return self._reject(b, SMOKE_FAILED, str(e), source, digest=digest)
        try:
            smoke_test(cand, self._last_crops())
        except Exception as e:  # noqa: BLE001 - any failure of the candidate is a smoke failure
            return self._reject(b, SMOKE_FAILED, f"{type(e).__name__}: {e}", source, digest=digest)
        if not self.slot.install(cand):
            log.warning("a frame was still in flight on the old bundle after 5 s")
        self.persist(b)
        self.stats.swap(True)
        log.info("swapped to %s%s (from %s)", cand.describe(), " [rollback]" if b.manifest.get("rollback") else "",
                 source or "?")
        self._send_ack(digest, True, (b.bundle_id, b.version, b.kind), None, f"active: {cand.describe()}")
        return True

    def _reject(self, b: Bundle | None, reason: RejectReason | str, detail: str, source: str = "",
                claimed: Ident = (None, None, None), digest: str | None = None) -> bool:
        """Count, log once per reason, ack; ``claimed`` is what an unverified manifest says.

        With ``digest`` (the bytes were decided on, not merely queued) the decision is remembered.
        """
        wire = RejectReason(reason).value  # a plain string from here on: counters and the wire
        self.stats.swap(False, wire)
        self.stats.log_once(f"bundle_{wire}", "rejected a bundle from %s (%s): %s; still serving %s",
                            source or "?", wire, detail, self.slot.active.describe())
        ident: Ident = (b.bundle_id, b.version, b.kind) if b else claimed
        if digest is None:
            self._ack(False, *ident, wire, detail)
        else:
            self._send_ack(digest, False, ident, wire, detail)
        return False


__all__ = ["BundleManager", "Claim", "read_claim", "smoke_test", "SMOKE_FAILED", "ACTIVE_FILE"]
