"""Forward uncertain crops (and a random share of confident ones) to discovery without ever slowing inference.

The camera worker only does O(window) work here (token bucket, a bounded hash of the crop,
identity keys and cosines against a short window of recent crops) and a non-blocking put
into a bounded queue; JPEG encoding and the Zenoh put happen on this module's own thread.
Every drop is counted by cause: ``rate_limited``, ``duplicate``, ``queue_full``,
``encode_failed``, ``publish_failed`` (the attachment failed its schema), ``undelivered``.

A crop with nowhere to go — no subscriber matches its camera's uncertain key (the peer or the
router is down), or the put raised — is not lost silently: it is counted (status
``uncertain.undelivered``) and held, the newest ``keep_undelivered`` per camera as encoded
JPEG + attachment, until the route is back (:meth:`UncertainForwarder.route_back`, called
from the publisher's matching listener, or the next crop of that camera finds a route); then
the held crops go out first, oldest first. A held crop pushed out by a newer one is dropped
as ``undelivered``. So every crop taken into the queue ends in ``sent``, in
``dropped_by_cause`` or, for now, in ``undelivered.held``.

Duplicates are decided by what identifies an object (:class:`Dedup`): the detector's object
id when the crop has one, else the crop's pixels (a hash), and embedding cosine only with a
threshold validated on the model (``a4d.dedup_cosine`` in the graph's metadata, written by
the export) or set explicitly in ``limits.dedup_threshold``.

Audit crops (``reason = "audit"``) are a random share (``limits.audit_fraction``) of the crops
whose every affordance is decided: an unbiased sample for the discovery peer. They have their
own token bucket, their own identity-only dedup (an embedding rule would bias the sample) and
may fill at most half of the queue, so they never take budget or room from uncertain crops.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import json
import logging
import math
import queue
import random
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from a4d_edge import schema
from a4d_edge.contract import META_DEDUP_COSINE

from .status import Stats
from .workers import stop_worker

Clock = Callable[[], float]
# publish(camera, jpeg bytes, attachment bytes)
PublishFn = Callable[[str, bytes, bytes], None]
# route(camera): does a subscriber match this camera's uncertain key now?
RouteFn = Callable[[str], bool]

log = logging.getLogger("a4d_edge.runtime.forward")


class TokenBucket:
    def __init__(self, rate: float, burst: int, clock: Clock = time.monotonic):
        self.rate = float(rate)
        self.burst = float(max(burst, 0))
        self.tokens = self.burst
        self.clock = clock
        self.t = clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


HASH_MAX_PIXELS = 1 << 16  # a larger crop is hashed on a fixed grid of at most this many pixels


def crop_hash(crop: np.ndarray) -> bytes:
    """sha256 of a crop's shape and pixels: equal only for bit-identical crops (no false merges).

    A crop over :data:`HASH_MAX_PIXELS` is hashed on a fixed pixel grid of at most that many
    pixels, so the cost on the camera worker stays bounded (~0.1 ms) for any crop size.
    """
    a = np.asarray(crop)
    h, w = (a.shape[0], a.shape[1]) if a.ndim >= 2 else (a.size, 1)
    step = max(1, math.ceil(math.sqrt(h * w / HASH_MAX_PIXELS)))
    d = hashlib.sha256(repr(a.shape).encode())
    d.update(np.ascontiguousarray(a[::step, ::step] if step > 1 else a).tobytes())
    return d.digest()[:16]


def identity_key(camera: object, object_id: object, crop: np.ndarray | None) -> tuple[str, ...] | None:
    """What identifies the object in a crop: the detector's id (per camera), else the crop's pixels."""
    if object_id is not None and not isinstance(object_id, bool) and str(object_id) != "":
        return ("id", str(camera), str(object_id))
    if crop is not None:
        return ("px", crop_hash(crop).hex())
    return None


def graph_dedup_cosine(meta: Mapping[str, str] | None) -> float | None:
    """The graph's validated embedding-dedup threshold (``a4d.dedup_cosine``); None: absent or malformed."""
    if not meta:
        return None
    try:
        v = float(meta[META_DEDUP_COSINE])
    except (KeyError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) and 0.0 < v <= 1.0 else None


