"""Where frames come from: :class:`FrameSource` and the sources built from the runtime config.

A source puts encoded frames (:class:`~..intake.EncodedFrame`) into its camera's inbox
from its own thread; the camera's worker decodes them. Built in:

- :class:`ZenohImageSource`: ``a4d/<robot>/camera/<camera>/image`` (JPEG, PNG, raw), one
  per configured camera, and the ROS 2 ``sensor_msgs`` Image / CompressedImage topics
  through rmw_zenoh (``[[ros.topics]]``).

Another transport is a class with ``camera``, ``start(inbox)`` and ``close()``.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import zenoh

from a4d_edge.errors import InputRejected

from ..config import RuntimeConfig
from ..intake import EncodedFrame, Frame, FrameLimits, SeqScaleChooser, frame_from_sample

log = logging.getLogger("a4d_edge.runtime")

ErrorFn = Callable[[str, str, str | None], None]  # (kind, detail, camera): counted in status


class FrameInbox(Protocol):
    """What a source delivers into (:class:`~..rois.CameraInbox`)."""

    def put_frame(self, item: EncodedFrame) -> None:
        """The newest frame wins the one slot (a frame replaced unread is counted)."""

    def wait_slot_free(self, timeout_s: float) -> bool:
        """True once the worker has taken the frame in the slot (False: timeout, or closed)."""


class FrameSource(Protocol):
    """One camera's frames from one transport."""

    camera: str

    def start(self, inbox: FrameInbox) -> None:
        """Begin delivering frames into ``inbox``; returns at once."""

    def close(self) -> None:
        """Stop delivering (the runtime is stopping); never raises."""


@dataclass
class SourceContext:
    """What a source factory may use: the started session, the config and the frame limits."""

    session: zenoh.Session
    cfg: RuntimeConfig
    limits: FrameLimits
    on_error: ErrorFn


def frame_limits(cfg: RuntimeConfig) -> FrameLimits:
    lim = cfg.limits
    return FrameLimits(max_payload_bytes=lim.max_payload_bytes, max_pixels=lim.max_pixels, max_side=lim.max_side,
                       max_aspect=lim.max_aspect_ratio, max_attachment_bytes=lim.max_attachment_bytes)


# ---------------------------------------------------------------- Zenoh (a4d keys and ROS 2 topics)

# (sample, choose_scale) → Frame, run on the camera's worker
SampleDecoder = Callable[[zenoh.Sample, SeqScaleChooser | None], Frame]


class _ZenohFrame:
    __slots__ = ("sample", "_decode")

    def __init__(self, sample: zenoh.Sample, decode: SampleDecoder):
        self.sample = sample
        self._decode = decode

    def decode(self, choose_scale: SeqScaleChooser | None = None) -> Frame:
        return self._decode(self.sample, choose_scale)


class ZenohImageSource:
    """Frames on one Zenoh key, queued from Zenoh's receive thread with nothing but the inbox's lock."""

    def __init__(self, session: zenoh.Session, key: str, camera: str, decode: SampleDecoder, on_error: ErrorFn):
        self.session, self.key, self.camera = session, key, camera
        self._decode = decode
        self._on_error = on_error
        self._sub: Any = None

    def start(self, inbox: FrameInbox) -> None:
        decode, on_error, camera = self._decode, self._on_error, self.camera

        def on_frame(sample: zenoh.Sample) -> None:
            try:
                inbox.put_frame(_ZenohFrame(sample, decode))
            except Exception as e:  # noqa: BLE001 - never let a callback raise
                on_error("frame_intake", f"{type(e).__name__}: {e}", camera)

        self._sub = self.session.declare_subscriber(self.key, zenoh.handlers.Callback(on_frame, indirect=False))

    def close(self) -> None:
        """Left to the session's close: never undeclared across threads."""


def image_decoder(camera: str, limits: FrameLimits) -> SampleDecoder:
    """The decoder of ``a4d/<robot>/camera/<camera>/image`` samples (attachment: seq, stamp, encoding)."""

    def decode(sample: zenoh.Sample, choose_scale: SeqScaleChooser | None) -> Frame:
        received = time.time_ns()
        n = len(sample.payload)
        if n > limits.max_payload_bytes:  # before copying it out of Zenoh
            raise InputRejected("payload_too_large", f"{n} bytes is over the {limits.max_payload_bytes}-byte limit")
        att = sample.attachment
        return frame_from_sample(camera, sample.payload.to_bytes(), str(sample.encoding),
                                 None if att is None else att.to_bytes(), limits, received, choose_scale=choose_scale)
    return decode


def zenoh_image_sources(ctx: SourceContext) -> list[FrameSource]:
    """One source per configured camera, on its image key."""
    from .. import publish as P

    return [ZenohImageSource(ctx.session, P.image_key(ctx.cfg.robot, cam.name), cam.name,
                             image_decoder(cam.name, ctx.limits), ctx.on_error) for cam in ctx.cfg.cameras]


def ros_image_sources(ctx: SourceContext) -> list[FrameSource]:
    """One source per ``[[ros.topics]]`` input (Image / CompressedImage); none unless ``ros.enabled``."""
    ros_cfg = ctx.cfg.ros
    if not ros_cfg.enabled:
        return []
    from .. import ros

    out: list[FrameSource] = []
    for topic in ros.input_topics(ros_cfg.topics):
        camera = topic.camera or topic.topic.strip("/").split("/")[-1]
        key = ros.topic_key(ros_cfg.domain, topic.topic, topic.type)
        log.info("ROS 2: %s (%s) on key %s as camera %s", topic.topic, topic.type, key, camera)
        cdr = ros.make_decoder(camera, topic.type, ctx.limits)

        def decode(sample: zenoh.Sample, choose_scale: SeqScaleChooser | None,
                   cdr: Callable[[Any], Frame] = cdr) -> Frame:
            return cdr(sample)  # a ROS image is always decoded whole

        out.append(ZenohImageSource(ctx.session, key, camera, decode, ctx.on_error))
    return out


# ---------------------------------------------------------------- the registry

def build_sources(ctx: SourceContext) -> list[FrameSource]:
    """Every frame source of the config: the cameras' image keys, then the ROS 2 inputs."""
    return zenoh_image_sources(ctx) + ros_image_sources(ctx)


__all__ = ["FrameInbox", "FrameSource", "SourceContext", "ZenohImageSource", "build_sources", "frame_limits",
           "image_decoder"]
