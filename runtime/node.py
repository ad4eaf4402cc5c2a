"""The runtime process: lifecycle, bundles and status around the frame path (docs/design.md §1, §6).

The frame path itself is :mod:`.pipeline`: each camera's frame sources (its Zenoh image
key, ROS 2 topics, ``[[sources]]`` such as a folder) fill one :class:`~.rois.CameraInbox`
together with its ROI subscriber; one :class:`~.pipeline.camera_worker.CameraWorker` per
camera decodes the newest frame, waits briefly for ROIs still to come, runs every crop of
the frame in one batched engine call and hands one :class:`~.pipeline.ServedFrame` to the
:class:`~.pipeline.SinkChain` (affordance JSON, ROS 2 detections, uncertain crops, and any
sink added with :meth:`RuntimeNode.add_sink`). Bundles are decided on the swap thread,
uncertain crops leave on the forwarder thread, and the status queryable only reads
counters: nothing heavy ever runs in a Zenoh callback, and nothing that goes wrong with one
input stops the process. Every frame received ends in exactly one counter (served, refused
by kind, or replaced unread): see :mod:`.status`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from a4d_edge import schema, zenoh_config
from a4d_edge.errors import InputKind, InputRejected, RejectReason
from a4d_edge.keys import TrustedKeys

from . import messages as M
from .active import ActiveSlot, builtin_active
from .config import CameraCfg, RuntimeConfig
from .engine import InferenceEngine
from .forward import UncertainForwarder
from .infer import SharedInference
from .intake import Frame
from .pipeline.camera_worker import CameraWorker
from .pipeline.crop_plan import ANTIALIASED
from .pipeline.discovery_requests import DiscoveryRequests
from .pipeline.sinks import AffordanceJsonSink, FrameSink, RosDetectionsSink, SinkChain, UncertainCropSink
from .pipeline.sources import FrameSource, SourceContext, build_sources, frame_limits
from .rois import CameraInbox, RoiBoard
from .status import Stats
from .swap import BundleManager, Claim

log = logging.getLogger("a4d_edge.runtime")

# a4d_edge.zenoh_config is not annotated; typed handles for this strictly checked module
build_config: Callable[[Any], zenoh.Config] = zenoh_config.build_config
open_session: Callable[[zenoh.Config], zenoh.Session] = zenoh_config.open_session

__all__ = ["ANTIALIASED", "RuntimeNode", "frame_limits"]


class RuntimeNode:
    def __init__(self, cfg: RuntimeConfig):
        self.cfg = cfg
        self.stats = Stats()
        self.session: zenoh.Session | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._boards: dict[str, RoiBoard] = {}
        self._inboxes: dict[str, CameraInbox] = {}
        self._workers: dict[str, CameraWorker] = {}
        self._pubs: dict[str, zenoh.Publisher] = {}  # "uncertain/<camera>" → its publisher
        self._decl: list[Any] = []  # keep declarations alive
        self.sources: list[FrameSource] = []
        self._last_crops: np.ndarray | None = None
        self.requests = DiscoveryRequests(cfg.limits.request_max_frames, cfg.limits.request_min_interval_s)
        self._ros_out: Any = None  # runtime.ros_out.RosOut when a Detection2DArray topic is configured
        # camera → {decode scale: frames}: how often decode_reduced decoded a frame smaller (1 = full)
        self.decode_scales: dict[str, dict[int, int]] = {}
        # every served frame goes to each sink in turn: the affordance message first, then
        # (declared at start) ROS 2 detections and uncertain crops, then sinks added with add_sink
        self.sinks = SinkChain(self.stats)
        self._affordance_sink = AffordanceJsonSink(self.stats)
        self.sinks.add(self._affordance_sink)
        self._extra_sinks: list[FrameSink] = []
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
                                            audit_window_s=lim.audit_window_s, audit_seed=lim.audit_seed,
                                            route=self._uncertain_route, keep_undelivered=lim.keep_undelivered)
        self._shared: SharedInference | None = None
        if cfg.inference == "shared":
            self._shared = SharedInference(self.slot, on_batch=self._keep_crops)

    # ------------------------------------------------------------ lifecycle

    def add_sink(self, sink: FrameSink) -> None:
        """Hand every frame served from now on to ``sink`` too (after the built-in outputs).

        Before :meth:`start` or while running; ``sink.serve`` runs on the camera's worker, and
        a sink that raises is counted (``output_failed``) without costing the other outputs.
        """
        if self.session is None:
            self._extra_sinks.append(sink)  # after the built-in sinks declared at start
        else:
            self.sinks.add(sink)

    def start(self) -> None:
        cfg = self.cfg
        robot = cfg.robot
        self.session = open_session(build_config(cfg.zenoh))
        s = self.session
        self._ack_pub = s.declare_publisher(M.ack_key(robot))
        if cfg.ros.enabled:
            from . import ros_out

            self._ros_out = ros_out.RosOut.declare(s, cfg.ros, self.stats.error)
            if self._ros_out is not None:
                self.sinks.add(RosDetectionsSink(self._ros_out))
        self.sinks.add(UncertainCropSink(robot, self.forwarder, self.requests, self.stats,
                                         cfg.limits.request_max_crops))
        for sink in self._extra_sinks:
            self.sinks.add(sink)
        self._extra_sinks.clear()
        for cam in cfg.cameras:
            self._declare_camera(cam.name)
        ctx = SourceContext(session=s, cfg=cfg, limits=frame_limits(cfg), on_error=self.stats.error)
        self.sources = build_sources(ctx)
        for source in self.sources:
            source.start(self._declare_camera(source.camera))
        if self._shared is not None:
            self._shared.start()
        for name, inbox in self._inboxes.items():
            cam = cfg.camera(name) or CameraCfg(name)
            worker = self._workers[name] = CameraWorker(
                cam, inbox, self._boards[name], cfg, self.stats, self.slot, self.sinks, shared=self._shared,
                keep_crops=self._keep_crops, decode_scales=self.decode_scales.setdefault(name, {}))
            self._spawn(f"a4d-cam-{name}", worker.run, self._stop)
        self._decl.append(s.declare_subscriber(M.BUNDLE_KEYS, self._on_bundle_sample))
        self._decl.append(s.declare_queryable(M.status_key(robot), self._on_status_query))
        self._decl.append(s.declare_subscriber(M.discovery_request_key(robot, "*"), self._on_discovery_request))
        self.forwarder.start()
        tasks: list[Callable[[], object]] = []
        if cfg.bundle:
            tasks.append(self._apply_bundle_file)
        if cfg.query_bundles_at_start:
            tasks.append(self._query_bundles)
        self.bundles.start(tasks)
        self._token = s.liveliness().declare_token(M.alive_key(robot))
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
        self._affordance_sink.declare(s, robot, name)
        pub = self._pubs["uncertain/" + name] = s.declare_publisher(M.uncertain_key(robot, name))

        def on_matching(status: Any) -> None:  # Zenoh's thread: only tell the forwarder
            if status.matching:
                self.forwarder.route_back(name)

        self._decl.append(pub.declare_matching_listener(on_matching))

        def on_rois(sample: zenoh.Sample) -> None:  # Zenoh's receive thread: copy and queue only
            try:
                n = len(sample.payload)
                if n > lim.max_roi_bytes:  # never copied out of Zenoh
                    inbox.put_rois(InputRejected(InputKind.ROIS_TOO_LARGE, f"ROI message of {n} bytes is over the "
                                                 f"{lim.max_roi_bytes}-byte limit"))
                else:
                    inbox.put_rois(sample.payload.to_bytes())
            except Exception as e:  # noqa: BLE001 - never let a callback raise
                self.stats.error("rois_intake", f"{type(e).__name__}: {e}", name)

        self._decl.append(s.declare_subscriber(M.rois_key(robot, name),
                                               zenoh.handlers.Callback(on_rois, indirect=False)))
        return inbox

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
        for inbox in self._inboxes.values():  # first: a source waiting for room in its inbox stops waiting
            inbox.close()
        for source in self.sources:
            try:
                source.close()
            except Exception:  # noqa: BLE001 - a source that cannot stop is left to its daemon thread
                log.debug("source close", exc_info=True)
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
            t.join(timeout=self.cfg.limits.stop_join_s)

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
            if len(data) > self.cfg.limits.max_request_bytes:
                raise InputRejected(InputKind.BAD_REQUEST, f"request of {len(data)} bytes is over the limit of "
                                    f"{self.cfg.limits.max_request_bytes} (limits.max_request_bytes)")
            try:
                req = schema.validate(schema.DISCOVERY_REQUEST, json.loads(data))
            except (ValueError, UnicodeDecodeError, RecursionError) as e:
                raise InputRejected(InputKind.BAD_REQUEST, f"discovery request: {e}") from None
            granted = self.requests.accept(cam, int(req["frames"]), req.get("task"))
            if granted is None:
                self.stats.request("rate_limited")
                return
            log.info("discovery request on camera %s: next %d frame(s), task %r", cam, granted, req.get("task"))
        except InputRejected as e:
            self.stats.request(e.kind)
            self.stats.log_once(e.kind, "%s", e.detail)
        except Exception as e:  # noqa: BLE001 - never let a callback raise
            self.stats.request("request_failed")
            self.stats.log_once("request_failed", "discovery request: %s: %s", type(e).__name__, e)

    def _on_status_query(self, query: zenoh.Query) -> None:
        try:
            msg = self.status()
            query.reply(M.status_key(self.cfg.robot), json.dumps(msg).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001
            self.stats.error("status_failed", f"{type(e).__name__}: {e}")

    def status(self) -> dict[str, Any]:
        snap = self.stats.snapshot()
        for cam, counts in list(self.decode_scales.items()):  # frames per decode scale (0 = not decoded)
            entry = snap["cameras"].get(cam)
            if entry is not None:
                entry["decode_scales"] = {str(k): v for k, v in sorted(list(counts.items()))}
        return M.status_message(robot=self.cfg.robot, active=self.slot.active, snapshot=snap)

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
        replies = list(self._session().get(M.BUNDLE_KEYS, timeout=self.cfg.query_timeout_s))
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
            msg = M.ack_message(robot=self.cfg.robot, accepted=accepted, bundle_id=bundle_id, version=version,
                                kind=kind, reason=reason, detail=detail, active=self.slot.active)
            self._ack_pub.put(json.dumps(msg).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as e:  # noqa: BLE001 - the session may be closing
            self.stats.error("ack_failed", f"{type(e).__name__}: {e}")

    def _uncertain_route(self, cam: str) -> bool:
        """Does a subscriber (the discovery peer, a recorder) match ``cam``'s uncertain key now?"""
        pub: Any = self._pubs.get("uncertain/" + cam)  # the stub says bool; it is a MatchingStatus
        return pub is not None and bool(pub.matching_status.matching)

    def _publish_uncertain(self, cam: str, jpeg: bytes, attachment: bytes) -> None:
        self._pubs["uncertain/" + cam].put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG, attachment=attachment)

    # ------------------------------------------------------------ camera workers

    def _keep_crops(self, batch: np.ndarray) -> None:
        """The last real crops, for the next swap's smoke test (a copy: the batch buffer is reused)."""
        self._last_crops = batch[:self.cfg.limits.smoke_crops].copy()

    def process(self, cam: CameraCfg, frame: Frame, t_start: float | None = None) -> dict[str, Any] | None:
        """Serve one decoded frame on ``cam``'s worker path; → the affordance message (None: refused, counted)."""
        served = self._workers[cam.name].serve(frame, t_start)
        return None if served is None else dict(served.message)
