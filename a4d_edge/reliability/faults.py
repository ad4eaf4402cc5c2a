"""``a4d-edge bench faults``: the reliability campaign of docs/runtime.md, against runtimes it starts.

Phases (each bounded in count and time; ``--quick`` is the short version ``make test`` runs):

1. fuzzed frames: bit-flipped and truncated JPEGs (an end marker appended), other formats
   declared as JPEG/PNG, valid JPEGs with trailing bytes; served or refused, by kind;
2. fuzzed attachments and ROI messages, each followed by a good frame that must be answered;
3. the four amplification inputs (a 65500×2 JPEG, a 16384² PNG of zeros, a raw 65536×2
   frame, a 4096×2160 frame with 64 ROIs 2 px high): the extra delay of a good frame sent
   just after each (stall beyond one normal frame) and the runtime's peak memory above
   steady state (VmHWM after resetting it through ``/proc/PID/clear_refs``), then a 30 Hz
   stream with an amplification input every half second: good frames answered;
4. fuzzed bundles (none may be accepted) and a burst of 40 valid bundles of one lineage
   (the newest must end active and every one must be acked);
5. a mixed flood from two publishers: ``received = served + Σ errors + stale`` must hold;
6. hot-swaps under a 30 Hz stream (no frame lost);
7. ``kill -9`` rounds during swaps (the persisted bundle verifies, nothing acked is lost);
8. a router killed and restarted on the same port (seconds until remote frames are answered
   again, and whether the liveliness token is back);
9. the lines C libraries wrote to stderr, for the same decoder-noisy inputs against a
   runtime with ``native_stderr = "inherit"`` (before) and the default ``"log"`` (after);
10. the discovery peer (``a4d-edge discover``, started as its own process): malformed
    uncertain messages (none stored) and ``kill -9`` while it writes (a peer restarted on
    the store opens it and reports every crop the killed one reported);
11. a peer whose VLM oracle (:class:`FlappingVLM`, a chat-completions server of our own)
    goes up, down (connection refused), slow (beyond the client timeout), HTTP 500, HTTP 429
    and malformed JSON while uncertain crops flow in: per mode crops stored, labels, the
    client's errors by kind; the peer must stay up, keep storing, and label again once the
    server is back.

The phases are :mod:`.runtime_phases` (1–9) and :mod:`.peer_phases` (10, 11 and the
console), their inputs :mod:`.inputs`, the processes and sessions :mod:`.harness`, the
table :mod:`.report`. Figures only: the command prints one table (``--json`` adds the raw
results); ``tests/runtime/test_faults.py`` asserts the structural facts. Every Zenoh session
is on 127.0.0.1 with multicast scouting off. The runtime never imports the discovery
package: the peer runs as a subprocess of the CLI.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from a4d_edge.bench.fixtures import resolve_model
from a4d_edge.zenoh_config import free_loopback_port

from .campaign import BUDGET_S, QUICK_BUDGET_S, CampaignBase
from .harness import Camera, Listener, Runtime, raw_stderr_lines, session, status
from .peer_phases import VLM_CYCLE, FlappingVLM, PeerPhases
from .report import format_table
from .runtime_phases import RuntimePhases

__all__ = ["BUDGET_S", "QUICK_BUDGET_S", "VLM_CYCLE", "Campaign", "CampaignBase", "FlappingVLM", "format_table",
           "main", "run_campaign"]


class Campaign(RuntimePhases, PeerPhases):
    """The whole campaign: :meth:`run` runs every phase in order, each bounded, within the budget."""

    def run(self) -> dict[str, Any]:
        from a4d_edge.keys import SigningKey, public_line

        self.key = SigningKey.generate("faults")
        self.pub = self.work / "faults.pub"
        self.pub.write_text(public_line(self.key.public, "faults"))
        r = self.results
        r["mode"] = "quick" if self.quick else "full"
        r["model"] = str(self.model)
        port = free_loopback_port()
        rt = Runtime(self.work, "main", self.model, port, keys=[self.pub])
        s = session(port)
        try:
            r["startup_s"] = round(rt.wait_alive(s), 2)
            self.rt, self.s = rt, s
            self.cam = Camera(s)
            self.listener = Listener(s)
            if not self.cam.matched():
                raise RuntimeError("the runtime does not subscribe to its camera")
            self.phase("fuzzed frames", self.phase_frames)
            self.phase("attachments and ROIs", self.phase_attachments_rois)
            self.phase("amplification", self.phase_amplification)
            self.phase("amplification stream", self.phase_amplification_stream)
            self.phase("bundles", self.phase_bundles)
            self.phase("flood", self.phase_flood)
            self.phase("hot-swap under load", self.phase_swaps)
            r["main_stderr_raw_lines"] = len(raw_stderr_lines(rt.stderr_lines()))
            st = status(s)
            r["main_native_stderr"] = st.get("native_stderr", {})
        finally:
            s.close()
            rt.stop()
        r["main_exit"] = rt.proc.returncode
        r["main_tracebacks"] = sum("Traceback" in ln for ln in rt.stderr_lines())
        self.phase("stderr before/after", self.phase_stderr)
        self.phase("kill -9 rounds", self.phase_kill9)
        self.phase("router restart", self.phase_router)
        if self.discovery:
            self.phase("discovery peer", self.phase_peer)
            self.phase("discovery peer: flapping VLM", self.phase_peer_vlm)
            self.phase("discovery peer: console attacks", self.phase_peer_console)
        else:
            r["peer"] = r["peer_vlm"] = r["peer_console"] = {"skipped": "--no-discovery"}
        r["total_s"] = round(time.monotonic() - self.t0, 1)
        return r


def run_campaign(model: Path | None = None, *, quick: bool = False, seed: int = 0, budget_s: float | None = None,
                 discovery: bool = True, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the campaign; its work folder (configs, logs, stores) is removed unless a phase failed."""
    camp = Campaign(resolve_model(model), quick=quick, seed=seed, budget_s=budget_s, discovery=discovery)
    if log is not None:
        camp.log = log
    try:
        r = camp.run()
    except BaseException:
        camp.log(f"[faults] logs kept in {camp.work}")
        raise
    if r.get("failed"):
        r["work_dir"] = str(camp.work)
    else:
        shutil.rmtree(camp.work, ignore_errors=True)
    return r


def main(args: argparse.Namespace) -> int:
    r = run_campaign(Path(args.model) if args.model else None, quick=args.quick, seed=args.seed,
                     budget_s=args.budget_s, discovery=not args.no_discovery)
    print(format_table(r))
    if args.json:
        print(json.dumps(r, indent=2, default=str))
    return 0
