"""``a4d-edge bundle show|verify|resign|rollback``: inspect and manage axis bundles."""

from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("bundle", help="inspect, verify, re-sign or roll back axis bundles")
    bs = p.add_subparsers(dest="bundle_command", metavar="ACTION")
    bs.required = True
    s = bs.add_parser("show", help="print a bundle's manifest (no verification)")
    s.add_argument("bundle")
    s.set_defaults(func=_show)
    v = bs.add_parser("verify", help="verify signature, hashes and arrays against trusted keys")
    v.add_argument("bundle")
    v.add_argument("--trusted", nargs="+", required=True, help=".pub files or directories of them")
    v.add_argument("--fingerprint", default=None, help="expected encoder fingerprint")
    v.add_argument("--active-version", type=int, default=None)
    v.set_defaults(func=_verify)
    r = bs.add_parser("rollback", help="re-issue an older bundle as a signed rollback (the only way back)")
    r.add_argument("bundle", help="the older bundle to return to")
    r.add_argument("--key", required=True, help="private signing key")
    r.add_argument("--trusted", nargs="+", required=True, help="keys the older bundle must verify against")
    r.add_argument("--out", required=True)
    r.set_defaults(func=_rollback)


def _show(args) -> int:
    from .. import bundle

    files = bundle.read(args.bundle)
    print(json.dumps(json.loads(files[bundle.MANIFEST]), indent=2))
    return 0


def _verify(args) -> int:
    from .. import bundle
    from ..keys import TrustedKeys

    try:
        b = bundle.verify(bundle.read(args.bundle), TrustedKeys.load(args.trusted),
                          expect_fingerprint=args.fingerprint, active_version=args.active_version)
    except bundle.BundleRejected as e:
        print(str(e))
        return 1
    print("ok:", b.summary())
    return 0


def _rollback(args) -> int:
    from .. import bundle
    from ..keys import SigningKey, TrustedKeys

    old = bundle.verify(bundle.read(args.bundle), TrustedKeys.load(args.trusted))
    key = SigningKey.load(args.key)
    rb = bundle.build(old.axes, old.tables, prompts=old.prompts, encoder_fingerprint=old.fingerprint,
                      version=old.version, key=key, lineage=old.lineage,
                      parent_version=old.manifest.get("parent_version"),
                      tau_default=old.tau_default, calibration=old.manifest.get("calibration"),
                      model_onnx=old.model_onnx, rollback=True, extra={"rollback_of": old.bundle_id})
    bundle.write(rb, args.out)
    print("wrote signed rollback", rb.summary(), "->", args.out)
    return 0
