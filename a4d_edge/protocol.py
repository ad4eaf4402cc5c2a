"""The protocol reference, generated from :mod:`a4d_edge.schema`, so the two cannot disagree.

``a4d-edge protocol --write docs/`` (or ``python -m a4d_edge.protocol docs/``) writes
``docs/protocol.md`` — every message with its key expression, direction, every field with
its type and bounds, the rules a JSON Schema cannot say, and an example — and one JSON
Schema file per message under ``docs/schemas/``. ``tests/core/test_protocol.py`` fails when
the committed files differ from what this module generates, and sends each input example,
exactly as generated, to a real runtime or discovery peer. Standard library only.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import contract
from . import schema as S
from .errors import RejectReason

JSON_SCHEMA_DRAFT = "https://json-schema.org/draft/2020-12/schema"


# ---------------------------------------------------------------- JSON Schema from the specs

def json_schema(spec: S.Spec) -> dict[str, Any]:
    """One of :mod:`a4d_edge.schema`'s specs as JSON Schema (draft 2020-12), every bound included."""
    if isinstance(spec, S.Obj):
        props = {**spec.required, **spec.optional}
        out: dict[str, Any] = {"type": "object", "properties": {k: json_schema(v) for k, v in props.items()},
                               "required": list(spec.required)}
        if not spec.extra:
            out["additionalProperties"] = False
        return out
    if isinstance(spec, S.Map):
        return {"type": "object", "propertyNames": json_schema(spec.keys), "additionalProperties":
                json_schema(spec.values), "maxProperties": spec.max_items}
    if isinstance(spec, S.Arr):
        return {"type": "array", "items": json_schema(spec.items), "minItems": spec.min_items,
                "maxItems": spec.max_items}
    if isinstance(spec, S.OneOf):
        return {"anyOf": [json_schema(o) for o in spec.options]}
    if isinstance(spec, S.Tau):
        return {"type": "number", "exclusiveMinimum": contract.TAU_LOW, "exclusiveMaximum": contract.TAU_HIGH}
    if isinstance(spec, (S.Num, S.Int)):
        out = {"type": "number" if isinstance(spec, S.Num) else "integer"}
        if spec.lo is not None:
            out["minimum"] = spec.lo
        if spec.hi is not None:
            out["maximum"] = spec.hi
        return out
    if isinstance(spec, S.Str):
        out = {"type": "string"}
        if spec.enum is not None and len(spec.enum) == 1:
            out["const"] = spec.enum[0]
        elif spec.enum is not None:
            out["enum"] = list(spec.enum)
        if spec.min_len:
            out["minLength"] = spec.min_len
        out["maxLength"] = spec.max_len
        return out
    if isinstance(spec, S.Bool):
        return {"type": "boolean"}
    if isinstance(spec, S.Null):
        return {"type": "null"}
    return {}


# ---------------------------------------------------------------- what travels where

@dataclass(frozen=True)
class Message:
    schema: str
    key: str  # the key expression (contract.*)
    direction: str
    carried: str  # where the JSON travels
    summary: str
    input_to: str = ""  # "runtime" / "peer": a process that takes it in (the example is sent there in a test)


