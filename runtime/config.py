"""The runtime's configuration (``a4d-edge run --config``): the dataclasses of its TOML.

Loaded by the one config loader, :func:`a4d_edge.config.load_config`: ``--set a.b=VALUE`` parses
VALUE as a TOML value (``--set zenoh.connect=["tcp/127.0.0.1:7447"]``, ``--set tau=0.2``) and falls
back to a plain string (``--set robot=r2``); unknown keys are errors; the fields declared with
``path_field`` (model, state_dir, bundle, trusted_keys, a source's path, the Zenoh file paths) are
relative to the config file when written in it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from a4d_edge.config import path_field
from a4d_edge.contract import SEGMENT_RULE, check_tau, is_segment
from a4d_edge.errors import ConfigError
from a4d_edge.zenoh_config import TlsSettings, ZenohSettings

if TYPE_CHECKING:
    from .intake import FrameLimits

NATIVE_STDERR = ("log", "inherit")
# How camera workers reach the engine (docs/runtime.md): each runs its own engine.run, or all
# hand their crops to one inference thread that batches the cameras' pending frames together.
INFERENCE_MODES = ("per_camera", "shared")


@dataclass
class CameraCfg:
    name: str
    # Fixed crop [x0, y0, x1, y1] in pixels used when no detector ROIs come with a frame.
    crop: list[float] | None = None

    def __post_init__(self) -> None:
        if not is_segment(self.name):  # the one pattern for names in keys (the peer refuses others)
            raise ConfigError(f"camera name {self.name!r} must be a key segment: {SEGMENT_RULE}")
        if self.crop is not None and (len(self.crop) != 4 or not (self.crop[2] > self.crop[0]
                                                                    and self.crop[3] > self.crop[1])):
            raise ConfigError(f"camera {self.name}: crop must be [x0, y0, x1, y1] with x1 > x0, y1 > y0")


_FRAME = "a4d.runtime.frame_limit"


def _frame(default: Any, name: str = "") -> Any:
    """A :class:`Limits` field that is also a field of :class:`FrameLimits` (under ``name``, default: its own)."""
    return field(default=default, metadata={_FRAME: name})


@dataclass
class Limits:
    max_payload_bytes: int = _frame(8 << 20)  # images and bundles over this are dropped unread
    max_bundle_bytes: int = 256 << 20
    # Bounded work per frame, checked from the header before decoding (docs/runtime.md)
    max_pixels: int = _frame(4096 * 2304)  # 9.4 Mpx: DCI 4K (4096×2160) fits
    max_side: int = _frame(8192)
    max_aspect_ratio: float = _frame(16.0, "max_aspect")  # long side / short side of a frame
    max_attachment_bytes: int = _frame(64 << 10)
    max_roi_bytes: int = 64 << 10  # an ROI message over this is refused unread (rois_too_large)
    min_roi_side_px: int = 8  # a detector box thinner than this is skipped (roi_too_small)
    roi_wait_ms: float = 30.0  # how long a frame waits for its ROIs once a detector has been seen
    max_rois: int = 64
    uncertain_rate: float = 2.0  # tokens per second
    uncertain_burst: int = 5
    # Duplicates of a crop forwarded in the last dedup_window_s: same detector object id, else same
    # pixels, else (only with a threshold) an embedding cosine ≥ the threshold (runtime/forward.py, Dedup).
    dedup_window_s: float = 10.0
    # unset: the graph's validated a4d.dedup_cosine, and no embedding rule when it has none;
    # a cosine in (0, 1]: that threshold instead; 0: no embedding rule at all
    dedup_threshold: float | None = None
    dedup_max: int = 256
    # Audit crops: a random share of the crops whose every affordance is decided, forwarded with
    # reason "audit" on their own budget (never taken from uncertain crops); 0 = none
    audit_fraction: float = 0.02  # probability per confident crop
    audit_rate: float = 0.5  # audit crops per second (their own token bucket) ...
    audit_burst: int = 2  # ... with this burst
    audit_window_s: float = 600.0  # one object (id or pixels) is audited at most once in this window
    audit_seed: int | None = None  # seed of the audit draw (unset: random); tests fix it
    uncertain_queue: int = 16
    # crops kept per camera when they cannot be delivered (no subscriber on the uncertain key, a
    # failed put), newest first, sent when the route is back; 0 = count them only
    keep_undelivered: int = 4
    bundle_queue: int = 4
    roi_cache: int = 64
    roi_queue: int = 64  # ROI messages waiting for the camera worker (the oldest is dropped, counted)
    # Discovery on request (a planner asks for every crop of the next frames, docs/runtime.md)
    request_max_frames: int = 3  # a request for more frames is cut to this
    request_min_interval_s: float = 1.0  # per camera; requests closer together are refused
    request_max_crops: int = 32  # crops forwarded per requested frame
    max_request_bytes: int = 64 << 10  # a discovery request over this is refused unread (bad_request)
    # The runtime's own housekeeping
    smoke_crops: int = 4  # the last real crops kept to smoke-test the next bundle with (docs/runtime.md)
    stop_join_s: float = 2.0  # at stop, how long each worker thread is waited for before it is left behind

    def frame(self) -> FrameLimits:
        """What one frame may cost, as the decoder checks it: the fields declared with ``_frame``."""
        from .intake import FrameLimits

        return FrameLimits(**{f.metadata[_FRAME] or f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                              if _FRAME in f.metadata})

    def __post_init__(self) -> None:
        for name in ("max_payload_bytes", "max_bundle_bytes", "max_pixels", "max_side", "max_attachment_bytes",
                     "max_roi_bytes", "min_roi_side_px", "max_rois", "roi_queue", "bundle_queue",
                     "max_request_bytes", "smoke_crops"):
            if getattr(self, name) < 1:
                raise ConfigError(f"limits.{name} must be at least 1, got {getattr(self, name)}")
        if self.max_aspect_ratio < 1:
            raise ConfigError(f"limits.max_aspect_ratio must be at least 1, got {self.max_aspect_ratio}")
        if self.dedup_threshold is not None and not 0.0 <= self.dedup_threshold <= 1.0:
            raise ConfigError(f"limits.dedup_threshold must be a cosine in [0, 1] (0: no embedding dedup), "
                              f"got {self.dedup_threshold}")
        if not 0.0 <= self.audit_fraction <= 1.0:
            raise ConfigError(f"limits.audit_fraction must lie in [0, 1], got {self.audit_fraction}")
        for name in ("audit_rate", "audit_burst", "audit_window_s", "uncertain_rate", "uncertain_burst",
                     "dedup_window_s", "keep_undelivered", "stop_join_s"):
            if getattr(self, name) < 0:
                raise ConfigError(f"limits.{name} must not be negative, got {getattr(self, name)}")


@dataclass
class ConnectRetry:
    """Zenoh's ``connect/retry``: how soon a lost or refused connect endpoint is tried again.

    ``None`` = not set: the Zenoh config file's value, else :data:`ROBOT_RETRY` (Zenoh's own
    1 s → 4 s back-off leaves a robot deaf for up to 4 s after its router restarts).
    """

    period_init_ms: int | None = None
    period_max_ms: int | None = None
    period_increase_factor: float | None = None

    def __post_init__(self) -> None:
        for name in ("period_init_ms", "period_max_ms"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ConfigError(f"zenoh.connect_retry.{name} must be at least 1 ms, got {v}")
        if self.period_increase_factor is not None and self.period_increase_factor < 1:
            raise ConfigError(f"zenoh.connect_retry.period_increase_factor must be ≥ 1, "
                              f"got {self.period_increase_factor}")


# Robot defaults: a restarted router is found again within half a second.
ROBOT_RETRY: dict[str, Any] = {"period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 2.0}


@dataclass
class RuntimeZenohSettings(ZenohSettings):
    """The runtime's ``[zenoh]`` table: :class:`ZenohSettings` plus the reconnect settings."""

    connect_retry: ConnectRetry = field(default_factory=ConnectRetry)

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.connect_retry, dict):
            self.connect_retry = ConnectRetry(**self.connect_retry)

    def retry(self) -> dict[str, Any]:
        """``connect/retry`` as it will be set (empty: left to the config file)."""
        r = self.connect_retry
        given = {k: v for k, v in (("period_init_ms", r.period_init_ms), ("period_max_ms", r.period_max_ms),
                                   ("period_increase_factor", r.period_increase_factor)) if v is not None}
        if self.config_file and not given:
            return {}
        return {**ROBOT_RETRY, **given}

    def explicit(self) -> dict[str, Any]:
        out: dict[str, Any] = super().explicit()
        retry = self.retry()
        if retry:
            out["connect/retry"] = retry
        return out


