"""``a4d-edge keys new``: make an Ed25519 signing key pair for bundles."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("keys", help="signing keys for bundles")
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    n = ks.add_parser("new", help="generate a key pair: PATH (private, 0600) and PATH.pub")
    n.add_argument("path")
    n.add_argument("--comment", default="", help="comment stored with the public key")
    n.set_defaults(func=_new)


def _new(args) -> int:
    from ..keys import SigningKey

    key = SigningKey.generate(args.comment)
    priv, pub = key.save(args.path)
    print(f"key id {key.key_id}\nprivate {priv}\npublic  {pub}")
    return 0