MESSAGES = (
    Message(S.AFFORDANCE, contract.affordance_key("<robot>", "<cam>"), "runtime → planner, anyone",
            "payload (`application/json`)", "One message per frame: per crop box, object id, η (`prob`), the paper's "
            "label, `uncertain` and the `state` planners act on, one entry per `names` entry."),
    Message(S.UNCERTAIN, contract.uncertain_key("<robot>", "<cam>"), "runtime → discovery peer",
            "attachment; the payload is the JPEG crop (`image/jpeg`)",
            "A crop forwarded to discovery, with its probabilities, embedding and why it was sent (`reason`).",
            "peer"),
    Message(S.ACK, contract.ack_key("<robot>"), "runtime → discovery peer, `bundle push`",
            "payload (`application/json`)", "The runtime's decision on one bundle it received.", "peer"),
    Message(S.STATUS, contract.status_key("<robot>"), "queryable on the runtime",
            "reply payload (`application/json`)", "Counters and rates of a running runtime."),
    Message(S.IMAGE_META, contract.image_key("<robot>", "<cam>"), "camera → runtime",
            "attachment of a camera frame; the payload is the JPEG, PNG or raw frame",
            "What the camera says about a frame; every field optional (raw frames need width and height).",
            "runtime"),
    Message(S.ROIS, contract.rois_key("<robot>", "<cam>"), "detector → runtime", "payload (`application/json`)",
            "The detector's boxes for the frame with the same `seq`.", "runtime"),
    Message(S.DISCOVERY_REQUEST, contract.discovery_request_key("<robot>", "<cam>"), "planner → runtime",
            "payload (`application/json`)",
            "Asks the runtime to forward every crop of its next `frames` frames to discovery (`reason` "
            "`requested`), not only the uncertain ones.", "runtime"),
    Message(S.RESOLUTION, contract.resolution_key("<robot>", "<cam>"), "discovery peer → planner",
            "payload (`application/json`)", "An oracle's answer for one uncertain crop: the fallback answer, "
            "seconds after the crop, before any retraining."),
    Message(S.PEER_STATUS, contract.peer_status_key("<peer>"), "queryable on the discovery peer",
            "reply payload (`application/json`)", "The peer's store, vocabulary, bundles, fleet and intake counters."),
    Message(S.MANIFEST, contract.bundle_key("<peer>", "<lineage>"), "discovery peer / `bundle push` → runtimes",
            "`manifest.json` inside the packed signed bundle (the payload), signed by `manifest.sig`",
            "What a signed bundle is: identity, lineage, version, encoder, affordances and the hash of every file."),
)

