"""The fault campaign's settings and state: counts per mode (quick or full), the time budget, shared helpers.

:class:`CampaignBase` holds what every phase uses: the seeded random source, the work
folder, the main runtime and its session, camera and listener, the campaign's signing key,
one input's outcome from the runtime's counters, a good frame's round trip, and bundles
signed for the model.
"""

from __future__ import annotations

import json
import random
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .harness import Camera, Listener, Runtime, cam_counts, status
from .inputs import Input, jpeg, scene

if TYPE_CHECKING:
    from a4d_edge.keys import SigningKey


BUDGET_S, QUICK_BUDGET_S = 600.0, 60.0  # default --budget-s (a4d_edge/reliability/cli.py's help says the same)
QUICK: dict[str, Any] = {
    "bitflip": 40, "truncated": 20, "foreign": 10, "trailing": 10, "bad_bundle_rounds": 1, "burst": 40,
    "flood": 1000, "swaps": 3, "kill_rounds": 2, "router_rounds": 1, "baseline": 10, "stream_s": 2.0,
    "peer_good": 6, "peer_kill_rounds": 1, "vlm_cycles": 1, "vlm_mode_s": 1.0, "vlm_crops_per_s": 6}
FULL: dict[str, Any] = {
    "bitflip": 1000, "truncated": 300, "foreign": 150, "trailing": 50, "bad_bundle_rounds": 100, "burst": 40,
    "flood": 10000, "swaps": 20, "kill_rounds": 20, "router_rounds": 3, "baseline": 30, "stream_s": 6.7,
    "peer_good": 20, "peer_kill_rounds": 3, "vlm_cycles": 2, "vlm_mode_s": 3.0, "vlm_crops_per_s": 8}


@dataclass
class CampaignBase:
    """The campaign's settings, state and helpers; the phases are :mod:`.runtime_phases` and :mod:`.peer_phases`."""

    model: Path
    quick: bool = False
    seed: int = 0
    budget_s: float | None = None  # None or 0: BUDGET_S, or QUICK_BUDGET_S with quick
    discovery: bool = True
    log: Callable[[str], None] = lambda msg: print(msg, file=sys.stderr, flush=True)
    results: dict[str, Any] = field(default_factory=dict)
    # set by Campaign.run (the main runtime and the campaign's signing key) and by _bundle (the model's figures)
    key: SigningKey = field(init=False, repr=False, compare=False)
    pub: Path = field(init=False, repr=False, compare=False)
    rt: Runtime = field(init=False, repr=False, compare=False)
    s: Any = field(init=False, repr=False, compare=False)
    cam: Camera = field(init=False, repr=False, compare=False)
    listener: Listener = field(init=False, repr=False, compare=False)
    _fp: str = field(init=False, repr=False, compare=False)
    _dim: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self.n: dict[str, Any] = QUICK if self.quick else FULL
        self.rng = random.Random(self.seed)
        self.budget = self.budget_s or (QUICK_BUDGET_S if self.quick else BUDGET_S)
        self.work = Path(tempfile.mkdtemp(prefix="a4d-faults-"))
        self.t0 = time.monotonic()
        self.seq = 1000

    # ------------------------------------------------------------ helpers

    def next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def over_budget(self) -> bool:
        return time.monotonic() - self.t0 > self.budget

    def phase(self, name: str, fn: Callable[[], None]) -> None:
        if self.over_budget():
            self.results.setdefault("skipped", []).append(name)
            self.log(f"[faults] {name}: skipped (over the {self.budget:.0f} s budget)")
            return
        t = time.monotonic()
        self.log(f"[faults] {name} ...")
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - one phase failing is a figure, not the end of the campaign
            self.results.setdefault("failed", {})[name] = f"{type(e).__name__}: {e}"
            self.log(f"[faults] {name}: FAILED {type(e).__name__}: {e}")
        self.results.setdefault("phase_s", {})[name] = round(time.monotonic() - t, 1)

    def good_frame(self, seed: int = 0) -> Input:
        """A 320×240 JPEG with its detector's ROI message (two boxes): what a camera and detector send."""
        rois = json.dumps({"boxes": [[20, 20, 140, 160], [150, 60, 300, 220]]}).encode()
        return Input("good", jpeg(scene(seed=seed % 7)), "image/jpeg", rois=rois)

    def outcome(self, s: Any, cam: Camera, inp: Input, before: dict[str, Any], timeout: float = 5.0) -> tuple[
            str, dict[str, Any]]:
        """Send one input and wait until the worker has finished with it: ("served" | kind, new counts)."""
        cam.send(inp, self.next_seq())
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            c = cam_counts(status(s))
            done = c["frames_out"] + sum(c["frame_errors"].values())
            if c["frames_in"] > before.get("frames_in", 0) and done == c["frames_in"]:
                if c["frames_out"] > before.get("frames_out", 0):
                    return "served", c
                for k, v in c["frame_errors"].items():
                    if v > before.get("frame_errors", {}).get(k, 0):
                        return k, c
            time.sleep(0.003)
        return "timeout", cam_counts(status(s))

    def ping(self, listener: Listener, cam: Camera, inp: Input, timeout: float = 5.0) -> float | None:
        """Publish a good frame and wait for its answer: latency in ms, None if none came."""
        seq = self.next_seq()
        t = time.perf_counter()
        cam.send(inp, seq)
        if not listener.wait(lambda: seq in listener.served, timeout):
            return None
        return (listener.served[seq] - t) * 1e3

    # ------------------------------------------------------------ phases against the main runtime

    def _bundle(self, version: int, **kw: Any) -> Any:
        from a4d_edge import bundle as B
        from a4d_edge.method import AxisSet, CalibrationTables
        from a4d_edge.runtime.engine import InferenceEngine

        if not hasattr(self, "_fp"):
            info = InferenceEngine(self.model).info
            self._fp, self._dim = info.fingerprint, info.embedding_dim
        rng = np.random.default_rng(version)
        k = 4
        names = [f"aff{i}" for i in range(k)]
        dim = kw.pop("dim", self._dim)
        axes = AxisSet.from_text_embeddings(names, rng.normal(size=(k, dim)), rng.normal(size=(k, dim)))
        tables = CalibrationTables.from_knots([(np.array([0.3, 0.5, 0.7]), np.array([0.05, 0.5, 0.95]))] * k)
        return B.build(axes, tables, prompts=None, encoder_fingerprint=kw.pop("fingerprint", self._fp),
                       version=version, key=kw.pop("key", self.key), **kw)
