"""Where frames come from: :class:`FrameSource` and the sources built from the runtime config.

A source puts encoded frames (:class:`~..intake.EncodedFrame`) into its camera's inbox
from its own thread; the camera's worker decodes them. Built in:

- :class:`ZenohImageSource`: ``a4d/<robot>/camera/<camera>/image`` (JPEG, PNG, raw), one
  per configured camera, and the ROS 2 ``sensor_msgs`` Image / CompressedImage topics
  through rmw_zenoh (``[[ros.topics]]``);
- :class:`FolderSource`: the image files of a directory (``[[sources]] kind = "folder"``).

Another transport is a class with ``camera``, ``start(inbox)`` and ``close()`` and a
factory registered with :func:`register_source` under the ``kind`` its ``[[sources]]``
entries name.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import zenoh

from a4d_edge.errors import ConfigError, InputKind, InputRejected

from ..config import RuntimeConfig, SourceCfg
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


SourceFactory = Callable[[SourceCfg, SourceContext], FrameSource]


def frame_limits(cfg: RuntimeConfig) -> FrameLimits:
    return cfg.limits.frame()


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
            raise InputRejected(InputKind.PAYLOAD_TOO_LARGE,
                                f"{n} bytes is over the {limits.max_payload_bytes}-byte limit")
        att = sample.attachment
        return frame_from_sample(camera, sample.payload.to_bytes(), str(sample.encoding),
                                 None if att is None else att.to_bytes(), limits, received, choose_scale=choose_scale)
    return decode


def zenoh_image_sources(ctx: SourceContext) -> list[FrameSource]:
    """One source per configured camera, on its image key."""
    from .. import messages as M

    return [ZenohImageSource(ctx.session, M.image_key(ctx.cfg.robot, cam.name), cam.name,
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


# ---------------------------------------------------------------- files

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


class _FileFrame:
    __slots__ = ("path", "camera", "limits", "received_ns")

    def __init__(self, path: Path, camera: str, limits: FrameLimits):
        self.path, self.camera, self.limits = path, camera, limits
        self.received_ns = time.time_ns()

    def decode(self, choose_scale: SeqScaleChooser | None = None) -> Frame:
        try:
            size = self.path.stat().st_size
            if size > self.limits.max_payload_bytes:  # never read
                raise InputRejected(InputKind.PAYLOAD_TOO_LARGE, f"{self.path.name}: {size} bytes is over the "
                                    f"{self.limits.max_payload_bytes}-byte limit")
            data = self.path.read_bytes()
        except OSError as e:
            raise InputRejected(InputKind.FILE_UNREADABLE, f"{self.path}: {e}") from None
        # no attachment: the encoding from the magic bytes, no seq (the camera counts), stamped when listed
        return frame_from_sample(self.camera, data, "", None, self.limits, self.received_ns,
                                 choose_scale=choose_scale)


class FolderSource:
    """The image files of a directory, in name order, each once; later files too while ``watch``.

    Names starting with a dot are skipped (write a file under a dot name, then rename it, so
    that no half-written file is read). The next file is queued only once the camera's
    worker has taken the previous one, so no frame is replaced unread.
    """

    def __init__(self, camera: str, path: Path, limits: FrameLimits, *, watch: bool = True, poll_s: float = 0.2):
        if not path.is_dir():
            raise ConfigError(f"sources: folder {path} (camera {camera}) is not a directory")
        self.camera, self.path, self.limits = camera, path, limits
        self.watch, self.poll_s = watch, poll_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.queued = 0  # files handed to the inbox

    def start(self, inbox: FrameInbox) -> None:
        self._thread = threading.Thread(target=self._run, args=(inbox,), name=f"a4d-folder-{self.camera}",
                                        daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _new_files(self, seen: set[str]) -> list[Path]:
        try:
            return sorted(p for p in self.path.iterdir() if p.name not in seen and not p.name.startswith(".")
                          and p.suffix.lower() in IMAGE_SUFFIXES)
        except OSError as e:
            log.warning("sources: cannot list %s: %s", self.path, e)
            return []

    def _run(self, inbox: FrameInbox) -> None:
        seen: set[str] = set()
        while not self._stop.is_set():
            for p in self._new_files(seen):
                while not inbox.wait_slot_free(0.5):
                    if self._stop.is_set():
                        return
                seen.add(p.name)
                inbox.put_frame(_FileFrame(p, self.camera, self.limits))
                self.queued += 1
            if not self.watch or self._stop.wait(self.poll_s):
                return


def folder_source(spec: SourceCfg, ctx: SourceContext) -> FrameSource:
    return FolderSource(spec.camera, Path(spec.path), ctx.limits, watch=spec.watch, poll_s=spec.poll_s)


# ---------------------------------------------------------------- the registry

SOURCE_KINDS: dict[str, SourceFactory] = {"folder": folder_source}


def register_source(kind: str, factory: SourceFactory) -> None:
    """Make ``[[sources]] kind = "<kind>"`` entries build their source with ``factory``."""
    SOURCE_KINDS[kind] = factory


def build_sources(ctx: SourceContext) -> list[FrameSource]:
    """Every frame source of the config: the cameras' image keys, the ROS 2 inputs, then ``[[sources]]``."""
    out = zenoh_image_sources(ctx) + ros_image_sources(ctx)
    for spec in ctx.cfg.sources:
        factory = SOURCE_KINDS.get(spec.kind)
        if factory is None:
            raise ConfigError(f"sources: kind {spec.kind!r}; expected one of {sorted(SOURCE_KINDS)}")
        out.append(factory(spec, ctx))
    return out


__all__ = ["FrameInbox", "FrameSource", "SourceContext", "SourceFactory", "ZenohImageSource", "FolderSource",
           "IMAGE_SUFFIXES", "SOURCE_KINDS", "build_sources", "frame_limits", "image_decoder", "register_source"]
