"""Camera streams over Eclipse Zenoh: rendered world scenes (+ ROIs) or a real source.

Keys (docs/design.md §6): ``a4d/<robot>/camera/<cam>/image`` — JPEG bytes, encoding image/jpeg,
attachment JSON ``{"seq", "stamp_ns", "encoding": "jpeg", "width", "height"}``; and, for
the world camera only, ``a4d/<robot>/camera/<cam>/rois`` — JSON ``{"seq", "stamp_ns",
"boxes": [[x0, y0, x1, y1], ...], "object_ids", "labels", "task"}``. Object ids are
simulator ids (``sim-<seed>-<scene>-<slot>``) that :class:`~a4d_edge.world.oracle.SimulatorOracle`
resolves back to the object.

Rendering a 640×480 scene takes ~0.1 s on this CPU, slower than a 10–30 Hz stream, so
scenes are rendered in a separate process (no GIL contention with publishing), a pool
of them is ready before the first frame, and each scene is shown for ``scene_seconds``
while the next ones render. Both streams stop on Ctrl-C or after ``duration``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import multiprocessing
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from a4d_edge import contract

from ..errors import InputRejected, UserInputError
from .scenes import SceneConfig

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp")


@dataclass
class StreamConfig:
    robot: str = "robot0"
    cam: str = "cam0"
    rate: float = 10.0
    duration: float = 0.0  # seconds; 0 = until Ctrl-C
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    jpeg_quality: int = 90

    @classmethod
    def from_args(cls, args) -> StreamConfig:
        from ..cliutil import endpoints

        connect, listen = endpoints(args)  # neither given: connect where `a4d-edge run` listens by default
        return cls(robot=args.robot, cam=args.cam, rate=args.rate, duration=args.duration,
                   connect=connect, listen=listen, jpeg_quality=args.jpeg_quality)

    def __post_init__(self) -> None:
        if self.rate <= 0:
            raise UserInputError("--rate must be > 0")
        if not self.connect and not self.listen:
            raise UserInputError("give --connect ENDPOINT or --listen ENDPOINT (e.g. tcp/127.0.0.1:7447)")

    @property
    def image_key(self) -> str:
        return contract.image_key(self.robot, self.cam)

    @property
    def rois_key(self) -> str:
        return contract.rois_key(self.robot, self.cam)


def open_zenoh(connect: list[str], listen: list[str]):
    """:func:`zenoh_config` opened; a port in use or a bad endpoint is one clear error (exit 2)."""
    from ..zenoh_config import open_session

    return open_session(zenoh_config(connect, listen))


def zenoh_config(connect: list[str], listen: list[str]):
    """Peer mode, explicit endpoints, multicast scouting off: the project's one Zenoh config."""
    from ..zenoh_config import ZenohSettings, build_config

    return build_config(ZenohSettings(mode="peer", connect=list(connect), listen=list(listen),
                                      multicast_scouting=False))


def _image_attachment(seq: int, stamp_ns: int, width: int, height: int) -> bytes:
    return json.dumps({"seq": seq, "stamp_ns": stamp_ns, "encoding": "jpeg", "width": width,
                       "height": height}).encode()


class _Clock:
    """Fixed-rate ticks bounded by a deadline; sleeps in short slices so Ctrl-C is prompt."""

    def __init__(self, rate: float, duration: float) -> None:
        self.period = 1.0 / rate
        self.start = time.monotonic()
        self.deadline = self.start + duration if duration > 0 else float("inf")
        self.next = self.start

    def wait(self) -> bool:
        """Sleep until the next tick; False once the deadline has passed."""
        while True:
            now = time.monotonic()
            if now >= self.deadline:
                return False
            if now >= self.next:
                self.next = max(self.next + self.period, now - self.period)  # no burst after a stall
                return True
            time.sleep(min(0.05, self.next - now, self.deadline - now))


@contextlib.contextmanager
def _stop_on_sigterm():
    """SIGTERM (systemd, docker, kill) stops a stream like Ctrl-C does: through KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _raise(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, _raise)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _worker_ignores_signals() -> None:
    """Helper processes leave Ctrl-C/SIGTERM to the parent, which stops them cleanly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


# ----------------------------------------------------------------------------- world camera