@dataclass
class _Seen:
    t: float
    key: tuple[str, ...] | None
    encoder: str
    emb: np.ndarray | None  # unit embedding
    tag: object = None  # the caller's (bench dedup: the true object)


class Dedup:
    """Was this object forwarded in the last ``window_s`` seconds?

    A crop is a duplicate of a recent one with the same identity key (the detector's object
    id on the same camera, else the crop's pixel hash, :func:`identity_key`). A crop *with*
    an object id is decided by its id alone: different ids are different objects, however
    close their embeddings. A crop without one is also a duplicate when its embedding's
    cosine to a recent crop's of the same encoder reaches the threshold: ``threshold`` when
    given (``0`` = never by embedding), else the ``graph_cosine`` the caller passes (the
    model's validated ``a4d.dedup_cosine``), else never — an unvalidated cosine merges
    different objects on a collapsed embedding.
    """

    def __init__(self, window_s: float, threshold: float | None, max_items: int = 256, clock: Clock = time.monotonic):
        self.window_s = window_s
        self.threshold = threshold
        self.clock = clock
        self._items: collections.deque[_Seen] = collections.deque(maxlen=max(1, max_items))

    def cosine(self, graph_cosine: float | None = None) -> float | None:
        """The embedding threshold in force (None: embedding dedup is off)."""
        t = self.threshold if self.threshold is not None else graph_cosine
        return t if t is not None and 0.0 < t <= 1.0 else None

    def _expire(self, now: float) -> None:
        while self._items and now - self._items[0].t > self.window_s:
            self._items.popleft()

    def remembers(self) -> bool:
        """Whether any crop of the last ``window_s`` is remembered (none: nothing can match)."""
        self._expire(self.clock())
        return bool(self._items)

    @staticmethod
    def _unit(emb: np.ndarray | None) -> np.ndarray | None:
        if emb is None:
            return None
        e = np.asarray(emb, np.float32).ravel()
        n = float(np.linalg.norm(e))
        if e.size == 0 or not np.isfinite(n) or n == 0:
            return None
        return e / n

    def match(self, emb: np.ndarray | None, key: tuple[str, ...] | None = None, encoder: str = "",
              graph_cosine: float | None = None) -> str | None:
        """Why this crop is a duplicate (``object_id``, ``image_hash``, ``embedding``), or None. Records nothing."""
        found = self.match_item(emb, key, encoder, graph_cosine)
        return None if found is None else found[0]

    def match_item(self, emb: np.ndarray | None, key: tuple[str, ...] | None = None, encoder: str = "",
                   graph_cosine: float | None = None) -> tuple[str, _Seen] | None:
        """:meth:`match` with the recent crop it matched (the most similar one for ``embedding``)."""
        self._expire(self.clock())
        if not self._items:
            return None
        if key is not None:
            same = next((it for it in self._items if it.key == key), None)
            if same is not None:
                return ("object_id" if key[0] == "id" else "image_hash"), same
            if key[0] == "id":
                return None
        thr = self.cosine(graph_cosine)
        e = None if thr is None else self._unit(emb)
        if thr is None or e is None:
            return None
        recent = [it for it in self._items if it.emb is not None and it.encoder == encoder and it.emb.shape == e.shape]
        if not recent:
            return None
        cos = np.stack([it.emb for it in recent if it.emb is not None]) @ e
        best = int(np.argmax(cos))
        return ("embedding", recent[best]) if float(cos[best]) >= thr else None

    def add(self, emb: np.ndarray | None, key: tuple[str, ...] | None = None, encoder: str = "",
            tag: object = None) -> None:
        now = self.clock()
        self._expire(now)
        self._items.append(_Seen(now, key, encoder, self._unit(emb), tag))

    def seen(self, emb: np.ndarray | None, key: tuple[str, ...] | None = None, encoder: str = "",
             graph_cosine: float | None = None) -> bool:
        """:meth:`match`, and record the crop when it is new."""
        if self.match(emb, key, encoder, graph_cosine) is not None:
            return True
        self.add(emb, key, encoder)
        return False


