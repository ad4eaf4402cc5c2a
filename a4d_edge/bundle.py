"""Signed axis bundles (docs/design.md §5): the unit a discovery peer pushes to robots.

A bundle is a set of named files: ``manifest.json``, ``manifest.sig`` (Ed25519 over the
manifest's exact bytes) and the arrays ``axis_pos.npy``, ``axis_neg.npy``, ``calib_x.npy``,
``calib_y.npy`` (plus ``model.onnx`` for a *model bundle*, whose encoder changed). The
manifest lists the sha256 and size of every other file, so the signature covers them all.

On disk a bundle is a directory of those files or one packed file (``.a4db``):
``b"A4DBNDL1"``, a u32 file count, then per file a u16 name length, the name, a u64
size and the bytes. The packed form is what travels over Zenoh.

:func:`verify` checks, in this order, and raises :class:`BundleRejected` with a distinct
``reason`` for each failure: container framing (``truncated``, ``malformed``), the
signature (``unsigned``, ``untrusted_key``, ``bad_signature``), the manifest
(``bad_manifest``), every file's hash (``hash_mismatch``), the arrays (``bad_arrays``),
and against the running system: ``fingerprint_mismatch``, ``dim_mismatch``, ``not_newer``.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import struct
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import contract, schema
from .errors import BundleRejected, RejectReason
from .fsutil import atomic_write_bytes, staged_dir
from .keys import SigningKey, TrustedKeys
from .method import AxisSet, CalibrationTables, check_tau
from .vocabulary import AffordancePrompt

FORMAT = contract.BUNDLE_FORMAT
MAGIC = b"A4DBNDL1"
MANIFEST = contract.BUNDLE_MANIFEST
SIGNATURE = contract.BUNDLE_SIGNATURE
ARRAY_FILES = contract.BUNDLE_ARRAYS
MODEL_FILE = contract.BUNDLE_MODEL
MAX_FILES = 16
MAX_NAME = 64
ALLOWED_FILES = {MANIFEST, SIGNATURE, *ARRAY_FILES, MODEL_FILE}

# The reasons verify() can give (the runtime adds smoke_failed, queue_full, superseded).
REASONS = tuple(r.value for r in RejectReason if r not in (
    RejectReason.SMOKE_FAILED, RejectReason.QUEUE_FULL, RejectReason.SUPERSEDED))
__all__ = ["BundleRejected", "RejectReason", "REASONS", "Bundle", "build", "pack", "unpack", "read", "write",
           "verify", "check_against", "npy_bytes", "file_entry", "sign_manifest"]


@dataclass
class Bundle:
    """A verified (or freshly built) bundle: its manifest, head arrays and raw files."""

    manifest: dict[str, Any]
    axes: AxisSet
    tables: CalibrationTables
    files: dict[str, bytes] = field(repr=False, default_factory=dict)

    @property
    def version(self) -> int:
        return int(self.manifest["version"])

    @property
    def bundle_id(self) -> str:
        return str(self.manifest["bundle_id"])

    @property
    def lineage(self) -> str:
        return str(self.manifest["lineage"])

    @property
    def kind(self) -> str:
        return str(self.manifest["kind"])

    @property
    def fingerprint(self) -> str:
        return str(self.manifest["encoder_fingerprint"])

    @property
    def names(self) -> list[str]:
        return list(self.axes.names)

    @property
    def tau_default(self) -> float:
        return float(self.manifest["tau_default"])

    @property
    def prompts(self) -> list[AffordancePrompt]:
        return [AffordancePrompt.from_dict(d) for d in self.manifest["affordances"]]

    @property
    def model_onnx(self) -> bytes | None:
        return self.files.get(MODEL_FILE)

    def pack(self) -> bytes:
        return pack(self.files)

    def summary(self) -> str:
        return (f"bundle {self.bundle_id} v{self.version} ({self.kind}, lineage {self.lineage}) "
                f"K={self.axes.k} D={self.axes.dim} encoder {self.fingerprint[:12]}")


# ---------------------------------------------------------------- building and signing

def npy_bytes(a: np.ndarray) -> bytes:
    """An array file's bytes exactly as :func:`build` writes them (float32 ``.npy``, no pickle)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def _sha256(b: bytes) -> str:
    return hashlib.sha256(b).hexdigest()


