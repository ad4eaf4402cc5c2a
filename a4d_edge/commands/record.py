"""``a4d-edge record``: a robot's messages into an MCAP file with JSON schemas, for replay and Foxglove.

Subscribes to ``a4d/<robot>/**`` and writes, each on a channel named by its key expression:
affordance messages (``a4d.affordance/v1``), uncertain crops (``a4d.uncertain/v1``: the
attachment plus the JPEG crop as base64 ``crop_jpeg``), acks (``a4d.ack/v1``) and, with
``--images``, camera frames (``foxglove.CompressedImage`` / ``foxglove.RawImage``, the bytes as
sent) and detector ROIs (``a4d.rois/v1``). Every channel's schema is JSON Schema made from
:mod:`a4d_edge.schema`'s specs, so Foxglove can show the fields. A recorded camera channel
replays with ``a4d-edge camera --source run.mcap --topic a4d/<robot>/camera/<cam>/image``.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import signal
import threading
import time
from pathlib import Path
from typing import Any

from .cliutil import add_connect_args, add_parser, connect_endpoints, open_zenoh

log = logging.getLogger("a4d_edge.record")

KINDS = ("affordance", "uncertain", "ack", "image", "rois")


def register(sub: Any) -> None:
    p = add_parser(sub, "record", help="record a robot's affordance, uncertain, ack (and camera) messages to MCAP",
                   description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="the .mcap file to write (an existing file is refused)")
    p.add_argument("--robot", default="robot", help="robot name in the key expressions (the runtime's default)")
    p.add_argument("--images", action="store_true",
                   help="also record camera frames and detector ROIs (the runtime relays them to this client)")
    p.add_argument("--duration", type=float, default=0.0,
                   help="stop after this many seconds (default 0: until Ctrl-C)")
    p.add_argument("--max-messages", type=int, default=0,
                   help="stop after this many affordance messages (default 0: no limit)")
    add_connect_args(p)
    p.set_defaults(func=_record)


# ---------------------------------------------------------------- JSON Schema from a4d_edge.schema

def json_schema(spec: Any) -> dict[str, Any]:
    """A spec of :mod:`a4d_edge.schema` as JSON Schema (the one converter: :func:`a4d_edge.protocol.json_schema`)."""
    from ..protocol import json_schema as convert

    return convert(spec)


_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
FOXGLOVE_SCHEMAS = {
    "foxglove.CompressedImage": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}},
    "foxglove.RawImage": {"type": "object", "properties": {
        "timestamp": _TIME, "frame_id": {"type": "string"}, "width": {"type": "integer"},
        "height": {"type": "integer"}, "encoding": {"type": "string"}, "step": {"type": "integer"},
        "data": {"type": "string", "contentEncoding": "base64"}}},
}


def _schemas() -> dict[str, dict[str, Any]]:
    from .. import schema as S

    unc = json_schema(S.UNCERTAIN_SPEC)
    unc["properties"]["crop_jpeg"] = {"type": "string", "contentEncoding": "base64"}
    unc.pop("additionalProperties", None)
    return {S.AFFORDANCE: json_schema(S.AFFORDANCE_SPEC), S.UNCERTAIN: unc, S.ACK: json_schema(S.ACK_SPEC),
            S.ROIS: json_schema(S.ROIS_SPEC), **FOXGLOVE_SCHEMAS}


# ---------------------------------------------------------------- the recorder

def kind_of(key: str, robot: str) -> str | None:
    """Which of :data:`KINDS` a key of ``robot`` carries (None: not recorded)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[1] != robot:
        return None
    if len(parts) == 4 and parts[2] in ("affordance", "uncertain"):
        return parts[2]
    if parts[2:] == ["runtime", "ack"]:
        return "ack"
    if len(parts) == 5 and parts[2] == "camera" and parts[4] in ("image", "rois"):
        return parts[4]
    return None


