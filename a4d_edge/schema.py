"""Message schemas of the wire protocol (docs/design.md §6) and a small validator.

The runtime validates every message it publishes with these, the tests check what they
receive with the same code, and the discovery peer reads uncertain crops and acks with
it: one definition of each message. The base install has no ``jsonschema``, so this is
a deliberately tiny subset of the idea: nested specs built from :class:`Obj`,
:class:`Arr`, :class:`Num`, :class:`Int`, :class:`Str`, :class:`Bool`, :class:`Anything`, :class:`Tau` and
:class:`OneOf`, plus cross-field checks (every per-affordance list has one entry per
name) in plain Python. :func:`validate` raises :class:`SchemaError` naming the path of
the first problem, e.g. ``crops[2].prob[0]: expected a number in [0, 1]``.

Every spec answers twice: :meth:`Spec.ok` says only whether a value passes (no path is
built, nothing raised: the runtime checks every message it publishes, once per frame), and
:meth:`Spec.check` raises the :class:`SchemaError` that names the problem. :func:`validate`
runs ``check`` only for a value ``ok`` refused; ``ok`` accepts exactly what ``check``
accepts (``tests/core/test_schema.py`` compares the two on mutated messages).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from . import contract
from .errors import UserInputError
from .method import STATES

AFFORDANCE = contract.SCHEMA_AFFORDANCE
UNCERTAIN = contract.SCHEMA_UNCERTAIN
ACK = contract.SCHEMA_ACK
STATUS = contract.SCHEMA_STATUS
IMAGE_META = contract.SCHEMA_IMAGE_META  # the JSON attachment of a camera frame (input)
ROIS = contract.SCHEMA_ROIS  # what a detector publishes (input)
RESOLUTION = contract.SCHEMA_RESOLUTION
DISCOVERY_REQUEST = contract.SCHEMA_DISCOVERY_REQUEST
PEER_STATUS = contract.SCHEMA_PEER_STATUS

RAW_ENCODINGS = ("rgb8", "bgr8")
SEQ_MAX = (1 << 63) - 1  # frame and ROI seq: a non-negative int64, as rmw_zenoh's sequence numbers
INT64_MIN = -(1 << 63)  # every integer from outside fits SQLite's (and numpy's) 64-bit integers
SIDE_MAX = (1 << 16) - 1  # image sides and box coordinates: the JPEG frame header's 16 bits
IMAGE_ENCODINGS = ("jpeg", "png", *RAW_ENCODINGS)


class SchemaError(UserInputError):
    """A message does not match its schema; ``path`` says where."""

    def __init__(self, path: str, problem: str):
        super().__init__(f"{path or '<message>'}: {problem}")
        self.path = path
        self.problem = problem


# ---------------------------------------------------------------- spec building blocks

def _finite(v: int | float) -> bool:
    """``math.isfinite`` that answers False for an int too large for a float (10**400), instead of raising."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _short(v: Any) -> str:
    """``repr(v)`` cut to 40 characters (a 400-digit integer is named, not printed)."""
    try:
        r = repr(v)
    except ValueError:  # an int over Python's digit limit for str()
        return f"an integer of about {int(v).bit_length() * 0.30103:.0f} digits"
    return r if len(r) <= 40 else r[:37] + "..."


class Spec:
    def check(self, v: Any, path: str) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def ok(self, v: Any) -> bool:
        """Whether ``check`` accepts ``v``, without building paths or raising (the fast path)."""
        try:
            self.check(v, "")
        except SchemaError:
            return False
        return True


def _is_number(v: Any) -> bool:
    """A finite int or float that is not a bool (what :class:`Num` takes)."""
    t = type(v)
    if t is float:
        return math.isfinite(v)
    return not isinstance(v, bool) and isinstance(v, (int, float)) and _finite(v)


@dataclass
class Anything(Spec):
    def check(self, v: Any, path: str) -> None:
        pass

    def ok(self, v: Any) -> bool:
        return True


@dataclass
class Tau(Spec):
    """τ in the open interval of :func:`a4d_edge.contract.check_tau`."""

    def check(self, v: Any, path: str) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
            raise SchemaError(path, f"expected a finite number, got {_short(v)}")
        try:
            contract.check_tau(v)
        except ValueError as e:
            raise SchemaError(path, str(e)) from None


@dataclass
class Null(Spec):
    def check(self, v: Any, path: str) -> None:
        if v is not None:
            raise SchemaError(path, "expected null")

    def ok(self, v: Any) -> bool:
        return v is None


