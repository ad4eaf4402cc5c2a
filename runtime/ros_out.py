"""Affordances out to ROS 2: ``vision_msgs/msg/Detection2DArray`` through rmw_zenoh (optional, ``ros`` extra).

One array per affordance message (per frame): one detection per crop with its box (centre and
size in pixels) and the object id as ``id``, one hypothesis per affordance with its name as
``class_id`` and the calibrated η as ``score``; the header carries the frame's stamp and the
input's frame id (a ROS input's own, else the camera name). RViz, Foxglove and any ROS 2
node read it without our JSON. Configured as ``[[ros.topics]]`` entries of that type
(``camera = ""``: every camera); see docs/runtime.md. The key, the type hash and the 33-byte
attachment are rmw_zenoh's (docs/design.md §6), and liveliness tokens make the topic appear in
``ros2 topic list`` and graph-based tools.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from . import ros

log = logging.getLogger("a4d_edge.runtime")

NODE_NAME = "a4d_edge_runtime"
DEFAULT_QOS = "::,10:,:,:,,"  # rmw_zenoh's encoding of the default QoS (reliable, volatile, keep last 10)
ADMIN = "@ros2_lv"
ErrorFn = Callable[[str, str, str | None], None]


def _mangle(name: str) -> str:
    return "%" if not name or name == "/" else name.replace("/", "%")


def _time(stamp_ns: int) -> Any:
    T = ros.typestore().types
    return T["builtin_interfaces/msg/Time"](sec=int(stamp_ns) // 1_000_000_000, nanosec=int(stamp_ns) % 1_000_000_000)


def detections(msg: Mapping[str, Any], frame_id: str) -> Any:
    """An ``a4d.affordance/v1`` message → a rosbags ``vision_msgs/msg/Detection2DArray``."""
    import numpy as np

    T = ros.typestore().types
    Header = T["std_msgs/msg/Header"]
    header = Header(stamp=_time(msg["stamp_ns"]), frame_id=frame_id)
    pose = T["geometry_msgs/msg/PoseWithCovariance"](
        pose=T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.0, y=0.0, z=0.0),
                                         orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        covariance=np.zeros(36, np.float64))
    out = []
    for crop in msg["crops"]:
        x0, y0, x1, y1 = (float(v) for v in crop["box"])
        bbox = T["vision_msgs/msg/BoundingBox2D"](
            center=T["vision_msgs/msg/Pose2D"](position=T["vision_msgs/msg/Point2D"](x=(x0 + x1) / 2, y=(y0 + y1) / 2),
                                               theta=0.0),
            size_x=x1 - x0, size_y=y1 - y0)
        results = [T["vision_msgs/msg/ObjectHypothesisWithPose"](
            hypothesis=T["vision_msgs/msg/ObjectHypothesis"](class_id=str(name), score=float(p)), pose=pose)
            for name, p in zip(msg["names"], crop["prob"], strict=True)]
        oid = crop.get("object_id")
        out.append(T["vision_msgs/msg/Detection2D"](header=header, results=results, bbox=bbox,
                                                     id="" if oid is None else str(oid)))
    return T[ros.DETECTIONS](header=header, detections=out)


def serialize(msg: Mapping[str, Any], frame_id: str) -> bytes:
    """CDR bytes of :func:`detections`."""
    return bytes(ros.typestore().serialize_cdr(detections(msg, frame_id), ros.DETECTIONS))


class _Publisher:
    def __init__(self, session: Any, domain: int, topic: str, type_hash: str, node_id: int, entity_id: int) -> None:
        self.topic = "/" + topic.strip("/")
        self.key = ros.topic_key(domain, self.topic, ros.DETECTIONS, type_hash)
        self.pub = session.declare_publisher(self.key)
        self.gid = os.urandom(16)
        self.seq = 0
        self._lock = threading.Lock()
        zid = str(session.info.zid())
        self.token = session.liveliness().declare_token(
            f"{ADMIN}/{domain}/{zid}/{node_id}/{entity_id}/MP/%/%/{NODE_NAME}/{_mangle(self.topic)}/"
            f"{ros.dds_type(ros.DETECTIONS)}/{type_hash}/{DEFAULT_QOS}")

    def put(self, data: bytes) -> None:
        with self._lock:  # several camera workers may share one topic
            self.seq += 1
            att = ros.pack_attachment(self.seq, time.time_ns(), self.gid)
            self.pub.put(data, attachment=att)


class RosOut:
    """The Detection2DArray publishers of one runtime; :meth:`publish` is called once per frame."""

    def __init__(self, session: Any, domain: int, topics: list[Any], on_error: ErrorFn) -> None:
        self.on_error = on_error
        type_hash = ros.type_hash(ros.DETECTIONS)
        zid = str(session.info.zid())
        self._node_token = session.liveliness().declare_token(
            f"{ADMIN}/{domain}/{zid}/0/0/NN/%/%/{NODE_NAME}")
        # camera name ("" = every camera) → publishers
        self.by_camera: dict[str, list[_Publisher]] = {}
        for i, t in enumerate(topics, 1):
            p = _Publisher(session, domain, t.topic, type_hash, 0, i)
            self.by_camera.setdefault(t.camera, []).append(p)
            log.info("ROS 2 out: %s (%s) on key %s for %s", p.topic, ros.DETECTIONS, p.key,
                     f"camera {t.camera}" if t.camera else "every camera")

    @classmethod
    def declare(cls, session: Any, ros_cfg: Any, on_error: ErrorFn) -> RosOut | None:
        """Publishers for the ``[[ros.topics]]`` of type Detection2DArray, or None if there are none."""
        topics = ros.output_topics(ros_cfg.topics)
        return cls(session, int(ros_cfg.domain), topics, on_error) if topics else None

    def publish(self, msg: Mapping[str, Any]) -> None:
        """Publish one affordance message's results; a failure is counted, never raised."""
        cam = str(msg["camera"])
        pubs = self.by_camera.get(cam, []) + self.by_camera.get("", [])
        if not pubs:
            return
        try:
            frame_id = (ros.frame_id_for(cam, msg.get("seq"), int(msg["stamp_ns"])) if msg.get("source") == "ros"
                        else None) or cam
            data = serialize(msg, frame_id)
            for p in pubs:
                p.put(data)
        except Exception as e:  # noqa: BLE001 - the JSON message is out already; ROS is an extra
            self.on_error("ros_publish_failed", f"{type(e).__name__}: {e}", cam)
