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
from dataclasses import dataclass, field
from pathlib import Path

from a4d_edge import contract

from ..errors import UserInputError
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
        return cls(robot=args.robot, cam=args.cam, rate=args.rate, duration=args.duration,
                   connect=list(args.connect), listen=list(args.listen), jpeg_quality=args.jpeg_quality)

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

        session = zenoh.open(zenoh_config(config.connect, config.listen))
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

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()


def stream_source_camera(config: StreamConfig, source: str, loop: bool = False) -> int:
    """Publish frames of a real source on the image key (no ROIs); returns 0 (1 if no frame was read)."""
    with _stop_on_sigterm():
        return _stream_source_camera(config, source, loop)


def _stream_source_camera(config: StreamConfig, source: str, loop: bool) -> int:
    from .render import encode_jpeg

    frames = FrameSource(source, loop=loop)
    session = None
    seq = 0
    try:
        import zenoh

        session = zenoh.open(zenoh_config(config.connect, config.listen))
        pub = session.declare_publisher(config.image_key, encoding=zenoh.Encoding.IMAGE_JPEG)
        clock = _Clock(config.rate, config.duration)
        while clock.wait():
            rgb = frames.read()
            if rgb is None:
                log.info("source %s ended", source)
                break
            h, w = rgb.shape[:2]
            pub.put(encode_jpeg(rgb, config.jpeg_quality), attachment=_image_attachment(seq, time.time_ns(), w, h))
            seq += 1
        log.info("published %d frame(s) from %s", seq, source)
    except KeyboardInterrupt:
        log.info("stopped by Ctrl-C / SIGTERM")
    finally:
        frames.close()
        if session is not None:
            session.close()
    return 0 if seq else 1