@dataclass
class Bool(Spec):
    def check(self, v: Any, path: str) -> None:
        if not isinstance(v, bool):
            raise SchemaError(path, f"expected a boolean, got {type(v).__name__}")

    def ok(self, v: Any) -> bool:
        return isinstance(v, bool)


@dataclass
class Num(Spec):
    lo: float | None = None
    hi: float | None = None

    def check(self, v: Any, path: str) -> None:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not _finite(v):
            raise SchemaError(path, f"expected a finite number, got {_short(v)}")
        if (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi):
            raise SchemaError(path, f"expected a number in [{self.lo}, {self.hi}], got {_short(v)}")

    def ok(self, v: Any) -> bool:
        return _is_number(v) and not ((self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi))


@dataclass
class Int(Spec):
    lo: int | None = None
    hi: int | None = None

    def check(self, v: Any, path: str) -> None:
        if isinstance(v, bool) or not isinstance(v, int):
            raise SchemaError(path, f"expected an integer, got {v!r}")
        if (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi):
            raise SchemaError(path, f"expected an integer in [{self.lo}, {self.hi}], got {_short(v)}")

    def ok(self, v: Any) -> bool:
        return isinstance(v, int) and not isinstance(v, bool) and not (
            (self.lo is not None and v < self.lo) or (self.hi is not None and v > self.hi))


@dataclass
class Str(Spec):
    enum: tuple[str, ...] | None = None
    max_len: int = 4096
    min_len: int = 0

    def check(self, v: Any, path: str) -> None:
        if not isinstance(v, str):
            raise SchemaError(path, f"expected a string, got {type(v).__name__}")
        if not (self.min_len <= len(v) <= self.max_len):
            raise SchemaError(path, f"string length {len(v)} outside [{self.min_len}, {self.max_len}]")
        if self.enum is not None and v not in self.enum:
            raise SchemaError(path, f"expected one of {list(self.enum)}, got {v!r}")

    def ok(self, v: Any) -> bool:
        return isinstance(v, str) and self.min_len <= len(v) <= self.max_len and (
            self.enum is None or v in self.enum)


@dataclass
class Arr(Spec):
    items: Spec
    min_items: int = 0
    max_items: int = 1 << 20

    def check(self, v: Any, path: str) -> None:
        if not isinstance(v, list):
            raise SchemaError(path, f"expected an array, got {type(v).__name__}")
        if not (self.min_items <= len(v) <= self.max_items):
            raise SchemaError(path, f"array of {len(v)} items outside [{self.min_items}, {self.max_items}]")
        for i, x in enumerate(v):
            self.items.check(x, f"{path}[{i}]")

    def ok(self, v: Any) -> bool:
        if not isinstance(v, list) or not (self.min_items <= len(v) <= self.max_items):
            return False
        return all(map(self.items.ok, v))


@dataclass
class OneOf(Spec):
    options: tuple[Spec, ...]

    def check(self, v: Any, path: str) -> None:
        errors = []
        for opt in self.options:
            try:
                opt.check(v, path)
                return
            except SchemaError as e:
                errors.append(e.problem)
        raise SchemaError(path, " or ".join(errors))

    def ok(self, v: Any) -> bool:
        return any(opt.ok(v) for opt in self.options)


@dataclass
class Obj(Spec):
    required: dict[str, Spec]
    optional: dict[str, Spec] = field(default_factory=dict)
    extra: bool = False  # allow keys not listed (inputs from others: be lenient)

    def check(self, v: Any, path: str) -> None:
        if not isinstance(v, dict):
            raise SchemaError(path, f"expected an object, got {type(v).__name__}")
        for k, spec in self.required.items():
            if k not in v:
                raise SchemaError(_join(path, k), "missing")
            spec.check(v[k], _join(path, k))
        for k, spec in self.optional.items():
            if k in v:
                spec.check(v[k], _join(path, k))
        if not self.extra:
            unknown = set(v) - set(self.required) - set(self.optional)
            if unknown:
                raise SchemaError(path, f"unexpected keys {sorted(unknown)}")

    def ok(self, v: Any) -> bool:
        if not isinstance(v, dict):
            return False
        for k, spec in self.required.items():
            if k not in v or not spec.ok(v[k]):
                return False
        for k, spec in self.optional.items():
            if k in v and not spec.ok(v[k]):
                return False
        if not self.extra:
            for k in v:
                if k not in self.required and k not in self.optional:
                    return False
        return True


