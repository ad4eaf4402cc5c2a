"""The project's error types: what went wrong is a type, never a phrase to search for.

- :class:`A4DError` — base of everything the project raises on purpose.
- :class:`UserInputError` — the user's input was wrong (a path, a flag, a config value,
  a file's contents). The CLI prints it as one line and exits 2.
- :class:`RejectReason` / :class:`BundleRejected` — why a bundle was refused; the enum's
  values are the strings that travel on the ack topic (``docs/runtime.md``).
- :class:`InputRejected` — a frame, ROI or uncertain message that a long-running process
  skips and counts under ``kind``.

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


class InputRejected(UserInputError):
    """A message a long-running process skips; ``kind`` is the counter it is filed under."""

    def __init__(self, kind: str, detail: str):
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail
