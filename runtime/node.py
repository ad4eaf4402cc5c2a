"""The runtime process: Zenoh in, onnxruntime, Zenoh out (docs/design.md §1, §6).

One worker thread per camera takes the newest frame together with the ROI messages that
arrived before it (one :class:`~.rois.CameraInbox`, filled in arrival order on Zenoh's
receive thread), waits briefly for ROIs still to come, runs every crop of the frame in one
batched engine call and publishes one affordance message. Bundles are decided on the swap
thread, uncertain crops leave on the forwarder thread, and the status queryable only
reads counters: nothing heavy ever runs in a Zenoh callback, and nothing that goes wrong
with one input stops the process. Every frame received ends in exactly one counter
(served, refused by kind, or replaced unread): see :mod:`.status`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from a4d_edge import schema, zenoh_config
from a4d_edge.errors import InputRejected, RejectReason
from a4d_edge.keys import TrustedKeys
from a4d_edge.preprocess import PreprocessCfg, check_crop, clamp_box, prepare
from a4d_edge.schema import SchemaError

from . import publish as P
from .config import CameraCfg, RuntimeConfig
from .engine import InferenceEngine
from .forward import UncertainForwarder, graph_dedup_cosine
from .infer import PreprocessChanged, SharedInference, released
from .intake import NOT_DECODED, Frame, FrameLimits, frame_from_sample
from .rois import CameraInbox, Crop, RoiBoard, RoiItem, RoiSet, crop_boxes, parse_rois, reduced_scale
from .status import Stats
from .swap import Active, ActiveSlot, BundleManager, Claim, builtin_active

log = logging.getLogger("a4d_edge.runtime")

Decoder = Callable[[zenoh.Sample], Frame]
# a4d_edge.zenoh_config is not annotated; typed handles for this strictly checked module
build_config: Callable[[Any], zenoh.Config] = zenoh_config.build_config
open_session: Callable[[zenoh.Config], zenoh.Session] = zenoh_config.open_session


# Resizes that average every source pixel: a crop decoded at 1/2–1/8 by libjpeg (which
# averages too) then resized gives nearly the pixels of the full crop resized. Bilinear and
# bicubic resizes sample a few pixels per output pixel, so a reduced decode changes what
# the model sees: measured, 6 % of the default model's decisions flip (docs/performance.md).
ANTIALIASED = ("area", "pil_bicubic", "pil_bilinear")


def _zbytes(z: zenoh.ZBytes | None) -> bytes | None:
    return None if z is None else z.to_bytes()


def frame_limits(cfg: RuntimeConfig) -> FrameLimits:
    lim = cfg.limits
    return FrameLimits(max_payload_bytes=lim.max_payload_bytes, max_pixels=lim.max_pixels, max_side=lim.max_side,
                       max_aspect=lim.max_aspect_ratio, max_attachment_bytes=lim.max_attachment_bytes)


class RuntimeNode:
    def __init__(self, cfg: RuntimeConfig):
        self.cfg = cfg
        self.stats = Stats()
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._boards: dict[str, RoiBoard] = {}
        self._inboxes: dict[str, CameraInbox] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._decl: list[Any] = []  # keep declarations alive
        self._last_crops: np.ndarray | None = None
        # camera → (frames still to forward whole, task, monotonic time of the last accepted request)
        self._requests: dict[str, tuple[int, str | None, float]] = {}
        self._requests_lock = threading.Lock()
        self._local_seq: dict[str, int] = {}
        self._ros_out: Any = None  # runtime.ros_out.RosOut when a Detection2DArray topic is configured
        self._buffers: dict[tuple[str, int, int], np.ndarray] = {}  # crop batches by (camera, n, size), reused
        # camera → {decode scale: frames}: how often decode_reduced decoded a frame smaller (1 = full)
        self.decode_scales: dict[str, dict[int, int]] = {}
        self.trusted = TrustedKeys.load(cfg.trusted_keys) if cfg.trusted_keys else TrustedKeys()
        for kid in self.trusted.demo_key_ids():
            log.warning("trusting DEMO key %s (%s): its private half is public, anyone can sign bundles "
                        "this robot accepts; use your own key (a4d-edge keys new) outside demos",
                        kid, self.trusted.comments[kid])
        t0 = time.perf_counter()
        model = Path(cfg.model)
        if not model.is_file():
            raise FileNotFoundError(f"model {model} does not exist (set model = \"...\" or --set model=PATH)")
        engine = InferenceEngine(model, threads=cfg.threads, backend=cfg.backend)
        self.slot = ActiveSlot(builtin_active(engine, cfg.tau))
        log.info("loaded %s in %.0f ms: encoder %s, D=%d, %dpx, precision %s, graph head v%d %s",
                 model, (time.perf_counter() - t0) * 1e3, engine.info.fingerprint[:16], engine.info.embedding_dim,
                 engine.size, engine.info.precision, engine.info.bundle_version, list(engine.info.affordances))
        if not len(self.trusted):
            log.warning("no trusted bundle keys configured: every bundle will be rejected (untrusted_key)")
        self.bundles = BundleManager(self.slot, self.trusted, self.stats, state_dir=cfg.state_dir, tau=cfg.tau,
                                     threads=cfg.threads, backend=cfg.backend, ack=self._publish_ack,
                                     max_bytes=cfg.limits.max_bundle_bytes, queue_size=cfg.limits.bundle_queue,
                                     last_crops=lambda: self._last_crops)
        self.bundles.resume()
        log.info("active: %s", self.slot.active.describe())
        lim = cfg.limits
        self.forwarder = UncertainForwarder(self._publish_uncertain, self.stats, rate=lim.uncertain_rate,
                                            burst=lim.uncertain_burst, dedup_window_s=lim.dedup_window_s,
                                            dedup_threshold=lim.dedup_threshold, dedup_max=lim.dedup_max,
                                            queue_size=lim.uncertain_queue, audit_fraction=lim.audit_fraction,
                                            audit_rate=lim.audit_rate, audit_burst=lim.audit_burst,
                                            audit_window_s=lim.audit_window_s, audit_seed=lim.audit_seed)
        self._shared: SharedInference | None = None
        if cfg.inference == "shared":
            self._shared = SharedInference(self.slot, on_batch=self._keep_crops)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        cfg = self.cfg
        robot = cfg.robot
        self.session = open_session(build_config(cfg.zenoh))
        s = self.session
        self._ack_pub = s.declare_publisher(P.ack_key(robot))
        for cam in cfg.cameras:
            inbox = self._declare_camera(cam.name)
            self._subscribe_frames(P.image_key(robot, cam.name), inbox, self._zenoh_decoder(cam.name))
        if cfg.ros.enabled:
            from . import ros, ros_out

            self._ros_out = ros_out.RosOut.declare(s, cfg.ros, self.stats.error)
            for topic in ros.input_topics(cfg.ros.topics):
                cam_name = topic.camera or topic.topic.strip("/").split("/")[-1]
                inbox = self._declare_camera(cam_name)
                key = ros.topic_key(cfg.ros.domain, topic.topic, topic.type)
                log.info("ROS 2: %s (%s) on key %s as camera %s", topic.topic, topic.type, key, cam_name)
                self._subscribe_frames(key, inbox, ros.make_decoder(cam_name, topic.type, frame_limits(cfg)))
        if self._shared is not None:
            self._shared.start()
        for name, inbox in self._inboxes.items():
            cam = cfg.camera(name) or CameraCfg(name)
            self._spawn(f"a4d-cam-{name}", self._camera_loop, cam, inbox)
        self._decl.append(s.declare_subscriber(P.BUNDLE_KEYS, self._on_bundle_sample))
        self._decl.append(s.declare_queryable(P.status_key(robot), self._on_status_query))
        self._decl.append(s.declare_subscriber(P.discovery_request_key(robot, "*"), self._on_discovery_request))
        self.forwarder.start()
        tasks: list[Callable[[], object]] = []
        if cfg.bundle:
            tasks.append(self._apply_bundle_file)
        if cfg.query_bundles_at_start:
            tasks.append(self._query_bundles)
        self.bundles.start(tasks)
        self._token = s.liveliness().declare_token(P.alive_key(robot))
        log.info("serving robot %s, cameras %s, zenoh %s listen=%s connect=%s", robot,
                 list(self._boards), cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect)

    def _declare_camera(self, name: str) -> CameraInbox:
        """A camera's inbox, ROI board, publishers and ROI subscriber (once per name)."""
        if name in self._inboxes:
            return self._inboxes[name]
        s = self._session()
        robot, lim = self.cfg.robot, self.cfg.limits
        inbox = self._inboxes[name] = CameraInbox(name, self.stats, lim.roi_queue)
        self._boards[name] = RoiBoard(lim.roi_cache)
        self.stats.declare_camera(name)  # listed in status (zero counts) before its first frame
        self._pubs[name] = s.declare_publisher(P.affordance_key(robot, name))
        self._pubs["uncertain/" + name] = s.declare_publisher(P.uncertain_key(robot, name))

        def on_rois(sample: zenoh.Sample) -> None:  # Zenoh's receive thread: copy and queue only
            try:
                n = len(sample.payload)
                if n > lim.max_roi_bytes:  # never copied out of Zenoh
                    inbox.put_rois(InputRejected("rois_too_large", f"ROI message of {n} bytes is over the "
                                                 f"{lim.max_roi_bytes}-byte limit"))
                else:
                    inbox.put_rois(sample.payload.to_bytes())
            except Exception as e:  # noqa: BLE001 - never let a callback raise
                self.stats.error("rois_intake", f"{type(e).__name__}: {e}", name)

        self._decl.append(s.declare_subscriber(P.rois_key(robot, name),
                                               zenoh.handlers.Callback(on_rois, indirect=False)))
        return inbox

    def _subscribe_frames(self, key: str, inbox: CameraInbox, decode: Decoder) -> None:
        """Frames into the inbox's one slot, on Zenoh's receive thread (after the ROIs that came first)."""

        def on_frame(sample: zenoh.Sample) -> None:
            try:
                inbox.put_frame((sample, decode))
            except Exception as e:  # noqa: BLE001 - never let a callback raise
                self.stats.error("frame_intake", f"{type(e).__name__}: {e}", inbox.camera)

        self._decl.append(self._session().declare_subscriber(key, zenoh.handlers.Callback(on_frame, indirect=False)))

    def _session(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("the runtime node is not started")
        return self.session

    def _spawn(self, name: str, fn: Callable[..., None], *args: Any) -> None:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        """Stop the workers (their inboxes close), then the session; never undeclare across threads."""
        self._stop.set()
        for inbox in self._inboxes.values():
            inbox.close()
        if self._shared is not None:
            self._shared.close()
        self.bundles.stop()
        self.forwarder.stop()
        if self.session is not None:
            try:
                self.session.close()
            except Exception:  # noqa: BLE001
                log.debug("session close", exc_info=True)
        for t in self._threads:
            t.join(timeout=2.0)

    def run(self, stop: threading.Event) -> None:
        self.start()
        try:
            stop.wait()
        finally:
            self.close()

    # ------------------------------------------------------------ callbacks (cheap only)

    def _on_bundle_sample(self, sample: zenoh.Sample) -> None:
        try:
            n = len(sample.payload)
            if n > self.cfg.limits.max_bundle_bytes:  # never copied out of Zenoh; acked all the same
                self.bundles.refuse(Claim(), RejectReason.MALFORMED,
                                    f"{n} bytes on {sample.key_expr} is over the "
                                    f"{self.cfg.limits.max_bundle_bytes}-byte bundle limit", str(sample.key_expr))
                return
            self.bundles.offer(sample.payload.to_bytes(), str(sample.key_expr))
        except Exception as e:  # noqa: BLE001
            self.stats.error("bundle_intake", f"{type(e).__name__}: {e}")

    def _on_discovery_request(self, sample: zenoh.Sample) -> None:
        """A planner asks: forward every crop of the next frame(s) to discovery, with its task."""
        try:
            self.stats.request("received")
            cam = str(sample.key_expr).rsplit("/", 1)[-1]
            if cam not in self._boards:
                self.stats.request("unknown_camera")
                self.stats.log_once("request_unknown_camera", "discovery request for unknown camera %r", cam)
                return
            data = sample.payload.to_bytes()
            if len(data) > 64 << 10:
                raise InputRejected("bad_request", f"request of {len(data)} bytes is over the 64 KiB limit")
            try:
                req = schema.validate(schema.DISCOVERY_REQUEST, json.loads(data))
            except (ValueError, UnicodeDecodeError, RecursionError) as e:
                raise InputRejected("bad_request", f"discovery request: {e}") from None
            lim = self.cfg.limits
            now = time.monotonic()
            with self._requests_lock:
                _, _, last = self._requests.get(cam, (0, None, -1e9))
                if now - last < lim.request_min_interval_s:
                    self.stats.request("rate_limited")
                    return
                self._requests[cam] = (min(int(req["frames"]), lim.request_max_frames), req.get("task"), now)
            log.info("discovery request on camera %s: next %d frame(s), task %r", cam,
                     min(int(req["frames"]), lim.request_max_frames), req.get("task"))
        except InputRejected as e:
            self.stats.request(e.kind)
            self.stats.log_once(e.kind, "%s", e.detail)
        except Exception as e:  # noqa: BLE001 - never let a callback raise
            self.stats.request("request_failed")
            self.stats.log_once("request_failed", "discovery request: %s: %s", type(e).__name__, e)

    def _take_request(self, cam: str) -> tuple[bool, str | None]:
        with self._requests_lock:
            left, task, last = self._requests.get(cam, (0, None, -1e9))
            if left <= 0:
                return False, None
            self._requests[cam] = (left - 1, task, last)
        return True, task

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            msg = self.status()
            query.reply(P.status_key(self.cfg.robot), json.dumps(msg).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001
            self.stats.error("status_failed", f"{type(e).__name__}: {e}")

    def status(self) -> dict[str, Any]:
        snap = self.stats.snapshot()
        for cam, counts in list(self.decode_scales.items()):  # frames per decode scale (0 = not decoded)
            entry = snap["cameras"].get(cam)
            if entry is not None:
                entry["decode_scales"] = {str(k): v for k, v in sorted(list(counts.items()))}
        return P.status_message(robot=self.cfg.robot, active=self.slot.active, snapshot=snap)

    # ------------------------------------------------------------ bundles at start

    def _apply_bundle_file(self) -> None:
        path = Path(self.cfg.bundle)
        try:
            from a4d_edge import bundle as bundle_mod

            data = bundle_mod.pack(bundle_mod.read(path))
        except Exception as e:  # noqa: BLE001 - a missing or broken file is a rejected bundle
            self.stats.error("bundle_file", f"{path}: {e}")
            return
        self.bundles.consider(data, f"file {path}")

    def _query_bundles(self) -> None:
        """Ask discovery peers for their newest bundles (their cache / queryable)."""
        replies = list(self._session().get(P.BUNDLE_KEYS, timeout=self.cfg.query_timeout_s))
        n = 0
        for r in replies:
            if r.ok is None:
                continue
            n += 1
            size = len(r.ok.payload)
            if size > self.cfg.limits.max_bundle_bytes:
                self.stats.error("bundle_too_large", f"{size} bytes from {r.ok.key_expr}")
                self.bundles.refuse(Claim(), RejectReason.MALFORMED,
                                    f"{size} bytes from {r.ok.key_expr} is over the bundle limit", "query")
                continue
            self.bundles.consider(r.ok.payload.to_bytes(), f"query {r.ok.key_expr}")
        log.info("start-up bundle query: %d replies", n)

    def _publish_ack(self, accepted: bool, bundle_id: str | None, version: int | None, kind: str | None,
                     reason: str | None, detail: str) -> None:
        try:
            msg = P.ack_message(robot=self.cfg.robot, accepted=accepted, bundle_id=bundle_id, version=version,
                                kind=kind, reason=reason, detail=detail, active=self.slot.active)
            self._ack_pub.put(json.dumps(msg).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - the session may be closing
            self.stats.error("ack_failed", f"{type(e).__name__}: {e}")

    def _publish_uncertain(self, cam: str, jpeg: bytes, attachment: bytes) -> None:
        self._pubs["uncertain/" + cam].put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG, attachment=attachment)

    # ------------------------------------------------------------ camera workers

    def _keep_crops(self, batch: np.ndarray) -> None:
        """The last real crops, for the next swap's smoke test (a copy: the batch buffer is reused)."""
        self._last_crops = batch[:4].copy()

    def _scale_chooser(self, cam: str) -> Callable[[int | None, int, int], int]:
        """The decode scale of a frame, from boxes known before its pixels are.

        Called on the camera's worker (the ROI board is that worker's alone), after the ROI
        messages that arrived before the frame were parsed. The boxes the frame will be
        served with are known when its ROI set is on the board already, or when no detector
        has been heard on this camera (or the frame has no seq): then the fixed crop or the
        whole frame. Otherwise its ROIs may still come, and the frame is decoded whole.

        - A frame whose detector boxes are all refused (too small, outside) is not decoded at
          all (:data:`~.intake.NOT_DECODED`): it is served with no crops for its header's cost.
        - With ``decode_reduced``, and only for a graph whose resize antialiases
          (:data:`ANTIALIASED`), a JPEG is decoded at the largest scale every box allows.
        """
        cam_cfg = self.cfg.camera(cam) or CameraCfg(cam)
        min_side = self.cfg.limits.min_roi_side_px
        counts = self.decode_scales.setdefault(cam, {})

        def ignore(kind: str, detail: str) -> None:  # counted when the frame is served, not here
            return None

        def choose(seq: int | None, width: int, height: int) -> int:
            board = self._boards[cam]
            rois = board.peek(seq)
            scale = 1
            pcfg = self.slot.active.engine.info.preprocess
            known = rois is not None or seq is None or not board.detector_seen
            if known:
                _, boxes = crop_boxes(rois, cam_cfg.crop, width, height, ignore, min_side)
                if not boxes:
                    scale = NOT_DECODED
                elif self.cfg.decode_reduced and pcfg.interpolation in ANTIALIASED:
                    # else the model must see a full decode's pixels
                    scale = reduced_scale([b for b, _, _ in boxes], int(pcfg.size))
            counts[scale] = counts.get(scale, 0) + 1
            return scale
        return choose

    def _zenoh_decoder(self, cam: str) -> Decoder:
        limits = frame_limits(self.cfg)
        choose = self._scale_chooser(cam)

        def decode(sample: zenoh.Sample) -> Frame:
            received = time.time_ns()
            n = len(sample.payload)
            if n > limits.max_payload_bytes:  # before copying it out of Zenoh
                raise InputRejected("payload_too_large",
                                    f"{n} bytes is over the {limits.max_payload_bytes}-byte limit")
            return frame_from_sample(cam, sample.payload.to_bytes(), str(sample.encoding),
                                     _zbytes(sample.attachment), limits, received, choose_scale=choose)
        return decode

    def _read_rois(self, cam: str, items: Sequence[RoiItem]) -> list[RoiSet]:
        """Parse queued ROI messages on the worker; each bad one counted under its kind."""
        board, lim = self._boards[cam], self.cfg.limits
        sets: list[RoiSet] = []
        for item in items:
            board.heard()  # even a malformed message says a detector publishes here
            try:
                if isinstance(item, InputRejected):
                    raise item
                sets.append(parse_rois(item, lim.max_roi_bytes, lim.max_rois))
            except InputRejected as e:
                self.stats.error(e.kind, e.detail, cam)
            except Exception as e:  # noqa: BLE001 - one message never stops the worker
                self.stats.error("bad_rois", f"{type(e).__name__}: {e}", cam)
        for r in sets:
            board.put(r)
        return sets

    def _camera_loop(self, cam: CameraCfg, inbox: CameraInbox) -> None:
        """Each frame taken ends in exactly one of: ``frame_out`` or ``frame_failed(kind)``."""
        while not self._stop.is_set() and not inbox.closed:
            item, rois = inbox.take(0.5)
            self._read_rois(cam.name, rois)
            if item is None:
                continue
            sample, decode = item
            del item
            self.stats.frame_in(cam.name)
            t_start = time.perf_counter()
            try:
                frame = decode(sample)
            except InputRejected as e:
                self.stats.frame_failed(cam.name, e.kind, e.detail)
                continue
            except Exception as e:  # noqa: BLE001 - an input our checks did not foresee
                log.debug("decode failed", exc_info=True)
                self.stats.frame_failed(cam.name, "decode_failed", f"{type(e).__name__}: {e}")
                continue
            finally:
                del sample
            try:
                self.process(cam, frame, t_start, inbox)
            except Exception as e:  # noqa: BLE001 - one frame's failure never stops the worker
                log.debug("frame failed", exc_info=True)
                self.stats.frame_failed(cam.name, "frame_failed", f"{type(e).__name__}: {e}")

    def process(self, cam: CameraCfg, frame: Frame, t_start: float | None = None,
                inbox: CameraInbox | None = None) -> dict[str, Any] | None:
        """Serve one decoded frame; returns the published message (None: refused, counted).

        Counts the frame as served (``frame_out``) once its message is published, or as
        ``schema_violation``; anything raised before publishing is the caller's to count.
        With ``inference = "shared"`` the crops go to the one inference thread and this
        worker publishes the rows it gets back (:mod:`.infer`).
        """
        t_start = time.perf_counter() - frame.decode_ms / 1e3 if t_start is None else t_start
        cfg, name = self.cfg, cam.name
        seq = frame.seq
        if seq is None:
            seq = self._local_seq.get(name, 0)
            self._local_seq[name] = seq + 1
        t0 = time.perf_counter()

        def more(left_s: float) -> list[RoiSet]:
            return [] if inbox is None else self._read_rois(name, inbox.wait_rois(left_s))

        rois = self._boards[name].wait_for(frame.seq, cfg.limits.roi_wait_ms / 1e3, more)
        t_roi = time.perf_counter()

        def bad_box(kind: str, detail: str) -> None:
            self.stats.error(kind, detail, name)

        mode, boxes = crop_boxes(rois, cam.crop, frame.width, frame.height, bad_box, cfg.limits.min_roi_side_px)
        base = {"decode": frame.decode_ms, "roi_wait": (t_roi - t0) * 1e3}
        shared = self._shared
        if shared is None:
            with self.slot.use(name) as active:
                t1 = time.perf_counter()
                batch, kept = self._prepare(name, frame, active.engine.info.preprocess, boxes, bad_box)
                t2 = time.perf_counter()
                out: dict[str, np.ndarray] | None = None
                if batch is not None:
                    out = active.engine.run(batch, active.head, active.tau)
                    self._keep_crops(batch)
                t3 = time.perf_counter()
                timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": (t3 - t2) * 1e3}
                return self._publish(cam, frame, seq, mode, kept, out, active, rois, timings, t_start)
        pcfg = shared.active_preprocess()
        for _ in range(3):  # a model swap between prepare and the run: prepare again (bounded)
            t1 = time.perf_counter()
            batch, kept = self._prepare(name, frame, pcfg, boxes, bad_box)
            t2 = time.perf_counter()
            if batch is None:
                with self.slot.use(name) as active:
                    timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": 0.0}
                    return self._publish(cam, frame, seq, mode, kept, None, active, rois, timings, t_start)
            try:
                res = shared.run(name, batch, pcfg)
            except PreprocessChanged:
                pcfg = shared.active_preprocess()
                continue
            with released(res):
                t3 = time.perf_counter()
                timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": (t3 - t2) * 1e3}
                return self._publish(cam, frame, seq, mode, kept, res.outputs, res.active, rois, timings, t_start)
        raise RuntimeError("the preprocess config kept changing under three model swaps")

    def _prepare(self, cam: str, frame: Frame, pcfg: PreprocessCfg, boxes: list[Crop],
                 bad_box: Callable[[str, str], None]) -> tuple[np.ndarray | None, list[Crop]]:
        """The frame's crops as one uint8 batch (None without any), in a buffer reused per batch size.

        A frame decoded at a reduced scale is cropped with its boxes scaled down; the
        elongation check still runs on the box's real size, so the same boxes are refused.
        """
        s = int(pcfg.size)
        kept: list[Crop] = []
        crops: list[np.ndarray] = []
        for box in boxes:
            try:
                if frame.scale > 1:
                    check_crop(box[0][2] - box[0][0], box[0][3] - box[0][1], pcfg)
                    crops.append(prepare(frame.image, pcfg, frame.in_image(box[0])))
                else:
                    crops.append(prepare(frame.image, pcfg, box[0]))
                kept.append(box)
            except InputRejected as e:  # bounded work: a crop too thin to resize is skipped, counted
                bad_box(e.kind, e.detail)
        if not crops:
            return None, kept
        key = (cam, len(crops), s)
        buf = self._buffers.get(key)
        if buf is None:
            if len(self._buffers) >= 64:
                self._buffers.clear()
            buf = self._buffers[key] = np.empty((len(crops), s, s, 3), np.uint8)
        for i, c in enumerate(crops):
            buf[i] = c
        return buf, kept

    def _publish(self, cam: CameraCfg, frame: Frame, seq: int, mode: str, boxes: list[Crop],
                 out: dict[str, np.ndarray] | None, active: Active, rois: RoiSet | None, timings: dict[str, float],
                 t_start: float) -> dict[str, Any] | None:
        """Build, check, count and send one affordance message (then its extra outputs)."""
        cfg, name = self.cfg, cam.name
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        try:
            msg = P.affordance_message(
                robot=cfg.robot, camera=name, seq=seq, stamp_ns=frame.stamp_ns, source=frame.source,
                active=active, task=rois.task if rois else None, rois_mode=mode,
                image_size=(frame.width, frame.height), crops=boxes, outputs=out, timings=timings,
                include_embedding=cfg.output.include_embedding)
        except SchemaError as e:
            self.stats.frame_failed(name, "schema_violation", f"outgoing affordance message: {e}")
            return None
        msg["timings_ms"]["total"] = round((time.perf_counter() - t_start) * 1e3, 4)
        payload = json.dumps(msg).encode()
        # counted before the put, so whoever receives the message and then asks for status sees it
        self.stats.frame_out(name, (time.perf_counter() - t_start) * 1e3)
        try:
            self._pubs[name].put(payload, encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - the session may be closing: refused after all, counted once
            self.stats.frame_unserved(name, "publish_failed", f"{type(e).__name__}: {e}")
            return None
        self._after_publish(name, frame, seq, boxes, out, active, rois, msg)
        return msg

    def _after_publish(self, cam: str, frame: Frame, seq: int, boxes: list[Crop], out: dict[str, np.ndarray] | None,
                       active: Active, rois: RoiSet | None, msg: dict[str, Any]) -> None:
        """Extra outputs of a served frame (ROS 2, uncertain crops): a failure is counted, the frame stays served."""
        try:
            if self._ros_out is not None:
                self._ros_out.publish(msg)
            if out is not None:
                self._forward_uncertain(cam, frame, seq, boxes, out, active, rois)
        except Exception as e:  # noqa: BLE001 - the affordance message is already out
            log.debug("after publish", exc_info=True)
            self.stats.error("output_failed", f"{type(e).__name__}: {e}", cam)

    def _forward_uncertain(self, cam: str, frame: Frame, seq: int, boxes: list[Crop], out: dict[str, np.ndarray],
                           active: Active, rois: RoiSet | None) -> None:
        unc = out["uncertain"]
        requested, req_task = self._take_request(cam)
        audits: list[int] = []  # confident crops drawn for an audit (reason "audit")
        if requested:
            chosen = np.arange(min(len(boxes), self.cfg.limits.request_max_crops))
            self.stats.request("served")
        else:
            unsure = unc.any(axis=1)
            chosen = np.flatnonzero(unsure)
            audits = self.forwarder.draw_audits(np.flatnonzero(~unsure))
        task = req_task if req_task is not None else (rois.task if rois else None)
        cosine = graph_dedup_cosine(getattr(active.engine, "metadata", None))
        for i, reason in [(i, "requested" if requested else "uncertain") for i in chosen] + \
                [(i, "audit") for i in audits]:
            box, oid, label = boxes[int(i)]
            x0, y0, x1, y1 = box if frame.scale == 1 else clamp_box(frame.in_image(box), frame.image.shape[1],
                                                                      frame.image.shape[0])
            meta = P.uncertain_meta(robot=self.cfg.robot, camera=cam, seq=seq, stamp_ns=frame.stamp_ns, box=box,
                                    object_id=oid, detector_label=label, task=task, active=active,
                                    prob=out["prob"][i], unc=unc[i], embedding=out["embedding"][i],
                                    reason=reason)
            self.forwarder.offer(frame.image[y0:y1, x0:x1], out["embedding"][i], meta, requested=requested,
                                 graph_cosine=cosine)