def render_scene_for_stream(seed: int, scene_index: int, frames: int, jpeg_quality: int,
                            scene_config: SceneConfig | None = None) -> dict:
    """Worker: render one scene as a few jittered JPEG frames with boxes, ids and type labels."""
    from .render import encode_jpeg, render_scene
    from .scenes import object_id, scene_specs, scene_streams

    specs = scene_specs(seed, scene_index, scene_config)
    _, render_rng = scene_streams(seed, scene_index)
    out = []
    for img in render_scene(specs, render_rng, jitter_frames=frames):
        h, w = img.rgb.shape[:2]
        out.append({"jpeg": encode_jpeg(img.rgb, jpeg_quality), "width": w, "height": h, "boxes": img.boxes,
                    "object_ids": [object_id(seed, scene_index, s) for s in img.slots],
                    "labels": [specs[s].object_type for s in img.slots]})
    return {"scene": scene_index, "frames": out}


def stream_world_camera(config: StreamConfig, seed: int = 0, scene_seconds: float = 3.0, pool: int = 3,
                        task: str | None = None, frames_per_scene: int = 3,
                        scene_config: SceneConfig | None = None) -> int:
    """Publish rendered scenes (new one every ``scene_seconds``) with ROI messages; returns 0.

    ``scene_config`` restricts the object types (the simulator oracle resolving these ids
    must be given the same one).
    """
    with _stop_on_sigterm():
        return _stream_world_camera(config, seed, scene_seconds, pool, task, frames_per_scene, scene_config)


def _stream_world_camera(config: StreamConfig, seed: int, scene_seconds: float, pool: int, task: str | None,
                         frames_per_scene: int, scene_config: SceneConfig | None = None) -> int:
    pool = max(1, pool)
    methods = multiprocessing.get_all_start_methods()
    ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
    renderer = ctx.Pool(1, initializer=_worker_ignores_signals)  # before zenoh starts its threads
    session = None
    try:
        pending = [renderer.apply_async(render_scene_for_stream, (seed, k, frames_per_scene, config.jpeg_quality,
                                                                  scene_config))
                   for k in range(pool)]
        next_scene = pool
        ready = [p.get(timeout=120) for p in pending[:pool]]  # the pre-rendered pool
        pending = [renderer.apply_async(render_scene_for_stream, (seed, next_scene, frames_per_scene,
                                                                  config.jpeg_quality, scene_config))]
        next_scene += 1
        log.info("pre-rendered %d scene(s); streaming on %s at %.1f Hz", len(ready), config.image_key, config.rate)

        import zenoh

        session = open_zenoh(config.connect, config.listen)
        pub_img = session.declare_publisher(config.image_key, encoding=zenoh.Encoding.IMAGE_JPEG)
        pub_roi = session.declare_publisher(config.rois_key, encoding=zenoh.Encoding.APPLICATION_JSON)
        clock = _Clock(config.rate, config.duration)
        scene = ready.pop(0)
        scene_started, seq = time.monotonic(), 0
        while clock.wait():
            if time.monotonic() - scene_started >= scene_seconds:
                if pending and pending[0].ready():
                    ready.append(pending.pop(0).get())
                if ready:
                    scene, scene_started = ready.pop(0), time.monotonic()
                    log.debug("scene %d", scene["scene"])
                while len(pending) + len(ready) < pool:
                    pending.append(renderer.apply_async(render_scene_for_stream, (
                        seed, next_scene, frames_per_scene, config.jpeg_quality, scene_config)))
                    next_scene += 1
            frame = scene["frames"][seq % len(scene["frames"])]
            stamp = time.time_ns()
            pub_img.put(frame["jpeg"], attachment=_image_attachment(seq, stamp, frame["width"], frame["height"]))
            roi = {"seq": seq, "stamp_ns": stamp, "boxes": frame["boxes"], "object_ids": frame["object_ids"],
                   "labels": frame["labels"]}
            if task:
                roi["task"] = task
            pub_roi.put(json.dumps(roi).encode())
            seq += 1
        log.info("published %d frame(s)", seq)
    except KeyboardInterrupt:
        log.info("stopped by Ctrl-C / SIGTERM")
    finally:
        if session is not None:
            session.close()
        renderer.terminate()
        renderer.join()
    return 0


# ----------------------------------------------------------------------------- real sources