@dataclass
class OutputCfg:
    include_embedding: bool = False  # add each crop's embedding to affordance messages


@dataclass
class RosTopic:
    topic: str  # e.g. "/camera/image_raw"
    type: str = "sensor_msgs/msg/Image"  # or sensor_msgs/msg/CompressedImage
    camera: str = ""  # camera name used in our own topics; default: last topic segment


@dataclass
class RosCfg:
    enabled: bool = False
    domain: int = 0
    topics: list[RosTopic] = field(default_factory=list)


@dataclass
class SourceCfg:
    """A frame source beyond the cameras' Zenoh keys and the ROS 2 topics (``[[sources]]``).

    ``kind = "folder"``: the image files (JPEG, PNG) in ``path``, in name order, each served
    once; with ``watch`` files that appear later are served too (the folder is listed every
    ``poll_s`` seconds). Frames are never replaced unread: the next file waits for the
    camera's worker. Kinds are registered in :mod:`a4d_edge.runtime.pipeline.sources`.
    """

    kind: str
    camera: str
    path: str = path_field("")
    watch: bool = True
    poll_s: float = 0.2

    def __post_init__(self) -> None:
        if not is_segment(self.camera):
            raise ConfigError(f"sources: camera {self.camera!r} must be a key segment: {SEGMENT_RULE}")
        if self.poll_s <= 0:
            raise ConfigError(f"sources: poll_s must be positive, got {self.poll_s}")
        from .pipeline.sources import SOURCE_KINDS

        if self.kind not in SOURCE_KINDS:
            raise ConfigError(f"sources: kind {self.kind!r}; expected one of {sorted(SOURCE_KINDS)}")