class Recorder:
    """Zenoh samples → MCAP messages; thread-safe (Zenoh calls back on several threads)."""

    def __init__(self, path: Path, robot: str, images: bool) -> None:
        from mcap.writer import Writer

        self.robot, self.images = robot, images
        self._file = open(path, "xb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._file)
        self._w.start(profile="", library="a4d-edge record")
        self._schema_ids: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._schemas = _schemas()
        self._lock = threading.Lock()
        self._seq = 0
        self.counts: dict[str, int] = {}
        self.affordances = threading.Event()
        self.n_affordance = 0
        self.max_affordance = 0
        self.subscriber: Any = None  # kept alive while recording

    def _channel(self, topic: str, schema_name: str) -> int:
        if schema_name not in self._schema_ids:
            self._schema_ids[schema_name] = self._w.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(self._schemas[schema_name]).encode())
        if topic not in self._channels:
            self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json",
                                                             schema_id=self._schema_ids[schema_name])
        return self._channels[topic]

    def on_sample(self, sample: Any) -> None:
        try:
            self._on(str(sample.key_expr), sample.payload.to_bytes(),
                     None if sample.attachment is None else sample.attachment.to_bytes())
        except Exception as e:  # noqa: BLE001 - never let a Zenoh callback raise; one bad message is skipped
            log.warning("not recorded: %s: %s: %s", sample.key_expr, type(e).__name__, e)

    def _on(self, key: str, payload: bytes, attachment: bytes | None) -> None:
        from .. import schema as S

        msg: dict[str, Any]

        kind = kind_of(key, self.robot)
        if kind is None or (kind in ("image", "rois") and not self.images):
            return
        now = time.time_ns()
        if kind == "image":
            meta = json.loads(attachment) if attachment else {}
            stamp = int(meta.get("stamp_ns") or now)
            enc = str(meta.get("encoding") or ("png" if payload[:8] == b"\x89PNG\r\n\x1a\n" else "jpeg"))
            ts = {"sec": stamp // 1_000_000_000, "nsec": stamp % 1_000_000_000}
            cam = key.split("/")[3]
            if enc in ("rgb8", "bgr8"):
                w, h = int(meta["width"]), int(meta["height"])
                name, msg = "foxglove.RawImage", {"timestamp": ts, "frame_id": cam, "width": w, "height": h,
                                                  "encoding": enc, "step": w * 3,
                                                  "data": base64.b64encode(payload).decode()}
            else:
                name, msg = "foxglove.CompressedImage", {"timestamp": ts, "frame_id": cam, "format": enc,
                                                         "data": base64.b64encode(payload).decode()}
        elif kind == "uncertain":
            msg = json.loads(attachment) if attachment else {}
            msg["crop_jpeg"] = base64.b64encode(payload).decode()
            name, stamp = S.UNCERTAIN, int(msg.get("stamp_ns") or now)
        else:
            msg = json.loads(payload)
            name = {"affordance": S.AFFORDANCE, "ack": S.ACK, "rois": S.ROIS}[kind]
            stamp = int(msg.get("stamp_ns") or now)
        data = json.dumps(msg).encode()
        with self._lock:
            if self._file.closed:
                return
            ch = self._channel(key, name)
            self._seq += 1
            self._w.add_message(channel_id=ch, log_time=now, publish_time=stamp, sequence=self._seq, data=data)
            self.counts[key] = self.counts.get(key, 0) + 1
            if kind == "affordance":
                self.n_affordance += 1
                if self.max_affordance and self.n_affordance >= self.max_affordance:
                    self.affordances.set()

    def close(self) -> None:
        with self._lock:
            if not self._file.closed:
                self._w.finish()
                self._file.close()


def _record(args: argparse.Namespace) -> int:
    from .. import contract
    from ..errors import UserInputError

    out = Path(args.out)
    if out.exists():
        raise UserInputError(f"{out} exists; refusing to overwrite a recording")
    if not out.parent.is_dir():
        raise UserInputError(f"{out.parent} is not a folder")
    from ..extras import require

    require("mcap", "`a4d-edge record`")
    session = open_zenoh(connect_endpoints(args), "a runtime")
    rec = Recorder(out, args.robot, args.images)
    rec.max_affordance = max(0, args.max_messages)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rec.subscriber = session.declare_subscriber(contract.robot_keys(args.robot), rec.on_sample)
        print(f"recording {contract.robot_keys(args.robot)} to {out} (Ctrl-C to stop)", flush=True)
        deadline = time.monotonic() + args.duration if args.duration > 0 else float("inf")
        while not stop.is_set() and not rec.affordances.is_set() and time.monotonic() < deadline:
            stop.wait(0.1)
    finally:
        session.close()
        rec.close()
        for s, h in old.items():
            signal.signal(s, h)
    for key, n in sorted(rec.counts.items()):
        print(f"{n:8d}  {key}")
    print(f"wrote {out}: {sum(rec.counts.values())} message(s) on {len(rec.counts)} channel(s)")
    return 0