# Field notes (dotted paths as in the tables; `[]` = each item). A field without a note is still listed.
NOTES: dict[str, dict[str, str]] = {
    "*": {
        "schema": "the message's schema name, **required**: a message without it is refused",
        "robot": "the robot's name; the same as the key's `<robot>` segment",
        "camera": "the camera's name; the same as the key's `<cam>` segment",
        "seq": "the frame's sequence number (from the camera's attachment, or rmw_zenoh's)",
        "stamp_ns": "nanoseconds since the Unix epoch (the frame's stamp where there is a frame)",
        "object_id": "the detector's object id (integer or string), null when none",
        "box": "`[x0, y0, x1, y1]` in pixels of the frame, x1 > x0 and y1 > y0",
        "task": "the planner's task text, null when none",
        "names": "the affordance names, in the order of every per-affordance array",
        "encoder": "the sha256 fingerprint of the image encoder the embedding comes from",
        "bundle": "the bundle the runtime served this with",
        "bundle.kind": "`builtin` (the graph's own head), `axis` or `model`",
        "detector_label": "the detector's class label, null when none",
    },
    S.AFFORDANCE: {
        "source": "`zenoh` (a camera on Zenoh) or `ros` (a ROS 2 topic through rmw_zenoh)",
        "tau": "τ of the uncertainty band: uncertain ⇔ τ < η < 1 − τ",
        "rois": "where the crops came from: the `detector`'s ROIs, the camera's fixed `crop`, or the whole `frame`",
        "image_size": "`[width, height]` of the frame",
        "crops[].prob": "η = iso(λ), the calibrated probability, one per name",
        "crops[].label": "the paper's geometric rule λ > ½ (kept for its metrics; do not act on it)",
        "crops[].uncertain": "τ < η < 1 − τ, one per name",
        "crops[].state": "what planners act on: `present` (η ≥ 1 − τ), `absent` (η ≤ τ) or `uncertain`; "
                         "optional for older producers, the runtime always sends it",
        "crops[].embedding": "the crop's image embedding, only with `output.include_embedding`",
        "timings_ms": "milliseconds spent per stage on this frame",
    },
    S.UNCERTAIN: {
        "probs": "η per name",
        "uncertain": "τ < η < 1 − τ per name",
        "embedding": "the crop's L2-normalised image embedding (the encoder's dimension)",
        "encoding": "the payload's encoding: always `jpeg`",
        "reason": "why it was sent: `uncertain` (some affordance was uncertain), `requested` (a planner's "
                  "discovery request) or `audit` (a random share of fully decided crops: the unbiased sample); "
                  "the runtime always sends it",
    },
    S.ACK: {
        "accepted": "whether the runtime now serves the bundle",
        "bundle_id": "the bundle decided (null if it could not be read)",
        "version": "its version",
        "kind": "its kind",
        "reason": "null when accepted, else one reject reason: "
                  + ", ".join(f"`{r.value}`" for r in RejectReason),
        "detail": "one human-readable line",
        "active": "the bundle the runtime serves after the decision",
    },
    S.STATUS: {
        "uncertain.dropped_by_cause": "forwarded crops dropped, by cause: `duplicate`, `rate_limited`, `queue_full`, "
                                      "`encode_failed`, `publish_failed`, `undelivered` (a held crop pushed out by "
                                      "a newer one)",
        "uncertain.undelivered": "crops (uncertain, requested and audit) that found no subscriber on their camera's "
                                 "uncertain key, or whose put failed; the newest `keep_per_camera` per camera are "
                                 "held and sent when a subscriber matches again",
        "uncertain.undelivered.crops": "crops not delivered when first sent (each counted once)",
        "uncertain.undelivered.by_cause": "`no_route` (no matching subscriber: the peer or the router is down) or "
                                          "`put_failed`",
        "uncertain.undelivered.held": "crops held now, every camera (`crops` = `resent` + `evicted` + `held`)",
        "uncertain.undelivered.held_by_camera": "camera → crops held now (cameras holding none left out)",
        "uncertain.undelivered.resent": "held crops sent once the route was back (also counted in `sent` or "
                                        "`audit.sent`)",
        "uncertain.undelivered.evicted": "held crops pushed out by newer ones (also in `dropped_by_cause."
                                         "undelivered`)",
        "uncertain.undelivered.keep_per_camera": "`limits.keep_undelivered`: crops held per camera at most",
    },
    S.ROIS: {
        "boxes": "`[x0, y0, x1, y1]` per object in frame pixels (clamped to the image; thin boxes skipped)",
        "object_ids": "one per box",
        "labels": "one per box",
        "seq": "the `seq` of the frame these boxes belong to",
    },
    S.IMAGE_META: {
        "encoding": "wins over the sample's Zenoh encoding; raw frames need `width` and `height`",
    },
    S.DISCOVERY_REQUEST: {
        "frames": "forward every crop of this many next frames (the runtime caps it at `limits.request_max_frames`)",
        "affordance": "the affordance the planner is looking for, null when none",
        "requester": "who asks (free text, logged)",
    },
    S.RESOLUTION: {
        "affordance": "the affordance answered",
        "label": "the oracle's answer (after its confidence gate)",
        "confidence": "the oracle's confidence",
        "source": "the oracle: `simulator`, `vlm:<model>`, `human:<who>`",
        "crop_id": "the peer's id of the stored crop",
        "peer": "the discovery peer's name",
    },
}

# Rules beyond each field's own type and bounds, checked by schema.validate.
RULES: dict[str, list[str]] = {
    S.AFFORDANCE: ["`crops[].prob`, `label`, `uncertain` and `state` have one entry per `names` entry.",
                   "`crops[].state[i]` is `uncertain` exactly when `crops[].uncertain[i]` is true.",
                   "every `crops[].embedding` of one message has the same length.",
                   "every box has x1 > x0 and y1 > y0."],
    S.UNCERTAIN: ["`probs` and `uncertain` have one entry per `names` entry; the box has x1 > x0 and y1 > y0.",
                  "the discovery peer also checks: `robot` and `camera` equal the key's segments, `encoder` is the "
                  "encoder it learns for, `embedding` has that encoder's dimension (not all zeros, finite as "
                  "float32), and the payload is a whole JPEG within its size limits."],
    S.ACK: ["the discovery peer stores an ack only when `robot` is its key's robot and `bundle_id`/`version` and "
            "`active` name bundles that peer served."],
    S.ROIS: ["`object_ids` and `labels`, when present, have one entry per box.",
             "other keys are allowed (ignored)."],
    S.IMAGE_META: ["other keys are allowed (ignored)."],
}

