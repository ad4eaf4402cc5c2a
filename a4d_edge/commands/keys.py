"""``a4d-edge keys new``: make an Ed25519 signing key pair for bundles."""

from __future__ import annotations

from pathlib import Path

from .cliutil import add_parser


def register(sub) -> None:
    p = add_parser(sub, "keys", help="signing keys for bundles")
    ks = p.add_subparsers(dest="keys_command", metavar="ACTION")
    ks.required = True
    n = add_parser(ks, "new", help="generate a key pair: PATH (private, 0600) and PATH.pub")
    n.add_argument("path", help="the private key's file, e.g. keys/ops (its folder is created)")
    n.add_argument("--comment", default="", help="comment stored with the public key")
    n.set_defaults(func=_new)


def _new(args) -> int:
    from ..errors import UserInputError
    from ..keys import SigningKey

    path = Path(args.path)
    if path.is_dir():
        raise UserInputError(f"{path} is a folder; give the key's file name, e.g. {path / 'ops'}")
    for p in (path, path.with_name(path.name + ".pub")):
        if p.exists():
            raise UserInputError(f"{p} exists; refusing to overwrite a key (choose another PATH)")
    if path.parent.exists() and not path.parent.is_dir():
        raise UserInputError(f"{path.parent} is not a folder")
    path.parent.mkdir(parents=True, exist_ok=True)
    key = SigningKey.generate(args.comment)
    priv, pub = key.save(path)
    print(f"key id {key.key_id}\nprivate {priv}\npublic  {pub}")
    return 0