@dataclass
class UncertainItem:
    crop_rgb: np.ndarray  # the crop at source resolution (a copy: frames are reused)
    meta: dict[str, Any]  # the JSON attachment, already complete


@dataclass
class _Held:
    """A crop that could not be delivered, ready to send: JPEG bytes and attachment bytes."""

    jpeg: bytes
    attachment: bytes
    audit: bool


_WAKE = UncertainItem(np.zeros((0, 0, 3), np.uint8), {})  # queued by route_back: look at the held crops


class UncertainForwarder:
    def __init__(self, publish: PublishFn, stats: Stats, *, rate: float, burst: int, dedup_window_s: float,
                 dedup_threshold: float | None, dedup_max: int = 256, queue_size: int = 16, jpeg_quality: int = 90,
                 audit_fraction: float = 0.0, audit_rate: float = 0.0, audit_burst: int = 0,
                 audit_window_s: float = 600.0, audit_seed: int | None = None, route: RouteFn | None = None,
                 keep_undelivered: int = 4):
        self._publish = publish
        self._route = route  # None: always a route (a put that raises is still held)
        self.stats = stats
        self.keep_undelivered = max(0, int(keep_undelivered))
        stats.keep_undelivered = self.keep_undelivered
        self._held: dict[str, collections.deque[_Held]] = {}  # camera → oldest first; the drain thread only
        self._woken: set[str] = set()  # cameras whose route came back (under _lock)
        self.bucket = TokenBucket(rate, burst)
        self.dedup = Dedup(dedup_window_s, dedup_threshold, dedup_max)
        # audits: their own budget and an identity-only memory (no embedding rule: a random sample)
        self.audit_fraction = float(audit_fraction)
        self.audit_bucket = TokenBucket(audit_rate, audit_burst)
        self.audit_dedup = Dedup(audit_window_s, 0.0, dedup_max)
        self._rng = random.Random(audit_seed)
        size = max(1, queue_size)
        self._audit_room = max(1, size // 2)  # audits never fill more than half the queue
        self._q: queue.Queue[UncertainItem | None] = queue.Queue(maxsize=size)
        self._lock = threading.Lock()
        self.jpeg_quality = jpeg_quality
        self._thread = threading.Thread(target=self._drain, name="a4d-uncertain", daemon=True)
        self._stop = threading.Event()

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        stop_worker(self._stop, self._q, self._thread, 2.0)

    def route_back(self, camera: str) -> None:
        """A subscriber matches ``camera``'s uncertain key again: send its held crops (cheap, never blocks)."""
        with self._lock:
            self._woken.add(camera)
        with contextlib.suppress(queue.Full):  # a full queue: the drain thread is awake and looks after each crop
            self._q.put_nowait(_WAKE)

    def held(self, camera: str) -> int:
        """Crops held for ``camera`` now (undelivered, waiting for a route)."""
        return len(self._held.get(camera, ()))

    def draw_audits(self, confident: Sequence[int] | np.ndarray) -> list[int]:
        """Of a frame's confident crops (indices), those drawn for an audit: each with ``audit_fraction``."""
        if self.audit_fraction <= 0:
            return []
        with self._lock:
            return [int(i) for i in confident if self._rng.random() < self.audit_fraction]

    def offer(self, crop_rgb: np.ndarray, embedding: np.ndarray, meta: dict[str, Any], requested: bool = False,
              graph_cosine: float | None = None) -> bool:
        """Called from a camera worker: cheap, never blocks; True if queued.

        ``requested`` crops (a planner asked for the whole frame) skip dedup and the token
        bucket: the request itself is rate-limited and bounded in crops by the node. A
        ``meta["reason"] == "audit"`` crop goes through the audit budget and memory.
        ``graph_cosine``: the active graph's validated embedding threshold (None: none).
        """
        audit = not requested and meta.get("reason") == "audit"
        key = None
        encoder = str(meta.get("encoder", ""))
        dedup, bucket = (self.audit_dedup, self.audit_bucket) if audit else (self.dedup, self.bucket)
        if not requested:
            with self._lock:
                # the identity (a pixel hash without an object id, ~0.1 ms) is needed only against
                # remembered crops, or to remember this one once queued
                if dedup.remembers():
                    key = identity_key(meta.get("camera"), meta.get("object_id"), crop_rgb)
                rule = dedup.match(embedding, key, encoder, graph_cosine)
                if rule is not None:
                    self.stats.uncertain(False, "duplicate", audit=audit, rule=rule)
                    return False
                if audit and self._q.qsize() >= self._audit_room:
                    self.stats.uncertain(False, "queue_full", audit=True)
                    return False
                if not bucket.take():
                    self.stats.uncertain(False, "rate_limited", audit=audit)
                    return False
        try:
            self._q.put_nowait(UncertainItem(np.ascontiguousarray(crop_rgb).copy(), meta))
        except queue.Full:
            self.stats.uncertain(False, "queue_full", audit=audit)
            return False
        if not requested:  # remembered once queued: a crop dropped for its budget may come again
            if key is None:
                key = identity_key(meta.get("camera"), meta.get("object_id"), crop_rgb)
            with self._lock:
                dedup.add(embedding, key, encoder)
        return True

    def _drain(self) -> None:
        while not self._stop.is_set():
            item = self._q.get()
            if item is None:
                break
            if item is not _WAKE:
                self._forward(item)
            with self._lock:
                woken, self._woken = self._woken, set()
            for cam in woken:
                self._flush(cam)

    def _forward(self, item: UncertainItem) -> None:
        audit = item.meta.get("reason") == "audit"
        try:
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(item.crop_rgb, cv2.COLOR_RGB2BGR),
                                    [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if not ok:
                raise ValueError("cv2.imencode returned False")
        except Exception as e:  # noqa: BLE001 - a crop we cannot encode is dropped, counted
            self.stats.uncertain(False, "encode_failed", audit=audit)
            self.stats.log_once("uncertain_encode_failed", "could not encode an uncertain crop: %s", e)
            return
        try:
            schema.validate(schema.UNCERTAIN, item.meta)
            held = _Held(jpeg.tobytes(), json.dumps(item.meta).encode(), audit)
        except Exception as e:  # noqa: BLE001 - a bug: an attachment that fails its schema is never sent
            self.stats.uncertain(False, "publish_failed", audit=audit)
            self.stats.log_once("uncertain_publish_failed", "could not publish an uncertain crop: %s", e)
            return
        cam = str(item.meta["camera"])
        if not self._has_route(cam):
            self._hold(cam, held, "no_route")
            return
        if not self._flush(cam):  # the held crops first; one that fails again keeps the new one waiting too
            self._hold(cam, held, "no_route" if not self._has_route(cam) else "put_failed")
            return
        if self._put(cam, held):
            self.stats.uncertain(True, audit=audit)
        else:
            self._hold(cam, held, "put_failed")

    def _has_route(self, cam: str) -> bool:
        if self._route is None:
            return True
        try:
            return bool(self._route(cam))
        except Exception:  # noqa: BLE001 - the session may be closing: no route
            return False

    def _put(self, cam: str, held: _Held) -> bool:
        try:
            self._publish(cam, held.jpeg, held.attachment)
            return True
        except Exception as e:  # noqa: BLE001 - the session may be closing
            self.stats.log_once("uncertain_put_failed", "could not put an uncertain crop (held): %s", e)
            return False

    def _hold(self, cam: str, held: _Held, cause: str) -> None:
        """Keep ``held`` as the camera's newest undelivered crop, pushing out its oldest beyond the bound."""
        self.stats.undelivered_held_crop(cam, cause)
        q = self._held.setdefault(cam, collections.deque())
        q.append(held)
        while len(q) > self.keep_undelivered:
            self.stats.undelivered_evicted_crop(cam, q.popleft().audit)

    def _flush(self, cam: str) -> bool:
        """Send ``cam``'s held crops, oldest first, while it has a route; True when none is left."""
        q = self._held.get(cam)
        while q:
            if not self._has_route(cam) or not self._put(cam, q[0]):
                return False
            self.stats.undelivered_resent_crop(cam, q.popleft().audit)
        return True
