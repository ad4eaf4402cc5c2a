"""A camera's inbox (ROI messages in order, the newest frame), and ROIs matched to frames by seq.

A camera's frame sources (:mod:`.pipeline.sources`) and its ROI subscriber put what they
receive into one :class:`CameraInbox`, still encoded, from their own threads (for Zenoh its
receive thread, ``indirect=False`` callbacks: nothing but a lock and an append there), so
the inbox holds them in the order they arrived. The camera worker takes
the frame together with every ROI message that arrived before it, and parses those ROIs
itself before it serves the frame: a frame never overtakes the ROIs published before it.
ROIs arriving after their frame are still waited for, up to ``limits.roi_wait_ms``, once
a detector has been heard on that camera; without one a frame goes straight to the fixed
crop or the whole frame.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from a4d_edge import schema
from a4d_edge.errors import InputKind, InputRejected, UserInputError
from a4d_edge.preprocess import clamp_box

from .intake import EncodedFrame
from .status import Stats


@dataclass(frozen=True)
class RoiSet:
    seq: int
    boxes: list[list[float]]
    object_ids: list[Any]
    labels: list[str | None]
    task: str | None


def parse_rois(data: bytes, max_bytes: int, max_rois: int) -> RoiSet:
    if len(data) > max_bytes:
        raise InputRejected(InputKind.ROIS_TOO_LARGE,
                            f"ROI message of {len(data)} bytes is over the {max_bytes}-byte limit")
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        raise InputRejected(InputKind.BAD_ROIS, f"ROI message of {len(data)} bytes is not JSON") from None
    except RecursionError:
        raise InputRejected(InputKind.BAD_ROIS, f"ROI message of {len(data)} bytes is nested too deeply") from None
    try:
        schema.validate(schema.ROIS, msg)
    except schema.SchemaError as e:
        raise InputRejected(InputKind.BAD_ROIS, str(e)) from None
    boxes = msg["boxes"]
    if len(boxes) > max_rois:
        raise InputRejected(InputKind.BAD_ROIS, f"{len(boxes)} boxes is over the limit of {max_rois}")
    n = len(boxes)
    ids = msg.get("object_ids") or [None] * n
    labels = msg.get("labels") or [None] * n
    return RoiSet(seq=msg["seq"], boxes=boxes, object_ids=list(ids), labels=list(labels), task=msg.get("task"))


# What a frame slot holds: a frame as its source received it, decoded by the camera's worker.
FrameItem = EncodedFrame
# An ROI message as queued: its bytes, or why it was refused unread (too large to copy).
RoiItem = bytes | InputRejected


class CameraInbox:
    """ROI messages in arrival order and the newest frame; filled by the camera's sources, emptied by one worker.

    A frame that replaces one the worker has not taken yet is counted as ``stale_skipped``
    right here (``Stats.frame_received``), so the count is exact whatever the frames' seq.
    """

    def __init__(self, camera: str, stats: Stats, roi_capacity: int = 64):
        self.camera = camera
        self.stats = stats
        self.roi_capacity = max(1, roi_capacity)
        self._cond = threading.Condition()
        self._frame: FrameItem | None = None
        self._rois: collections.deque[RoiItem] = collections.deque()
        self._closed = False

    def put_frame(self, item: FrameItem) -> None:
        """From a subscriber callback: the newest frame wins the one slot."""
        with self._cond:
            replaced = self._frame is not None
            self._frame = item
            self.stats.frame_received(self.camera, replaced)
            self._cond.notify_all()

    def put_rois(self, data: RoiItem) -> None:
        """From the ROI subscriber's callback: queued in order (the oldest dropped, counted, when full)."""
        dropped = False
        with self._cond:
            if len(self._rois) >= self.roi_capacity:
                self._rois.popleft()
                dropped = True
            self._rois.append(data)
            self.stats.rois_received(self.camera)
            self._cond.notify_all()
        if dropped:
            self.stats.error("roi_queue_full", f"{self.roi_capacity} ROI messages waiting; dropped the oldest",
                             self.camera)

    def take(self, timeout_s: float) -> tuple[FrameItem | None, list[RoiItem]]:
        """Wait up to ``timeout_s`` for anything; → (the frame or None, the ROI messages before it, in order)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is None and not self._rois and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            frame, self._frame = self._frame, None
            rois = list(self._rois)
            self._rois.clear()
            if frame is not None:  # a source pacing itself (wait_slot_free) may put the next one
                self._cond.notify_all()
        return frame, rois

    def wait_slot_free(self, timeout_s: float) -> bool:
        """For a source that must not replace frames: wait up to ``timeout_s`` until the worker
        has taken the frame in the slot; False on timeout or once the inbox is closed."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._frame is not None and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return not self._closed

    def wait_rois(self, timeout_s: float) -> list[RoiItem]:
        """ROI messages that arrive within ``timeout_s`` (a frame that arrives meanwhile stays in its slot)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._rois and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            rois = list(self._rois)
            self._rois.clear()
        return rois

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed


class RoiBoard:
    """ROI sets of one camera by seq, newest ``capacity`` kept (used by that camera's worker only)."""

    def __init__(self, capacity: int = 64):
        self.capacity = capacity
        self._sets: collections.OrderedDict[int, RoiSet] = collections.OrderedDict()
        self.detector_seen = False

    def heard(self) -> None:
        """A detector publishes on this camera (even a malformed message says so)."""
        self.detector_seen = True

    def put(self, rois: RoiSet) -> None:
        self.detector_seen = True
        self._sets[rois.seq] = rois
        self._sets.move_to_end(rois.seq)
        while len(self._sets) > self.capacity:
            self._sets.popitem(last=False)

    def peek(self, seq: int | None) -> RoiSet | None:
        """The ROI set of frame ``seq`` if it is here already (left in place for :meth:`wait_for`)."""
        return None if seq is None else self._sets.get(seq)

    def wait_for(self, seq: int | None, timeout_s: float,
                 more: Callable[[float], Sequence[RoiSet]] | None = None) -> RoiSet | None:
        """The ROI set of frame ``seq``; if a detector exists and it is not here yet, ``more(seconds)``
        is asked for newly arrived sets until ``timeout_s`` has passed."""
        if seq is None:
            return None
        deadline = time.monotonic() + timeout_s
        while True:
            hit = self._sets.pop(seq, None)
            if hit is not None:
                return hit
            left = deadline - time.monotonic()
            if not self.detector_seen or left <= 0 or more is None:
                return None
            for r in more(left):
                self.put(r)


# (box clamped to the image, object_id, detector_label)
Crop = tuple[list[int], Any, str | None]
# on_bad_box(kind, detail): one box skipped, the rest of the frame still served
BadBox = Callable[[str, str], None]


def crop_boxes(rois: RoiSet | None, fixed_crop: Sequence[float] | None, width: int, height: int,
               on_bad_box: BadBox, min_side: int = 2) -> tuple[str, list[Crop]]:
    """→ (mode, [(box, object_id, detector_label)]) with boxes clamped to the image.

    A box that is malformed or outside the image (``bad_roi_box``) or smaller than
    ``min_side`` pixels on a side after clamping (``roi_too_small``) is reported through
    ``on_bad_box`` and skipped; the other boxes of the frame are still served.
    """
    if rois is not None:
        out: list[Crop] = []
        for box, oid, label in zip(rois.boxes, rois.object_ids, rois.labels, strict=True):  # parse_rois checks lengths
            try:
                clamped = list(clamp_box(box, width, height))
            except (ValueError, TypeError) as e:
                on_bad_box("bad_roi_box", str(e))
                continue
            if min(clamped[2] - clamped[0], clamped[3] - clamped[1]) < min_side:
                on_bad_box("roi_too_small", f"box {box} is {clamped[2] - clamped[0]}x{clamped[3] - clamped[1]} px "
                           f"in the {width}x{height} image, under the {min_side} px minimum side")
                continue
            out.append((clamped, oid, label))
        return "detector", out
    if fixed_crop is not None:
        try:
            return "crop", [(list(clamp_box(fixed_crop, width, height)), None, None)]
        except UserInputError as e:
            on_bad_box("bad_roi_box", f"configured crop: {e}")
    return "frame", [([0, 0, width, height], None, None)]


REDUCED_SCALES = (8, 4, 2)  # what libjpeg can decode directly, largest first


def reduced_scale(boxes: Sequence[Sequence[int]], size: int, scales: Sequence[int] = REDUCED_SCALES) -> int:
    """The largest decode scale at which every box still covers a ``size`` × ``size`` model input.

    Each box side shrinks by the scale, and the crop is then resized to the model input; as
    long as its shorter side is still at least ``size`` the resize only shrinks, so the model
    sees nearly the pixels a full decode gives. 1 (full decode) when a box is smaller, or
    when there is no box at all.
    """
    if not boxes:
        return 1
    short = min(min(int(b[2]) - int(b[0]), int(b[3]) - int(b[1])) for b in boxes)
    for f in scales:
        if short >= size * f:
            return int(f)
    return 1