@dataclass
class SourceFrame:
    """One frame as it goes on the wire: ``jpeg``/``png`` bytes or raw ``rgb8``/``bgr8`` rows."""

    payload: bytes
    encoding: str
    width: int
    height: int
    stamp_ns: int | None = None  # the recording's header stamp (None: a live source, stamped when sent)
    t_ns: int | None = None  # the recording's log time, for replay at the recorded rate


class FrameSource:
    """Frames (RGB uint8) from a video file, an image folder, or a V4L2 device index."""

    def __init__(self, source: str, loop: bool = False) -> None:
        import cv2

        self._cv2 = cv2
        self.loop = loop
        self.files: list[Path] = []
        self.cap = None
        self.index = 0
        path = Path(source)
        if path.is_dir():
            self.files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
            if not self.files:
                raise UserInputError(f"{source}: no images ({', '.join(IMAGE_EXTENSIONS)})")
        elif source.isdigit():
            self.cap = cv2.VideoCapture(int(source))
        elif path.is_file():
            self.cap = cv2.VideoCapture(str(path))
        else:
            raise FileNotFoundError(f"camera source {source!r} is neither a file, a folder nor a device index")
        if self.cap is not None and not self.cap.isOpened():
            raise UserInputError(f"OpenCV could not open camera source {source!r}")
        self.source = source

    def read(self):
        """Next RGB frame, or None at the end (files/folders without --loop) or on a device failure."""
        cv2 = self._cv2
        if self.files:
            if self.index >= len(self.files):
                if not self.loop:
                    return None
                self.index = 0
            bgr = cv2.imread(str(self.files[self.index]), cv2.IMREAD_COLOR)
            self.index += 1
            if bgr is None:
                log.warning("skipping unreadable image %s", self.files[self.index - 1])
                return self.read() if self.index < len(self.files) else None
            return bgr[:, :, ::-1]
        ok, bgr = self.cap.read()
        if not ok and self.loop and not self.source.isdigit():
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            ok, bgr = self.cap.read()
        return bgr[:, :, ::-1] if ok else None

    def frames(self, jpeg_quality: int = 90) -> Iterator[SourceFrame]:
        from .render import encode_jpeg

        while (rgb := self.read()) is not None:
            h, w = rgb.shape[:2]
            yield SourceFrame(encode_jpeg(rgb, jpeg_quality), "jpeg", w, h)

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()


# MCAP image channels we replay: (schema name, message encoding)
ROS_IMAGE, ROS_COMPRESSED = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
FOXGLOVE_RAW, FOXGLOVE_COMPRESSED = "foxglove.RawImage", "foxglove.CompressedImage"
MCAP_IMAGE_SCHEMAS = {(ROS_IMAGE, "cdr"), (ROS_COMPRESSED, "cdr"), (FOXGLOVE_RAW, "json"),
                      (FOXGLOVE_COMPRESSED, "json")}


