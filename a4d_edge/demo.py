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

This module only arranges the processes (:class:`LoopDemo`) and tells the story from
their messages; every part is the real command a user would run. The scenes are
synthetic and the output says so.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from . import bundle as B
from . import contract
from .errors import UserInputError
from .keys import SigningKey, TrustedKeys
from .preprocess import decode_image
from .procs import ManagedProcess, a4d_argv, wait_alive

log = logging.getLogger(__name__)

DEFAULT_DIR = Path("models") / "default"
DEMO_KEY = "demo_key.DEMO-ONLY.pem"
DEMO_PUB = "demo_key.pub"
# Scenes rich in what the story needs: things a wheeled robot can and cannot drive onto.
# how long a runtime ack waits for the peer's status to name the candidate it answers
ACK_GRACE_S = 5.0
STORY_TYPES = ("slab", "tray", "stairs", "ramp", "box", "table", "ball", "mug", "cube", "bin", "log")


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


@dataclass
class StoryLog:
    """What the demo saw, in order; also the summary's source."""

    lines: list[str] = field(default_factory=list)
    acks: list[dict] = field(default_factory=list)
    resolutions: int = 0
    uncertain_seen: int = 0
    versions: list[int] = field(default_factory=list)
    messages: int = 0


FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.4
PANEL_BG = (24, 24, 24)  # BGR: the dark panel behind every label, so the text needs no outline


def _line_metrics() -> tuple[int, int]:
    """(line pitch, cap height) of the label font, one for every line."""
    (_, th), base = cv2.getTextSize("Ag?", FONT, FONT_SCALE, 1)
    return th + base + 3, th


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(boxes: list[tuple[int, int, int, int]], sizes: list[tuple[int, int]],
                 width: int, height: int, taken: list[tuple[int, int, int, int]] | None = None
                 ) -> list[tuple[int, int, int, int]]:
    """One panel (x0, y0, x1, y1) per box, inside the picture and overlapping no other panel where there is room.

    Each panel of ``sizes[i]`` (w, h) goes at the first free place among: above its box, below it,
    inside its top edge, right of it, left of it; failing those, slid down from above the box a line
    at a time; failing that, wherever it overlaps the fewest panels. ``taken`` holds areas to keep free.
    """
    placed: list[tuple[int, int, int, int]] = list(taken or [])
    out: list[tuple[int, int, int, int]] = []

    def clamp(x: int, y: int, w: int, h: int) -> tuple[int, int, int, int]:
        x = min(max(0, x), max(0, width - w))
        y = min(max(0, y), max(0, height - h))
        return (x, y, x + w, y + h)

    for (x0, y0, x1, y1), (w, h) in zip(boxes, sizes, strict=True):
        spots = [clamp(x0, y0 - h - 1, w, h), clamp(x0, y1 + 2, w, h), clamp(x0 + 3, y0 + 3, w, h),
                 clamp(x1 + 2, y0, w, h), clamp(x0 - w - 2, y0, w, h)]
        spots += [clamp(x0, y, w, h) for y in range(max(0, y0 - h - 1), height - h + 1, 4)]
        spots += [clamp(x, y, w, h) for y in range(0, height - h + 1, 8) for x in range(0, width - w + 1, 16)]
        free = next((r for r in spots if not any(_overlap(r, p) for p in placed)), None)
        if free is None:
            free = min(spots[:5], key=lambda r: sum(_overlap(r, p) for p in placed))
        placed.append(free)
        out.append(free)
    return out


