"""One camera's worker: inbox → decode (scale from the crop plan) → ROIs → engine → served frame → sinks.

The worker is the only reader of its camera's inbox and ROI board. For each frame it
takes (with the ROI messages that arrived before it) it decodes the frame, makes the
frame's :class:`~.crop_plan.CropPlan` once, prepares every crop in one batch, runs the
engine (itself, or through the shared inference thread), builds the affordance message and
hands one :class:`~.served.ServedFrame` to the :class:`~.sinks.SinkChain`. Every frame
taken ends in exactly one counter: ``frame_out`` or ``frame_failed(kind)``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from a4d_edge.errors import InputRejected
from a4d_edge.preprocess import PreprocessCfg, check_crop, prepare
from a4d_edge.schema import SchemaError

from .. import messages as M
from ..active import Active, ActiveSlot
from ..config import CameraCfg, RuntimeConfig
from ..infer import PreprocessChanged, SharedInference, released
from ..intake import EncodedFrame, Frame
from ..rois import CameraInbox, Crop, RoiBoard, RoiItem, RoiSet, parse_rois
from ..status import Stats
from .crop_plan import CropPlan, plan_crops
from .served import ServedFrame
from .sinks import SinkChain

log = logging.getLogger("a4d_edge.runtime")

MAX_BUFFERS = 64  # crop batch buffers kept per camera (by batch size and input side)


class CameraWorker:
    def __init__(self, cam: CameraCfg, inbox: CameraInbox, board: RoiBoard, cfg: RuntimeConfig, stats: Stats,
                 slot: ActiveSlot, sinks: SinkChain, *, shared: SharedInference | None = None,
                 keep_crops: Callable[[np.ndarray], None] | None = None,
                 decode_scales: dict[int, int] | None = None):
        self.cam, self.inbox, self.board = cam, inbox, board
        self.cfg, self.stats, self.slot, self.sinks = cfg, stats, slot, sinks
        self.shared = shared
        self.keep_crops = keep_crops
        # {decode scale: frames}: how often a frame was decoded smaller (1 = full, 0 = not at all)
        self.decode_scales = {} if decode_scales is None else decode_scales
        self._local_seq = 0
        self._buffers: dict[tuple[int, int], np.ndarray] = {}  # crop batches by (n, size), reused

    @property
    def name(self) -> str:
        return self.cam.name

    # ------------------------------------------------------------ the loop

    def run(self, stop: threading.Event) -> None:
        """Each frame taken ends in exactly one of: ``frame_out`` or ``frame_failed(kind)``."""
        name, inbox = self.cam.name, self.inbox
        while not stop.is_set() and not inbox.closed:
            item, rois = inbox.take(0.5)
            self.read_rois(rois)
            if item is None:
                continue
            self.stats.frame_in(name)
            t_start = time.perf_counter()
            try:
                frame, plan = self.decode(item)
            except InputRejected as e:
                self.stats.frame_failed(name, e.kind, e.detail)
                continue
            except Exception as e:  # noqa: BLE001 - an input our checks did not foresee
                log.debug("decode failed", exc_info=True)
                self.stats.frame_failed(name, "decode_failed", f"{type(e).__name__}: {e}")
                continue
            finally:
                del item
            try:
                self.serve(frame, t_start, plan)
            except Exception as e:  # noqa: BLE001 - one frame's failure never stops the worker
                log.debug("frame failed", exc_info=True)
                self.stats.frame_failed(name, "frame_failed", f"{type(e).__name__}: {e}")

    def read_rois(self, items: Sequence[RoiItem]) -> list[RoiSet]:
        """Parse queued ROI messages; each bad one counted under its kind."""
        board, lim, name = self.board, self.cfg.limits, self.cam.name
        sets: list[RoiSet] = []
        for item in items:
            board.heard()  # even a malformed message says a detector publishes here
            try:
                if isinstance(item, InputRejected):
                    raise item
                sets.append(parse_rois(item, lim.max_roi_bytes, lim.max_rois))
            except InputRejected as e:
                self.stats.error(e.kind, e.detail, name)
            except Exception as e:  # noqa: BLE001 - one message never stops the worker
                self.stats.error("bad_rois", f"{type(e).__name__}: {e}", name)
        for r in sets:
            board.put(r)
        return sets

    # ------------------------------------------------------------ decode

    def decode(self, item: EncodedFrame) -> tuple[Frame, CropPlan | None]:
        """The frame, and its crop plan when its boxes were known before its pixels.

        The boxes are known when the frame's ROI set is on the board already, or when no
        detector has been heard on this camera (or the frame has no seq): then the fixed crop
        or the whole frame. Otherwise its ROIs may still come: no plan yet, a full decode.
        A frame whose every detector box is refused is not decoded at all
        (:data:`~..intake.NOT_DECODED`); with ``decode_reduced`` and an antialiasing resize a
        JPEG is decoded at the largest scale every box allows (:meth:`CropPlan.decode_scale`).
        """
        planned: list[CropPlan] = []
        counts = self.decode_scales

        def choose(seq: int | None, width: int, height: int) -> int:
            board = self.board
            rois = board.peek(seq)
            scale = 1
            if rois is not None or seq is None or not board.detector_seen:
                plan = plan_crops(rois, self.cam.crop, width, height, self.cfg.limits.min_roi_side_px)
                planned.append(plan)
                scale = plan.decode_scale(self.slot.active.engine.info.preprocess, self.cfg.decode_reduced)
            counts[scale] = counts.get(scale, 0) + 1
            return scale

        frame = item.decode(choose)
        return frame, (planned[-1] if planned else None)

    # ------------------------------------------------------------ serve

    def serve(self, frame: Frame, t_start: float | None = None, plan: CropPlan | None = None) -> ServedFrame | None:
        """Serve one decoded frame → what the sinks got (None: refused, counted).

        Counts the frame as served (``frame_out``) before the sinks run, or as
        ``schema_violation``; anything raised before that is the caller's to count.
        """
        t_start = time.perf_counter() - frame.decode_ms / 1e3 if t_start is None else t_start
        cfg, name = self.cfg, self.cam.name
        seq = frame.seq
        if seq is None:
            seq = self._local_seq
            self._local_seq += 1
        t0 = time.perf_counter()

        def more(left_s: float) -> list[RoiSet]:
            return self.read_rois(self.inbox.wait_rois(left_s))

        rois = self.board.wait_for(frame.seq, cfg.limits.roi_wait_ms / 1e3, more)
        t_roi = time.perf_counter()
        if plan is None or not plan.fits(rois, frame.width, frame.height):
            plan = plan_crops(rois, self.cam.crop, frame.width, frame.height, cfg.limits.min_roi_side_px)
        for kind, detail in plan.refused:
            self.stats.error(kind, detail, name)
        base = {"decode": frame.decode_ms, "roi_wait": (t_roi - t0) * 1e3}
        shared = self.shared
        if shared is None:
            with self.slot.use(name) as active:
                t1 = time.perf_counter()
                batch, kept = self._prepare(frame, active.engine.info.preprocess, plan.crops)
                t2 = time.perf_counter()
                out: dict[str, np.ndarray] | None = None
                if batch is not None:
                    out = active.engine.run(batch, active.head, active.tau)
                t3 = time.perf_counter()
                timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": (t3 - t2) * 1e3}
                served = self._hand_out(frame, seq, rois, plan, kept, out, active, timings, t_start, t3)
            if batch is not None and self.keep_crops is not None:  # once the message is out: off its latency
                self.keep_crops(batch)
            return served
        pcfg = shared.active_preprocess()
        for _ in range(3):  # a model swap between prepare and the run: prepare again (bounded)
            t1 = time.perf_counter()
            batch, kept = self._prepare(frame, pcfg, plan.crops)
            t2 = time.perf_counter()
            if batch is None:
                with self.slot.use(name) as active:
                    timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": 0.0}
                    return self._hand_out(frame, seq, rois, plan, kept, None, active, timings, t_start, t2)
            try:
                res = shared.run(name, batch, pcfg)
            except PreprocessChanged:
                pcfg = shared.active_preprocess()
                continue
            with released(res):
                t3 = time.perf_counter()
                timings = {**base, "preprocess": (t2 - t1) * 1e3, "inference": (t3 - t2) * 1e3}
                return self._hand_out(frame, seq, rois, plan, kept, res.outputs, res.active, timings, t_start, t3)
        raise RuntimeError("the preprocess config kept changing under three model swaps")

    def _prepare(self, frame: Frame, pcfg: PreprocessCfg,
                 boxes: Sequence[Crop]) -> tuple[np.ndarray | None, list[Crop]]:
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
                self.stats.error(e.kind, e.detail, self.cam.name)
        if not crops:
            return None, kept
        key = (len(crops), s)
        buf = self._buffers.get(key)
        if buf is None:
            if len(self._buffers) >= MAX_BUFFERS:
                self._buffers.clear()
            buf = self._buffers[key] = np.empty((len(crops), s, s, 3), np.uint8)
        for i, c in enumerate(crops):
            buf[i] = c
        return buf, kept

    def _hand_out(self, frame: Frame, seq: int, rois: RoiSet | None, plan: CropPlan, kept: list[Crop],
                  out: dict[str, np.ndarray] | None, active: Active, timings: dict[str, float], t_start: float,
                  t_end: float) -> ServedFrame | None:
        """Build and check the message, count the frame as served, then every sink in turn."""
        name = self.cam.name
        timings["total"] = (t_end - t_start) * 1e3  # the one clock reading of the frame's end
        try:
            msg = M.affordance_message(
                robot=self.cfg.robot, camera=name, seq=seq, stamp_ns=frame.stamp_ns, source=frame.source,
                active=active, task=rois.task if rois else None, rois_mode=plan.mode,
                image_size=(frame.width, frame.height), crops=kept, outputs=out, timings=timings,
                include_embedding=self.cfg.output.include_embedding)
        except SchemaError as e:
            self.stats.frame_failed(name, "schema_violation", f"outgoing affordance message: {e}")
            return None
        served = ServedFrame(camera=name, seq=seq, frame=frame, rois=rois, plan=plan, crops=kept, outputs=out,
                             active=active, timings_ms=msg["timings_ms"], message=msg)
        # counted before any sink sends it, so whoever receives the message and then asks for status sees it
        self.stats.frame_out(name, timings["total"])
        self.sinks.serve(served)
        return served


__all__ = ["CameraWorker"]
