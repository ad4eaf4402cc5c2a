"""The demo's report: the story told as it happens (:class:`Narrator`) and the summary at the end.

The story is told in the order things happened: candidate, gate verdict, push, the runtime's
acceptance. A runtime ack arrives on its own topic and can overtake the peer's status that
names the candidate it answers, so an ack waits until its candidate has been told (or
``ACK_GRACE_S`` passed).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from a4d_edge import bundle as B
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.shipped import DEMO_KEY

from .listener import StoryLog
from .plan import SCENE_OBJECTS, DemoOptions

log = logging.getLogger(__name__)

# how long a runtime ack waits for the peer's status to name the candidate it answers
ACK_GRACE_S = 5.0


class Narrator:
    """Tells the story on stdout (unless quiet) and keeps it in ``story``; safe to call from any thread."""

    def __init__(self, opts: DemoOptions, story: StoryLog | None = None):
        self.opts = opts
        self.story = story or StoryLog()
        self.t0 = time.monotonic()
        self.lock = threading.RLock()  # the narration: pending acks, what was told, the last peer status
        self.wake = threading.Event()  # set by an ack: the main loop asks the peer's status at once
        self._seen_candidates: set[tuple] = set()
        self._pending_acks: list[tuple[float, dict]] = []
        self._pushed: set[int] = set()
        self._last_progress = ""
        self.peer_status: dict | None = None

    @property
    def acks_pending(self) -> bool:
        with self.lock:
            return bool(self._pending_acks)

    def say(self, text: str) -> None:
        line = f"[{time.monotonic() - self.t0:6.1f}s] {text}"
        with self.story.lock:
            self.story.lines.append(line)
        if not self.opts.quiet:
            print(line, flush=True)

    def ack_received(self, ack: dict) -> None:
        """A runtime ack: kept until the candidate it answers has been told (or ACK_GRACE_S passed)."""
        with self.story.lock:
            self.story.acks.append(ack)
        with self.lock:
            self._pending_acks.append((time.monotonic(), ack))
        self.wake.set()

    def tell(self, st: dict | None, final: bool = False) -> None:
        """Tell the peer's news in ``st`` (label progress, candidates with their gate verdicts and pushes),
        then every pending ack whose bundle was told pushed, is older than ACK_GRACE_S, or all when ``final``."""
        with self.lock:
            if st:
                self.peer_status = st
                self._last_progress = self._progress(st, self._last_progress)
            now = time.monotonic()
            keep = []
            for at, ack in self._pending_acks:
                if final or ack["version"] in self._pushed or now - at > ACK_GRACE_S:
                    verdict = ("ACCEPTED" if ack["accepted"]
                               else f"refused ({ack['reason']}: {str(ack.get('detail', ''))[:120]})")
                    self.say(f"runtime: bundle v{ack['version']} {verdict}; now serving v{ack['active']['version']}")
                else:
                    keep.append((at, ack))
            self._pending_acks = keep

    def _progress(self, st: dict, last: str) -> str:
        """One line when the peer's label counts change; per new candidate: it, its gate verdict, its push."""
        a = self.opts.affordance
        t = st["learning"]["targets"].get(a)
        recent = st["bundles"]["recent"]
        text = (f"discovery: {st['store']['crops']} crops stored, "
                + (f"{t['labels']}/{t['needed']} labels for '{a}' ({t['positive']} positive)" if t else
                   f"'{a}' in bundle v{st['bundles']['current']['version']}"))
        if t is None or text.split(", ", 1)[-1] == last.split(", ", 1)[-1]:
            text = last  # only label progress is news; crop counts alone are not
        if text != last:
            self.say(text)
        for c in recent:
            ident = (c["version"], c["affordance"], json.dumps(c.get("labels"), sort_keys=True))
            if ident in self._seen_candidates:
                continue
            self._seen_candidates.add(ident)
            labels = c.get("labels") or {}
            counts = (f", {labels['n']} labels, {labels.get('n_pos', '?')} positive"
                      if isinstance(labels, dict) and "n" in labels else "")
            self.say(f"discovery: candidate '{c['affordance']}' for bundle v{c['version']} "
                     f"({c['learner']} learner{counts})")
            self.say(f"  gate verdict: {c.get('evidence') or c.get('verdict')}"[:400])
            if c.get("accepted"):
                self._pushed.add(int(c["version"]))
                self.say(f"discovery: signed bundle v{c['version']} pushed to robot '{self.opts.robot}'")
        return text


def summarise(o: DemoOptions, work: Path, story: StoryLog, base: B.Bundle, status: dict | None, peer: dict | None,
              saved: list[str]) -> dict:
    """The run's summary (``summary.json``): what each process reported, the planner's pick and its physics check."""
    planner = {}
    pj = work / "planner.json"
    if pj.is_file():
        planner = json.loads(pj.read_text())
    gate = None
    accepted = None
    if peer:
        learned = peer["bundles"].get("accepted", {}).get(o.affordance)
        accepted = learned["first"] if learned else None
        gate = accepted.get("gate") if accepted else None
    pick = planner.get("pick")
    pick_truth = None
    if pick and isinstance(pick.get("object_id"), str):
        pick_truth = physics_label(pick["object_id"], o)
    verdicts = [{"version": c["version"], "verdict": c.get("verdict"), "evidence": c.get("evidence"),
                 "labels": c.get("labels")} for c in (peer or {}).get("bundles", {}).get("recent", [])
                if c.get("affordance") == o.affordance]
    summary = {
        "synthetic": True,
        "task": o.task, "affordance": o.affordance,
        "base_bundle": {"version": base.version, "names": list(base.names)},
        "crops_sent": (status or {}).get("uncertain", {}).get("sent"),
        "requests": (status or {}).get("requests"),
        "uncertain_seen": story.uncertain_seen,
        "resolutions": story.resolutions,
        "labels_by_oracle": (peer or {}).get("store", {}).get("labels_by_oracle"),
        "crops_stored": (peer or {}).get("store", {}).get("crops"),
        "acks": [{"version": a["version"], "accepted": a["accepted"], "reason": a["reason"]}
                 for a in story.acks],
        "versions_published": story.versions,
        "candidate": accepted,
        "gate": gate,
        "verdicts": verdicts,
        "base_unchanged": base_unchanged(o, work, base),
        "candidates": (peer or {}).get("bundles", {}).get("recent"),
        "planner": planner,
        "pick_is_physically_right": pick_truth,
        "frames": saved,
        "logs": str(work),
    }
    print_summary(summary, o.quiet)
    return summary


