"""``discovery.toml``: the peer's configuration as data (every key overridable with ``--set``).

Loaded by the one config loader, :func:`a4d_edge.config.load_config`: the fields declared with
``path_field`` are resolved against the TOML file's folder, so a config next to its keys and
bundles works from any working directory (``--set`` paths: the working directory; a database
URL is left as it is). See ``docs/discovery.md`` for every key.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from a4d_edge.config import path_field
from a4d_edge.contract import check_tau
from a4d_edge.errors import ConfigError
from a4d_edge.zenoh_config import ZenohSettings

from .console.config import ConsoleCfg
from .learn import LearnConfig
from .oracles.vlm import VLMConfig
from .vocab import VocabConfig

ORACLE_KINDS = ("simulator", "vlm")


@dataclass
class SimulatorCfg:
    """The world's physics oracle; ``scene_types`` must match the camera's (ids name scenes, not types)."""

    scene_types: list[str] = field(default_factory=list)
    min_objects: int = 3
    max_objects: int = 6
    dataset: str = path_field("")  # a generated world folder whose object ids the oracle should know too


@dataclass
class ModelCfg:
    """The workstation's copy of the robots' model, for the ``text`` learner and synonym merging."""

    arch: str = ""  # empty: no text tower (the prototype learner still works)
    weights: str = path_field("")
    model_config: str = path_field("")


@dataclass
class IntakeCfg:
    queue: int = 256  # uncertain messages waiting for the intake worker; more are dropped and counted
    max_payload_bytes: int = 4 << 20
    max_attachment_bytes: int = 1 << 20
    min_side_px: int = 4  # crops smaller than this are refused (nothing to learn from)
    # Checked from the JPEG header before a pixel is decoded (a4d_edge.bounded_decode): rejected_too_large.
    max_pixels: int = 4096 * 2304
    max_side: int = 8192
    max_aspect_ratio: float = 32.0  # the runtime never forwards a crop more elongated (crop_too_elongated)
    # acks waiting for the intake worker, in their own queue: a flood of acks never crowds out crops
    ack_queue: int = 1024  # a fleet acks each push at once: room for every robot
    # The crops' queue is also bounded in bytes (payload + attachment) and per robot; when it is
    # full the robot holding the most loses its oldest crop (a flood costs the flooding robot).
    queue_bytes: int = 64 << 20
    robot_queue: int = 64
    workers: int = 2  # validator threads (attachment, embedding, JPEG header and bounded decode)
    # Group commit: one transaction per commit_max crops, or commit_ms after the group's first crop.
    commit_max: int = 64
    commit_ms: float = 20.0

    def __post_init__(self) -> None:
        for name in ("queue", "max_payload_bytes", "max_attachment_bytes", "max_pixels", "max_side", "ack_queue",
                     "queue_bytes", "robot_queue", "workers", "commit_max"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"intake.{name} must be at least 1, got {getattr(self, name)}")
        if self.max_aspect_ratio < 1:
            raise ConfigError(f"intake.max_aspect_ratio must be at least 1, got {self.max_aspect_ratio}")
        if self.queue_bytes < self.max_payload_bytes + self.max_attachment_bytes:
            raise ConfigError(f"intake.queue_bytes ({self.queue_bytes}) must hold one crop of the largest size "
                              f"(intake.max_payload_bytes + intake.max_attachment_bytes)")
        if not 0 <= self.commit_ms <= 10_000 or self.workers > 64:
            raise ConfigError(f"intake.commit_ms must lie in 0..10000 and intake.workers in 1..64, got "
                              f"{self.commit_ms} and {self.workers}")


@dataclass
class LabelingCfg:
    propose: bool = True  # ask the oracle for affordance proposals on every new crop
    label_uncertain: bool = True  # also label the bundle's affordances the robot was unsure of
    max_labels_per_crop: int = 12
    queue: int = 1024
    resolution: bool = True  # publish each oracle answer back to the robot (the fallback)
    retry_max_s: float = 30.0  # an unavailable oracle is asked again after 1, 2, 4, ... s, at most this
    sweep_s: float = 60.0  # when idle, crops stored but never asked about (a full queue) are queued again
    # A peer's lease on a crop it labels (peers sharing a store label each crop once): longer than
    # any oracle's answer with its retries; a peer killed mid-label leaves its crops to the others'
    # sweep when the lease runs out.
    lease_s: float = 300.0
    label_audit: bool = True  # label audited crops (random confident ones) for every axis of the bundle
    # When the gate finds the evidence for an affordance short: stored crops with no label for it
    # are queued (at most evidence_batch), and with request_frames > 0 the robots that sent crops
    # lately (at most request_sources robot/camera pairs) are asked to forward every crop of that
    # many next frames; at most once per request_interval_s per affordance.
    evidence_batch: int = 64
    request_frames: int = 0
    request_sources: int = 8
    request_interval_s: float = 30.0
    # Labeller threads. 0: as many as the oracle can serve at once (the VLM client's
    # vlm.max_concurrency; 1 for the simulator and the human queue), so one slow request
    # does not hold up the crops behind it.
    workers: int = 0

    def __post_init__(self) -> None:
        if not 0 <= self.workers <= 64:
            raise ConfigError(f"labeling.workers must be in 0..64 (0: the oracle's concurrency), not {self.workers}")
        if self.evidence_batch < 0 or not 0 <= self.request_frames <= 10 or self.request_sources < 0:
            raise ConfigError("labeling.evidence_batch ≥ 0, labeling.request_frames in 0..10, "
                              "labeling.request_sources ≥ 0")
        if self.request_interval_s <= 0:
            raise ConfigError("labeling.request_interval_s must be positive")
        if not self.lease_s > 0:  # also refuses NaN
            raise ConfigError(f"labeling.lease_s must be positive (seconds), not {self.lease_s}")


@dataclass
class DiscoveryConfig:
    peer: str = "discovery"
    # An SQLite file (the default), or "postgresql://…" for a database several peers share
    store: str = path_field("discovery.sqlite")
    max_crops: int = 20000  # retention: the oldest unlabelled crops go first
    keep_acks: int = 100  # retention: the newest acks kept per robot
    robots: list[str] = field(default_factory=lambda: ["*"])  # robot names to listen to
    key: str = path_field("")  # the peer's private signing key (a4d-edge keys new)
    base_bundle: str = path_field("")  # the bundle the robots start from (e.g. models/default/bundle.a4db)
    trusted_keys: list[str] = path_field(default_factory=list)  # keys the base bundle must verify against
    # A bundle whose axes are the zero-shot reference in the gate's figures (e.g. the text
    # tower's untrained axis for a name), when no text tower is configured.
    reference_bundle: str = path_field("")
    encoder: str = ""  # expected encoder fingerprint; empty: the base bundle's
    oracles: list[str] = field(default_factory=lambda: ["simulator"])  # in order; the first that can answer does
    tau: float | None = None  # τ of pushed bundles; None: the base bundle's
    batch_size: int = 16  # crops per discovery batch (the vocabulary memory's unit)
    # An affordance the bundle already has is refitted (and recalibrated) from the oracles'
    # labels once it has this many new labels since its last attempt; 0 = never.
    refit_every: int = 48
    # Refits are tried at most once per window; every axis accepted in one pass goes out as one bundle.
    refit_window_s: float = 60.0
    learn_interval_s: float = 2.0
    status_interval_s: float = 0.5
    summary_interval_s: float = 60.0  # one INFO line of crops, labels and verdicts per interval; 0 = never
    refusal_log_interval_s: float = 60.0  # a WARNING per kind of refused message at most once per interval
    model: ModelCfg = field(default_factory=ModelCfg)
    simulator: SimulatorCfg = field(default_factory=SimulatorCfg)
    vlm: VLMConfig = field(default_factory=VLMConfig)
    vocab: VocabConfig = field(default_factory=VocabConfig)
    learn: LearnConfig = field(default_factory=LearnConfig)
    intake: IntakeCfg = field(default_factory=IntakeCfg)
    labeling: LabelingCfg = field(default_factory=LabelingCfg)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    console: ConsoleCfg = field(default_factory=ConsoleCfg)  # the web console (docs/console.md); off unless bind is set

    def __post_init__(self) -> None:
        if not self.peer or "/" in self.peer or "*" in self.peer:
            raise ConfigError(f"peer {self.peer!r} must be a non-empty key segment")
        unknown = [o for o in self.oracles if o not in ORACLE_KINDS]
        if unknown or not self.oracles:
            raise ConfigError(f"oracles {self.oracles}: each must be one of {ORACLE_KINDS} (people label with "
                              "a4d-edge label or the console, into the same store)")
        if self.tau is not None:
            check_tau(self.tau)
        if self.batch_size < 1 or self.learn_interval_s <= 0 or self.max_crops < 1 or self.refit_window_s < 0:
            raise ConfigError("batch_size, max_crops ≥ 1, learn_interval_s > 0 and refit_window_s ≥ 0")
        if self.keep_acks < 1:
            raise ConfigError(f"keep_acks must be at least 1, got {self.keep_acks}")
        for r in self.robots:
            if not r or "/" in r:
                raise ConfigError(f"robot {r!r} must be a key segment or *")