@dataclass
class Map(Spec):
    """An object whose keys are data (e.g. file names), each value checked by ``values``."""

    keys: Str
    values: Spec
    max_items: int = 1 << 16

    def check(self, v: Any, path: str) -> None:
        if not isinstance(v, dict):
            raise SchemaError(path, f"expected an object, got {type(v).__name__}")
        if len(v) > self.max_items:
            raise SchemaError(path, f"{len(v)} entries is over the limit of {self.max_items}")
        for k, x in v.items():
            self.keys.check(k, _join(path, str(k)))
            self.values.check(x, _join(path, str(k)))

    def ok(self, v: Any) -> bool:
        return isinstance(v, dict) and len(v) <= self.max_items and all(
            self.keys.ok(k) and self.values.ok(x) for k, x in v.items())


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def nullable(spec: Spec) -> Spec:
    return OneOf((Null(), spec))


# ---------------------------------------------------------------- the messages

NAME = Str(min_len=1, max_len=64)
U63 = Int(lo=0, hi=SEQ_MAX)  # seq, stamp_ns, versions, ids: non-negative 63-bit integers
OBJECT_ID = nullable(OneOf((Int(lo=INT64_MIN, hi=SEQ_MAX), Str(max_len=256))))
BOX = Arr(Num(), min_items=4, max_items=4)
INT_BOX = Arr(Int(lo=0, hi=SIDE_MAX), min_items=4, max_items=4)
PROB = Num(0.0, 1.0)
BUNDLE_REF = Obj({"id": Str(max_len=128), "version": U63, "kind": Str(enum=("builtin", "axis", "model"))})

CROP = Obj(
    required={
        "box": INT_BOX,
        "object_id": OBJECT_ID,
        "prob": Arr(PROB),
        "label": Arr(Bool()),
        "uncertain": Arr(Bool()),
    },
    # state: present (η ≥ 1 − τ) / absent (η ≤ τ) / uncertain, a4d_edge.method.state — what planners act on.
    # Optional for older producers; the runtime always sends it. `label` is the paper's λ > ½.
    optional={"detector_label": nullable(Str(max_len=256)), "embedding": Arr(Num()),
              "state": Arr(Str(enum=STATES))},
)

AFFORDANCE_SPEC = Obj(
    required={
        "schema": Str(enum=(AFFORDANCE,)),
        "robot": NAME,
        "camera": NAME,
        "seq": U63,
        "stamp_ns": U63,
        "source": Str(enum=("zenoh", "ros")),
        "bundle": BUNDLE_REF,
        "encoder": Str(max_len=128),
        "names": Arr(NAME, min_items=1, max_items=4096),
        "tau": Tau(),
        "task": nullable(Str(max_len=4096)),
        "rois": Str(enum=("detector", "crop", "frame")),
        "image_size": Arr(Int(lo=1, hi=SIDE_MAX), min_items=2, max_items=2),
        "crops": Arr(CROP, max_items=4096),
        "timings_ms": Obj({k: Num(0.0) for k in ("decode", "roi_wait", "preprocess", "inference", "total")}),
    },
)

UNCERTAIN_SPEC = Obj(
    required={
        "schema": Str(enum=(UNCERTAIN,)),
        "robot": NAME,
        "camera": NAME,
        "seq": U63,
        "stamp_ns": U63,
        "object_id": OBJECT_ID,
        "box": INT_BOX,
        "task": nullable(Str(max_len=4096)),
        "names": Arr(NAME, min_items=1),
        "probs": Arr(PROB),
        "uncertain": Arr(Bool()),
        "embedding": Arr(Num(), min_items=1),
        "bundle": BUNDLE_REF,
        "encoder": Str(max_len=128),
        "encoding": Str(enum=("jpeg",)),
    },
    # reason: "uncertain" (the runtime was unsure), "requested" (a planner asked for every crop of a frame) or
    # "audit" (a random share of crops whose every affordance was decided: an unbiased sample, docs/runtime.md)
    optional={"detector_label": nullable(Str(max_len=256)),
              "reason": Str(enum=("uncertain", "requested", "audit"))},
)

ACK_SPEC = Obj(
    required={
        "schema": Str(enum=(ACK,)),
        "robot": NAME,
        "accepted": Bool(),
        "bundle_id": nullable(Str(max_len=128)),
        "version": nullable(Int(lo=INT64_MIN, hi=SEQ_MAX)),
        "kind": nullable(Str(max_len=16)),
        "reason": nullable(Str(max_len=64)),
        "detail": Str(max_len=4096),
        "active": BUNDLE_REF,
        "stamp_ns": U63,
    },
)

