"""Seeded multi-object scenes and self-describing object ids.

Why: a camera stream carries only object ids in its ROI messages; the simulator oracle
must turn such an id back into the exact object to run a physics test on it. An id
``sim-<seed>-<scene>-<slot>`` names the world seed, the scene index and the slot: the
scene's specs are regenerated from ``SeedSequence([seed, scene])`` (no registry file
needed, any process can resolve any id).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..errors import UserInputError
from .catalogue import ObjectSpec, sample_spec, type_names

_ID_RE = re.compile(r"^sim-(\d+)-(\d+)-(\d+)$")


@dataclass(frozen=True)
class SceneConfig:
    min_objects: int = 3
    max_objects: int = 6
    types: tuple[str, ...] = ()  # empty = every catalogue type


def scene_streams(seed: int, scene_index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent (scene, render) random streams: changing the renderer never reshuffles objects."""
    scene_ss, render_ss = np.random.SeedSequence([seed, scene_index]).spawn(2)
    return np.random.default_rng(scene_ss), np.random.default_rng(render_ss)


def scene_specs(seed: int, scene_index: int, config: SceneConfig | None = None) -> list[ObjectSpec]:
    config = config or SceneConfig()
    rng, _ = scene_streams(seed, scene_index)
    types = list(config.types) or type_names()
    n = int(rng.integers(config.min_objects, config.max_objects + 1))
    return [sample_spec(types[int(rng.integers(len(types)))], rng) for _ in range(n)]


def object_id(seed: int, scene_index: int, slot: int) -> str:
    return f"sim-{seed}-{scene_index}-{slot}"


def parse_object_id(oid: str) -> tuple[int, int, int]:
    m = _ID_RE.match(oid)
    if not m:
        raise UserInputError(f"object id {oid!r} is not a simulator id (expected sim-<seed>-<scene>-<slot>)")
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


def spec_for_object_id(oid: str, config: SceneConfig | None = None) -> ObjectSpec:
    seed, scene, slot = parse_object_id(oid)
    specs = scene_specs(seed, scene, config)
    if slot >= len(specs):
        raise UserInputError(f"object id {oid!r}: scene {scene} has only {len(specs)} objects")
    return specs[slot]
