"""Accuracy on what the deployed runtime sees: detector boxes cut from world scene frames.

The same scenes as ``a4d-edge world camera`` (seeded specs, tight segmentation boxes),
labelled by the simulator oracle (physics), crops prepared exactly as the runtime
prepares them and run through the fused graph with the bundle's head.
"""

from __future__ import annotations

import numpy as np

from ..metrics import constant_guess
from ..preprocess import prepare
from .oracle import SimulatorOracle
from .render import render_scene
from .scenes import object_id, scene_specs, scene_streams


def evaluate_scenes(engine, head, scenes: int = 30, seed: int = 1000, tau: float | None = None) -> dict:
    """Accuracy per affordance and overall on ``scenes`` world scenes (physics labels)."""
    tau = engine.info.tau_default if tau is None else tau
    oracle = SimulatorOracle()
    names = list(head.names)
    known = [n for n in names if n in oracle.affordances]
    correct: dict[str, list[bool]] = {n: [] for n in known}
    truth: dict[str, list[int]] = {n: [] for n in known}
    uncertain = []
    for idx in range(scenes):
        specs = scene_specs(seed, idx)
        _, render_rng = scene_streams(seed, idx)
        frame = render_scene(specs, render_rng)[0]
        if not frame.boxes:
            continue
        crops = np.stack([prepare(frame.rgb, engine.info.preprocess, box) for box in frame.boxes])
        out = engine.run(crops, head, tau)
        for i, slot in enumerate(frame.slots):
            labels = oracle.label_many(object_id(seed, idx, slot), known)
            for n in known:
                k = names.index(n)
                correct[n].append(bool(out["label"][i, k]) == bool(labels[n].label))
                truth[n].append(int(labels[n].label))
                uncertain.append(bool(out["uncertain"][i, k]))
    allc = [c for v in correct.values() for c in v]
    flat = [(n, y) for n, v in truth.items() for y in v]
    constant = constant_guess([y for _, y in flat], [n for n, _ in flat])["accuracy"] if flat else 0.0
    return {"constant_guess_accuracy": constant, "scenes": scenes, "seed": seed, "n": len(allc),
            "accuracy": float(np.mean(allc)) if allc else None,
            "uncertain_rate": float(np.mean(uncertain)) if uncertain else None,
            "per_affordance": {n: float(np.mean(v)) for n, v in correct.items() if v}}
