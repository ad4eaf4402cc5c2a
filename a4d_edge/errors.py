"""The project's error types: what went wrong is a type, never a phrase to search for.

- :class:`A4DError` — base of everything the project raises on purpose.
- :class:`UserInputError` — the user's input was wrong (a path, a flag, a config value,
  a file's contents). The CLI prints it as one line and exits 2.
- :class:`RejectReason` / :class:`BundleRejected` — why a bundle was refused; the enum's
  values are the strings that travel on the ack topic (``docs/runtime.md``).
- :class:`InputKind` / :class:`InputRejected` — a frame, ROI or uncertain message that a
  long-running process skips and counts under ``kind``; the enum's values are the counters'
  names in status JSON.

Anything else escaping a command is a bug: the CLI says so, exits 1, and shows the
traceback under ``-v``.
"""

from __future__ import annotations

import enum
import re

# A Rust source location as native libraries (Zenoh) append it to their error text, possibly
# several times and inside brackets: " at /root/.cargo/registry/src/…/zenoh-…/src/tcp.rs:61."
_SOURCE_LOCATION = re.compile(r"\s+at\s+\S+?\.rs:\d+(?::\d+)?\.?(?=[\])}]|\s|$)")


def without_source_locations(text: str) -> str:
    """``text`` without the Rust source locations a native library put in it: what a user reads."""
    return _SOURCE_LOCATION.sub("", text).strip()


class A4DError(Exception):
    """Base of the project's deliberate errors."""


class UserInputError(A4DError, ValueError):
    """Bad input from the user: shown as one line, exit status 2.

    A ``ValueError`` too, so library callers that caught ``ValueError`` keep working.
    """


class ConfigError(UserInputError):
    """A config file or ``--set`` override is wrong; the message names the key."""


class RejectReason(str, enum.Enum):
    """Why a bundle was refused; each value is the wire string on the ack topic."""

    TRUNCATED = "truncated"
    MALFORMED = "malformed"
    UNSIGNED = "unsigned"
    UNTRUSTED_KEY = "untrusted_key"
    BAD_SIGNATURE = "bad_signature"
    BAD_MANIFEST = "bad_manifest"
    HASH_MISMATCH = "hash_mismatch"
    BAD_ARRAYS = "bad_arrays"
    FINGERPRINT_MISMATCH = "fingerprint_mismatch"
    DIM_MISMATCH = "dim_mismatch"
    NOT_NEWER = "not_newer"
    SMOKE_FAILED = "smoke_failed"
    QUEUE_FULL = "queue_full"
    SUPERSEDED = "superseded"

    def __str__(self) -> str:
        return self.value


class BundleRejected(UserInputError):
    """A bundle failed a check; ``reason`` is a :class:`RejectReason`, ``detail`` says what."""

    def __init__(self, reason: RejectReason | str, detail: str):
        try:
            reason = RejectReason(reason)
        except ValueError:
            raise TypeError(f"unknown bundle rejection reason {reason!r}") from None
        super().__init__(f"bundle rejected ({reason.value}): {detail}")
        self.reason = reason
        self.detail = detail


class InputKind(str, enum.Enum):
    """Why a frame, ROI, crop or other input message was skipped; each value is the counter it is filed
    under, as it appears in status JSON (``docs/protocol.md``) and in the processes' logs."""

    # the payload and its attachment, before anything is decoded
    PAYLOAD_TOO_LARGE = "payload_too_large"
    TOO_LARGE = "too_large"  # the peer: a crop over its byte or pixel limits
    BAD_ATTACHMENT = "bad_attachment"
    NO_ATTACHMENT = "no_attachment"
    KEY_MISMATCH = "key_mismatch"
    BAD_KEY = "bad_key"
    # the image: its header, its size and its pixels
    UNKNOWN_ENCODING = "unknown_encoding"
    BAD_IMAGE = "bad_image"
    BAD_JPEG = "bad_jpeg"
    BAD_RAW_SIZE = "bad_raw_size"
    BAD_DEPTH = "bad_depth"
    BAD_CDR = "bad_cdr"
    TOO_MANY_PIXELS = "too_many_pixels"
    BAD_ASPECT_RATIO = "bad_aspect_ratio"
    SIDE_TOO_LONG = "side_too_long"
    TOO_SMALL = "too_small"
    FILE_UNREADABLE = "file_unreadable"
    # detector ROIs and crops
    BAD_ROIS = "bad_rois"
    ROIS_TOO_LARGE = "rois_too_large"
    BAD_CROP = "bad_crop"
    CROP_TOO_ELONGATED = "crop_too_elongated"
    BAD_EMBEDDING = "bad_embedding"
    WRONG_DIM = "wrong_dim"
    WRONG_ENCODER = "wrong_encoder"
    UNKNOWN_BUNDLE = "unknown_bundle"
    # requests and acks
    BAD_REQUEST = "bad_request"
    BAD_ACK = "bad_ack"

    def __str__(self) -> str:
        return self.value


class InputRejected(UserInputError):
    """A message a long-running process skips; ``kind`` (an :class:`InputKind`) is the counter it is filed under."""

    def __init__(self, kind: InputKind | str, detail: str):
        try:
            kind = InputKind(kind)
        except ValueError:
            raise TypeError(f"unknown input rejection kind {kind!r}") from None
        super().__init__(f"{kind.value}: {detail}")
        self.kind = kind
        self.detail = detail
