"""ROS 2 topics through rmw_zenoh (optional; needs the ``ros`` extra, ``rosbags``): camera images in,
``vision_msgs/msg/Detection2DArray`` out (:mod:`a4d_edge.runtime.ros_out`).

rmw_zenoh publishes a topic on the key ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>``
with CDR payloads and a 33-byte attachment ``<qqB16s`` (sequence number, source
timestamp in ns, 16, publisher gid). We subscribe with ``*`` in place of the hash, so a
distro whose type hash differs still matches (the CDR layout of ``sensor_msgs/Image``
and ``CompressedImage`` is the same in every ROS 2 distro). CDR is decoded with rosbags;
rosbags is imported only when a ROS topic is configured, so the lean install never needs it.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from a4d_edge.errors import ConfigError, InputKind, InputRejected

from .intake import Frame, FrameLimits, check_size, decode_payload

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
TYPES = (IMAGE, COMPRESSED)  # inputs
DETECTIONS = "vision_msgs/msg/Detection2DArray"
OUTPUT_TYPES = (DETECTIONS,)
ATTACHMENT = struct.Struct("<qqB16s")  # 33 bytes
STORE = "ROS2_JAZZY"

# vision_msgs 4.1.1 (Humble, Jazzy, Rolling): not in rosbags' stores, so registered from the
# package's own definitions (comments dropped: they are not part of the type hash).
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nObjectHypothesisWithPose[] results\n"
                                   "BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nDetection2D[] detections\n",
}

_typestore: Any = None  # a rosbags Typestore (rosbags is optional: untyped here)


def typestore() -> Any:
    global _typestore
    if _typestore is None:
        from a4d_edge.extras import require

        require("rosbags.typesys", "ROS 2 messages")
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        ts = get_typestore(getattr(Stores, STORE))
        for name, text in VISION_MSGS.items():
            ts.register(get_types_from_msg(text, name))
        _typestore = ts
    return _typestore


def dds_type(ros_type: str) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs::msg::dds_::Image_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def topic_key(domain: int, topic: str, ros_type: str, type_hash: str = "*") -> str:
    if ros_type not in TYPES + OUTPUT_TYPES:
        raise ValueError(f"ROS type {ros_type!r}: only {TYPES + OUTPUT_TYPES} are supported")
    return f"{int(domain)}/{topic.strip('/')}/{dds_type(ros_type)}/{type_hash}"


def _check_types(topics: list[Any]) -> None:
    for t in topics:
        if t.type not in TYPES + OUTPUT_TYPES:
            raise ConfigError(f"ros.topics: {t.topic} has type {t.type!r}; inputs are {list(TYPES)}, "
                              f"outputs {list(OUTPUT_TYPES)}")


def input_topics(topics: list[Any]) -> list[Any]:
    """The ``[[ros.topics]]`` entries that are camera inputs; an unknown type is a config error."""
    _check_types(topics)
    return [t for t in topics if t.type in TYPES]


def output_topics(topics: list[Any]) -> list[Any]:
    """The ``[[ros.topics]]`` entries the runtime publishes its results on (``camera = ""``: every camera)."""
    _check_types(topics)
    return [t for t in topics if t.type in OUTPUT_TYPES]


# camera → (seq, stamp_ns, frame_id) of the last ROS frame decoded for it. The camera's worker
# decodes a frame and publishes its results in turn, so the output can carry the input's frame id.
_frame_ids: dict[str, tuple[int | None, int, str]] = {}


def frame_id_for(camera: str, seq: int | None, stamp_ns: int) -> str | None:
    """The header frame id of the ROS frame with this seq and stamp on ``camera``, if it was one."""
    last = _frame_ids.get(camera)
    if last is None or last[1] != stamp_ns or (seq is not None and last[0] is not None and last[0] != seq):
        return None
    return last[2]


def type_hash(ros_type: str) -> str:
    return str(typestore().hash_rihs01(ros_type))


def pack_attachment(seq: int, stamp_ns: int, gid: bytes = b"\x00" * 16) -> bytes:
    return ATTACHMENT.pack(int(seq), int(stamp_ns), 16, gid[:16].ljust(16, b"\x00"))


def parse_attachment(raw: bytes | None) -> tuple[int | None, int | None]:
    if raw is None or len(raw) != ATTACHMENT.size:
        return None, None
    seq, stamp, n, _gid = ATTACHMENT.unpack(raw)
    return (seq if seq >= 0 else None), (stamp if stamp >= 0 else None)


def image_from_msg(msg: Any, limits: FrameLimits | None = None) -> np.ndarray:
    """sensor_msgs/Image → RGB uint8 (rgb8, bgr8, rgba8, bgra8, mono8), after the size checks."""
    enc = str(msg.encoding).lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h >= 1 and w >= 1:
        check_size(w, h, limits or FrameLimits(), "sensor_msgs/Image")
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3}.get(enc)
    if channels is None:
        kind = (InputKind.BAD_DEPTH if enc.endswith("16") or "16u" in enc or "32f" in enc
                else InputKind.UNKNOWN_ENCODING)
        raise InputRejected(kind, f"sensor_msgs/Image encoding {msg.encoding!r} is not supported (8-bit only)")
    data = np.asarray(msg.data, np.uint8)
    if h < 1 or w < 1 or step < w * channels or data.size != step * h:
        raise InputRejected(InputKind.BAD_RAW_SIZE,
                            f"Image {w}x{h} {enc} step {step} needs {step * h} bytes, got {data.size}")
    rows = data.reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if channels == 1:
        return cv2.cvtColor(rows, cv2.COLOR_GRAY2RGB)
    if enc in ("bgr8", "8uc3"):
        return cv2.cvtColor(rows, cv2.COLOR_BGR2RGB)
    if enc == "rgba8":
        return cv2.cvtColor(rows, cv2.COLOR_RGBA2RGB)
    if enc == "bgra8":
        return cv2.cvtColor(rows, cv2.COLOR_BGRA2RGB)
    return np.ascontiguousarray(rows)


def image_from_compressed(msg: Any, limits: FrameLimits | None = None) -> np.ndarray:
    fmt = str(msg.format).lower()
    data = np.asarray(msg.data, np.uint8).tobytes()
    kind = "png" if "png" in fmt else "jpeg" if ("jpeg" in fmt or "jpg" in fmt) else None
    if kind is None:
        kind = "png" if data[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"
    return decode_payload(data, kind, {}, limits)


def make_decoder(camera: str, ros_type: str, limits: FrameLimits | int) -> Callable[[Any], Frame]:
    """A function Zenoh sample → :class:`Frame` for the camera worker (``limits``: or just the payload limit)."""
    ts = typestore()
    lim = limits if isinstance(limits, FrameLimits) else FrameLimits(max_payload_bytes=int(limits))
    max_payload = lim.max_payload_bytes

    def decode(sample: Any) -> Frame:  # a zenoh.Sample
        received = time.time_ns()
        t0 = time.perf_counter()
        if len(sample.payload) > max_payload:
            raise InputRejected(InputKind.PAYLOAD_TOO_LARGE,
                                f"{len(sample.payload)} bytes is over the {max_payload}-byte limit")
        raw = sample.payload.to_bytes()
        try:
            msg = ts.deserialize_cdr(raw, ros_type)
        except Exception as e:  # noqa: BLE001 - rosbags raises several kinds for bad CDR
            raise InputRejected(InputKind.BAD_CDR, f"{ros_type}: {type(e).__name__}: {e}") from None
        image = image_from_msg(msg, lim) if ros_type == IMAGE else image_from_compressed(msg, lim)
        seq, src_stamp = parse_attachment(None if sample.attachment is None else sample.attachment.to_bytes())
        st = msg.header.stamp
        stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec)
        if stamp <= 0:
            stamp = src_stamp or received
        _frame_ids[camera] = (seq, stamp, str(msg.header.frame_id))
        return Frame(camera=camera, seq=seq, stamp_ns=stamp, image=image, encoding=ros_type.rsplit("/", 1)[-1],
                     received_ns=received, decode_ms=(time.perf_counter() - t0) * 1e3, source="ros")
    return decode


def serialize_image(rgb: np.ndarray, *, stamp_ns: int, frame_id: str = "camera",
                    compressed: str | None = None) -> bytes:
    """CDR bytes of a sensor_msgs/Image (rgb8) or CompressedImage (``compressed`` = "jpeg"/"png")."""
    ts = typestore()
    T = ts.types
    Time = T["builtin_interfaces/msg/Time"]
    Header = T["std_msgs/msg/Header"]
    header = Header(stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame_id)
    if compressed:
        ok, buf = cv2.imencode(".png" if compressed == "png" else ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        if not ok:
            raise ValueError(f"could not encode a {rgb.shape} image as {compressed}")
        msg = T[COMPRESSED](header=header, format=compressed, data=np.frombuffer(buf.tobytes(), np.uint8))
        return bytes(ts.serialize_cdr(msg, COMPRESSED))
    h, w = rgb.shape[:2]
    msg = T[IMAGE](header=header, height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3,
                   data=np.ascontiguousarray(rgb).reshape(-1))
    return bytes(ts.serialize_cdr(msg, IMAGE))