# One example per message, validated against its schema when the reference is generated.
ENCODER = "9c1185a5c5e9fc54612808977ee8f548b2258d31b7b0d4d3e1e55a7c3a8c2f01"
BUNDLE_ID = "3f2a9c1e5b7d4a60"
STAMP = 1_700_000_000_000_000_000
EXAMPLES: dict[str, dict[str, Any]] = {
    S.AFFORDANCE: {
        "schema": S.AFFORDANCE, "robot": "r1", "camera": "front", "seq": 42, "stamp_ns": STAMP, "source": "zenoh",
        "bundle": {"id": BUNDLE_ID, "version": 7, "kind": "axis"}, "encoder": ENCODER,
        "names": ["graspable", "movable"], "tau": 0.1, "task": "tidy the table", "rois": "detector",
        "image_size": [640, 480],
        "crops": [{"box": [10, 20, 200, 220], "object_id": "sim-0-3-1", "detector_label": "mug",
                   "prob": [0.93, 0.52], "label": [True, True], "uncertain": [False, True],
                   "state": ["present", "uncertain"]}],
        "timings_ms": {"decode": 1.9, "roi_wait": 0.1, "preprocess": 0.4, "inference": 18.2, "total": 20.9},
    },
    S.UNCERTAIN: {
        "schema": S.UNCERTAIN, "robot": "r1", "camera": "front", "seq": 42, "stamp_ns": STAMP,
        "object_id": "sim-0-3-1", "box": [10, 20, 200, 220], "task": "tidy the table",
        "names": ["graspable", "movable"], "probs": [0.93, 0.52], "uncertain": [False, True],
        "embedding": [0.5, -0.25, 0.125, 0.5, -0.5, 0.25, 0.125, -0.25],
        "bundle": {"id": BUNDLE_ID, "version": 7, "kind": "axis"}, "encoder": ENCODER, "encoding": "jpeg",
        "detector_label": "mug", "reason": "uncertain",
    },
    S.ACK: {
        "schema": S.ACK, "robot": "r1", "accepted": True, "bundle_id": BUNDLE_ID, "version": 7, "kind": "axis",
        "reason": None, "detail": "swapped", "active": {"id": BUNDLE_ID, "version": 7, "kind": "axis"},
        "stamp_ns": STAMP,
    },
    S.STATUS: {
        "schema": S.STATUS, "robot": "r1", "uptime_s": 12.5,
        "active": {"id": BUNDLE_ID, "version": 7, "kind": "axis", "names": ["graspable", "movable"],
                   "encoder": ENCODER, "tau": 0.1},
        "cameras": {"front": {"in_hz": 29.9, "out_hz": 29.9, "frames_received": 374, "frames_in": 374,
                              "frames_out": 374, "stale_skipped": 0, "frame_errors": {}, "errors": 0,
                              "rois_received": 374}},
        "errors": {}, "latency_ms": {"p50": 20.9, "p99": 31.0, "n": 374},
        "swaps": {"accepted": 1, "rejected": 0, "rejected_by_reason": {}},
        "uncertain": {"sent": 12, "dropped": 3, "dropped_by_cause": {"duplicate": 3},
                      "duplicate_by": {"object_id": 3}, "audit": {"sent": 1, "dropped": 0, "dropped_by_cause": {}},
                      "undelivered": {"crops": 2, "by_cause": {"no_route": 2}, "held": 0, "held_by_camera": {},
                                      "resent": 2, "evicted": 0, "keep_per_camera": 4}},
        "requests": {"received": 0, "served_frames": 0, "refused": {}}, "cameras_configured": ["front"],
    },
    S.IMAGE_META: {"seq": 42, "stamp_ns": STAMP, "encoding": "jpeg", "width": 640, "height": 480},
    S.ROIS: {"seq": 42, "stamp_ns": STAMP, "boxes": [[10, 20, 200, 220], [300, 100, 420, 260]],
             "object_ids": ["sim-0-3-1", 7], "labels": ["mug", None], "task": "tidy the table"},
    S.DISCOVERY_REQUEST: {"schema": S.DISCOVERY_REQUEST, "frames": 1, "task": "drive onto the low platform",
                          "affordance": "traversable", "requester": "planner", "stamp_ns": STAMP},
    S.RESOLUTION: {
        "schema": S.RESOLUTION, "robot": "r1", "camera": "front", "seq": 42, "object_id": "sim-0-3-1",
        "affordance": "traversable", "label": True, "confidence": "high", "source": "simulator", "stamp_ns": STAMP,
        "crop_id": 17, "evidence": "the platform bore the robot's weight", "peer": "discovery",
        "box": [10, 20, 200, 220], "task": "drive onto the low platform",
    },
    S.PEER_STATUS: {
        "schema": S.PEER_STATUS, "peer": "discovery", "uptime_s": 40.1,
        "store": {"crops": 120, "labelled_crops": 30, "labels": 60},
        "vocabulary": {"memory": ["traversable"], "pending": [], "in_bundle": ["graspable", "movable"]},
        "bundles": {"lineage": "base", "current": {"id": BUNDLE_ID, "version": 7, "names": ["graspable", "movable"]}},
        "fleet": {"r1": {"version": 7, "accepted": True}}, "intake": {"stored": 120, "duplicate": 2},
    },
    S.MANIFEST: {
        "format": contract.BUNDLE_FORMAT, "kind": "axis", "bundle_id": BUNDLE_ID, "lineage": "base", "version": 7,
        "parent_version": 6, "rollback": False, "encoder_fingerprint": ENCODER, "embedding_dim": 8,
        "affordances": [{"name": "graspable", "positive": "a photo of an object that is graspable",
                         "negative": "a photo of an object that is slippery"},
                        {"name": "movable", "positive": "a photo of an object that is movable",
                         "negative": "a photo of an object that is anchored"}],
        "tau_default": 0.1, "calibration": {"method": "isotonic"}, "created_at": "2026-12-18T10:00:00Z",
        "key_id": "5d41402abc4b2a76",
        "files": {n: {"sha256": "0" * 64, "size": 256} for n in contract.BUNDLE_ARRAYS},
    },
}


