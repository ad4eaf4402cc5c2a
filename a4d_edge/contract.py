"""The wire and graph contract in one lean module: key expressions, metadata keys, τ range.

Everything that crosses a process boundary is named here once — the Zenoh key
expressions of ``docs/design.md`` §6, the fused graph's metadata keys and head input
names (§4), the allowed τ interval, the schema names (re-exported from
:mod:`a4d_edge.schema`). The runtime, the world camera, the demo, the benchmarks, the
discovery peer and the tests import these instead of spelling strings again. This module
imports nothing but the standard library (and the lean error types), so the robot side can use it.
"""

from __future__ import annotations

import math
import re

from .errors import UserInputError

# ---------------------------------------------------------------- key expressions (§6)

ROOT = "a4d"
DISCOVERY = f"{ROOT}/discovery"


def image_key(robot: str, cam: str) -> str:
    return f"{ROOT}/{robot}/camera/{cam}/image"


def rois_key(robot: str, cam: str) -> str:
    return f"{ROOT}/{robot}/camera/{cam}/rois"


def affordance_key(robot: str, cam: str) -> str:
    return f"{ROOT}/{robot}/affordance/{cam}"


def uncertain_key(robot: str, cam: str) -> str:
    return f"{ROOT}/{robot}/uncertain/{cam}"


def resolution_key(robot: str, cam: str) -> str:
    """Discovery → planner: an oracle's answer for one uncertain crop (the fallback)."""
    return f"{ROOT}/{robot}/resolution/{cam}"


def discovery_request_key(robot: str, cam: str) -> str:
    """Planner → runtime: forward every crop of the next frame(s) to discovery."""
    return f"{ROOT}/{robot}/discovery/request/{cam}"


def ack_key(robot: str) -> str:
    return f"{ROOT}/{robot}/runtime/ack"


def status_key(robot: str) -> str:
    return f"{ROOT}/{robot}/runtime/status"


def alive_key(robot: str) -> str:
    return f"{ROOT}/{robot}/runtime/alive"


def robot_keys(robot: str) -> str:
    """Every key of one robot (a wildcard): what a monitor subscribes to."""
    return f"{ROOT}/{robot}/**"


def bundle_key(peer: str, lineage: str) -> str:
    return f"{DISCOVERY}/{peer}/bundle/{lineage}"


def peer_status_key(peer: str) -> str:
    return f"{DISCOVERY}/{peer}/status"


def peer_alive_key(peer: str) -> str:
    return f"{DISCOVERY}/{peer}/alive"


# Wildcards: what a runtime subscribes to for bundles, what a peer listens to from robots.
BUNDLE_KEYS = f"{DISCOVERY}/*/bundle/**"
ALL_UNCERTAIN = f"{ROOT}/*/uncertain/*"
ALL_ACKS = f"{ROOT}/*/runtime/ack"
ALL_RUNTIMES_ALIVE = f"{ROOT}/*/runtime/alive"
# the transport-floor bench's own echo pair (a4d_edge/bench/echo.py), under no robot's keys
BENCH_ECHO_PING = f"{ROOT}/bench/echo/ping"
BENCH_ECHO_PONG = f"{ROOT}/bench/echo/pong"


# A robot or camera name, i.e. one key segment taken from the network: letters, digits, _ . -, at most 64,
# starting with a letter, digit or _ (so no "..", no quotes, HTML, spaces or wildcards). One pattern for
# every name the peer and the console read off a Zenoh key.
SEGMENT_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")
SEGMENT_RULE = "1-64 of A-Z a-z 0-9 _ . -, not starting with . or -, no '..'"


def is_segment(name: object) -> bool:
    """Whether ``name`` is a robot or camera name (:data:`SEGMENT_RE`, and no ``..``)."""
    return isinstance(name, str) and SEGMENT_RE.fullmatch(name) is not None and ".." not in name