_RATE = Obj({"in_hz": Num(0.0), "out_hz": Num(0.0), "frames_in": Int(lo=0), "frames_out": Int(lo=0),
             "stale_skipped": Int(lo=0), "errors": Int(lo=0)})
STATUS_SPEC = Obj(
    required={
        "schema": Str(enum=(STATUS,)),
        "robot": NAME,
        "uptime_s": Num(0.0),
        "active": Obj({"id": Str(max_len=128), "version": Int(lo=0), "kind": Str(), "names": Arr(NAME),
                       "encoder": Str(max_len=128), "tau": Tau()}),
        "cameras": Obj({}, extra=True),
        "errors": Obj({}, extra=True),
        "latency_ms": Obj({"p50": nullable(Num(0.0)), "p99": nullable(Num(0.0)), "n": Int(lo=0)}),
        "swaps": Obj({"accepted": Int(lo=0), "rejected": Int(lo=0), "rejected_by_reason": Obj({}, extra=True)}),
        "uncertain": Obj({"sent": Int(lo=0), "dropped": Int(lo=0), "dropped_by_cause": Obj({}, extra=True)},
                         # optional (older runtimes): duplicates by dedup rule, audit crops counted apart
                         optional={"duplicate_by": Obj({}, extra=True),
                                   "audit": Obj({"sent": Int(lo=0), "dropped": Int(lo=0),
                                                 "dropped_by_cause": Obj({}, extra=True)}),
                                   # crops with no route (or a failed put): counted, the newest held per camera
                                   "undelivered": Obj({"crops": Int(lo=0), "by_cause": Obj({}, extra=True),
                                                       "held": Int(lo=0), "held_by_camera": Obj({}, extra=True),
                                                       "resent": Int(lo=0), "evicted": Int(lo=0),
                                                       "keep_per_camera": Int(lo=0)})}),
    },
    optional={"requests": Obj({"received": Int(lo=0), "served_frames": Int(lo=0), "refused": Obj({}, extra=True)}),
              "cameras_configured": Arr(NAME),
              # lines C libraries wrote to stderr, when the runtime captures them (runtime/native_log.py)
              "native_stderr": Obj({"lines": Int(lo=0), "by_source": Obj({}, extra=True)})},
)

IMAGE_META_SPEC = Obj(
    required={},
    optional={"seq": Int(lo=0, hi=SEQ_MAX), "stamp_ns": U63, "encoding": Str(enum=IMAGE_ENCODINGS),
              "width": Int(lo=1, hi=1 << 16), "height": Int(lo=1, hi=1 << 16)},
    extra=True,
)

ROIS_SPEC = Obj(
    required={"seq": Int(lo=0, hi=SEQ_MAX), "boxes": Arr(BOX, max_items=1024)},
    optional={"stamp_ns": U63, "object_ids": Arr(OBJECT_ID), "labels": Arr(nullable(Str(max_len=256))),
              "task": nullable(Str(max_len=4096))},
    extra=True,
)

RESOLUTION_SPEC = Obj(
    required={
        "schema": Str(enum=(RESOLUTION,)),
        "robot": NAME,
        "camera": NAME,
        "seq": U63,
        "object_id": OBJECT_ID,
        "affordance": NAME,
        "label": Bool(),
        "confidence": Str(enum=("high", "medium", "low")),
        "source": Str(min_len=1, max_len=128),  # the oracle: simulator, vlm:<model>, human:<who>
        "stamp_ns": U63,
    },
    optional={"crop_id": U63, "evidence": Str(max_len=4096), "peer": NAME, "box": INT_BOX,
              "task": nullable(Str(max_len=4096))},
)

DISCOVERY_REQUEST_SPEC = Obj(
    required={
        "schema": Str(enum=(DISCOVERY_REQUEST,)),
        "frames": Int(lo=1, hi=10),  # forward every crop of this many next frames
    },
    optional={"task": nullable(Str(max_len=4096)), "affordance": nullable(NAME), "requester": Str(max_len=128),
              "stamp_ns": U63},
)

PEER_STATUS_SPEC = Obj(
    required={
        "schema": Str(enum=(PEER_STATUS,)),
        "peer": NAME,
        "uptime_s": Num(0.0),
        "store": Obj({}, extra=True),
        "vocabulary": Obj({}, extra=True),
        "bundles": Obj({}, extra=True),
        "fleet": Obj({}, extra=True),
        "intake": Obj({}, extra=True),
    },
    optional={"oracles": Obj({}, extra=True), "learning": Obj({}, extra=True)},
    extra=True,
)

