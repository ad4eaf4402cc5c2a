"""The demo's plan: its options, the base bundle the robot starts from, and each process's config.

The runtime and the discovery peer are configured as objects (:class:`RuntimeConfig`,
:class:`DiscoveryConfig`), checked when they are built, and written as the TOML files a user
would give ``a4d-edge run --config`` and ``a4d-edge discover --config`` (``runtime.toml`` and
``discovery.toml`` in the work folder, where they stay with the logs).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

from a4d_edge import bundle as B
from a4d_edge.config import write_config
from a4d_edge.errors import UserInputError
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.learning import LEARNERS
from a4d_edge.procs import a4d_argv
from a4d_edge.shipped import DEMO_KEY, DEMO_PUB

DEFAULT_DIR = Path("models") / "default"
PEER = "demo"  # the discovery peer's name (its key segment)
# Scenes rich in what the story needs: things a wheeled robot can and cannot drive onto.
STORY_TYPES = ("slab", "tray", "stairs", "ramp", "box", "table", "ball", "mug", "cube", "bin", "log")
SCENE_OBJECTS = (4, 6)  # objects per scene (min, max), for the camera, the oracle and the pick's check


@dataclass
class DemoOptions:
    model_dir: Path = DEFAULT_DIR
    out: Path = Path("out") / "demo"
    duration: float = 150.0  # the story ends earlier when the planner picks; this is the bound
    rate: float = 5.0
    frames_to_save: int = 8
    robot: str = "demo"
    camera: str = "front"
    seed: int = 0
    task: str = "drive onto the low platform"
    affordance: str = "traversable"
    types: tuple[str, ...] = STORY_TYPES
    scene_seconds: float = 5.0
    learner: str = "prototype"
    min_labels: int = 16
    work: Path | None = None  # where configs, stores and logs go (default: a temp folder)
    quiet: bool = False

    def __post_init__(self) -> None:
        self.model_dir, self.out = Path(self.model_dir), Path(self.out)
        if self.duration <= 0 or self.rate <= 0:
            raise UserInputError("duration and rate must be positive")
        if self.learner not in LEARNERS:
            raise UserInputError(f"learner {self.learner!r}; expected one of {LEARNERS}")


@dataclass
class DemoPlan:
    """What :func:`make_plan` prepared: the base bundle, each process's endpoint and command line."""

    base: B.Bundle
    base_path: Path
    endpoints: dict[str, str]
    argv: dict[str, list[str]]


def base_bundle_without(model_dir: Path, affordance: str, out: Path) -> tuple[Path, B.Bundle]:
    """The shipped base bundle, minus ``affordance`` if it has it (re-signed with the demo key)."""
    trusted = TrustedKeys.load([model_dir / DEMO_PUB])
    base = B.verify(B.read(model_dir / "bundle.a4db"), trusted)
    if affordance not in base.names:
        shutil.copyfile(model_dir / "bundle.a4db", out)
        return out, base
    keep = [n for n in base.names if n != affordance]
    idx = [base.names.index(n) for n in keep]
    from a4d_edge.method import CalibrationTables

    tables = CalibrationTables(base.tables.x[idx], base.tables.y[idx])
    prompts = [p for p in base.prompts if p.name in keep]
    b = B.build(base.axes.select(keep), tables, prompts=prompts, encoder_fingerprint=base.fingerprint,
                version=base.version + 1, key=SigningKey.load(model_dir / DEMO_KEY), lineage=base.lineage,
                parent_version=base.version, tau_default=base.tau_default,
                calibration=base.manifest.get("calibration"), extra={"derived": f"shipped bundle without {affordance}"})
    B.write(b, out)
    return out, b


def runtime_config(o: DemoOptions, work: Path, base_path: Path, ep: dict[str, str]):
    """The robot's runtime: the base bundle, one camera, listening for the peer, connected to the camera."""
    from a4d_edge.runtime.config import CameraCfg, Limits, RuntimeConfig, RuntimeZenohSettings

    return RuntimeConfig(
        robot=o.robot, cameras=[CameraCfg(o.camera)], model=str((o.model_dir / "model.onnx").resolve()),
        bundle=str(base_path), trusted_keys=[str((o.model_dir / DEMO_PUB).resolve())],
        state_dir=str(work / "runtime-state"), threads=1, query_timeout_s=0.5,
        zenoh=RuntimeZenohSettings(listen=[ep["runtime"]], connect=[ep["camera"]], multicast_scouting=False),
        limits=Limits(uncertain_rate=4.0, uncertain_burst=8, request_min_interval_s=2.0))


