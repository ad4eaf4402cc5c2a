"""Detector ROIs, matched to frames by seq with a bounded wait.

ROI messages are small JSON, so they are parsed in the Zenoh callback (bounded by the
payload limit) and kept in a small per-camera table by seq; the camera worker waits on
a condition for its frame's seq. A frame waits only once a detector has been heard on
that camera: without one it goes straight to the fixed crop or the whole frame.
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
from a4d_edge.errors import InputRejected
from a4d_edge.preprocess import clamp_box


@dataclass(frozen=True)
class RoiSet:
    seq: int
    boxes: list[list[float]]
    object_ids: list[Any]
    labels: list[str | None]
    task: str | None


def parse_rois(data: bytes, max_bytes: int, max_rois: int) -> RoiSet:
    if len(data) > max_bytes:
        raise InputRejected("payload_too_large", f"ROI message of {len(data)} bytes is over the limit")
    try:
        msg = json.loads(data)
    except (ValueError, UnicodeDecodeError):
        raise InputRejected("bad_rois", f"ROI message of {len(data)} bytes is not JSON") from None
    try:
        schema.validate(schema.ROIS, msg)
    except schema.SchemaError as e:
        raise InputRejected("bad_rois", str(e)) from None
    boxes = msg["boxes"]
    if len(boxes) > max_rois:
        raise InputRejected("bad_rois", f"{len(boxes)} boxes is over the limit of {max_rois}")
    n = len(boxes)
    ids = msg.get("object_ids") or [None] * n
    labels = msg.get("labels") or [None] * n
    return RoiSet(seq=msg["seq"], boxes=boxes, object_ids=list(ids), labels=list(labels), task=msg.get("task"))


class RoiBoard:
    """ROI sets of one camera by seq, newest ``capacity`` kept."""

    def __init__(self, capacity: int = 64):
        self.capacity = capacity
        self._sets: collections.OrderedDict[int, RoiSet] = collections.OrderedDict()
        self._cond = threading.Condition()
        self.detector_seen = False

    def heard(self) -> None:
        """A detector publishes on this camera (even a malformed message says so)."""
        self.detector_seen = True

    def put(self, rois: RoiSet) -> None:
        with self._cond:
            self.detector_seen = True
            self._sets[rois.seq] = rois
            self._sets.move_to_end(rois.seq)
            while len(self._sets) > self.capacity:
                self._sets.popitem(last=False)
            self._cond.notify_all()

    def wait_for(self, seq: int | None, timeout_s: float) -> RoiSet | None:
        """The ROI set of frame ``seq``, waiting up to ``timeout_s`` if a detector exists."""
        if seq is None:
            return None
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                hit = self._sets.pop(seq, None)
                if hit is not None:
                    return hit
                left = deadline - time.monotonic()
                if not self.detector_seen or left <= 0:
                    return None
                self._cond.wait(left)


# (box clamped to the image, object_id, detector_label)
Crop = tuple[list[int], Any, str | None]


def crop_boxes(rois: RoiSet | None, fixed_crop: Sequence[float] | None, width: int, height: int,
               on_bad_box: Callable[[str], None]) -> tuple[str, list[Crop]]:
    """→ (mode, [(box, object_id, detector_label)]) with boxes clamped to the image.

    A box that is malformed or outside the image is reported through ``on_bad_box`` and
    skipped; the other boxes of the frame are still served.
    """
    if rois is not None:
        out: list[Crop] = []
        for box, oid, label in zip(rois.boxes, rois.object_ids, rois.labels, strict=True):  # parse_rois checks lengths
            try:
                out.append((list(clamp_box(box, width, height)), oid, label))
            except (ValueError, TypeError) as e:
                on_bad_box(str(e))
        return "detector", out
    if fixed_crop is not None:
        try:
            return "crop", [(list(clamp_box(fixed_crop, width, height)), None, None)]
        except ValueError as e:
            on_bad_box(f"configured crop: {e}")
    return "frame", [([0, 0, width, height], None, None)]
