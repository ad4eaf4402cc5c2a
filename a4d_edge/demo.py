"""``a4d-edge demo``: the main job on the shipped default model, end to end over Zenoh.

Three processes on loopback, as on a robot: the world camera (pybullet scenes as JPEG
frames + detector ROIs), the lean runtime (``python -m a4d_edge.runtime run``), and this
process, which prints each object's affordances live, pushes a signed bundle update
half-way through to show a hot-swap, and writes annotated frames as PNG files.
The scenes are synthetic (the project's pybullet world) and the output says so.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from . import contract
from . import bundle as B
from .keys import SigningKey, TrustedKeys
from .preprocess import decode_image

log = logging.getLogger(__name__)

DEFAULT_DIR = Path("models") / "default"


@dataclass
class DemoOptions:
    model_dir: Path = DEFAULT_DIR
    out: Path = Path("out") / "demo"
    duration: float = 20.0
    rate: float = 5.0
    frames_to_save: int = 8
    robot: str = "demo"
    camera: str = "front"
    seed: int = 0
    swap: bool = True



def annotate(image: np.ndarray, msg: dict, top: int = 3) -> np.ndarray:
    """Each crop's box, its likely affordances, and its uncertain ones marked with '?'."""
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    names = msg["names"]
    for crop in msg["crops"]:
        x0, y0, x1, y1 = (int(v) for v in crop["box"])
        any_unc = any(crop["uncertain"])
        colour = (0, 165, 255) if any_unc else (60, 200, 60)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 2)
        order = np.argsort(-np.asarray(crop["prob"]))
        lines = [str(crop.get("detector_label") or crop.get("object_id") or "object")]
        for k in order[:top]:
            mark = "?" if crop["uncertain"][k] else ""
            lines.append(f"{names[k]} {crop['prob'][k]:.2f}{mark}")
        font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.4
        line_h = 13
        width = max(cv2.getTextSize(t, font, scale, 1)[0][0] for t in lines) + 6
        panel_y = y0 - line_h * len(lines) - 4 if y0 - line_h * len(lines) - 4 >= 0 else y0 + 2
        panel = img[panel_y:panel_y + line_h * len(lines) + 4, x0:x0 + width]
        panel[:] = (panel * 0.35).astype(np.uint8)  # darken behind the text so it stays readable
        for i, text in enumerate(lines):
            cv2.putText(img, text, (x0 + 3, panel_y + line_h * (i + 1)), font, scale,
                        (255, 255, 255) if i == 0 else colour, 1, cv2.LINE_AA)
    v = msg["bundle"]["version"]
    cv2.putText(img, f"bundle v{v}  seq {msg['seq']}  synthetic pybullet scene", (8, img.shape[0] - 10),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def format_message(msg: dict) -> str:
    names = msg["names"]
    rows = [f"frame {msg['seq']:>4}  bundle v{msg['bundle']['version']}  "
            f"{msg['timings_ms']['total']:.1f} ms"]
    for crop in msg["crops"]:
        likely = [f"{n} {p:.2f}" + ("?" if u else "") for n, p, lab, u in
                  zip(names, crop["prob"], crop["label"], crop["uncertain"]) if lab or u]
        rows.append(f"   {str(crop.get('detector_label') or crop.get('object_id')):<16} "
                    + (", ".join(likely) if likely else "(nothing likely)"))
    return "\n".join(rows)


def _runtime_config(tmp: Path, opts: DemoOptions, cam_port: int, rt_port: int) -> Path:
    cfg = tmp / "runtime.toml"
    model = (opts.model_dir / "model.onnx").resolve()
    cfg.write_text(
        f'robot = "{opts.robot}"\nmodel = "{model}"\nstate_dir = "{tmp / "state"}"\n'
        f'bundle = "{(opts.model_dir / "bundle.a4db").resolve()}"\n'
        f'trusted_keys = ["{(opts.model_dir / "demo_key.pub").resolve()}"]\nthreads = 2\n'
        f'query_bundles_at_start = false\n[[cameras]]\nname = "{opts.camera}"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{rt_port}"]\nconnect = ["tcp/127.0.0.1:{cam_port}"]\n'
        f'multicast_scouting = false\n'
        f'[limits]\nroi_wait_ms = 200.0\n')
    return cfg


def run_demo(opts: DemoOptions) -> dict:
    import zenoh

    from .zenoh_config import ZenohSettings, build_config, free_loopback_port

    for f in ("model.onnx", "bundle.a4db", "demo_key.pub"):
        if not (opts.model_dir / f).is_file():
            raise FileNotFoundError(f"{opts.model_dir / f} is missing: the demo runs on the shipped default model")
    opts.out.mkdir(parents=True, exist_ok=True)
    for old in opts.out.glob("frame_*.png"):
        old.unlink()
    tmp = Path(tempfile.mkdtemp(prefix="a4d-demo-"))
    cam_port, rt_port = free_loopback_port(), free_loopback_port()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    camera_log, runtime_log = open(tmp / "camera.log", "w"), open(tmp / "runtime.log", "w")
    procs = []
    session = None
    frames: dict[int, np.ndarray] = {}
    messages: list[dict] = []
    acks: list[dict] = []
    saved: list[Path] = []
    lock = threading.Lock()
    try:
        # Explicit loopback mesh: camera and runtime listen, the runtime connects to the camera,
        # this process connects to both (peers do not route for each other).
        session = zenoh.open(build_config(ZenohSettings(
            mode="peer", connect=[f"tcp/127.0.0.1:{cam_port}", f"tcp/127.0.0.1:{rt_port}"], multicast_scouting=False)))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "a4d_edge.world", "world", "camera", "--robot", opts.robot, "--cam", opts.camera,
             "--rate", str(opts.rate), "--duration", str(opts.duration + 90), "--listen", f"tcp/127.0.0.1:{cam_port}",
             "--seed", str(opts.seed), "--scene-seconds", "4", "--pool", "3"],
            stdout=camera_log, stderr=subprocess.STDOUT, env=env, cwd=tmp))
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "a4d_edge.runtime", "run", "-c", str(_runtime_config(tmp, opts, cam_port, rt_port))],
            stdout=runtime_log, stderr=subprocess.STDOUT, env=env, cwd=tmp))

        def on_image(sample):
            att = sample.attachment
            try:
                seq = int(json.loads(att.to_bytes())["seq"]) if att is not None else -1
            except (ValueError, KeyError):
                return
            with lock:
                frames[seq] = sample.payload.to_bytes()  # decoded only if annotated
                for s in sorted(frames)[:-30]:
                    del frames[s]

        def on_affordance(sample):
            with lock:
                messages.append(json.loads(sample.payload.to_bytes()))

        def on_ack(sample):
            with lock:
                acks.append(json.loads(sample.payload.to_bytes()))

        subs = [session.declare_subscriber(contract.image_key(opts.robot, opts.camera), on_image),
                session.declare_subscriber(contract.affordance_key(opts.robot, opts.camera), on_affordance),
                session.declare_subscriber(contract.ack_key(opts.robot), on_ack)]
        print(f"a4d-edge demo: world camera (tcp/127.0.0.1:{cam_port}) → runtime (tcp/127.0.0.1:{rt_port}), "
              f"{opts.duration:.0f} s "
              "(synthetic pybullet scenes; the default model was trained on the same synthetic world)")
        t0 = time.monotonic()
        deadline_first = t0 + 90.0
        while not messages and time.monotonic() < deadline_first:
            for p in procs:
                if p.poll() is not None:
                    raise RuntimeError(f"a demo process exited early; logs in {tmp}")
            time.sleep(0.1)
        if not messages:
            raise RuntimeError(f"no affordance message within 90 s; logs in {tmp}")
        t_start = time.monotonic()
        printed, swapped, last_save, last_print = 0, False, 0.0, 0.0
        while time.monotonic() - t_start < opts.duration:
            time.sleep(0.2)
            with lock:
                new = messages[printed:]
                printed = len(messages)
            if new:
                msg = new[-1]
                now = time.monotonic()
                if now - last_print >= 1.0:
                    print(format_message(msg), flush=True)
                    last_print = now
                with lock:
                    jpeg = frames.get(msg["seq"])
                if jpeg is not None and len(saved) < opts.frames_to_save and now - last_save > opts.duration / max(1, opts.frames_to_save):
                    path = opts.out / f"frame_{msg['seq']:05d}.png"
                    cv2.imwrite(str(path), annotate(decode_image(jpeg), msg))
                    saved.append(path)
                    last_save = now
            if opts.swap and not swapped and time.monotonic() - t_start > opts.duration / 2:
                swapped = True
                update = _bundle_update(opts.model_dir)
                session.put(contract.bundle_key("demo", "base"), update.pack())
                print(f"-- pushed signed bundle v{update.version} (demo key) to the runtime --", flush=True)
            with lock:
                for a in acks:
                    print(f"-- runtime ack: {'accepted' if a.get('accepted') else 'rejected'} bundle "
                          f"v{a.get('version')} ({a.get('reason') or 'ok'}) --", flush=True)
                acks.clear()
        status = None
        for reply in session.get(contract.status_key(opts.robot), timeout=3.0):
            if reply.ok is not None:
                status = json.loads(reply.ok.payload.to_bytes())
        del subs
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        if session is not None:
            session.close()
        camera_log.close()
        runtime_log.close()
    versions = sorted({m["bundle"]["version"] for m in messages})
    print(f"\n{len(messages)} affordance messages, bundle versions seen {versions}; "
          f"annotated frames: {', '.join(str(p) for p in saved) or 'none'}")
    print(f"logs: {tmp}")
    return {"messages": len(messages), "versions": versions, "saved": [str(p) for p in saved], "status": status,
            "logs": str(tmp)}


def _bundle_update(model_dir: Path) -> B.Bundle:
    """The shipped base bundle re-issued as the next version, signed with the demo key."""
    trusted = TrustedKeys.load([model_dir / "demo_key.pub"])
    base = B.verify(B.read(model_dir / "bundle.a4db"), trusted)
    key = SigningKey.load(model_dir / "demo_key.DEMO-ONLY.pem")
    return B.build(base.axes, base.tables, prompts=base.prompts, encoder_fingerprint=base.fingerprint,
                   version=base.version + 1, key=key, lineage=base.lineage, parent_version=base.version,
                   tau_default=base.tau_default, calibration=base.manifest.get("calibration"))