def file_entry(data: bytes) -> dict[str, Any]:
    """The manifest's ``files`` entry for one file: what the signature covers of it."""
    return {"sha256": _sha256(data), "size": len(data)}


def sign_manifest(manifest: dict[str, Any], key: SigningKey) -> dict[str, bytes]:
    """``{manifest.json: bytes, manifest.sig: Ed25519 signature of those exact bytes}``."""
    mbytes = (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode()
    return {MANIFEST: mbytes, SIGNATURE: key.sign(mbytes)}


def build(
    axes: AxisSet,
    tables: CalibrationTables,
    *,
    prompts: list[AffordancePrompt] | None,
    encoder_fingerprint: str,
    version: int,
    key: SigningKey,
    lineage: str = "base",
    parent_version: int | None = None,
    tau_default: float = 0.1,
    calibration: dict[str, Any] | None = None,
    model_onnx: bytes | None = None,
    rollback: bool = False,
    extra: dict[str, Any] | None = None,
) -> Bundle:
    """Make and sign a bundle; checks everything a runtime would check first."""
    if tables.k != axes.k:
        raise ValueError(f"{tables.k} calibration tables for {axes.k} axes")
    if prompts is None:
        prompts = [AffordancePrompt.default(n) for n in axes.names]
    if [p.name for p in prompts] != list(axes.names):
        raise ValueError("prompts must name the axes in order")
    if not isinstance(version, int) or version < 1:
        raise ValueError(f"version must be a positive integer, got {version!r}")
    check_tau(tau_default)
    files = {
        "axis_pos.npy": npy_bytes(axes.axis_pos),
        "axis_neg.npy": npy_bytes(axes.axis_neg),
        "calib_x.npy": npy_bytes(tables.x),
        "calib_y.npy": npy_bytes(tables.y),
    }
    if model_onnx is not None:
        files[MODEL_FILE] = bytes(model_onnx)
    manifest = {
        "format": FORMAT,
        "kind": "model" if model_onnx is not None else "axis",
        "bundle_id": uuid.uuid4().hex[:16],
        "lineage": lineage,
        "version": version,
        "parent_version": parent_version,
        "rollback": bool(rollback),
        "encoder_fingerprint": encoder_fingerprint,
        "embedding_dim": axes.dim,
        "affordances": [p.to_dict() for p in prompts],
        "tau_default": float(tau_default),
        "calibration": calibration or {"method": "identity"},
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "key_id": key.key_id,
        "files": {n: file_entry(b) for n, b in sorted(files.items())},
        **(extra or {}),
    }
    files.update(sign_manifest(manifest, key))
    return Bundle(manifest, axes, tables, files)


# ---------------------------------------------------------------- containers

def pack(files: dict[str, bytes]) -> bytes:
    out = [MAGIC, struct.pack("<I", len(files))]
    for name in sorted(files):
        nb = name.encode()
        out += [struct.pack("<H", len(nb)), nb, struct.pack("<Q", len(files[name])), files[name]]
    return b"".join(out)


def unpack(data: bytes | bytearray | memoryview, max_size: int = 512 << 20) -> dict[str, bytes]:
    """Parse the packed form; framing errors are ``truncated`` or ``malformed``."""
    data = memoryview(bytes(data))
    if len(data) > max_size:
        raise BundleRejected(RejectReason.MALFORMED, f"{len(data)} bytes is over the {max_size}-byte limit")
    if len(data) < len(MAGIC) + 4:
        raise BundleRejected(RejectReason.TRUNCATED, f"only {len(data)} bytes")
    if bytes(data[:8]) != MAGIC:
        raise BundleRejected(RejectReason.MALFORMED, "not an a4d bundle (bad magic)")
    (count,) = struct.unpack_from("<I", data, 8)
    if count > MAX_FILES:
        raise BundleRejected(RejectReason.MALFORMED, f"{count} files is over the limit of {MAX_FILES}")
    pos, files = 12, {}
    for i in range(count):
        if pos + 2 > len(data):
            raise BundleRejected(RejectReason.TRUNCATED, f"ends inside the header of file {i}")
        (nlen,) = struct.unpack_from("<H", data, pos)
        pos += 2
        if nlen == 0 or nlen > MAX_NAME:
            raise BundleRejected(RejectReason.MALFORMED, f"file {i} has a name of {nlen} bytes")
        if pos + nlen + 8 > len(data):
            raise BundleRejected(RejectReason.TRUNCATED, f"ends inside the header of file {i}")
        try:
            name = bytes(data[pos:pos + nlen]).decode()
        except UnicodeDecodeError:
            raise BundleRejected(RejectReason.MALFORMED, f"file {i} has a name that is not UTF-8") from None
        pos += nlen
        (size,) = struct.unpack_from("<Q", data, pos)
        pos += 8
        if pos + size > len(data):
            raise BundleRejected(RejectReason.TRUNCATED, f"{name}: needs {size} bytes, {len(data) - pos} left")
        if name not in ALLOWED_FILES or name in files:
            raise BundleRejected(RejectReason.MALFORMED, f"unexpected or repeated file {name!r}")
        files[name] = bytes(data[pos:pos + size])
        pos += size
    if pos != len(data):
        raise BundleRejected(RejectReason.MALFORMED, f"{len(data) - pos} bytes of trailing data")
    return files


def read(path: str | os.PathLike[str]) -> dict[str, bytes]:
    """Read a bundle directory or packed file into its named files (not yet verified)."""
    path = Path(path)
    if path.is_dir():
        files = {}
        for p in sorted(path.iterdir()):
            if p.name.startswith("."):
                continue
            if p.name not in ALLOWED_FILES:
                raise BundleRejected(RejectReason.MALFORMED, f"unexpected file {p.name!r} in {path}")
            files[p.name] = p.read_bytes()
        return files
    if not path.is_file():
        raise FileNotFoundError(f"no bundle at {path}")
    return unpack(path.read_bytes())


def write(files: dict[str, bytes] | Bundle, path: str | os.PathLike[str]) -> Path:
    """Write a packed file (``*.a4db``) or a directory, atomically either way."""
    if isinstance(files, Bundle):
        files = files.files
    path = Path(path)
    if path.suffix == ".a4db":
        atomic_write_bytes(path, pack(files))
        return path
    with staged_dir(path) as tmp:  # an interrupted write leaves nothing behind
        for name, data in files.items():
            with open(tmp / name, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
    return path


# ---------------------------------------------------------------- verification

def _load_npy(name: str, data: bytes) -> np.ndarray:
    try:
        a: np.ndarray = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:  # numpy raises several kinds for a bad header
        raise BundleRejected(RejectReason.BAD_ARRAYS, f"{name}: not a valid .npy array ({e})") from None
    if a.dtype != np.float32 or a.ndim != 2:
        raise BundleRejected(RejectReason.BAD_ARRAYS, f"{name}: expected a 2-D float32 array, got {a.dtype} {a.shape}")
    return a


def verify(
    files: dict[str, bytes] | bytes | bytearray | memoryview,
    trusted: TrustedKeys,
    *,
    expect_fingerprint: str | None = None,
    expect_dim: int | None = None,
    active_version: int | None = None,
) -> Bundle:
    """Accept a bundle only if every check of docs/design.md §5 passes (see module doc)."""
    if isinstance(files, (bytes, bytearray, memoryview)):
        files = unpack(files)
    if MANIFEST not in files:
        raise BundleRejected(RejectReason.MALFORMED, f"no {MANIFEST}")
    if SIGNATURE not in files:
        raise BundleRejected(RejectReason.UNSIGNED, f"no {SIGNATURE}")
    mbytes, sig = files[MANIFEST], files[SIGNATURE]
    # The key id is read before the signature is checked, but only picks which trusted
    # key to try: a forged id can do no more than fail the check.
    try:
        manifest = json.loads(mbytes)
        kid = manifest["key_id"]
        if not isinstance(kid, str):
            raise TypeError
    except (ValueError, KeyError, TypeError):
        manifest, kid = None, None
    if kid is not None and kid not in trusted:
        raise BundleRejected(RejectReason.UNTRUSTED_KEY, f"signed by key {kid}, trusted keys are {trusted.ids}")
    if len(sig) != 64 or kid is None or not trusted.verify(kid, sig, mbytes):
        raise BundleRejected(RejectReason.BAD_SIGNATURE, "the Ed25519 signature over the manifest does not verify")
    manifest = _check_manifest(manifest)
    listed = manifest["files"]
    present = set(files) - {MANIFEST, SIGNATURE}
    if set(listed) != present:
        raise BundleRejected(RejectReason.HASH_MISMATCH,
                             f"manifest lists {sorted(listed)}, bundle has {sorted(present)}")
    for name, meta in listed.items():
        data = files[name]
        if len(data) != meta["size"]:
            raise BundleRejected(RejectReason.TRUNCATED if len(data) < meta["size"] else RejectReason.HASH_MISMATCH,
                                 f"{name}: {len(data)} bytes, manifest says {meta['size']}")
        if _sha256(data) != meta["sha256"]:
            raise BundleRejected(RejectReason.HASH_MISMATCH, f"{name}: sha256 differs from the manifest")
    if manifest["kind"] == "model" and MODEL_FILE not in files:
        raise BundleRejected(RejectReason.BAD_MANIFEST, f"a model bundle needs {MODEL_FILE}")
    names = [a["name"] for a in manifest["affordances"]]
    arrays = {n: _load_npy(n, files[n]) for n in ARRAY_FILES}
    try:
        axes = AxisSet(tuple(names), arrays["axis_pos.npy"], arrays["axis_neg.npy"])
        tables = CalibrationTables(arrays["calib_x.npy"], arrays["calib_y.npy"])
    except ValueError as e:
        raise BundleRejected(RejectReason.BAD_ARRAYS, str(e)) from None
    if tables.k != axes.k:
        raise BundleRejected(RejectReason.BAD_ARRAYS, f"{tables.k} calibration tables for {axes.k} axes")
    if axes.dim != manifest["embedding_dim"]:
        raise BundleRejected(RejectReason.BAD_ARRAYS,
                             f"axes are {axes.dim}-D, manifest says {manifest['embedding_dim']}")
    bundle = Bundle(manifest, axes, tables, dict(files))
    check_against(bundle, expect_fingerprint=expect_fingerprint, expect_dim=expect_dim,
                  active_version=active_version)
    return bundle


def check_against(bundle: Bundle, *, expect_fingerprint: str | None = None, expect_dim: int | None = None,
                  active_version: int | None = None) -> None:
    """The checks that depend on what is running now."""
    if expect_fingerprint is not None and bundle.kind == "axis" and bundle.fingerprint != expect_fingerprint:
        raise BundleRejected(RejectReason.FINGERPRINT_MISMATCH,
                             f"bundle is for encoder {bundle.fingerprint[:16]}, running {expect_fingerprint[:16]}")
    if expect_dim is not None and bundle.kind == "axis" and bundle.axes.dim != expect_dim:
        raise BundleRejected(RejectReason.DIM_MISMATCH,
                             f"bundle axes are {bundle.axes.dim}-D, the encoder gives {expect_dim}-D")
    if active_version is not None and bundle.version <= active_version and not bundle.manifest.get("rollback"):
        raise BundleRejected(RejectReason.NOT_NEWER,
                             f"version {bundle.version} is not newer than active {active_version}"
                             " (only a signed rollback may go back)")


def _check_manifest(manifest: Any) -> dict[str, Any]:
    """The manifest's shape is the schema module's (one definition); names must be valid keys too."""
    try:
        schema.validate(schema.MANIFEST, manifest)
        for a in manifest["affordances"]:
            AffordancePrompt.from_dict(a)
    except ValueError as e:
        raise BundleRejected(RejectReason.BAD_MANIFEST, str(e)) from None
    checked: dict[str, Any] = manifest
    return checked
