"""A task planner on a4d-edge's messages: pick the object that affords what the task needs.

The A4D paper's "move the cart" example, on the wire protocol (docs/design.md §6):

1. read the robot's affordance messages (``a4d/<robot>/affordance/<cam>``);
2. if the needed affordance is in the active bundle, pick the crop whose calibrated
   probability η is highest among those whose ``state`` is ``present`` (η ≥ 1 − τ,
   ``a4d_edge.method.state``; the paper's ``label`` is not what a planner acts on);
3. if the affordance is unknown to the robot, or nothing is confident, ask the runtime to
   send every crop of its next frame to discovery (``a4d/<robot>/discovery/request/<cam>``,
   with the task), at most once per ``--request-interval`` seconds;
4. meanwhile use the discovery peer's fallback answers (``a4d/<robot>/resolution/<cam>``):
   an oracle's label for one crop, within seconds, before any retraining;
5. once the peer pushes a bundle that has the affordance and the runtime swaps it in, the
   planner picks from the robot's own predictions again.

Run it beside a runtime and a discovery peer (``make demo`` does):

    python examples/planner.py --robot demo --camera front --task "drive onto the low platform" \
        --affordance traversable --connect tcp/127.0.0.1:7447

It prints one line per decision and, with ``--result FILE``, writes a JSON summary.
Only the base install is needed (zenoh and a4d_edge's contract and schema modules).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import zenoh

from a4d_edge import contract, schema
from a4d_edge.zenoh_config import ZenohSettings, build_config, open_session

log = logging.getLogger("a4d_edge.examples.planner")


@dataclass
class Pick:
    object_id: str | int | None
    detector_label: str | None
    prob: float
    bundle_version: int
    seq: int
    source: str  # "model" (the robot's own prediction) or "fallback" (an oracle's answer)
    t_s: float


@dataclass
class PlannerResult:
    task: str
    affordance: str
    requests: int = 0
    frames_seen: int = 0
    first_request_s: float | None = None
    fallbacks: list[dict] = field(default_factory=list)
    fallback_pick: Pick | None = None
    pick: Pick | None = None
    versions_seen: list[int] = field(default_factory=list)
    learned_at_s: float | None = None  # when the affordance first appeared in the robot's messages


class Planner:
    def __init__(self, session, robot: str, camera: str, task: str, affordance: str, *,
                 request_interval_s: float = 5.0, confident_frames: int = 2, patience_s: float = 20.0, say=print):
        self.session, self.robot, self.camera = session, robot, camera
        self.task, self.affordance = task, affordance
        self.request_interval_s = request_interval_s
        self.patience_s = patience_s  # how long to wait for a confident prediction before using the fallback
        self._oracle_says: dict[str, bool] = {}  # object id → the oracle's latest answer
        self._last_frame: tuple[dict, int, int] | None = None  # the newest message that had the affordance
        self.confident_frames = confident_frames  # the same object confident this many frames in a row
        self.say = say
        self.t0 = time.monotonic()
        self.result = PlannerResult(task, affordance)
        self.done = threading.Event()
        self._lock = threading.Lock()
        self._last_request = -1e9
        self._streak: tuple[object, int] = (None, 0)
        self._request_pub = session.declare_publisher(contract.discovery_request_key(robot, camera))
        self._subs = [session.declare_subscriber(contract.affordance_key(robot, camera), self._on_affordance),
                      session.declare_subscriber(contract.resolution_key(robot, camera), self._on_resolution)]

    def now(self) -> float:
        return round(time.monotonic() - self.t0, 2)

    # -- the robot's predictions

    def _on_affordance(self, sample) -> None:
        try:
            msg = schema.validate(schema.AFFORDANCE, json.loads(sample.payload.to_bytes()))
        except (ValueError, UnicodeDecodeError):
            return
        with self._lock:
            if self.done.is_set():
                return
            self.result.frames_seen += 1
            version = int(msg["bundle"]["version"])
            if version not in self.result.versions_seen:
                self.result.versions_seen.append(version)
            if self.affordance not in msg["names"]:
                self._request(f"the robot's bundle v{version} has no '{self.affordance}' axis")
                return
            if self.result.learned_at_s is None:
                self.result.learned_at_s = self.now()
                self.say(f"[{self.now():6.1f}s] planner: bundle v{version} knows '{self.affordance}' now")
            k = msg["names"].index(self.affordance)
            tau = float(msg["tau"])
            self._last_frame = (msg, k, version)
            confident = [c for c in msg["crops"] if _state(c, k, tau) == "present"]
            if not confident:
                self._streak = (None, 0)
                if self._fallback_pick(msg, k, version):
                    return
                self._request(f"no object is confidently '{self.affordance}' (τ = {tau})")
                return
            best = max(confident, key=lambda c: c["prob"][k])
            oid = best["object_id"]
            streak = self._streak[1] + 1 if self._streak[0] == oid else 1
            self._streak = (oid, streak)
            if streak >= self.confident_frames:
                self.result.pick = Pick(oid, best.get("detector_label"), round(best["prob"][k], 4), version,
                                        msg["seq"], "model", self.now())
                self.say(f"[{self.now():6.1f}s] planner: PICK {oid} ({best.get('detector_label')}) for "
                         f"'{self.task}': η({self.affordance}) = {best['prob'][k]:.3f}, bundle v{version}")
                self.done.set()

    def _fallback_pick(self, msg: dict, k: int, version: int) -> bool:
        """The paper's uncertainty-guided fallback: when the robot stays unsure for ``patience_s`` after
        learning the affordance, act on an object in view that an oracle confirmed (highest η first)."""
        learned = self.result.learned_at_s
        if learned is None or self.now() - learned < self.patience_s:
            return False
        confirmed = [c for c in msg["crops"] if self._oracle_says.get(str(c["object_id"])) is True
                     and _state(c, k, float(msg["tau"])) != "absent"]
        if not confirmed:
            return False
        best = max(confirmed, key=lambda c: c["prob"][k])
        self.result.pick = Pick(best["object_id"], best.get("detector_label"), round(best["prob"][k], 4), version,
                                msg["seq"], "fallback", self.now())
        self.say(f"[{self.now():6.1f}s] planner: PICK {best['object_id']} ({best.get('detector_label')}) for "
                 f"'{self.task}': the robot is unsure (η = {best['prob'][k]:.3f} on bundle v{version}), "
                 "the oracle confirmed it")
        self.done.set()
        return True

    def _request(self, why: str) -> None:
        now = time.monotonic()
        if now - self._last_request < self.request_interval_s:
            return
        self._last_request = now
        req = schema.validate(schema.DISCOVERY_REQUEST, {
            "schema": schema.DISCOVERY_REQUEST, "frames": 1, "task": self.task, "affordance": self.affordance,
            "requester": "examples/planner.py", "stamp_ns": time.time_ns()})
        self._request_pub.put(json.dumps(req).encode())
        self.result.requests += 1
        if self.result.first_request_s is None:
            self.result.first_request_s = self.now()
        self.say(f"[{self.now():6.1f}s] planner: {why}; asking for discovery on the next frame")

    # -- the discovery peer's fallback answers

    def _on_resolution(self, sample) -> None:
        try:
            msg = schema.validate(schema.RESOLUTION, json.loads(sample.payload.to_bytes()))
        except (ValueError, UnicodeDecodeError):
            return
        if msg["affordance"] != self.affordance:
            return
        with self._lock:
            self._oracle_says[str(msg["object_id"])] = bool(msg["label"]) and msg["confidence"] != "low"
            self.result.fallbacks.append({k: msg[k] for k in ("object_id", "label", "confidence", "source", "seq")})
            verdict = "is" if msg["label"] else "is not"
            self.say(f"[{self.now():6.1f}s] planner: fallback from {msg['source']}: object {msg['object_id']} "
                     f"{verdict} {self.affordance} ({msg['confidence']} confidence)")
            if self._last_frame is not None and not self.done.is_set():
                self._fallback_pick(*self._last_frame)  # the confirmed object may still be in view
            if msg["label"] and msg["confidence"] != "low" and self.result.fallback_pick is None:
                self.result.fallback_pick = Pick(msg["object_id"], None, 1.0, -1, msg["seq"], "fallback", self.now())
                self.say(f"[{self.now():6.1f}s] planner: can act now on the fallback: {msg['object_id']}")

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):  # the session may already be closed
                s.undeclare()


def _state(crop: dict, k: int, tau: float) -> str:
    """The crop's state for affordance k; from η for producers older than the ``state`` field."""
    if "state" in crop:
        return str(crop["state"][k])
    from a4d_edge.method import state

    return str(state([crop["prob"][k]], tau)[0])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--robot", default="robot", help="robot name in the key expressions")
    p.add_argument("--camera", default="cam0", help="camera name in the key expressions")
    p.add_argument("--task", required=True, help="the task, sent along with discovery requests")
    p.add_argument("--affordance", required=True, help="the affordance the task needs (e.g. traversable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen on")
    p.add_argument("--duration", type=float, default=120.0, help="give up after this many seconds")
    p.add_argument("--request-interval", type=float, default=5.0, help="seconds between discovery requests")
    p.add_argument("--patience", type=float, default=20.0,
                   help="seconds after the robot learns the affordance before acting on an oracle's answer")
    p.add_argument("--result", default=None, help="write the JSON summary here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    settings = ZenohSettings(connect=args.connect, listen=args.listen, multicast_scouting=False)
    session: zenoh.Session = open_session(build_config(settings))
    planner = None
    try:
        planner = Planner(session, args.robot, args.camera, args.task, args.affordance,
                          request_interval_s=args.request_interval, patience_s=args.patience,
                          say=lambda s: print(s, flush=True))
        print(f"[{planner.now():6.1f}s] planner: task '{args.task}' needs '{args.affordance}'", flush=True)
        planner.done.wait(args.duration)
        if planner.result.pick is None:
            print(f"[{planner.now():6.1f}s] planner: no confident pick within {args.duration} s", flush=True)
    finally:
        if planner is not None:
            planner.close()
        session.close()
    if args.result:
        with open(args.result, "w") as f:
            json.dump(asdict(planner.result), f, indent=2)
    return 0 if planner.result.pick is not None else 3


if __name__ == "__main__":
    sys.exit(main())