class McapSource:
    """Image frames of one topic of an MCAP file, in log-time order.

    rosbag2 recordings (CDR ``sensor_msgs/msg/Image`` / ``CompressedImage``, decoded with
    rosbags as the runtime's ROS input does) and ``a4d-edge record`` files (JSON
    ``foxglove.RawImage`` / ``foxglove.CompressedImage``). Compressed images go out as they
    were recorded and raw ones as raw ``rgb8``: nothing is re-encoded, so a replay gives the
    runtime the same pixels the recording saw.
    """

    def __init__(self, path: str | Path, topic: str | None = None, loop: bool = False) -> None:
        from ..extras import require

        make_reader = require("mcap.reader", "`a4d-edge camera --source FILE.mcap`").make_reader
        self.path, self.loop = Path(path), loop
        try:
            with open(self.path, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception as e:  # noqa: BLE001 - mcap raises several kinds for a file that is not MCAP
            raise UserInputError(f"{self.path}: not a readable MCAP file ({type(e).__name__}: {e})") from None
        if summary is None:
            raise UserInputError(f"{self.path}: the MCAP file has no summary (unfinished recording?); "
                                 "`mcap recover` can rebuild it")
        images = {}
        for ch in summary.channels.values():
            sc = summary.schemas.get(ch.schema_id)
            if sc is not None and (sc.name, ch.message_encoding) in MCAP_IMAGE_SCHEMAS:
                images[ch.topic] = sc.name
        if topic is None:
            if len(images) != 1:
                raise UserInputError(f"{self.path}: pass --topic, one of the image topics {sorted(images)}"
                                     if images else f"{self.path}: no image topics (sensor_msgs/msg/Image, "
                                                    "CompressedImage, foxglove.RawImage, foxglove.CompressedImage)")
            topic = next(iter(images))
        if topic not in images:
            all_topics = sorted({ch.topic for ch in summary.channels.values()})
            raise UserInputError(f"{self.path}: topic {topic!r} is not an image topic here; image topics "
                                 f"{sorted(images)}, all topics {all_topics}")
        self.topic, self.kind = topic, images[topic]
        if self.kind in (ROS_IMAGE, ROS_COMPRESSED):
            from ..runtime import ros

            self._ts = ros.typestore()  # MissingExtra (exit 2) without rosbags

    def frames(self, jpeg_quality: int = 90) -> Iterator[SourceFrame]:
        from mcap.reader import make_reader

        while True:
            with open(self.path, "rb") as f:
                for _, _, message in make_reader(f).iter_messages(topics=[self.topic]):
                    try:
                        yield self._frame(message.data, int(message.log_time))
                    except (InputRejected, ValueError, KeyError, TypeError) as e:
                        log.warning("skipping a %s message at %d: %s", self.kind, message.log_time, e)
            if not self.loop:
                return

    def _frame(self, data: bytes, log_ns: int) -> SourceFrame:
        import base64

        if self.kind in (ROS_IMAGE, ROS_COMPRESSED):
            from ..runtime import ros

            msg = self._ts.deserialize_cdr(data, self.kind)
            st = msg.header.stamp
            stamp = int(st.sec) * 1_000_000_000 + int(st.nanosec) or log_ns
            if self.kind == ROS_IMAGE:
                rgb = ros.image_from_msg(msg)
                return SourceFrame(rgb.tobytes(), "rgb8", rgb.shape[1], rgb.shape[0], stamp, log_ns)
            return self._compressed(bytes(msg.data), str(msg.format), stamp, log_ns)
        m = json.loads(data)
        ts = m.get("timestamp") or {}
        stamp = int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0)) or log_ns
        raw = base64.b64decode(m["data"])
        if self.kind == FOXGLOVE_COMPRESSED:
            return self._compressed(raw, str(m.get("format", "")), stamp, log_ns)
        w, h, enc = int(m["width"]), int(m["height"]), str(m["encoding"]).lower()
        step = int(m.get("step") or w * 3)
        if enc not in ("rgb8", "bgr8") or step < w * 3 or len(raw) < step * h:
            raise ValueError(f"foxglove.RawImage {w}x{h} {enc} step {step} with {len(raw)} bytes")
        rows = np.frombuffer(raw, np.uint8)[: step * h].reshape(h, step)[:, : w * 3]
        return SourceFrame(rows.tobytes(), enc, w, h, stamp, log_ns)

    @staticmethod
    def _compressed(data: bytes, fmt: str, stamp: int, log_ns: int) -> SourceFrame:
        from ..preprocess import decode_image

        fmt = fmt.lower()
        enc = "png" if "png" in fmt or data[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"
        rgb = decode_image(data)
        return SourceFrame(data, enc, int(rgb.shape[1]), int(rgb.shape[0]), stamp, log_ns)

    def close(self) -> None:
        pass


def open_source(source: str, loop: bool = False, topic: str | None = None) -> FrameSource | McapSource:
    """A camera source by name: ``*.mcap`` is a recording, anything else goes to OpenCV."""
    if source.lower().endswith(".mcap"):
        if not Path(source).is_file():
            raise FileNotFoundError(f"recording {source} does not exist")
        return McapSource(source, topic, loop)
    if topic is not None:
        raise UserInputError("--topic is for .mcap sources only")
    return FrameSource(source, loop=loop)


def _attachment(seq: int, stamp_ns: int, encoding: str, width: int, height: int) -> bytes:
    return json.dumps({"seq": seq, "stamp_ns": stamp_ns, "encoding": encoding, "width": width,
                       "height": height}).encode()


class _Replies:
    """The runtime's affordance messages for this camera: the newest seq answered."""

    def __init__(self, session, key: str) -> None:
        self._cond = threading.Condition()
        self.last: int = -1
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        try:
            seq = int(json.loads(sample.payload.to_bytes())["seq"])
        except (ValueError, KeyError, TypeError):
            return
        with self._cond:
            self.last = max(self.last, seq)
            self._cond.notify_all()

    def wait(self, seq: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.last >= seq, timeout)


def stream_source_camera(config: StreamConfig, source: str, loop: bool = False, topic: str | None = None,
                         as_fast_as_possible: bool = False, reply_timeout: float = 5.0,
                         wait_subscriber: float = 10.0) -> int:
    """Publish the frames of a real source on the image key (no ROIs).

    Returns 0, or 1 if no frame was read; nobody subscribing is a :class:`UserInputError`
    (before the first frame if ``wait_subscriber`` > 0, else once the source is done).
    """
    with _stop_on_sigterm():
        return _stream_source_camera(config, source, loop, topic, as_fast_as_possible, reply_timeout,
                                     wait_subscriber)


def _stream_source_camera(config: StreamConfig, source: str, loop: bool, topic: str | None, as_fast: bool,
                          reply_timeout: float, wait_subscriber: float) -> int:
    import zenoh

    from ..cliutil import wait_for_match

    frames = open_source(source, loop=loop, topic=topic)
    recorded = isinstance(frames, McapSource)
    session = None
    seq = unheard = unanswered = 0
    nobody = (f"nobody subscribes to {config.image_key} (this camera: connect {config.connect} listen "
              f"{config.listen}): start `a4d-edge run` first and check that its robot and camera names "
              f"(--robot {config.robot} --cam {config.cam}) and endpoints meet these")
    encodings = {"jpeg": zenoh.Encoding.IMAGE_JPEG, "png": zenoh.Encoding.IMAGE_PNG}
    try:
        session = open_zenoh(config.connect, config.listen)
        pub = session.declare_publisher(config.image_key)
        if wait_subscriber > 0:
            log.info("waiting up to %.0f s for a subscriber on %s", wait_subscriber, config.image_key)
            if not wait_for_match(pub, wait_subscriber):
                raise UserInputError(f"{nobody} (waited {wait_subscriber:g} s)")
        replies = _Replies(session, contract.affordance_key(config.robot, config.cam)) if as_fast else None
        clock = _Clock(config.rate, config.duration)
        t_wall, t_first, t_prev = 0.0, 0, -1  # wall time and recording time of the (re)start; the last frame's
        pace = "as fast as the runtime answers" if as_fast else "at the recorded rate" if recorded \
            else f"at {config.rate:g} Hz"
        log.info("publishing %s on %s %s", source, config.image_key, pace)
        for fr in frames.frames(config.jpeg_quality):
            if as_fast or recorded:
                if time.monotonic() >= clock.deadline:
                    break
                if recorded and not as_fast and fr.t_ns is not None:
                    if t_prev < 0 or fr.t_ns < t_prev:  # first frame, or the recording looped
                        t_wall, t_first = time.monotonic(), fr.t_ns
                    t_prev = fr.t_ns
                    delay = t_wall + (fr.t_ns - t_first) / 1e9 - time.monotonic()
                    if delay > 0:
                        time.sleep(min(delay, max(0.0, clock.deadline - time.monotonic())))
            elif not clock.wait():
                break
            if not pub.matching_status.matching:
                unheard += 1
            stamp = fr.stamp_ns if fr.stamp_ns is not None else time.time_ns()
            pub.put(fr.payload, encoding=encodings.get(fr.encoding, zenoh.Encoding(f"image/x-raw;{fr.encoding}")),
                    attachment=_attachment(seq, stamp, fr.encoding, fr.width, fr.height))
            if replies is not None and not replies.wait(seq, reply_timeout):
                unanswered += 1
            seq += 1
        log.info("published %d frame(s) from %s%s%s", seq, source,
                 f"; {unheard} while nobody subscribed" if unheard else "",
                 f"; {unanswered} not answered within {reply_timeout:g} s" if unanswered else "")
    except KeyboardInterrupt:
        log.info("stopped by Ctrl-C / SIGTERM after %d frame(s)", seq)
        return 0
    finally:
        frames.close()
        if session is not None:
            session.close()
    if seq and unheard == seq:
        raise UserInputError(f"published {seq} frame(s) but {nobody}")
    return 0 if seq else 1