def annotate(image: np.ndarray, msg: dict, top: int = 3, highlight: str | None = None) -> np.ndarray:
    """Each crop's box and one label panel with its likely affordances ('?' marks uncertain ones,
    ``highlight`` first); panels are placed so they do not overlap one another or the footer."""
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    h_img, w_img = img.shape[:2]
    names = msg["names"]
    lh, th = _line_metrics()
    footer = f"bundle v{msg['bundle']['version']}  (synthetic world)"
    fw = cv2.getTextSize(footer, FONT, FONT_SCALE, 1)[0][0] + 8
    footer_box = (0, h_img - lh - 4, min(w_img, fw), h_img)
    boxes, sizes, texts, colours = [], [], [], []
    for crop in msg["crops"]:
        x0, y0, x1, y1 = (int(v) for v in crop["box"])
        colour = (0, 165, 255) if any(crop["uncertain"]) else (60, 200, 60)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 2)
        order = [int(i) for i in np.argsort(-np.asarray(crop["prob"]), kind="stable")]
        if highlight in names:
            k = names.index(highlight)
            order = [k] + [i for i in order if i != k]
        lines = [f"{names[i]} {crop['prob'][i]:.2f}{'?' if crop['uncertain'][i] else ''}" for i in order[:top]]
        tw = max(cv2.getTextSize(t, FONT, FONT_SCALE, 1)[0][0] for t in lines) if lines else 0
        boxes.append((x0, y0, x1, y1))
        sizes.append((tw + 8, lh * len(lines) + 4))
        texts.append(lines)
        colours.append(colour)
    for (px0, py0, px1, py1), lines, colour in zip(place_labels(boxes, sizes, w_img, h_img, [footer_box]),
                                                   texts, colours, strict=True):
        if not lines:
            continue
        cv2.rectangle(img, (px0, py0), (px1 - 1, py1 - 1), PANEL_BG, -1)
        cv2.rectangle(img, (px0, py0), (px1 - 1, py1 - 1), colour, 1)
        for j, text in enumerate(lines):
            cv2.putText(img, text, (px0 + 4, py0 + 3 + lh * j + th), FONT, FONT_SCALE, (255, 255, 255), 1,
                        cv2.LINE_AA)
    cv2.rectangle(img, footer_box[:2], (footer_box[2] - 1, footer_box[3] - 1), PANEL_BG, -1)
    cv2.putText(img, footer, (4, h_img - 6), FONT, FONT_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def base_bundle_without(model_dir: Path, affordance: str, out: Path) -> tuple[Path, B.Bundle]:
    """The shipped base bundle, minus ``affordance`` if it has it (re-signed with the demo key)."""
    trusted = TrustedKeys.load([model_dir / DEMO_PUB])
    base = B.verify(B.read(model_dir / "bundle.a4db"), trusted)
    if affordance not in base.names:
        shutil.copyfile(model_dir / "bundle.a4db", out)
        return out, base
    keep = [n for n in base.names if n != affordance]
    idx = [base.names.index(n) for n in keep]
    from .method import CalibrationTables

    tables = CalibrationTables(base.tables.x[idx], base.tables.y[idx])
    prompts = [p for p in base.prompts if p.name in keep]
    b = B.build(base.axes.select(keep), tables, prompts=prompts, encoder_fingerprint=base.fingerprint,
                version=base.version + 1, key=SigningKey.load(model_dir / DEMO_KEY), lineage=base.lineage,
                parent_version=base.version, tau_default=base.tau_default,
                calibration=base.manifest.get("calibration"), extra={"derived": f"shipped bundle without {affordance}"})
    B.write(b, out)
    return out, b


class LoopDemo:
    """Arrange the five processes, tell the story, summarise; ``run()`` returns the summary dict."""

    def __init__(self, opts: DemoOptions):
        self.opts = opts
        for f in ("model.onnx", "bundle.a4db", DEMO_PUB, DEMO_KEY):
            if not (opts.model_dir / f).is_file():
                raise UserInputError(f"{opts.model_dir / f} is missing: the demo runs on the shipped default model "
                                     "(models/default) or a folder laid out like it")
        self.planner_script = Path(__file__).resolve().parents[1] / "examples" / "planner.py"
        if not self.planner_script.is_file():
            raise UserInputError(f"{self.planner_script} is missing: the demo runs from a source checkout")
        self._tmp = None
        if opts.work is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="a4d-demo-")
            self.work = Path(self._tmp.name)
        else:
            self.work = Path(opts.work)
            self.work.mkdir(parents=True, exist_ok=True)
        self.story = StoryLog()
        self._lock = threading.Lock()
        self.t0 = time.monotonic()
        self.procs: list[ManagedProcess] = []
        self._seen_candidates: set[tuple] = set()
        # the story in the order things happened: candidate, gate verdict, push, then the runtime's ack,
        # which arrives on its own topic and can overtake the peer's status that names the candidate
        self._narrate_lock = threading.RLock()
        self._pending_acks: list[tuple[float, dict]] = []
        self._pushed: set[int] = set()
        self._last_progress = ""
        self._peer_status: dict | None = None
        self._wake = threading.Event()

    def say(self, text: str) -> None:
        line = f"[{time.monotonic() - self.t0:6.1f}s] {text}"
        with self._lock:
            self.story.lines.append(line)
        if not self.opts.quiet:
            print(line, flush=True)

    # ------------------------------------------------------------ set-up

    def _prepare(self) -> dict:
        from .zenoh_config import free_loopback_port

        o, w = self.opts, self.work
        base_path, base = base_bundle_without(o.model_dir, o.affordance, w / "base.a4db")
        ports = {k: free_loopback_port() for k in ("camera", "runtime", "peer", "planner")}
        ep = {k: f"tcp/127.0.0.1:{p}" for k, p in ports.items()}
        types = json.dumps(list(o.types))
        pub = str((o.model_dir / DEMO_PUB).resolve())
        camera = a4d_argv("world", "camera", "--robot", o.robot, "--cam", o.camera, "--listen", ep["camera"],
                          "--rate", str(o.rate), "--duration", str(o.duration + 30), "--seed", str(o.seed),
                          "--scene-seconds", str(o.scene_seconds), "--pool", "3", "--task", o.task,
                          "--types", ",".join(o.types), "--min-objects", "4", "--max-objects", "6")
        runtime = a4d_argv(
            "run", "--set", f"robot={json.dumps(o.robot)}", "--set", f'cameras=[{{name = "{o.camera}"}}]',
            "--set", f"model={json.dumps(str((o.model_dir / 'model.onnx').resolve()))}",
            "--set", f"bundle={json.dumps(str(base_path))}", "--set", f"trusted_keys={json.dumps([pub])}",
            "--set", f"state_dir={json.dumps(str(w / 'runtime-state'))}", "--set", "threads=1",
            "--set", f"zenoh.listen={json.dumps([ep['runtime']])}",
            "--set", f"zenoh.connect={json.dumps([ep['camera']])}", "--set", "zenoh.multicast_scouting=false",
            "--set", "query_timeout_s=0.5", "--set", "limits.uncertain_rate=4.0", "--set", "limits.uncertain_burst=8",
            "--set", "limits.request_min_interval_s=2.0")
        peer = a4d_argv(
            "discover", "--set", 'peer="demo"', "--set", f"store={json.dumps(str(w / 'discovery.sqlite'))}",
            "--set", f"key={json.dumps(str((o.model_dir / DEMO_KEY).resolve()))}",
            "--set", f"base_bundle={json.dumps(str(base_path))}", "--set", f"trusted_keys={json.dumps([pub])}",
            "--set", f"reference_bundle={json.dumps(str((o.model_dir / 'bundle.a4db').resolve()))}",
            "--set", f"robots={json.dumps([o.robot])}", "--set", f"simulator.scene_types={types}",
            "--set", "simulator.min_objects=4", "--set", "simulator.max_objects=6",
            "--set", f"learn.learner={json.dumps(o.learner)}", "--set", f"learn.min_labels={o.min_labels}",
            "--set", f"learn.gate.min_labels={o.min_labels}", "--set", "learn_interval_s=1.0",
            # the story is the new affordance: base axes are not refitted, and when the gate finds the
            # evidence short the peer asks the robot to forward whole frames for more labels
            "--set", "refit_every=0", "--set", "labeling.request_frames=2", "--set", "labeling.request_interval_s=10",
            "--set", f"zenoh.listen={json.dumps([ep['peer']])}",
            "--set", f"zenoh.connect={json.dumps([ep['runtime']])}",
            "--set", "zenoh.multicast_scouting=false", *self._peer_model_args())
        import sys

        planner = [sys.executable, str(self.planner_script), "--robot", o.robot, "--camera", o.camera,
                   "--task", o.task, "--affordance", o.affordance, "--listen", ep["planner"],
                   "--connect", ep["runtime"], "--connect", ep["peer"], "--duration", str(o.duration),
                   "--request-interval", "4", "--patience", "20", "--result", str(w / "planner.json")]
        return {"base": base, "ep": ep, "argv": {"camera": camera, "runtime": runtime, "peer": peer,
                                                  "planner": planner}}

    def _peer_model_args(self) -> list[str]:
        """The model's torch checkpoint for the peer, where the folder ships one: its text tower gives the
        new affordance's zero-shot axis, the figure the learnt one is compared with."""
        ck = self.opts.model_dir / "model.pt"
        report = self.opts.model_dir / "export_report.json"
        if not ck.is_file() or not report.is_file():
            return []
        arch = json.loads(report.read_text()).get("arch")
        if not arch:
            return []
        return ["--set", f"model.arch={json.dumps(arch)}", "--set", f"model.weights={json.dumps(str(ck.resolve()))}"]

    # ------------------------------------------------------------ the story

    def run(self) -> dict:
        from .zenoh_config import ZenohSettings, build_config, open_session

        o = self.opts
        plan = self._prepare()
        base: B.Bundle = plan["base"]
        self.say(f"synthetic pybullet world; task '{o.task}' needs '{o.affordance}'; the robot's base bundle "
                 f"v{base.version} has {list(base.names)}")
        o.out.mkdir(parents=True, exist_ok=True)
        session = None
        saved: list[str] = []
        frames: dict[int, bytes] = {}
        status = peer_status = None
        try:
            for name in ("camera", "runtime", "peer"):
                self.procs.append(ManagedProcess(name, plan["argv"][name], self.work / f"{name}.log",
                                                 cwd=str(self.work)))
            session = open_session(build_config(ZenohSettings(connect=[plan["ep"]["runtime"], plan["ep"]["peer"]],
                                                              multicast_scouting=False)))
            wait_alive(session, contract.alive_key(o.robot), 90, self.procs)
            wait_alive(session, contract.peer_alive_key("demo"), 90, self.procs)
            self.say("runtime and discovery peer are up; starting the planner")
            subs = self._subscribe(session, frames, saved)
            planner = ManagedProcess("planner", plan["argv"]["planner"], self.work / "planner.log",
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
                self._wake.wait(1.0)  # an ack wakes the loop at once: its candidate is told first
                self._wake.clear()
            planner.proc.wait(timeout=10)
            reader.join(timeout=5)
            status = _query(session, contract.status_key(o.robot))
            self._narrate(session, final=True)
            peer_status = self._peer_status
            del subs
        finally:
            for p in reversed(self.procs):
                p.stop()
            if session is not None:
                session.close()
        summary = self._summary(base, status, peer_status, saved)
        (self.work / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
        return summary

    def _subscribe(self, session: Any, frames: dict[int, bytes], saved: list[str]) -> list:
        o = self.opts
        last_save = [0.0]
        learned_frames = [0]

        def on_image(sample: Any) -> None:
            try:
                meta = json.loads(sample.attachment.to_bytes()) if sample.attachment is not None else {}
                frames[int(meta.get("seq", -1))] = sample.payload.to_bytes()
                for k in sorted(frames)[:-30]:
                    frames.pop(k, None)
            except Exception:  # noqa: BLE001 - a frame we cannot index is simply not saved
                pass

        def on_affordance(sample: Any) -> None:
            try:
                msg = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            with self._lock:
                self.story.messages += 1
                v = int(msg["bundle"]["version"])
                if v not in self.story.versions:
                    self.story.versions.append(v)
            jpeg = frames.get(msg["seq"])
            learned = o.affordance in msg["names"]
            if learned:
                learned_frames[0] += 1
            now = time.monotonic()
            want = len(saved) < o.frames_to_save and msg["crops"] and (
                now - last_save[0] > o.duration / max(1, o.frames_to_save) or (learned and learned_frames[0] == 3))
            if jpeg is not None and want:
                path = o.out / f"frame_{msg['seq']:05d}_v{msg['bundle']['version']}.png"
                cv2.imwrite(str(path), annotate(decode_image(jpeg), msg, highlight=o.affordance))
                saved.append(str(path))
                last_save[0] = now

        def on_ack(sample: Any) -> None:
            try:
                ack = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            self.ack_received(ack)

        def on_uncertain(sample: Any) -> None:
            with self._lock:
                self.story.uncertain_seen += 1

        def on_resolution(sample: Any) -> None:
            with self._lock:
                self.story.resolutions += 1

        return [session.declare_subscriber(contract.image_key(o.robot, o.camera), on_image),
                session.declare_subscriber(contract.affordance_key(o.robot, o.camera), on_affordance),
                session.declare_subscriber(contract.ack_key(o.robot), on_ack),
                session.declare_subscriber(contract.uncertain_key(o.robot, o.camera), on_uncertain),
                session.declare_subscriber(contract.resolution_key(o.robot, o.camera), on_resolution)]

    def _relay(self, planner: ManagedProcess, session: Any) -> None:
        assert planner.proc.stdout is not None  # noqa: S101 - started with stdout_pipe
        for raw in planner.proc.stdout:
            text = raw.rstrip()
            if text:  # the planner stamps its own clock; the story uses one clock
                if self._pending_acks:  # what the planner saw follows the push it reacts to
                    self._narrate(session)
                self.say(text.split("] ", 1)[1] if text.startswith("[") and "] " in text else text)

    def ack_received(self, ack: dict) -> None:
        """A runtime ack: kept until the candidate it answers has been told (or ACK_GRACE_S passed)."""
        with self._lock:
            self.story.acks.append(ack)
        with self._narrate_lock:
            self._pending_acks.append((time.monotonic(), ack))
        self._wake.set()

    def _narrate(self, session: Any, final: bool = False) -> None:
        """Ask the peer's status, tell what is new in it, then the acks that now have their candidate."""
        with self._narrate_lock:
            st = _query(session, contract.peer_status_key("demo"))
            self.tell(st or self._peer_status, final=final)

    def tell(self, st: dict | None, final: bool = False) -> None:
        """Tell the peer's news in ``st`` (label progress, candidates with their gate verdicts and pushes),
        then every pending ack whose bundle was told pushed, is older than ACK_GRACE_S, or all when ``final``."""
        with self._narrate_lock:
            if st:
                self._peer_status = st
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

    # ------------------------------------------------------------ the summary

    def _summary(self, base: B.Bundle, status: dict | None, peer: dict | None, saved: list[str]) -> dict:
        o = self.opts
        planner = {}
        pj = self.work / "planner.json"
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
            pick_truth = _physics_label(pick["object_id"], o)
        verdicts = [{"version": c["version"], "verdict": c.get("verdict"), "evidence": c.get("evidence"),
                     "labels": c.get("labels")} for c in (peer or {}).get("bundles", {}).get("recent", [])
                    if c.get("affordance") == o.affordance]
        summary = {
            "synthetic": True,
            "task": o.task, "affordance": o.affordance,
            "base_bundle": {"version": base.version, "names": list(base.names)},
            "crops_sent": (status or {}).get("uncertain", {}).get("sent"),
            "requests": (status or {}).get("requests"),
            "uncertain_seen": self.story.uncertain_seen,
            "resolutions": self.story.resolutions,
            "labels_by_oracle": (peer or {}).get("store", {}).get("labels_by_oracle"),
            "crops_stored": (peer or {}).get("store", {}).get("crops"),
            "acks": [{"version": a["version"], "accepted": a["accepted"], "reason": a["reason"]}
                     for a in self.story.acks],
            "versions_published": self.story.versions,
            "candidate": accepted,
            "gate": gate,
            "verdicts": verdicts,
            "base_unchanged": self._base_unchanged(base),
            "candidates": (peer or {}).get("bundles", {}).get("recent"),
            "planner": planner,
            "pick_is_physically_right": pick_truth,
            "frames": saved,
            "logs": str(self.work),
        }
        self._print_summary(summary)
        return summary

    def _base_unchanged(self, base: B.Bundle) -> bool | None:
        """Whether every bundle the peer accepted kept the base axes and tables bit for bit."""
        path = self.work / "discovery.sqlite"
        if not path.is_file():
            return None
        from .discovery.store import DiscoveryStore

        trusted = TrustedKeys([SigningKey.load(self.opts.model_dir / DEMO_KEY).public])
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

    def _print_summary(self, s: dict) -> None:
        if self.opts.quiet:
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


def _query(session: Any, key: str, timeout: float = 2.0) -> dict | None:
    try:
        for r in session.get(key, timeout=timeout):
            if r.ok is not None:
                return json.loads(r.ok.payload.to_bytes())
    except Exception:  # noqa: BLE001 - a missed status is retried
        return None
    return None


def _physics_label(object_id: str, o: DemoOptions) -> bool | None:
    try:
        from .world.oracle import SimulatorOracle
        from .world.scenes import SceneConfig

        oracle = SimulatorOracle(scene_config=SceneConfig(min_objects=4, max_objects=6, types=tuple(o.types)))
        return bool(oracle.label(object_id, o.affordance).label)
    except Exception:  # noqa: BLE001 - the check is informative
        log.debug("physics check of the pick failed", exc_info=True)
        return None


def run_demo(opts: DemoOptions) -> dict:
    return LoopDemo(opts).run()


__all__ = ["DemoOptions", "LoopDemo", "annotate", "base_bundle_without", "place_labels", "run_demo"]