def example(kind: str) -> dict[str, Any]:
    """A copy of the example message of ``kind``, checked against its schema."""
    msg: dict[str, Any] = json.loads(json.dumps(EXAMPLES[kind]))
    return S.validate(kind, msg)


# ---------------------------------------------------------------- the reference

def schema_file_name(kind: str) -> str:
    return kind.replace("/", "-") + ".schema.json"


def schema_document(m: Message) -> dict[str, Any]:
    doc: dict[str, Any] = {"$schema": JSON_SCHEMA_DRAFT, "$id": m.schema, "title": m.schema,
                           "description": f"{m.summary} Key: {m.key}. Carried in: {m.carried}. "
                                          "Generated from a4d_edge/schema.py by a4d_edge/protocol.py."}
    doc.update(json_schema(S.SPECS[m.schema]))
    doc["examples"] = [example(m.schema)]
    return doc


def _fmt_int(v: int) -> str:
    if v == S.SEQ_MAX:
        return "2⁶³ − 1"
    if v == S.INT64_MIN:
        return "−2⁶³"
    return f"{v:,}".replace(",", " ") if abs(v) >= 10_000 else str(v)


def _fmt_num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else str(v)


def _type_and_bounds(spec: S.Spec) -> tuple[str, str]:
    if isinstance(spec, S.Obj):
        return ("object" + (" (other keys allowed)" if spec.extra else ""), "")
    if isinstance(spec, S.Map):
        kt, kb = _type_and_bounds(spec.keys)
        vt, _ = _type_and_bounds(spec.values)
        return (f"object: {kt} → {vt}", f"at most {_fmt_int(spec.max_items)} entries" + (f"; keys {kb}" if kb else ""))
    if isinstance(spec, S.Arr):
        it, ib = _type_and_bounds(spec.items)
        n = (f"exactly {spec.min_items}" if spec.min_items == spec.max_items
             else f"{spec.min_items}–{_fmt_int(spec.max_items)}")
        return (f"array of {it}", f"{n} items" + (f"; each {ib}" if ib else ""))
    if isinstance(spec, S.OneOf):
        parts = [_type_and_bounds(o) for o in _options(spec)]
        bounded = [(t, b) for t, b in parts if b]
        return (" or ".join(t for t, _ in parts),
                bounded[0][1] if len(bounded) == 1 else "; ".join(f"{t}: {b}" for t, b in bounded))
    if isinstance(spec, S.Tau):
        return ("number", f"{_fmt_num(contract.TAU_LOW)} < τ < {_fmt_num(contract.TAU_HIGH)}")
    if isinstance(spec, S.Int):
        return ("integer", _range(spec.lo, spec.hi, _fmt_int))
    if isinstance(spec, S.Num):
        return ("number (finite)", _range(spec.lo, spec.hi, _fmt_num))
    if isinstance(spec, S.Str):
        if spec.enum is not None and len(spec.enum) == 1:
            return ("string", f"= `{spec.enum[0]}`")
        if spec.enum is not None:
            return ("string", "one of " + ", ".join(f"`{e}`" for e in spec.enum))
        return ("string", f"length {spec.min_len}–{spec.max_len}")
    if isinstance(spec, S.Bool):
        return ("boolean", "")
    if isinstance(spec, S.Null):
        return ("null", "")
    return ("any JSON value", "")


