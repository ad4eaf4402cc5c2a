"""Where served frames go: :class:`FrameSink`, the :class:`SinkChain`, and the built-in sinks.

Every served frame (:class:`~.served.ServedFrame`) is handed to each sink of the chain in
turn, on the camera's worker. A sink that raises is logged (once per kind, then counted
only) and counted in status as ``output_failed``; the sinks after it still get the frame.
Built in, in this order: :class:`AffordanceJsonSink` (``a4d.affordance/v1`` on
``a4d/<robot>/affordance/<camera>``), :class:`RosDetectionsSink` (``vision_msgs``
Detection2DArray, when configured) and :class:`UncertainCropSink` (crops to discovery).
More are added with :meth:`RuntimeNode.add_sink <..node.RuntimeNode.add_sink>`.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import zenoh

from a4d_edge.preprocess import clamp_box

from .. import messages as M
from ..forward import UncertainForwarder, graph_dedup_cosine
from ..status import Stats
from .discovery_requests import DiscoveryRequests
from .served import ServedFrame

log = logging.getLogger("a4d_edge.runtime")


class FrameSink(Protocol):
    """One output of served frames. ``serve`` runs on the camera's worker: keep it short, never block."""

    name: str  # named in logs and error details

    def serve(self, served: ServedFrame) -> None:
        """Send, store or forward one served frame; raising is counted, the other sinks still run."""


class SinkChain:
    """The sinks of one runtime, each frame to each of them, one sink's failure isolated from the others."""

    def __init__(self, stats: Stats):
        self.stats = stats
        self._sinks: tuple[FrameSink, ...] = ()
        self._lock = threading.Lock()

    def add(self, sink: FrameSink) -> None:
        """Append a sink; safe while frames are served (from the next frame on)."""
        with self._lock:
            self._sinks = (*self._sinks, sink)

    @property
    def sinks(self) -> tuple[FrameSink, ...]:
        return self._sinks

    def serve(self, served: ServedFrame) -> None:
        for sink in self._sinks:
            try:
                sink.serve(served)
            except Exception as e:  # noqa: BLE001 - one output's failure never costs the others
                log.debug("sink %s", getattr(sink, "name", sink), exc_info=True)
                self.stats.error("output_failed", f"sink {getattr(sink, 'name', type(sink).__name__)}: "
                                 f"{type(e).__name__}: {e}", served.camera)


class AffordanceJsonSink:
    """The ``a4d.affordance/v1`` message of each frame on its camera's affordance key.

    The frame is counted as served before this sink runs (so whoever receives the message and
    then asks for status sees it); a put that fails moves it to ``publish_failed``.
    """

    name = "affordance"

    def __init__(self, stats: Stats):
        self.stats = stats
        self._pubs: dict[str, zenoh.Publisher] = {}

    def declare(self, session: zenoh.Session, robot: str, camera: str) -> None:
        # not express: an express message goes out in a transmission batch of its own; with both cores
        # busy, back-to-back frames lost served messages (test_pipeline's source test: 1 of 6 runs
        # express, 0 of 10 batched), most likely Zenoh dropping puts on a full transmission queue
        self._pubs[camera] = session.declare_publisher(M.affordance_key(robot, camera))

    def serve(self, served: ServedFrame) -> None:
        payload = json.dumps(served.message).encode()
        try:
            self._pubs[served.camera].put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - the session may be closing: refused after all, counted once
            self.stats.frame_unserved(served.camera, "publish_failed", f"{type(e).__name__}: {e}")


class RosDetectionsSink:
    """The frame's results as ``vision_msgs/msg/Detection2DArray`` (:mod:`..ros_out`)."""

    name = "ros_detections"

    def __init__(self, ros_out: Any):  # a runtime.ros_out.RosOut (the ros extra is optional)
        self.ros_out = ros_out

    def serve(self, served: ServedFrame) -> None:
        self.ros_out.publish(served.message)


class UncertainCropSink:
    """Crops to discovery (:class:`~..forward.UncertainForwarder`): the uncertain ones, every crop of
    a requested frame, and a random share of confident ones as audits."""

    name = "uncertain_crops"

    def __init__(self, robot: str, forwarder: UncertainForwarder, requests: DiscoveryRequests, stats: Stats,
                 max_crops: int):
        self.robot = robot
        self.forwarder = forwarder
        self.requests = requests
        self.stats = stats
        self.max_crops = max_crops

    def serve(self, served: ServedFrame) -> None:
        out: Mapping[str, np.ndarray] | None = served.outputs
        if out is None:
            return
        cam, frame, boxes, active = served.camera, served.frame, served.crops, served.active
        # the message's rows (Python lists of the same outputs): no array work per frame
        rows: list[dict[str, Any]] = served.message["crops"]
        requested, req_task = self.requests.take(cam)
        audits: list[int] = []  # confident crops drawn for an audit (reason "audit")
        if requested:
            chosen = list(range(min(len(boxes), self.max_crops)))
            self.stats.request("served")
        else:
            unsure = [any(row["uncertain"]) for row in rows]
            chosen = [i for i, u in enumerate(unsure) if u]
            audits = self.forwarder.draw_audits([i for i, u in enumerate(unsure) if not u])
        if not chosen and not audits:
            return
        task = req_task if req_task is not None else served.task
        cosine = graph_dedup_cosine(getattr(active.engine, "metadata", None))
        for i, reason in [(i, "requested" if requested else "uncertain") for i in chosen] + \
                [(i, "audit") for i in audits]:
            box, oid, label = boxes[i]
            x0, y0, x1, y1 = box if frame.scale == 1 else clamp_box(frame.in_image(box), frame.image.shape[1],
                                                                      frame.image.shape[0])
            meta = M.uncertain_meta(robot=self.robot, camera=cam, seq=served.seq, stamp_ns=frame.stamp_ns, box=box,
                                    object_id=oid, detector_label=label, task=task, active=active,
                                    prob=rows[i]["prob"], unc=rows[i]["uncertain"], embedding=out["embedding"][i],
                                    reason=reason)
            self.forwarder.offer(frame.image[y0:y1, x0:x1], out["embedding"][i], meta, requested=requested,
                                 graph_cosine=cosine)


__all__ = ["FrameSink", "SinkChain", "AffordanceJsonSink", "RosDetectionsSink", "UncertainCropSink"]
