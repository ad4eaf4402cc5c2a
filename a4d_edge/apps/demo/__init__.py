"""``a4d-edge demo``: the whole A4D loop on the shipped default model, over Zenoh on loopback.

The story (docs/discovery.md): the robot's base bundle lacks the affordance a task needs
(``traversable`` for "drive onto the low platform"). Five processes, as on a robot and a
workstation:

- the **world camera** streams pybullet scenes rich in platforms, ramps and steps, with
  detector ROIs and the task;
- the **runtime** (lean, onnxruntime) publishes affordances and forwards uncertain crops;
- the **planner** (``examples/planner.py``) finds nothing that affords the task and asks
  the runtime to forward whole frames to discovery;
- the **discovery peer** (simulator oracle, demo key) proposes the missing affordance,
  labels crops (answering the planner at once on the resolution topic), learns a candidate
  axis from a few labels and asks the gate; only an accepted candidate becomes signed bundle
  v+1, pushed to the robot;
- then either the runtime swaps v+1 in and the planner picks from the robot's own prediction
  (or, when the robot stays unsure, an object an oracle confirmed), or no bundle is pushed and
  the planner has only the fallback answers.

The story is told in the order things happened: candidate, gate verdict, push, the runtime's
acceptance.

The package is split by job: :mod:`.plan` (options, the base bundle, each process's config
written as TOML and its command line), :mod:`.listener` (the Zenoh subscriptions; no file I/O
on Zenoh's threads: annotated frames go through a bounded queue to one writer thread),
:mod:`.report` (the story told as it happens, the summary) and :mod:`.annotate` (drawing).
:class:`LoopDemo` here only runs the processes; every part is the real command a user would
run. The scenes are synthetic and the output says so.
"""

from __future__ import annotations

import json
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from a4d_edge import contract
from a4d_edge.errors import UserInputError
from a4d_edge.procs import ManagedProcess, wait_alive
from a4d_edge.shipped import DEMO_KEY, DEMO_PUB

from .annotate import FONT, FONT_SCALE, PANEL_BG, annotate, line_metrics, place_labels
from .listener import DemoListener, StoryLog, query_json
from .plan import DEFAULT_DIR, PEER, STORY_TYPES, DemoOptions, DemoPlan, base_bundle_without, make_plan
from .report import ACK_GRACE_S, Narrator, summarise

PLANNER = Path("examples") / "planner.py"  # in the source checkout


def _planner_script() -> Path:
    """``examples/planner.py`` of the checkout this package runs from."""
    here = Path(__file__).resolve()
    for parent in here.parents:
        if (parent / PLANNER).is_file():
            return parent / PLANNER
    return here.parents[3] / PLANNER


class LoopDemo:
    """Run the five processes of :func:`~.plan.make_plan`, tell the story, summarise; ``run()`` returns the summary."""

    def __init__(self, opts: DemoOptions):
        self.opts = opts
        for f in ("model.onnx", "bundle.a4db", DEMO_PUB, DEMO_KEY):
            if not (opts.model_dir / f).is_file():
                raise UserInputError(f"{opts.model_dir / f} is missing: the demo runs on the shipped default model "
                                     "(models/default) or a folder laid out like it")
        self.planner_script = _planner_script()
        if not self.planner_script.is_file():
            raise UserInputError(f"{self.planner_script} is missing: the demo runs from a source checkout")
        self._tmp: tempfile.TemporaryDirectory | None = None
        if opts.work is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="a4d-demo-")
            self.work = Path(self._tmp.name)
        else:
            self.work = Path(opts.work)
            self.work.mkdir(parents=True, exist_ok=True)
        self.narrator = Narrator(opts)
        self.story = self.narrator.story
        self.procs: list[ManagedProcess] = []

    def say(self, text: str) -> None:
        self.narrator.say(text)

    def run(self) -> dict:
        from a4d_edge.zenoh_config import ZenohSettings, build_config, open_session

        o = self.opts
        plan: DemoPlan = make_plan(o, self.work, self.planner_script)
        base = plan.base
        self.say(f"synthetic pybullet world; task '{o.task}' needs '{o.affordance}'; the robot's base bundle "
                 f"v{base.version} has {list(base.names)}")
        o.out.mkdir(parents=True, exist_ok=True)
        listener = DemoListener(o.robot, o.camera, o.affordance, o.out, o.frames_to_save,
                                o.duration / max(1, o.frames_to_save), self.story, self.narrator.ack_received)
        session = None
        status = peer_status = None
        try:
            for name in ("camera", "runtime", "peer"):
                self.procs.append(ManagedProcess(name, plan.argv[name], self.work / f"{name}.log",
                                                 cwd=str(self.work)))
            session = open_session(build_config(ZenohSettings(
                connect=[plan.endpoints["runtime"], plan.endpoints["peer"]], multicast_scouting=False)))
            wait_alive(session, contract.alive_key(o.robot), 90, self.procs)
            wait_alive(session, contract.peer_alive_key(PEER), 90, self.procs)
            self.say("runtime and discovery peer are up; starting the planner")
            listener.subscribe(session)
            planner = ManagedProcess("planner", plan.argv["planner"], self.work / "planner.log",
                                     cwd=str(self.work), stdout_pipe=True)
            self.procs.append(planner)
            reader = threading.Thread(target=self._relay, args=(planner, session), daemon=True)
            reader.start()
            deadline = time.monotonic() + o.duration
            while time.monotonic() < deadline and planner.running:
                for p in self.procs[:3]:
                    if not p.running:
                        raise RuntimeError(f"{p.name} died (exit {p.proc.returncode}):\n{p.tail()}")
                self._narrate(session)
                self.narrator.wake.wait(1.0)  # an ack wakes the loop at once: its candidate is told first
                self.narrator.wake.clear()
            planner.proc.wait(timeout=10)
            reader.join(timeout=5)
            status = query_json(session, contract.status_key(o.robot))
            self._narrate(session, final=True)
            peer_status = self.narrator.peer_status
        finally:
            listener.close()
            for p in reversed(self.procs):
                p.stop()
            if session is not None:
                session.close()
        summary = summarise(o, self.work, self.story, base, status, peer_status, listener.saved)
        (self.work / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        return summary

    def _relay(self, planner: ManagedProcess, session: Any) -> None:
        """The planner's stdout, line by line, into the story (it stamps its own clock; the story uses one)."""
        assert planner.proc.stdout is not None  # noqa: S101 - started with stdout_pipe
        for raw in planner.proc.stdout:
            text = raw.rstrip()
            if text:
                if self.narrator.acks_pending:  # what the planner saw follows the push it reacts to
                    self._narrate(session)
                self.say(text.split("] ", 1)[1] if text.startswith("[") and "] " in text else text)

    def _narrate(self, session: Any, final: bool = False) -> None:
        """Ask the peer's status, tell what is new in it, then the acks that now have their candidate."""
        with self.narrator.lock:
            st = query_json(session, contract.peer_status_key(PEER))
            self.narrator.tell(st or self.narrator.peer_status, final=final)


def run_demo(opts: DemoOptions) -> dict:
    return LoopDemo(opts).run()


__all__ = ["ACK_GRACE_S", "DEFAULT_DIR", "FONT", "FONT_SCALE", "PANEL_BG", "STORY_TYPES", "DemoListener",
           "DemoOptions", "DemoPlan", "LoopDemo", "Narrator", "StoryLog", "annotate", "base_bundle_without",
           "line_metrics", "make_plan", "place_labels", "run_demo", "summarise"]