def _options(spec: S.OneOf) -> list[S.Spec]:
    """A OneOf's alternatives with nested OneOfs flattened (nullable(OneOf(...)) is one list)."""
    out: list[S.Spec] = []
    for o in spec.options:
        out += _options(o) if isinstance(o, S.OneOf) else [o]
    return out


def _range(lo: Any, hi: Any, fmt: Any) -> str:
    if lo is not None and hi is not None:
        return f"{fmt(lo)} … {fmt(hi)}"
    if lo is not None:
        return f"≥ {fmt(lo)}"
    if hi is not None:
        return f"≤ {fmt(hi)}"
    return ""


def _children(spec: S.Spec) -> tuple[str, S.Obj] | None:
    """The object a row's fields continue into (``""`` for an object, ``"[]"`` for an array of objects)."""
    if isinstance(spec, S.Obj) and (spec.required or spec.optional):
        return "", spec
    if isinstance(spec, S.Arr) and isinstance(spec.items, S.Obj) and (spec.items.required or spec.items.optional):
        return "[]", spec.items
    return None


def field_rows(kind: str, spec: S.Obj, prefix: str = "") -> list[tuple[str, str, str, str, str]]:
    """(path, required, type, bounds, note) for every field, depth first."""
    rows = []
    common, own = NOTES["*"], NOTES.get(kind, {})
    for name, sub, req in ([(k, v, True) for k, v in spec.required.items()]
                           + [(k, v, False) for k, v in spec.optional.items()]):
        path = f"{prefix}{name}"
        t, b = _type_and_bounds(sub)
        note = own.get(path) or common.get(path) or common.get(path.rsplit(".", 1)[-1], "")
        rows.append((path, "yes" if req else "no", t, b, note))
        nested = _children(sub)
        if nested is not None:
            suffix, obj = nested
            rows += field_rows(kind, obj, f"{path}{suffix}.")
    return rows


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def protocol_markdown() -> str:
    out = ["# The wire protocol", "",
           "<!-- Generated by `a4d-edge protocol --write docs/` from `a4d_edge/schema.py` (a4d_edge/protocol.py): "
           "do not edit by hand; tests/core/test_protocol.py fails when this file differs from what it generates. -->",
           "",
           "Every message of a4d-edge on Eclipse Zenoh, as `a4d_edge/schema.py` checks it: the key expression "
           "(`a4d_edge/contract.py`), who sends it, where its JSON travels, every field with its type and bounds, "
           "the rules across fields, and an example. A message that does not match its schema is refused by its "
           "receiver (and counted in its status under its kind); outgoing messages are validated before they are "
           "sent. The same schemas as JSON Schema (draft 2020-12), each with its example: "
           "[`docs/schemas/`](schemas/). `a4d-edge echo KEY` decodes and checks live messages against them.",
           "",
           "Common conventions: names (`robot`, `camera`, affordance names) are 1–64 characters (robot and camera "
           "names read off a key also follow `[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}` without `..`); integers that "
           "cross the network fit 63 bits; pixel sides and box coordinates fit 16 bits (≤ 65 535); every number "
           "is finite. Every message that has a `schema` field must send it: it names the message and its "
           "version.", "",
           "| schema | key expression | direction | JSON in |", "|---|---|---|---|"]
    for m in MESSAGES:
        out.append(f"| [`{m.schema}`](#{_anchor(m.schema)}) | `{m.key}` | {m.direction} | {m.carried} |")
    for m in MESSAGES:
        spec = S.SPECS[m.schema]
        assert isinstance(spec, S.Obj)
        out += ["", f"## {m.schema}", "", m.summary, "",
                f"- key: `{m.key}`",
                f"- direction: {m.direction}", f"- JSON in: {m.carried}",
                f"- JSON Schema: [`schemas/{schema_file_name(m.schema)}`](schemas/{schema_file_name(m.schema)})"]
        if spec.extra:
            out.append("- other keys are allowed and ignored")
        out += ["", "| field | required | type | bounds | meaning |", "|---|---|---|---|---|"]
        for path, req, t, b, note in field_rows(m.schema, spec):
            out.append(f"| `{path}` | {req} | {_cell(t)} | {_cell(b)} | {_cell(note)} |")
        rules = RULES.get(m.schema)
        if rules:
            out += ["", "Rules beyond each field's own bounds:", ""] + [f"- {r}" for r in rules]
        out += ["", "Example:", "", "```json", pretty(example(m.schema)), "```"]
    return "\n".join(out) + "\n"


