"""The simulator as an oracle: physics labels for world objects, proposals from the task table.

Why: in the synthetic world the physics tests are the ground truth, so the simulator is
an exact, free oracle for any crop whose ``object_id`` names a world object
(``sim-<seed>-<scene>-<slot>``, or an id registered on the world oracle). pybullet is
imported only when the first question is asked, so importing the discovery package
stays light.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Sequence
from typing import TYPE_CHECKING

from a4d_edge.vocabulary import BASE_AFFORDANCES
from a4d_edge.world.tasks import TaskTable, default_task_table

from .base import Crop, Label, OracleCannotAnswer, Proposal, Usage

if TYPE_CHECKING:
    from a4d_edge.world.labels import LabelResult
    from a4d_edge.world.oracle import SimulatorOracle as WorldOracle

log = logging.getLogger("a4d_edge.discovery.simulator")


class SimulatorOracle:
    """``label`` runs the affordance's physics test; ``propose`` labels the base names plus the task's needs."""

    name = "simulator"

    def __init__(self, world: WorldOracle | None = None, tasks: TaskTable | None = None,
                 base: Sequence[str] = BASE_AFFORDANCES):
        self._world = world
        self.tasks = tasks or default_task_table()
        self.base = tuple(base)
        self._lock = threading.Lock()  # the world oracle's cache is not thread-safe; physics is CPU-bound anyway

    @property
    def world(self) -> WorldOracle:
        if self._world is None:
            from a4d_edge.world.oracle import SimulatorOracle as WorldOracle

            self._world = WorldOracle()
        return self._world

    def known_affordances(self) -> list[str]:
        """Names a physics test exists for (the only ones this oracle can label)."""
        from a4d_edge.world.labels import LABEL_TESTS

        return sorted(LABEL_TESTS)

    def _physics(self, crop: Crop, affordance: str) -> LabelResult:
        from a4d_edge.world.labels import LABEL_TESTS

        if affordance not in LABEL_TESTS:
            raise OracleCannotAnswer(f"the simulator has no physics test for {affordance!r} "
                                     f"(known: {', '.join(sorted(LABEL_TESTS))})")
        if not crop.object_id:
            raise OracleCannotAnswer("the crop carries no object id: the simulator cannot tell which object it is")
        with self._lock:
            try:
                self.world.spec(crop.object_id)
            except ValueError as e:  # spec() raises ValueError only for ids it cannot resolve
                raise OracleCannotAnswer(f"the simulator does not know object {crop.object_id!r}: {e}") from None
            try:
                return self.world.label(crop.object_id, affordance)
            except RuntimeError as e:  # pybullet failed to build the body
                log.warning("physics test %s on %s failed: %s", affordance, crop.object_id, e)
                raise OracleCannotAnswer(f"physics test {affordance!r} failed on {crop.object_id!r}: {e}") from None

    def label(self, crop: Crop, affordance: str) -> Label:
        t0 = time.monotonic()
        result = self._physics(crop, affordance)
        return Label(affordance=affordance, value=int(result.label), confidence="high", oracle=self.name,
                     evidence=f"physics: {result.margin}", raw_value=int(result.label),
                     details={"margin": result.margin, "object_id": crop.object_id},
                     usage=Usage(latency_s=time.monotonic() - t0))

    def propose(self, crop: Crop, task: str | None, known: Sequence[str] = ()) -> Proposal:
        """Base names and the task's needs (tasks.toml), each labelled by physics; ``known`` is not used.

        A needed affordance without a physics test is left out (logged): a proposal holds 0/1 facts only.
        """
        t0 = time.monotonic()
        context = task if task is not None else crop.task
        match = self.tasks.match(context)
        names = list(self.base) + [n for n in match.needs if n not in self.base]
        available = set(self.known_affordances())
        affordances: dict[str, int] = {}
        margins: dict[str, float] = {}
        for name in names:
            if name not in available:
                log.info("task %r needs %r but the simulator has no test for it; left out", context, name)
                continue
            result = self._physics(crop, name)
            affordances[name], margins[name] = int(result.label), result.margin
        raw = json.dumps({"task": context, "task_match": match.how, "matched": list(match.matched),
                          "margins": margins})
        return Proposal(affordances=affordances, oracle=self.name, raw=raw,
                        usage=Usage(latency_s=time.monotonic() - t0), template=self.tasks.ref)