@dataclass
class RuntimeConfig:
    robot: str = "robot"
    cameras: list[CameraCfg] = field(default_factory=lambda: [CameraCfg("cam0")])
    model: str = path_field("models/default/model.onnx")
    state_dir: str = path_field("state")
    bundle: str = path_field("")  # optional bundle file to apply at start (if newer than the persisted one)
    tau: float | None = None  # None: the active bundle's default
    threads: int = 0  # onnxruntime intra-op threads; 0 = onnxruntime's choice
    # "onnxruntime" (base install) or "openvino" (pip install 'a4d-edge[openvino]'); same graph, same contract
    backend: str = "onnxruntime"
    trusted_keys: list[str] = path_field(default_factory=list)
    query_bundles_at_start: bool = True
    query_timeout_s: float = 2.0
    # "log": what C libraries write to stderr (libjpeg, libpng, OpenCV, ...) goes through the
    # runtime's logging, rate-limited, and JPEG decoder warnings refuse the frame; "inherit": raw stderr.
    native_stderr: str = "log"
    # "per_camera": every camera worker runs the engine itself (concurrent runs share the cores);
    # "shared": workers decode and prepare, one inference thread runs every pending frame in one batch.
    inference: str = "per_camera"
    # Decode a JPEG at 1/2, 1/4 or 1/8 scale (libjpeg's DCT scaling) when every box of the frame,
    # known before decoding, still covers the model input at that scale; otherwise full size.
    decode_reduced: bool = False
    zenoh: RuntimeZenohSettings = field(default_factory=RuntimeZenohSettings)
    limits: Limits = field(default_factory=Limits)
    output: OutputCfg = field(default_factory=OutputCfg)
    ros: RosCfg = field(default_factory=RosCfg)
    sources: list[SourceCfg] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not is_segment(self.robot):
            raise ConfigError(f"robot {self.robot!r} must be a key segment: {SEGMENT_RULE}")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate camera names {names}")
        if self.tau is not None:
            check_tau(self.tau)
        if self.native_stderr not in NATIVE_STDERR:
            raise ConfigError(f"native_stderr {self.native_stderr!r}; expected one of {NATIVE_STDERR}")
        if self.inference not in INFERENCE_MODES:
            raise ConfigError(f"inference {self.inference!r}; expected one of {INFERENCE_MODES}")
        from .engine import BACKENDS

        if self.backend not in BACKENDS:
            raise ConfigError(f"backend {self.backend!r}; expected one of {BACKENDS}")

    def camera(self, name: str) -> CameraCfg | None:
        return next((c for c in self.cameras if c.name == name), None)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


__all__ = ["RuntimeConfig", "CameraCfg", "Limits", "OutputCfg", "RosCfg", "RosTopic", "SourceCfg", "ZenohSettings",
           "RuntimeZenohSettings", "ConnectRetry", "ROBOT_RETRY", "TlsSettings"]