def peer_config(o: DemoOptions, work: Path, base_path: Path, ep: dict[str, str]):
    """The discovery peer: the simulator oracle, the demo key, the story's scenes and learner."""
    from a4d_edge.discovery.config import DiscoveryConfig, ModelCfg, SimulatorCfg
    from a4d_edge.zenoh_config import ZenohSettings

    d = DiscoveryConfig()
    learn = dataclasses.replace(d.learn, learner=o.learner, min_labels=o.min_labels,
                                gate=dataclasses.replace(d.learn.gate, min_labels=o.min_labels))
    return dataclasses.replace(
        d, peer=PEER, store=str(work / "discovery.sqlite"), key=str((o.model_dir / DEMO_KEY).resolve()),
        base_bundle=str(base_path), trusted_keys=[str((o.model_dir / DEMO_PUB).resolve())],
        reference_bundle=str((o.model_dir / "bundle.a4db").resolve()), robots=[o.robot],
        simulator=SimulatorCfg(scene_types=list(o.types), min_objects=SCENE_OBJECTS[0], max_objects=SCENE_OBJECTS[1]),
        learn=learn, learn_interval_s=1.0,
        # the story is the new affordance: base axes are not refitted, and when the gate finds the
        # evidence short the peer asks the robot to forward whole frames for more labels
        refit_every=0, labeling=dataclasses.replace(d.labeling, request_frames=2, request_interval_s=10.0),
        zenoh=ZenohSettings(listen=[ep["peer"]], connect=[ep["runtime"]], multicast_scouting=False),
        model=peer_model(o.model_dir) or ModelCfg())


def peer_model(model_dir: Path):
    """The model's torch checkpoint for the peer, where the folder ships one: its text tower gives the
    new affordance's zero-shot axis, the figure the learnt one is compared with. None: no text tower."""
    from a4d_edge.discovery.config import ModelCfg

    ck = model_dir / "model.pt"
    report = model_dir / "export_report.json"
    if not ck.is_file() or not report.is_file():
        return None
    arch = json.loads(report.read_text()).get("arch")
    return ModelCfg(arch=arch, weights=str(ck.resolve())) if arch else None


def make_plan(o: DemoOptions, work: Path, planner_script: Path) -> DemoPlan:
    """The base bundle, free loopback ports, the two configs written to ``work`` and every command line."""
    from a4d_edge.zenoh_config import free_loopback_port

    work = work.resolve()
    base_path, base = base_bundle_without(o.model_dir, o.affordance, work / "base.a4db")
    ep = {k: f"tcp/127.0.0.1:{free_loopback_port()}" for k in ("camera", "runtime", "peer", "planner")}
    runtime_toml = write_config(runtime_config(o, work, base_path, ep), work / "runtime.toml")
    peer_toml = write_config(peer_config(o, work, base_path, ep), work / "discovery.toml")
    camera = a4d_argv("world", "camera", "--robot", o.robot, "--cam", o.camera, "--listen", ep["camera"],
                      "--rate", str(o.rate), "--duration", str(o.duration + 30), "--seed", str(o.seed),
                      "--scene-seconds", str(o.scene_seconds), "--pool", "3", "--task", o.task,
                      "--types", ",".join(o.types), "--min-objects", str(SCENE_OBJECTS[0]),
                      "--max-objects", str(SCENE_OBJECTS[1]))
    planner = [sys.executable, str(planner_script), "--robot", o.robot, "--camera", o.camera,
               "--task", o.task, "--affordance", o.affordance, "--listen", ep["planner"],
               "--connect", ep["runtime"], "--connect", ep["peer"], "--duration", str(o.duration),
               "--request-interval", "4", "--patience", "20", "--result", str(work / "planner.json")]
    return DemoPlan(base=base, base_path=base_path, endpoints=ep,
                    argv={"camera": camera, "runtime": a4d_argv("run", "--config", str(runtime_toml)),
                          "peer": a4d_argv("discover", "--config", str(peer_toml)), "planner": planner})
