"""Runtime configuration: dataclasses loaded from TOML, every key overridable.

``--set a.b=VALUE`` parses VALUE as a TOML value (``--set zenoh.connect=["tcp/127.0.0.1:7447"]``,
``--set tau=0.2``) and falls back to a plain string (``--set robot=r2``). Unknown keys are
errors: a typo in a robot's config should stop it at start, not be ignored silently.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from a4d_edge.contract import check_tau
from a4d_edge.config import apply_override, apply_overrides, from_dict, parse_value, read_toml
from a4d_edge.zenoh_config import TlsSettings, ZenohSettings
from a4d_edge.zenoh_config import resolve_paths as resolve_zenoh_paths
from a4d_edge.errors import ConfigError



@dataclass
class CameraCfg:
    name: str
    # Fixed crop [x0, y0, x1, y1] in pixels used when no detector ROIs come with a frame.
    crop: list[float] | None = None

    def __post_init__(self):
        if not self.name or "/" in self.name or "*" in self.name:
            raise ConfigError(f"camera name {self.name!r} must be a non-empty key segment")
        if self.crop is not None and (len(self.crop) != 4 or not (self.crop[2] > self.crop[0]
                                                                    and self.crop[3] > self.crop[1])):
            raise ConfigError(f"camera {self.name}: crop must be [x0, y0, x1, y1] with x1 > x0, y1 > y0")


@dataclass
class Limits:
    max_payload_bytes: int = 8 << 20  # images and bundles over this are dropped unread
    max_bundle_bytes: int = 256 << 20
    roi_wait_ms: float = 30.0  # how long a frame waits for its ROIs once a detector has been seen
    max_rois: int = 64
    uncertain_rate: float = 2.0  # tokens per second
    uncertain_burst: int = 5
    dedup_window_s: float = 10.0
    dedup_threshold: float = 0.97  # cosine; closer than this to a recent crop = duplicate
    dedup_max: int = 256
    uncertain_queue: int = 16
    bundle_queue: int = 4
    roi_cache: int = 64
    # Discovery on request (a planner asks for every crop of the next frames, docs/runtime.md)
    request_max_frames: int = 3  # a request for more frames is cut to this
    request_min_interval_s: float = 1.0  # per camera; requests closer together are refused
    request_max_crops: int = 32  # crops forwarded per requested frame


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
class RuntimeConfig:
    robot: str = "robot"
    cameras: list[CameraCfg] = field(default_factory=lambda: [CameraCfg("cam0")])
    model: str = "models/default/model.onnx"
    state_dir: str = "state"
    bundle: str = ""  # optional bundle file to apply at start (if newer than the persisted one)
    tau: float | None = None  # None: the active bundle's default
    threads: int = 0  # onnxruntime intra-op threads; 0 = onnxruntime's choice
    trusted_keys: list[str] = field(default_factory=list)
    query_bundles_at_start: bool = True
    query_timeout_s: float = 2.0
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    limits: Limits = field(default_factory=Limits)
    output: OutputCfg = field(default_factory=OutputCfg)
    ros: RosCfg = field(default_factory=RosCfg)

    def __post_init__(self):
        if not self.robot or "/" in self.robot or "*" in self.robot:
            raise ConfigError(f"robot {self.robot!r} must be a non-empty key segment")
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ConfigError(f"duplicate camera names {names}")
        if self.tau is not None:
            check_tau(self.tau)

    def camera(self, name: str) -> CameraCfg | None:
        return next((c for c in self.cameras if c.name == name), None)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------- loading

def load(path: str | Path | None, overrides: list[str] = ()) -> RuntimeConfig:
    """TOML file (optional) + ``--set`` overrides → a checked :class:`RuntimeConfig`.

    Relative paths in the file (model, state_dir, bundle, trusted_keys) are taken
    relative to the file's directory, so a config and its keys can move together.
    """
    data: dict = {}
    if path is not None:
        data = _resolve_paths(read_toml(path), Path(path).resolve().parent)
    apply_overrides(data, overrides)
    # --set paths are relative to the working directory, like any command-line path
    return from_dict(RuntimeConfig, data)


def _resolve_paths(data: dict, base: Path) -> dict:
    def fix(p):
        return p if not p or Path(p).is_absolute() else str(base / p)

    data = dict(data)
    for key in ("model", "state_dir", "bundle"):
        if isinstance(data.get(key), str):
            data[key] = fix(data[key])
    if isinstance(data.get("trusted_keys"), list):
        data["trusted_keys"] = [fix(p) if isinstance(p, str) else p for p in data["trusted_keys"]]
    if isinstance(data.get("zenoh"), dict):  # zenoh.config_file and zenoh.tls.* paths
        data["zenoh"] = resolve_zenoh_paths(data["zenoh"], base)
    return data


__all__ = ["RuntimeConfig", "CameraCfg", "Limits", "OutputCfg", "RosCfg", "RosTopic", "ZenohSettings",
           "TlsSettings", "load", "from_dict", "apply_override", "parse_value"]
