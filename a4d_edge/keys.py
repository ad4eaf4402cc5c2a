"""Ed25519 signing keys for bundles.

Private keys are PKCS#8 PEM files (mode 0600); public keys are one line,
``ed25519 <64 hex chars> <comment>``, so a list of trusted keys is easy to read and diff.
A key id is the first 16 hex chars of the sha256 of the raw public key.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from .errors import UserInputError
from .fsutil import atomic_write_bytes, atomic_write_text


def key_id(public: Ed25519PublicKey) -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def public_line(public: Ed25519PublicKey, comment: str = "") -> str:
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return f"ed25519 {raw.hex()} {comment}".rstrip() + "\n"


def parse_public_line(line: str, where: str = "public key") -> Ed25519PublicKey:
    parts = line.split()
    if len(parts) < 2 or parts[0] != "ed25519":
        raise UserInputError(f"{where}: expected 'ed25519 <hex> [comment]'")
    try:
        raw = bytes.fromhex(parts[1])
        return Ed25519PublicKey.from_public_bytes(raw)
    except ValueError:
        raise UserInputError(f"{where}: not a 32-byte hex Ed25519 public key") from None


@dataclass(frozen=True)
class SigningKey:
    private: Ed25519PrivateKey
    comment: str = ""

    @classmethod
    def generate(cls, comment: str = "") -> SigningKey:
        return cls(Ed25519PrivateKey.generate(), comment)

    @property
    def public(self) -> Ed25519PublicKey:
        return self.private.public_key()

    @property
    def key_id(self) -> str:
        return key_id(self.public)

    def sign(self, data: bytes) -> bytes:
        return self.private.sign(data)

    def save(self, path: str | os.PathLike) -> tuple[Path, Path]:
        """Write ``path`` (private, 0600) and ``path.pub``; refuse to overwrite."""
        path = Path(path)
        pub_path = path.with_name(path.name + ".pub")
        for p in (path, pub_path):
            if p.exists():
                raise FileExistsError(f"{p} exists; refusing to overwrite a key")
        pem = self.private.private_bytes(
            serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        )
        atomic_write_bytes(path, pem)
        os.chmod(path, 0o600)
        atomic_write_text(pub_path, public_line(self.public, self.comment))
        return path, pub_path

    @classmethod
    def load(cls, path: str | os.PathLike) -> SigningKey:
        path = Path(path)
        try:
            key = serialization.load_pem_private_key(path.read_bytes(), password=None)
        except ValueError:
            raise UserInputError(f"{path}: not a PEM private key") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise UserInputError(f"{path}: not an Ed25519 private key")
        return cls(key)


class TrustedKeys:
    """The public keys a runtime accepts bundles from, by key id."""

    def __init__(self, keys: list[Ed25519PublicKey] | None = None, comments: dict[str, str] | None = None):
        self._keys = {key_id(k): k for k in keys or []}
        self.comments = dict(comments or {})  # key id → the comment on its .pub line

    @classmethod
    def load(cls, paths) -> TrustedKeys:
        """Load ``.pub`` files, or files with one key per line; directories load every ``*.pub``."""
        keys, comments = [], {}
        for p in [Path(p) for p in paths]:
            files = sorted(p.glob("*.pub")) if p.is_dir() else [p]
            for f in files:
                for i, line in enumerate(f.read_text().splitlines(), 1):
                    if line.strip() and not line.lstrip().startswith("#"):
                        key = parse_public_line(line, f"{f}:{i}")
                        keys.append(key)
                        comments[key_id(key)] = " ".join(line.split()[2:])
        return cls(keys, comments)

    def demo_key_ids(self) -> list[str]:
        """Trusted keys marked as demo keys: public, so anyone can sign for them."""
        return sorted(k for k, c in self.comments.items() if "DEMO KEY" in c.upper())

    def __contains__(self, kid: str) -> bool:
        return kid in self._keys

    def __len__(self) -> int:
        return len(self._keys)

    @property
    def ids(self) -> list[str]:
        return sorted(self._keys)

    def with_key(self, key: Ed25519PublicKey, comment: str = "") -> TrustedKeys:
        """A copy that also trusts ``key`` (e.g. a peer trusting its own signatures)."""
        kid = key_id(key)
        return TrustedKeys([*self._keys.values(), key], {**self.comments, kid: comment})

    def verify(self, kid: str, signature: bytes, data: bytes) -> bool:
        key = self._keys.get(kid)
        if key is None:
            return False
        try:
            key.verify(signature, data)
            return True
        except InvalidSignature:
            return False
