"""``a4d-edge bundle show|verify|rollback|push``: inspect, manage and deliver axis bundles.

A rejected bundle is bad input, whichever action found it: one line on stderr naming the
reason (``a4d-edge: error: bundle rejected (<reason>): ...``) and exit status 2.
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

from .cliutil import add_connect_args, add_parser, connect_endpoints, open_zenoh, wait_for_match


def _add_trusted(p: Any, what: str) -> None:
    p.add_argument("--trusted", action="append", required=True, metavar="KEY.pub",
                   help=what + " (a .pub file or a folder of them; repeatable, before or after the bundle)")


def register(sub: Any) -> None:
    p = add_parser(sub, "bundle", help="inspect, verify, roll back or push signed axis bundles")
    bs = p.add_subparsers(dest="bundle_command", metavar="ACTION")
    bs.required = True
    s = add_parser(bs, "show", help="print a bundle's manifest (no verification)")
    s.add_argument("bundle", help="a .a4db file or bundle folder")
    s.set_defaults(func=_show)
    v = add_parser(bs, "verify", help="verify signature, hashes and arrays against trusted keys")
    v.add_argument("bundle", help="a .a4db file or bundle folder")
    _add_trusted(v, "a key the bundle must be signed by")
    v.add_argument("--fingerprint", default=None, help="expected encoder fingerprint (sha256 hex)")
    v.add_argument("--active-version", type=int, default=None,
                   help="the robot's active version: the bundle must be newer (or a signed rollback)")
    v.set_defaults(func=_verify)
    r = add_parser(bs, "rollback", help="re-issue an older bundle as a signed rollback (the only way back)")
    r.add_argument("bundle", help="the older bundle to return to")
    r.add_argument("--key", required=True, help="private signing key")
    _add_trusted(r, "a key the older bundle must verify against")
    r.add_argument("--out", required=True,
                   help="where the rollback bundle goes (.a4db file or folder); an existing one needs --force")
    r.add_argument("--force", action="store_true", help="replace an existing --out bundle")
    r.set_defaults(func=_rollback)
    u = add_parser(bs, "push", help="send a bundle to running robots and wait for each robot's ack")
    u.add_argument("bundle", help="a signed .a4db file or bundle folder")
    u.add_argument("--peer", default="cli", help="the <peer> segment of the bundle key a4d/discovery/<peer>/bundle/…")
    u.add_argument("--robot", action="append", default=[], metavar="NAME",
                   help="wait for this robot's ack (repeatable; default: every runtime alive now)")
    u.add_argument("--timeout", type=float, default=15.0, help="seconds to wait for the acks")
    add_connect_args(u, "a robot's runtime")
    u.set_defaults(func=_push)


def _show(args: Any) -> int:
    from .. import bundle

    files = bundle.read(args.bundle)
    print(json.dumps(json.loads(files[bundle.MANIFEST]), indent=2))
    return 0


def _verify(args: Any) -> int:
    from .. import bundle
    from ..keys import TrustedKeys

    # BundleRejected is a UserInputError: one line on stderr, exit 2 (like rollback and push)
    b = bundle.verify(bundle.read(args.bundle), TrustedKeys.load(args.trusted),
                      expect_fingerprint=args.fingerprint, active_version=args.active_version)
    print("ok:", b.summary())
    return 0


def _rollback(args: Any) -> int:
    from .. import bundle
    from ..fsutil import refuse_existing
    from ..keys import SigningKey, TrustedKeys

    refuse_existing(args.out, args.force, "a signed bundle")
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


# ---------------------------------------------------------------- push

class _Acks:
    """Acks from every robot for one bundle id, as they arrive."""

    def __init__(self, bundle_id: str) -> None:
        self.bundle_id = bundle_id
        self.by_robot: dict[str, dict[str, Any]] = {}
        self._cond = threading.Condition()

    def on_sample(self, sample: Any) -> None:
        try:
            msg = json.loads(sample.payload.to_bytes())
            robot = str(msg["robot"])
        except (ValueError, KeyError, TypeError):
            return
        if msg.get("bundle_id") != self.bundle_id:
            return
        with self._cond:
            self.by_robot[robot] = msg
            self._cond.notify_all()

    def wait(self, robots: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not all(r in self.by_robot for r in robots):
                left = deadline - time.monotonic()
                if left <= 0:
                    return
                self._cond.wait(min(left, 0.2))


def alive_robots(session: Any, timeout: float = 2.0) -> list[str]:
    """Robots whose runtime's liveliness token is visible (``a4d/<robot>/runtime/alive``)."""
    from .. import contract

    robots = set()
    for r in session.liveliness().get(contract.ALL_RUNTIMES_ALIVE, timeout=timeout):
        if r.ok is not None:
            parts = str(r.ok.key_expr).split("/")
            if len(parts) == 4:
                robots.add(parts[1])
    return sorted(robots)


def _active_id(session: Any, robot: str) -> str | None:
    from .. import contract
    from ..procs import query_status

    try:
        st = query_status(session, contract.status_key(robot), 2.0, required=False)
        return None if st is None else str(st["active"]["id"])
    except (ValueError, KeyError, TypeError):
        return None


def _push(args: Any) -> int:
    from .. import bundle, contract
    from ..errors import UserInputError

    files = bundle.read(args.bundle)  # a truncated or malformed file is refused here, before any robot sees it
    manifest = json.loads(files[bundle.MANIFEST])
    bid, version, lineage = str(manifest["bundle_id"]), manifest.get("version"), str(manifest.get("lineage", "base"))
    data = bundle.pack(files)
    connect = connect_endpoints(args)
    session = open_zenoh(connect, "a runtime")
    try:
        robots = sorted(set(args.robot)) or alive_robots(session)
        if not robots:
            raise UserInputError(f"no runtime is alive (no {contract.ALL_RUNTIMES_ALIVE} token reachable via "
                                 f"{', '.join(connect)}); start one or name it with --robot")
        acks = _Acks(bid)
        subs = [session.declare_subscriber(contract.ack_key(r), acks.on_sample) for r in robots]
        key = contract.bundle_key(args.peer, lineage)
        pub = session.declare_publisher(key)
        if not wait_for_match(pub, min(args.timeout, 10.0)):
            raise UserInputError(f"nobody subscribes to {key}: no runtime is reachable")
        pub.put(data)
        print(f"pushed {bid[:12]} v{version} ({len(data)} bytes) on {key}; waiting up to {args.timeout:g} s "
              f"for {', '.join(robots)}", flush=True)
        acks.wait(robots, args.timeout)
        failed = []
        for r in robots:
            ack = acks.by_robot.get(r)
            if ack is None:
                if _active_id(session, r) == bid:  # an older runtime does not ack a repeated bundle
                    print(f"{r}: already active v{version}")
                    continue
                print(f"{r}: no ack within {args.timeout:g} s")
                failed.append(f"{r} (no ack)")
            elif ack.get("accepted"):
                print(f"{r}: accepted v{ack.get('version')} ({ack.get('detail')})")
            else:
                print(f"{r}: refused ({ack.get('reason')}): {ack.get('detail')}")
                failed.append(f"{r} ({ack.get('reason')})")
        del subs
    finally:
        session.close()
    if failed:
        raise UserInputError(f"bundle {bid[:12]} v{version} not accepted by {len(failed)} of {len(robots)} "
                             f"robot(s): {', '.join(failed)}")
    return 0