# Bundle manifests (docs/design.md §5); the file names allowed are the bundle module's business.
BUNDLE_FILE_NAMES = (*contract.BUNDLE_ARRAYS, contract.BUNDLE_MODEL)
MANIFEST_SPEC = Obj(
    required={
        "format": Str(enum=(contract.BUNDLE_FORMAT,)),
        "kind": Str(enum=("axis", "model")),
        "bundle_id": Str(min_len=1, max_len=128),
        "lineage": Str(min_len=1, max_len=64),
        "version": Int(lo=1, hi=SEQ_MAX),
        "rollback": Bool(),
        "encoder_fingerprint": Str(min_len=1, max_len=128),
        "embedding_dim": Int(lo=1, hi=1 << 16),
        "affordances": Arr(Obj({"name": NAME, "positive": Str(min_len=1), "negative": Str(min_len=1)}),
                           min_items=1, max_items=4096),
        "tau_default": Tau(),
        "calibration": Obj({}, extra=True),
        "created_at": Str(max_len=64),
        "key_id": Str(min_len=1, max_len=128),
        "files": Map(Str(enum=BUNDLE_FILE_NAMES), Obj({"sha256": Str(min_len=64, max_len=64), "size": Int(lo=0)})),
    },
    optional={"parent_version": nullable(U63)},
    extra=True,  # build(extra=...) may add provenance fields; the signature covers them all
)
MANIFEST = "a4d.bundle_manifest/v1"

SPECS: dict[str, Spec] = {
    MANIFEST: MANIFEST_SPEC,
    RESOLUTION: RESOLUTION_SPEC, DISCOVERY_REQUEST: DISCOVERY_REQUEST_SPEC, PEER_STATUS: PEER_STATUS_SPEC,
    AFFORDANCE: AFFORDANCE_SPEC, UNCERTAIN: UNCERTAIN_SPEC, ACK: ACK_SPEC, STATUS: STATUS_SPEC,
    IMAGE_META: IMAGE_META_SPEC, ROIS: ROIS_SPEC,
}


def _per_name(msg: dict[str, Any], keys: Sequence[str], where: str, k: int) -> None:
    for key in keys:
        if len(msg[key]) != k:
            raise SchemaError(_join(where, key), f"{len(msg[key])} entries for {k} affordance names")


def validate(kind: str, msg: Any) -> dict[str, Any]:
    """Check ``msg`` against schema ``kind`` (one of :data:`SPECS`); returns it unchanged."""
    try:
        spec = SPECS[kind]
    except KeyError:
        raise SchemaError("", f"unknown schema {kind!r}") from None
    if not spec.ok(msg):
        spec.check(msg, "")
    if kind == AFFORDANCE:
        k = len(msg["names"])
        dim = None
        for i, crop in enumerate(msg["crops"]):
            where = f"crops[{i}]"
            _per_name(crop, ("prob", "label", "uncertain"), where, k)
            if "state" in crop:
                _per_name(crop, ("state",), where, k)
                for j, (st, unc) in enumerate(zip(crop["state"], crop["uncertain"], strict=True)):
                    if (st == "uncertain") != unc:
                        raise SchemaError(f"{where}.state[{j}]", f"{st!r} contradicts uncertain = {unc}")
            if "embedding" in crop:
                dim = len(crop["embedding"]) if dim is None else dim
                if len(crop["embedding"]) != dim:
                    raise SchemaError(f"{where}.embedding", "embeddings of one message differ in length")
            _check_box(crop["box"], f"{where}.box")
    elif kind == UNCERTAIN:
        _per_name(msg, ("probs", "uncertain"), "", len(msg["names"]))
        _check_box(msg["box"], "box")
    elif kind == ROIS:
        n = len(msg["boxes"])
        for key in ("object_ids", "labels"):
            if key in msg and len(msg[key]) != n:
                raise SchemaError(key, f"{len(msg[key])} entries for {n} boxes")
    checked: dict[str, Any] = msg
    return checked


def _check_box(box: Sequence[Any], path: str) -> None:
    if not (box[2] > box[0] and box[3] > box[1]):
        raise SchemaError(path, f"box {box} is empty (need x1 > x0 and y1 > y0)")


def is_valid(kind: str, msg: Any) -> bool:
    try:
        validate(kind, msg)
        return True
    except SchemaError:
        return False