def parse_robot_camera(key: str, kind: str) -> tuple[str, str]:
    """``a4d/<robot>/<kind>/<cam>`` → (robot, cam); ValueError for any other shape or a name off the pattern."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2] != kind or not parts[1] or not parts[3]:
        raise ValueError(f"key {key!r} is not {ROOT}/<robot>/{kind}/<cam>")
    for what, name in (("robot", parts[1]), ("camera", parts[3])):
        if not is_segment(name):
            raise ValueError(f"key {key[:200]!r}: {what} name {name[:80]!r} is not a key segment ({SEGMENT_RULE})")
    return parts[1], parts[3]


def parse_ack_robot(key: str) -> str:
    """``a4d/<robot>/runtime/ack`` → robot; ValueError for any other shape or a name off the pattern."""
    parts = str(key).split("/")
    if len(parts) != 4 or parts[0] != ROOT or parts[2:] != ["runtime", "ack"] or not is_segment(parts[1]):
        raise ValueError(f"key {key[:200]!r} is not {ROOT}/<robot>/runtime/ack with a robot name of the pattern")
    return parts[1]


# ---------------------------------------------------------------- fused graph (§4)

GRAPH_CONTRACT = "a4d.fused/v2"  # η = iso(λ): the tables read the unclipped λ (method.calibrate)
GRAPH_CONTRACT_V1 = "a4d.fused/v1"  # η = iso(clip(λ, 0, 1)); still read and served (runtime/engine.py)
GRAPH_CONTRACTS = (GRAPH_CONTRACT_V1, GRAPH_CONTRACT)  # every contract the runtime serves

META_CONTRACT = "a4d.contract"
META_FINGERPRINT = "a4d.encoder_fingerprint"
META_PREPROCESS = "a4d.preprocess"
META_AFFORDANCES = "a4d.affordances"
META_BUNDLE_VERSION = "a4d.bundle_version"
META_BUNDLE_ID = "a4d.bundle_id"
META_EMBEDDING_DIM = "a4d.embedding_dim"
META_TAU_DEFAULT = "a4d.tau_default"
META_PRECISION = "a4d.precision"
# Optional: the embedding cosine at or above which two crops are one object, measured by the export on
# its verify set (at most ~1 % of different-object pairs reach it); absent = no embedding dedup (runtime/forward.py)
META_DEDUP_COSINE = "a4d.dedup_cosine"

# Graph input and output names: stable, documented, checked by the export tests.
INPUT_IMAGE = "image"
INPUT_TAU = "tau"
HEAD_INPUTS = ("axis_pos", "axis_neg", "calib_x", "calib_y")
OUTPUTS = ("embedding", "sim_pos", "sim_neg", "lambda", "prob", "label", "uncertain")

# ---------------------------------------------------------------- τ (§2)

TAU_LOW = 0.0  # exclusive
TAU_HIGH = 0.5  # exclusive


def check_tau(tau: object) -> float:
    """τ must lie in the open interval (0, 0.5): uncertain ⇔ τ < η < 1 − τ."""
    if isinstance(tau, (bool, str, bytes)) or not hasattr(tau, "__float__"):
        raise UserInputError(f"tau must lie in ({TAU_LOW}, {TAU_HIGH}), got {tau!r}")
    try:
        t = float(tau)
    except OverflowError:  # an int beyond any float (10**400)
        raise UserInputError(f"tau must lie in ({TAU_LOW}, {TAU_HIGH}), got an integer beyond any float") from None
    if not (math.isfinite(t) and TAU_LOW < t < TAU_HIGH):
        raise UserInputError(f"tau must lie in ({TAU_LOW}, {TAU_HIGH}), got {tau!r}")
    return t

# ---------------------------------------------------------------- schema names (§6)

SCHEMA_AFFORDANCE = "a4d.affordance/v1"
SCHEMA_UNCERTAIN = "a4d.uncertain/v1"
SCHEMA_ACK = "a4d.ack/v1"
SCHEMA_STATUS = "a4d.status/v1"
SCHEMA_IMAGE_META = "a4d.image_meta/v1"
SCHEMA_ROIS = "a4d.rois/v1"
SCHEMA_RESOLUTION = "a4d.resolution/v1"
SCHEMA_DISCOVERY_REQUEST = "a4d.discovery_request/v1"
SCHEMA_PEER_STATUS = "a4d.peer_status/v1"
SCHEMA_DATASET = "a4d.dataset/v1"
BUNDLE_FORMAT = "a4d.bundle/v1"

# ---------------------------------------------------------------- bundle files (§5)

BUNDLE_MANIFEST = "manifest.json"
BUNDLE_SIGNATURE = "manifest.sig"
BUNDLE_ARRAYS = ("axis_pos.npy", "axis_neg.npy", "calib_x.npy", "calib_y.npy")
BUNDLE_MODEL = "model.onnx"
