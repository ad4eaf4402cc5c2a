"""The runtime process: Zenoh in, onnxruntime, Zenoh out (docs/design.md §1, §6).

One worker thread per camera takes the newest frame, waits briefly for its ROIs, runs
every crop of the frame in one batched engine call and publishes one affordance
message. Bundles are decided on the swap thread, uncertain crops leave on the forwarder
thread, and the status queryable only reads counters: nothing heavy ever runs in a Zenoh
callback, and nothing that goes wrong with one input stops the process.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from a4d_edge.keys import TrustedKeys
from a4d_edge.preprocess import prepare
from a4d_edge import schema
from a4d_edge.schema import SchemaError
from a4d_edge.zenoh_config import build_config, open_session

from . import publish as P
from .config import CameraCfg, RuntimeConfig
from .engine import InferenceEngine
from .forward import UncertainForwarder
from a4d_edge.errors import InputRejected

from .intake import Frame, frame_from_sample
from .rois import RoiBoard, crop_boxes, parse_rois
from .status import Stats
from .swap import ActiveSlot, BundleManager, builtin_active

log = logging.getLogger("a4d_edge.runtime")


def _zbytes(z) -> bytes | None:
    return None if z is None else z.to_bytes()


class RuntimeNode:
    def __init__(self, cfg: RuntimeConfig):
        self.cfg = cfg
        self.stats = Stats()
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._boards: dict[str, RoiBoard] = {}
        self._pubs: dict[str, object] = {}
        self._decl: list = []  # keep declarations alive
        self._last_crops: np.ndarray | None = None
        # camera → (frames still to forward whole, task, monotonic time of the last accepted request)
        self._requests: dict[str, tuple[int, str | None, float]] = {}
        self._requests_lock = threading.Lock()
        self._local_seq: dict[str, int] = {}
        self.trusted = TrustedKeys.load(cfg.trusted_keys) if cfg.trusted_keys else TrustedKeys()
        for kid in self.trusted.demo_key_ids():
            log.warning("trusting DEMO key %s (%s): its private half is public, anyone can sign bundles "
                        "this robot accepts; use your own key (a4d-edge keys new) outside demos",
                        kid, self.trusted.comments[kid])
        t0 = time.perf_counter()
        model = Path(cfg.model)
        if not model.is_file():
            raise FileNotFoundError(f"model {model} does not exist (set model = \"...\" or --set model=PATH)")
        engine = InferenceEngine(model, threads=cfg.threads)
        self.slot = ActiveSlot(builtin_active(engine, cfg.tau))
        log.info("loaded %s in %.0f ms: encoder %s, D=%d, %dpx, precision %s, graph head v%d %s",
                 model, (time.perf_counter() - t0) * 1e3, engine.info.fingerprint[:16], engine.info.embedding_dim,
                 engine.size, engine.info.precision, engine.info.bundle_version, list(engine.info.affordances))
        if not len(self.trusted):
            log.warning("no trusted bundle keys configured: every bundle will be rejected (untrusted_key)")
        self.bundles = BundleManager(self.slot, self.trusted, self.stats, state_dir=cfg.state_dir, tau=cfg.tau,
                                     threads=cfg.threads, ack=self._publish_ack,
                                     max_bytes=cfg.limits.max_bundle_bytes, queue_size=cfg.limits.bundle_queue,
                                     last_crops=lambda: self._last_crops)
        self.bundles.resume()
        log.info("active: %s", self.slot.active.describe())
        lim = cfg.limits
        self.forwarder = UncertainForwarder(self._publish_uncertain, self.stats, rate=lim.uncertain_rate,
                                            burst=lim.uncertain_burst, dedup_window_s=lim.dedup_window_s,
                                            dedup_threshold=lim.dedup_threshold, dedup_max=lim.dedup_max,
                                            queue_size=lim.uncertain_queue)

    # ------------------------------------------------------------ lifecycle

    def start(self) -> None:
        cfg = self.cfg
        robot = cfg.robot
        self.session = open_session(build_config(cfg.zenoh))
        s = self.session
        self._ack_pub = s.declare_publisher(P.ack_key(robot))
        for cam in cfg.cameras:
            self._declare_camera(cam.name)
            sub = s.declare_subscriber(P.image_key(robot, cam.name), zenoh.handlers.RingChannel(1))
            self._decl.append(sub)
            decode = self._zenoh_decoder(cam.name)
            self._spawn(f"a4d-cam-{cam.name}", self._camera_loop, cam, sub, decode)
        if cfg.ros.enabled:
            from . import ros

            for topic in cfg.ros.topics:
                cam_name = topic.camera or topic.topic.strip("/").split("/")[-1]
                cam = cfg.camera(cam_name) or CameraCfg(cam_name)
                self._declare_camera(cam_name)
                key = ros.topic_key(cfg.ros.domain, topic.topic, topic.type)
                sub = s.declare_subscriber(key, zenoh.handlers.RingChannel(1))
                self._decl.append(sub)
                log.info("ROS 2: %s (%s) on key %s as camera %s", topic.topic, topic.type, key, cam_name)
                self._spawn(f"a4d-ros-{cam_name}", self._camera_loop, cam, sub,
                            ros.make_decoder(cam_name, topic.type, cfg.limits.max_payload_bytes))
        self._decl.append(s.declare_subscriber(P.BUNDLE_KEYS, self._on_bundle_sample))
        self._decl.append(s.declare_queryable(P.status_key(robot), self._on_status_query))
        self._decl.append(s.declare_subscriber(P.discovery_request_key(robot, "*"), self._on_discovery_request))
        self.forwarder.start()
        tasks = []
        if cfg.bundle:
            tasks.append(self._apply_bundle_file)
        if cfg.query_bundles_at_start:
            tasks.append(self._query_bundles)
        self.bundles.start(tasks)
        self._token = s.liveliness().declare_token(P.alive_key(robot))
        log.info("serving robot %s, cameras %s, zenoh %s listen=%s connect=%s", robot,
                 [c for c in self._boards], cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect)

    def _declare_camera(self, name: str) -> None:
        robot = self.cfg.robot
        if name in self._boards:
            return
        self._boards[name] = RoiBoard(self.cfg.limits.roi_cache)
        self._pubs[name] = self.session.declare_publisher(P.affordance_key(robot, name))
        self._pubs["uncertain/" + name] = self.session.declare_publisher(P.uncertain_key(robot, name))
        self._decl.append(self.session.declare_subscriber(P.rois_key(robot, name), self._rois_callback(name)))

    def _spawn(self, name, fn, *args) -> None:
        t = threading.Thread(target=fn, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def close(self) -> None:
        """Stop threads by closing the session (recv() then raises); never undeclare across threads."""
        self._stop.set()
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

    def _rois_callback(self, cam: str):
        board = self._boards[cam]
        lim = self.cfg.limits

        def on_rois(sample) -> None:
            board.heard()
            try:
                board.put(parse_rois(sample.payload.to_bytes(), lim.max_payload_bytes, lim.max_rois))
            except InputRejected as e:
                self.stats.error(e.kind, e.detail, cam)
            except Exception as e:  # noqa: BLE001 - never let a callback raise
                self.stats.error("bad_rois", f"{type(e).__name__}: {e}", cam)
        return on_rois

    def _on_bundle_sample(self, sample) -> None:
        try:
            if len(sample.payload) > self.cfg.limits.max_bundle_bytes:
                self.stats.error("bundle_too_large", f"{len(sample.payload)} bytes on {sample.key_expr}")
                return
            self.bundles.offer(sample.payload.to_bytes(), str(sample.key_expr))
        except Exception as e:  # noqa: BLE001
            self.stats.error("bundle_intake", f"{type(e).__name__}: {e}")

    def _on_discovery_request(self, sample) -> None:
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
            except (ValueError, UnicodeDecodeError) as e:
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

    def _on_status_query(self, query) -> None:
        try:
            msg = self.status()
            query.reply(P.status_key(self.cfg.robot), json.dumps(msg).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001
            self.stats.error("status_failed", f"{type(e).__name__}: {e}")

    def status(self) -> dict:
        return P.status_message(robot=self.cfg.robot, active=self.slot.active, snapshot=self.stats.snapshot())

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
        replies = list(self.session.get(P.BUNDLE_KEYS, timeout=self.cfg.query_timeout_s))
        n = 0
        for r in replies:
            if r.ok is None:
                continue
            n += 1
            if len(r.ok.payload) > self.cfg.limits.max_bundle_bytes:
                self.stats.error("bundle_too_large", f"{len(r.ok.payload)} bytes from {r.ok.key_expr}")
                continue
            self.bundles.consider(r.ok.payload.to_bytes(), f"query {r.ok.key_expr}")
        log.info("start-up bundle query: %d replies", n)

    def _publish_ack(self, accepted, bundle_id, version, kind, reason, detail) -> None:
        try:
            msg = P.ack_message(robot=self.cfg.robot, accepted=accepted, bundle_id=bundle_id, version=version,
                                kind=kind, reason=reason, detail=detail, active=self.slot.active)
            self._ack_pub.put(json.dumps(msg).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - the session may be closing
            self.stats.error("ack_failed", f"{type(e).__name__}: {e}")

    def _publish_uncertain(self, cam: str, jpeg: bytes, attachment: bytes) -> None:
        self._pubs["uncertain/" + cam].put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG, attachment=attachment)

    # ------------------------------------------------------------ camera workers

    def _zenoh_decoder(self, cam: str):
        limit = self.cfg.limits.max_payload_bytes

        def decode(sample) -> Frame:
            received = time.time_ns()
            if len(sample.payload) > limit:  # before copying it out of Zenoh
                raise InputRejected("payload_too_large", f"{len(sample.payload)} bytes is over the {limit}-byte limit")
            return frame_from_sample(cam, sample.payload.to_bytes(), str(sample.encoding),
                                     _zbytes(sample.attachment), limit, received)
        return decode

    def _camera_loop(self, cam: CameraCfg, sub, decode) -> None:
        while not self._stop.is_set():
            try:
                sample = sub.recv()
            except zenoh.ZError:
                break  # the session was closed
            except Exception as e:  # noqa: BLE001
                self.stats.error("recv_failed", f"{type(e).__name__}: {e}", cam.name)
                break
            t_start = time.perf_counter()
            try:
                frame = decode(sample)
            except InputRejected as e:
                self.stats.error(e.kind, e.detail, cam.name)
                continue
            except Exception as e:  # noqa: BLE001
                self.stats.error("bad_image", f"{type(e).__name__}: {e}", cam.name)
                continue
            try:
                self.process(cam, frame, t_start)
            except Exception as e:  # noqa: BLE001 - one frame's failure never stops the worker
                log.debug("frame failed", exc_info=True)
                self.stats.error("frame_failed", f"{type(e).__name__}: {e}", cam.name)

    def process(self, cam: CameraCfg, frame: Frame, t_start: float | None = None) -> dict | None:
        """Serve one decoded frame; returns the published message."""
        t_start = time.perf_counter() - frame.decode_ms / 1e3 if t_start is None else t_start
        cfg = self.cfg
        seq = frame.seq
        if seq is None:
            seq = self._local_seq.get(cam.name, 0)
            self._local_seq[cam.name] = seq + 1
        self.stats.frame_in(cam.name, frame.seq)
        t0 = time.perf_counter()
        rois = self._boards[cam.name].wait_for(frame.seq, cfg.limits.roi_wait_ms / 1e3)
        t_roi = time.perf_counter()

        def bad_box(detail: str) -> None:
            self.stats.error("bad_roi_box", detail, cam.name)

        mode, boxes = crop_boxes(rois, cam.crop, frame.width, frame.height, bad_box)
        with self.slot.use(cam.name) as active:
            t1 = time.perf_counter()
            pcfg = active.engine.info.preprocess
            crops = [prepare(frame.image, pcfg, box) for box, _, _ in boxes]
            t2 = time.perf_counter()
            if crops:
                batch = np.stack(crops)
                out = active.engine.run(batch, active.head, active.tau)
                self._last_crops = batch[:4]
            else:
                out = None
            t3 = time.perf_counter()
            timings = {"decode": frame.decode_ms, "roi_wait": (t_roi - t0) * 1e3, "preprocess": (t2 - t1) * 1e3,
                       "inference": (t3 - t2) * 1e3, "total": (t3 - t_start) * 1e3}
            try:
                msg = P.affordance_message(
                    robot=cfg.robot, camera=cam.name, seq=seq, stamp_ns=frame.stamp_ns, source=frame.source,
                    active=active, task=rois.task if rois else None, rois_mode=mode,
                    image_size=(frame.width, frame.height), crops=boxes, outputs=out, timings=timings,
                    include_embedding=cfg.output.include_embedding)
            except SchemaError as e:
                self.stats.error("schema_violation", f"outgoing affordance message: {e}", cam.name)
                return None
            msg["timings_ms"]["total"] = round((time.perf_counter() - t_start) * 1e3, 4)
            self._pubs[cam.name].put(json.dumps(msg).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
            total_ms = (time.perf_counter() - t_start) * 1e3
            if out is not None:
                self._forward_uncertain(cam.name, frame, seq, boxes, out, active, rois)
        self.stats.frame_out(cam.name, total_ms)
        return msg

    def _forward_uncertain(self, cam, frame, seq, boxes, out, active, rois) -> None:
        unc = out["uncertain"]
        requested, req_task = self._take_request(cam)
        if requested:
            chosen = np.arange(min(len(boxes), self.cfg.limits.request_max_crops))
            self.stats.request("served")
        else:
            chosen = np.flatnonzero(unc.any(axis=1))
        task = req_task if req_task is not None else (rois.task if rois else None)
        for i in chosen:
            box, oid, label = boxes[int(i)]
            x0, y0, x1, y1 = box
            meta = P.uncertain_meta(robot=self.cfg.robot, camera=cam, seq=seq, stamp_ns=frame.stamp_ns, box=box,
                                    object_id=oid, detector_label=label, task=task, active=active,
                                    prob=out["prob"][i], unc=unc[i], embedding=out["embedding"][i],
                                    reason="requested" if requested else "uncertain")
            self.forwarder.offer(frame.image[y0:y1, x0:x1], out["embedding"][i], meta, requested=requested)