def base_unchanged(o: DemoOptions, work: Path, base: B.Bundle) -> bool | None:
    """Whether every bundle the peer accepted kept the base axes and tables bit for bit."""
    path = work / "discovery.sqlite"
    if not path.is_file():
        return None
    from a4d_edge.discovery.store import DiscoveryStore

    trusted = TrustedKeys([SigningKey.load(o.model_dir / DEMO_KEY).public])
    store = DiscoveryStore(path)
    try:
        for row in store.bundles(status="accepted", with_packed=True):
            if row.packed is None or row.version <= base.version:
                continue
            b = B.verify(row.packed, trusted)
            for n in base.names:
                i, j = base.names.index(n), b.names.index(n)
                if not (np.array_equal(base.axes.axis_pos[i], b.axes.axis_pos[j])
                        and np.array_equal(base.axes.axis_neg[i], b.axes.axis_neg[j])
                        and np.array_equal(base.tables.x[i], b.tables.x[j])
                        and np.array_equal(base.tables.y[i], b.tables.y[j])):
                    return False
    finally:
        store.close()
    return True


def print_summary(s: dict, quiet: bool = False) -> None:
    """The summary as the lines a person reads at the end of the run."""
    if quiet:
        return
    a = s["affordance"]
    print("\n== summary (synthetic pybullet world) ==")
    print(f"crops sent by the runtime: {s['crops_sent']}  (stored by the peer: {s['crops_stored']}); "
          f"discovery requests: {s['requests']}")
    print(f"labels by oracle: {json.dumps(s['labels_by_oracle'])}; fallback answers sent: {s['resolutions']}")
    acks = ", ".join(f"v{x['version']} {'accepted' if x['accepted'] else 'refused: ' + str(x['reason'])}"
                     for x in s["acks"])
    print(f"bundles: {acks or 'none pushed'}; versions in affordance messages: {s['versions_published']}")
    print(f"base axes unchanged in every pushed bundle: {s['base_unchanged']}")
    for v in s["verdicts"]:
        print(f"gate verdict: {v['evidence'] or v['verdict']}"[:600])
    g = s["gate"]
    if g:
        c = s["candidate"]
        f = g["per_affordance"][a]
        act = f.get("acting") or {}
        print(f"'{a}' learned as bundle v{c['version']} ({c['learner']} learner, {c['labels']['n']} labels, "
              f"{c['labels']['n_pos']} positive): out-of-sample balanced accuracy of η > ½ "
              f"{act.get('balanced_accuracy', 0):.2f}, lower bound {act.get('lower', 0):.2f} over "
              f"{act.get('pos_objects')}+{act.get('neg_objects')} objects, coverage {act.get('coverage', 0):.2f}")
        zs = f.get("zero_shot")
        if zs and zs.get("balanced_accuracy") is not None:
            print(f"  the zero-shot text axis on the same crops: {zs['balanced_accuracy']:.2f} balanced")
    else:
        last = s["verdicts"][-1]["verdict"] if s["verdicts"] else "no candidate"
        print(f"no bundle with '{a}' was pushed: the gate could not stand behind an axis ({last}). On the "
              "shipped default model the embedding barely separates this affordance (docs/discovery.md); "
              f"the robot acted on the oracles' fallback answers instead ({s['resolutions']} sent)")
        fb = (s["planner"] or {}).get("fallback_pick")
        if fb:
            print(f"planner: the fallback confirmed object {fb['object_id']} as '{a}' first; "
                  "the robot's own bundle still has no axis to pick by")
    p = s["planner"].get("pick") if s["planner"] else None
    if p:
        verdicts = {True: "physically right", False: "physically WRONG", None: "not checked"}
        truth = verdicts[s["pick_is_physically_right"]]
        how = ("its own confident prediction" if p["source"] == "model"
               else "an oracle's answer (the robot stayed unsure)")
        print(f"planner picked {p['object_id']} ({p['detector_label']}) with η = {p['prob']} on bundle "
              f"v{p['bundle_version']} at {p['t_s']} s from {how} ({truth})")
    print(f"annotated frames: {', '.join(s['frames']) or 'none'}")
    print(f"logs: {s['logs']}")


def physics_label(object_id: str, o: DemoOptions) -> bool | None:
    """Whether the simulator's physics says ``object_id`` affords the story's affordance (None: not checked)."""
    try:
        from a4d_edge.world.oracle import SimulatorOracle
        from a4d_edge.world.scenes import SceneConfig

        scenes = SceneConfig(min_objects=SCENE_OBJECTS[0], max_objects=SCENE_OBJECTS[1], types=tuple(o.types))
        oracle = SimulatorOracle(scene_config=scenes)
        return bool(oracle.label(object_id, o.affordance).label)
    except Exception:  # noqa: BLE001 - the check is informative
        log.debug("physics check of the pick failed", exc_info=True)
        return None