def pretty(v: Any, indent: int = 0) -> str:
    """JSON with objects one key a line and arrays of scalars on one line (as the README writes them)."""
    pad = "  " * indent
    if isinstance(v, dict) and v:
        items = [f"{pad}  {json.dumps(k)}: {pretty(x, indent + 1)}" for k, x in v.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}"
    if isinstance(v, list) and any(isinstance(x, (dict, list)) and x for x in v):
        items = [f"{pad}  {pretty(x, indent + 1)}" for x in v]
        return "[\n" + ",\n".join(items) + f"\n{pad}]"
    return json.dumps(v, ensure_ascii=False)


def _anchor(title: str) -> str:
    return "".join(c for c in title.lower() if c.isalnum() or c in "-_ ").replace(" ", "-")


def generate() -> dict[str, str]:
    """Relative path (under ``docs/``) → text, for every generated file."""
    files = {"protocol.md": protocol_markdown()}
    for m in MESSAGES:
        files[f"schemas/{schema_file_name(m.schema)}"] = pretty(schema_document(m)) + "\n"
    return files


def write(docs: str | Path) -> list[Path]:
    """Write (or rewrite) the generated files under ``docs``; stale schema files are removed."""
    from .fsutil import atomic_write_text

    docs = Path(docs)
    files = generate()
    written = []
    for rel, text in files.items():
        path = docs / rel
        atomic_write_text(path, text)
        written.append(path)
    schemas = docs / "schemas"
    for old in schemas.glob("*.schema.json"):
        if f"schemas/{old.name}" not in files:
            old.unlink()
    return written


def differences(docs: str | Path) -> list[str]:
    """Generated files that are missing or differ under ``docs`` (and stale schema files)."""
    docs = Path(docs)
    files = generate()
    out = [rel for rel, text in files.items() if not (docs / rel).is_file() or (docs / rel).read_text() != text]
    out += [f"schemas/{p.name} (stale)" for p in (docs / "schemas").glob("*.schema.json")
            if f"schemas/{p.name}" not in files]
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    for p in write(argv[0] if argv else "docs"):
        print(f"wrote {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
