"""Simulator oracle: physics labels on demand for objects seen on the world camera.

Why: discovery asks an oracle (VLM, simulator or human) for labels of uncertain crops;
in the synthetic world the simulator is an exact oracle. It resolves an object id from
a ROI message (``sim-<seed>-<scene>-<slot>``, or an id registered explicitly, e.g. from
a generated dataset's ``progress.jsonl``) to its :class:`ObjectSpec` and runs the label
test registered under the affordance's name — including affordances nobody asked for
before, as long as :data:`~a4d_edge.world.labels.LABEL_TESTS` has a test for them.
"""

from __future__ import annotations

from pathlib import Path

from .catalogue import ObjectSpec
from .folder import world_objects
from .labels import LABEL_TESTS, LabelResult, RobotLimits
from .scenes import SceneConfig, spec_for_object_id


class SimulatorOracle:
    def __init__(self, limits: RobotLimits | None = None, scene_config: SceneConfig | None = None,
                 cache_size: int = 4096) -> None:
        self.limits = limits or RobotLimits()
        self.scene_config = scene_config
        self._registry: dict[str, ObjectSpec] = {}
        self._cache: dict[tuple[str, str], LabelResult] = {}
        self._cache_size = cache_size

    def register(self, object_id: str, spec: ObjectSpec) -> None:
        """Map a non-simulator id (e.g. a dataset's obj00012) to its spec."""
        self._registry[object_id] = spec

    @classmethod
    def from_dataset(cls, root: str | Path, **kw) -> SimulatorOracle:
        """An oracle that also knows every object of a generated world dataset."""
        oracle = cls(**kw)
        for obj in world_objects(root):
            oracle.register(obj.object_id, obj.object_spec())
        return oracle

    @property
    def affordances(self) -> list[str]:
        return sorted(LABEL_TESTS)

    def spec(self, object_id: str) -> ObjectSpec:
        if object_id in self._registry:
            return self._registry[object_id]
        return spec_for_object_id(object_id, self.scene_config)

    def label(self, object_id: str, affordance: str) -> LabelResult:
        """(label, margin) of ``affordance`` for the object; ValueError for unknown names or ids."""
        test = LABEL_TESTS.get(affordance)
        if test is None:
            raise ValueError(f"the simulator has no label test for affordance {affordance!r}; "
                             f"known: {', '.join(sorted(LABEL_TESTS))}")
        key = (object_id, affordance)
        if key not in self._cache:
            if len(self._cache) >= self._cache_size:
                self._cache.pop(next(iter(self._cache)))
            self._cache[key] = test(self.spec(object_id), self.limits)
        return self._cache[key]

    def label_many(self, object_id: str, affordances) -> dict[str, LabelResult]:
        return {a: self.label(object_id, a) for a in affordances}
