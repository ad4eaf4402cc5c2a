"""``a4d-edge bench runtime``: the runtime end to end next to bare inference, in one run.

Starts ``python -m a4d_edge.runtime run`` as its own process on loopback, then:
1. latency: publish one JPEG frame (+ ROIs), wait for its affordance message, repeat;
   blocks of bare measurements (the same decode → prepare → ``engine.run`` in this
   process, and ``engine.run`` alone) are interleaved so drift on a shared machine hits
   both alike;
2. saturation: publish faster than the runtime can serve for a few seconds and count
   messages per second (newest-only intake drops the rest);
3. the runtime process's CPU (utime+stime from /proc/PID/stat) and resident memory.
Figures only, never a pass/fail test.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from a4d_edge import contract
from a4d_edge.errors import UserInputError
from a4d_edge.zenoh_config import free_loopback_port

# Relative to a checkout: the working directory's, then the one this module runs from.
DEFAULT_MODEL = Path("models") / "default" / "model.onnx"
TOY_MODEL = Path("tests") / "fixtures" / "toy_fused.onnx"
CHECKOUT = Path(__file__).resolve().parents[1]


def resolve_model(model: str | Path | None = None) -> Path:
    """``model`` if given (it must exist); else models/default/model.onnx of the working directory,
    then of the checkout this module runs from, then the toy test graph in either place."""
    if model:
        if not Path(model).is_file():
            raise UserInputError(f"model {model} does not exist (pass --model FILE.onnx)")
        return Path(model)
    for rel in (DEFAULT_MODEL, TOY_MODEL):
        for base in (Path.cwd(), CHECKOUT):
            if (base / rel).is_file():
                return base / rel
    raise UserInputError(f"no --model given and no {DEFAULT_MODEL} (nor the toy graph {TOY_MODEL}) in the working "
                         f"directory or in {CHECKOUT}: pass --model FILE.onnx")


def _proc_cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _proc_mem_mb(pid: int) -> tuple[float, float]:
    vals = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM"):
            vals[k] = int(v.split()[0]) / 1024
    return vals.get("VmRSS", 0.0), vals.get("VmHWM", 0.0)


def textured_frame(w: int, h: int, seed: int = 0, blocks: int = 6) -> np.ndarray:
    """A textured RGB frame (blurred noise and flat blocks): what a camera would send."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.integers(0, 256, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    for _ in range(blocks):
        x0, y0 = int(rng.integers(0, w - w // 4)), int(rng.integers(0, h - h // 4))
        img[y0:y0 + h // 4, x0:x0 + w // 4] = rng.integers(0, 256, 3)
    return img


def _boxes(w: int, h: int, n: int) -> list[list[int]]:
    return [[(i * w) // (n + 1), h // 6, (i * w) // (n + 1) + w // 3, h // 6 + h // 2] for i in range(n)]


def _pct(x: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if len(x) else float("nan")


def run_bench(model: Path, *, frames: int = 300, saturation_s: float = 5.0, width: int = 640, height: int = 480,
              crops: int = 1, threads: int = 0, backend: str = "onnxruntime",
              log: Callable[..., object] = print) -> dict[str, Any]:
    import zenoh

    from a4d_edge.preprocess import decode_image, prepare
    from a4d_edge.zenoh_config import ZenohSettings, build_config

    from .engine import InferenceEngine

    port = free_loopback_port()
    tmp = Path(tempfile.mkdtemp(prefix="a4d-bench-"))
    cfg_path = tmp / "bench.toml"
    cfg_path.write_text(
        f'robot = "bench"\nmodel = "{model.resolve()}"\nstate_dir = "{tmp / "state"}"\nthreads = {threads}\n'
        f'backend = "{backend}"\n'
        f'query_bundles_at_start = false\n[[cameras]]\nname = "cam0"\n'
        f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\nmulticast_scouting = false\n'
        f'[limits]\nroi_wait_ms = 100.0\nuncertain_rate = 0.0\nuncertain_burst = 0\naudit_fraction = 0.0\n')
    t_spawn = time.perf_counter()
    proc = _spawn_runtime(cfg_path, tmp)
    session = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])))
    received: dict[int, float] = {}
    cond = threading.Condition()

    def on_msg(sample: Any) -> None:  # a zenoh.Sample
        t = time.perf_counter()
        seq = json.loads(sample.payload.to_bytes())["seq"]
        with cond:
            received[seq] = t
            cond.notify_all()

    try:
        sub = session.declare_subscriber(contract.affordance_key("bench", "cam0"), on_msg)
        _wait_alive(session, proc, tmp)
        startup_s = time.perf_counter() - t_spawn
        img = textured_frame(width, height)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpeg = buf.tobytes()
        boxes = _boxes(width, height, crops) if crops > 0 else None
        crop_boxes: list[list[int] | None] = list(boxes) if boxes else [None]  # None: the whole frame
        img_key, roi_key = contract.image_key("bench", "cam0"), contract.rois_key("bench", "cam0")
        img_pub = session.declare_publisher(img_key)
        roi_pub = session.declare_publisher(roi_key)
        sent: dict[int, float] = {}

        def publish(seq: int) -> None:
            if boxes:
                roi_pub.put(json.dumps({"seq": seq, "boxes": boxes}).encode())
            sent[seq] = time.perf_counter()
            img_pub.put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG,
                        attachment=json.dumps({"seq": seq, "stamp_ns": time.time_ns()}).encode())

        def ping(seq: int) -> float | None:
            publish(seq)
            with cond:
                cond.wait_for(lambda: seq in received, timeout=5.0)
            return (received[seq] - sent[seq]) * 1e3 if seq in received else None

        engine = InferenceEngine(model, threads=threads, backend=backend)
        pcfg = engine.info.preprocess
        batch = np.stack([prepare(img, pcfg, b) for b in crop_boxes])
        for s in range(-20, 0):  # warm-up both paths
            ping(s + 10_000_000)
            engine.run(batch)
        e2e, bare_pipe, bare_inf = [], [], []
        seq = 0
        block = 25
        while seq < frames:
            for _ in range(min(block, frames - seq)):
                lat = ping(seq)
                if lat is not None:
                    e2e.append(lat)
                seq += 1
            for _ in range(block):
                t0 = time.perf_counter()
                im = decode_image(jpeg)
                b = np.stack([prepare(im, pcfg, bx) for bx in crop_boxes])
                t1 = time.perf_counter()
                engine.run(b)
                t2 = time.perf_counter()
                bare_pipe.append((t2 - t0) * 1e3)
                bare_inf.append((t2 - t1) * 1e3)
        lost = frames - len(e2e)
        del engine
        # saturation: publish every ~1 ms; the runtime takes the newest frame each time
        with cond:
            received.clear()
        cpu0, w0 = _proc_cpu_s(proc.pid), time.perf_counter()
        seq = 20_000_000
        while time.perf_counter() - w0 < saturation_s:
            publish(seq)
            seq += 1
            time.sleep(0.001)
        time.sleep(0.2)
        wall = time.perf_counter() - w0
        cpu1 = _proc_cpu_s(proc.pid)
        with cond:
            served = sum(1 for t in received.values() if t - w0 <= saturation_s + 0.2)
        rss, hwm = _proc_mem_mb(proc.pid)
        del sub
    finally:
        _stop_runtime(session, proc)
    res: dict[str, Any] = {
        "model": str(model), "frame": f"{width}x{height} JPEG {len(jpeg) // 1024} KB", "crops": max(crops, 1),
        "input_px": int(pcfg.size), "startup_s": round(startup_s, 2),
        "e2e_p50_ms": _pct(e2e, 50), "e2e_p99_ms": _pct(e2e, 99), "lost": lost,
        "bare_pipeline_p50_ms": _pct(bare_pipe, 50), "bare_pipeline_p99_ms": _pct(bare_pipe, 99),
        "bare_inference_p50_ms": _pct(bare_inf, 50), "bare_inference_p99_ms": _pct(bare_inf, 99),
        "published_per_s": round((seq - 20_000_000) / saturation_s, 1),
        "saturation_fps": round(served / saturation_s, 1),
        "cpu_percent_of_one_core": round(100 * (cpu1 - cpu0) / wall, 1),
        "rss_mb": round(rss, 1), "peak_rss_mb": round(hwm, 1),
    }
    res["ratio_vs_bare_pipeline"] = res["e2e_p50_ms"] / res["bare_pipeline_p50_ms"]
    res["ratio_vs_bare_inference"] = res["e2e_p50_ms"] / res["bare_inference_p50_ms"]
    return res


def format_table(r: dict[str, Any]) -> str:
    rows = [
        ("model", r["model"]), ("input / frame / crops", f'{r["input_px"]} px / {r["frame"]} / {r["crops"]}'),
        ("runtime start-up (spawn → alive)", f'{r["startup_s"]:.2f} s'),
        ("end-to-end publish → message  p50 / p99", f'{r["e2e_p50_ms"]:.2f} / {r["e2e_p99_ms"]:.2f} ms'
                                                       f' ({r["lost"]} lost)'),
        ("bare decode+prepare+run       p50 / p99",
         f'{r["bare_pipeline_p50_ms"]:.2f} / {r["bare_pipeline_p99_ms"]:.2f} ms'),
        ("bare engine.run               p50 / p99",
         f'{r["bare_inference_p50_ms"]:.2f} / {r["bare_inference_p99_ms"]:.2f} ms'),
        ("ratio e2e / bare pipeline", f'{r["ratio_vs_bare_pipeline"]:.2f}x'),
        ("ratio e2e / bare inference", f'{r["ratio_vs_bare_inference"]:.2f}x'),
        ("saturation (offered)", f'{r["saturation_fps"]:.1f} fps ({r["published_per_s"]:.0f} frames/s offered)'),
        ("runtime CPU at saturation", f'{r["cpu_percent_of_one_core"]:.0f} % of one core'),
        ("runtime resident memory", f'{r["rss_mb"]:.0f} MB (peak {r["peak_rss_mb"]:.0f} MB)'),
    ]
    return _two_columns(rows)


def _spawn_runtime(cfg_path: Path, tmp: Path) -> subprocess.Popen[bytes]:
    """``a4d-edge run`` as its own process, logging to ``tmp/runtime.log``."""
    with open(tmp / "runtime.log", "w") as logf:  # the child keeps its own copy of the descriptor
        return subprocess.Popen([sys.executable, "-m", "a4d_edge.runtime", "run", "-c", str(cfg_path)],
                                stdout=logf, stderr=subprocess.STDOUT, cwd=str(tmp))


def _wait_alive(session: Any, proc: subprocess.Popen[bytes], tmp: Path, timeout_s: float = 60.0) -> None:
    """Until the runtime's liveliness token shows (bounded); its log if it died or never came up."""
    deadline = time.monotonic() + timeout_s
    while not list(session.liveliness().get(contract.alive_key("bench"), timeout=0.5)):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"runtime did not start:\n{(tmp / 'runtime.log').read_text()}")
        time.sleep(0.05)


def _stop_runtime(session: Any, proc: subprocess.Popen[bytes]) -> None:
    """Close the bench's session, then the runtime process it started (killed after 10 s)."""
    session.close()
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def _two_columns(rows: Sequence[tuple[str, str]]) -> str:
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{w}}  {b}" for a, b in rows)


def main(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    r = run_bench(model, frames=args.frames, saturation_s=args.saturation_s, width=args.width, height=args.height,
                  crops=args.crops, threads=args.threads, backend=getattr(args, "backend", "onnxruntime"))
    print(format_table(r))
    if args.json:
        print(json.dumps(r, indent=2))
    return 0


# ---------------------------------------------------------------- bench cameras: N cameras at a rate

VARIANTS = ("per_camera", "shared", "per_camera+reduced", "shared+reduced")


def _variant_settings(variant: str) -> tuple[str, bool]:
    """``shared+reduced`` → (inference mode, decode_reduced)."""
    mode, _, extra = variant.partition("+")
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}; expected one of {VARIANTS}")
    return mode, extra == "reduced"


def _status(session: Any, robot: str) -> dict[str, Any]:
    for r in session.get(contract.status_key(robot), timeout=3.0):
        if r.ok is not None:
            reply: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
            return reply
    raise RuntimeError("the runtime did not answer its status query")


def run_cameras_once(model: Path, n_cams: int, variant: str, *, hz: float = 30.0, seconds: float = 10.0,
                     warmup_s: float = 1.5, width: int = 640, height: int = 480, crops: int = 2, threads: int = 0,
                     backend: str = "onnxruntime") -> dict[str, Any]:
    """One runtime process serving ``n_cams`` cameras, each publishing at ``hz`` for ``seconds``.

    Cameras are evenly out of phase (free-running cameras, not a hardware trigger). Latency
    is publish → affordance message, per frame answered; stale skips and frames served come
    from the runtime's own status counters (differences over the measured window).
    """
    import zenoh

    from a4d_edge.zenoh_config import ZenohSettings, build_config

    mode, reduced = _variant_settings(variant)
    port = free_loopback_port()
    tmp = Path(tempfile.mkdtemp(prefix="a4d-bench-cams-"))
    cams = [f"cam{i}" for i in range(n_cams)]
    cfg_path = tmp / "bench.toml"
    cfg_path.write_text(
        f'robot = "bench"\nmodel = "{model.resolve()}"\nstate_dir = "{tmp / "state"}"\nthreads = {threads}\n'
        f'backend = "{backend}"\ninference = "{mode}"\ndecode_reduced = {"true" if reduced else "false"}\n'
        f'query_bundles_at_start = false\n'
        + "".join(f'[[cameras]]\nname = "{c}"\n' for c in cams)
        + f'[zenoh]\nlisten = ["tcp/127.0.0.1:{port}"]\nmulticast_scouting = false\n'
          f'[limits]\nroi_wait_ms = 100.0\nuncertain_rate = 0.0\nuncertain_burst = 0\naudit_fraction = 0.0\n')
    proc = _spawn_runtime(cfg_path, tmp)
    session = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])))
    lock = threading.Lock()
    received: dict[tuple[str, int], float] = {}
    sent: dict[tuple[str, int], float] = {}

    def on_msg(sample: Any) -> None:  # a zenoh.Sample
        t = time.perf_counter()
        msg = json.loads(sample.payload.to_bytes())
        with lock:
            received[(str(msg["camera"]), int(msg["seq"]))] = t

    try:
        sub = session.declare_subscriber(contract.affordance_key("bench", "*"), on_msg)
        _wait_alive(session, proc, tmp)
        jpegs, pubs = [], []
        boxes = _boxes(width, height, crops) if crops > 0 else None
        for i, c in enumerate(cams):
            img = textured_frame(width, height, seed=i)
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
            jpegs.append(buf.tobytes())
            pubs.append((session.declare_publisher(contract.image_key("bench", c)),
                         session.declare_publisher(contract.rois_key("bench", c))))
        time.sleep(0.3)  # let the runtime's subscribers match ours

        def stream(duration_s: float, seq0: int) -> int:
            """Every camera at ``hz``, evenly out of phase; returns frames per camera published."""
            t0 = time.perf_counter()
            k = 0
            period = 1.0 / hz
            while True:
                for i, c in enumerate(cams):
                    due = t0 + k * period + i * period / n_cams
                    delay = due - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)
                    seq = seq0 + k
                    img_pub, roi_pub = pubs[i]
                    if boxes:
                        roi_pub.put(json.dumps({"seq": seq, "boxes": boxes}).encode())
                    with lock:
                        sent[(c, seq)] = time.perf_counter()
                    img_pub.put(jpegs[i], encoding=zenoh.Encoding.IMAGE_JPEG,
                                attachment=json.dumps({"seq": seq, "stamp_ns": time.time_ns()}).encode())
                k += 1
                if time.perf_counter() - t0 >= duration_s:
                    return k

        stream(warmup_s, 0)
        time.sleep(0.3)
        st0 = _status(session, "bench")
        with lock:
            received.clear()
            sent.clear()
        cpu0, w0 = _proc_cpu_s(proc.pid), time.perf_counter()
        per_cam = stream(seconds, 1_000_000)
        time.sleep(0.3)  # the last frames' answers
        wall = time.perf_counter() - w0
        cpu1 = _proc_cpu_s(proc.pid)
        st1 = _status(session, "bench")
        rss, hwm = _proc_mem_mb(proc.pid)
        del sub
    finally:
        _stop_runtime(session, proc)
    with lock:
        lat = [(received[k] - sent[k]) * 1e3 for k in received if k in sent]
        got = {c: sum(1 for k in received if k[0] == c and k in sent) for c in cams}

    def diff(c: str, key: str) -> int:
        return int(st1["cameras"][c][key]) - int(st0["cameras"][c][key])

    stale = {c: diff(c, "stale_skipped") for c in cams}
    return {
        "variant": variant, "cameras": n_cams, "hz": hz, "seconds": seconds, "published_per_camera": per_cam,
        "fps_per_camera": [round(got[c] / seconds, 2) for c in cams],
        "fps_total": round(sum(got.values()) / seconds, 2),
        "latency_p50_ms": round(_pct(lat, 50), 2), "latency_p99_ms": round(_pct(lat, 99), 2),
        "stale_skipped": sum(stale.values()), "stale_by_camera": [stale[c] for c in cams],
        "frame_errors": {c: st1["cameras"][c]["frame_errors"] for c in cams if st1["cameras"][c]["frame_errors"]},
        "cpu_percent_of_one_core": round(100 * (cpu1 - cpu0) / wall, 1), "rss_mb": round(rss, 1),
        "peak_rss_mb": round(hwm, 1),
    }


def run_cameras_bench(model: Path, counts: Sequence[int] = (1, 2, 4),
                      variants: Sequence[str] = ("per_camera", "shared"),
                      log: Callable[..., object] = print, **kw: Any) -> list[dict[str, Any]]:
    """Every (camera count, variant) once; for each count the variants run back to back, so
    drift on a shared machine hits them alike."""
    rows = []
    for n in counts:
        for v in variants:
            r = run_cameras_once(model, n, v, **kw)
            log(f"  {n} camera(s), {v}: {r['fps_total']:.1f} fps, p50 {r['latency_p50_ms']:.1f} ms, "
                f"p99 {r['latency_p99_ms']:.1f} ms, stale {r['stale_skipped']}, "
                f"CPU {r['cpu_percent_of_one_core']:.0f} %")
            rows.append(r)
    return rows


def format_cameras_table(rows: Sequence[dict[str, Any]]) -> str:
    head = ("cams", "variant", "fps/camera", "fps total", "p50 ms", "p99 ms", "stale", "CPU %", "× per_camera fps",
            "× per_camera p50")
    base = {r["cameras"]: r for r in rows if r["variant"] == "per_camera"}
    lines = []
    for r in rows:
        b = base.get(r["cameras"])
        fps_ratio = f'{r["fps_total"] / b["fps_total"]:.2f}' if b and b["fps_total"] else "-"
        lat_ratio = f'{r["latency_p50_ms"] / b["latency_p50_ms"]:.2f}' if b and b["latency_p50_ms"] else "-"
        lines.append((str(r["cameras"]), r["variant"], " ".join(f"{x:.1f}" for x in r["fps_per_camera"]),
                      f'{r["fps_total"]:.1f}', f'{r["latency_p50_ms"]:.1f}', f'{r["latency_p99_ms"]:.1f}',
                      str(r["stale_skipped"]), f'{r["cpu_percent_of_one_core"]:.0f}', fps_ratio, lat_ratio))
    widths = [max(len(h), *(len(x[i]) for x in lines)) for i, h in enumerate(head)]
    out = ["  ".join(h.ljust(w) for h, w in zip(head, widths, strict=True))]
    out += ["  ".join(x.ljust(w) for x, w in zip(line, widths, strict=True)) for line in lines]
    return "\n".join(out)


def main_cameras(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    counts = [int(x) for x in str(args.cameras).split(",") if x.strip()]
    variants = [v.strip() for v in str(args.variants).split(",") if v.strip()]
    for v in variants:
        _variant_settings(v)
    print(f"model {model}, {args.width}x{args.height} JPEG, {args.crops} ROIs per frame, {args.hz:g} Hz per camera, "
          f"{args.seconds:g} s per run")
    rows = run_cameras_bench(model, counts, variants, hz=args.hz, seconds=args.seconds, width=args.width,
                             height=args.height, crops=args.crops, threads=args.threads, backend=args.backend)
    print(format_cameras_table(rows))
    if args.json:
        print(json.dumps(rows, indent=2))
    return 0


# ---------------------------------------------------------------- bench decode: full vs reduced, in process

WORLD_IMAGES = Path("build") / "default" / "data" / "images"


def world_like_frames(n: int, width: int, height: int, images: Path | None, seed: int = 0,
                      objects: int = 3, min_side: int = 200) -> list[tuple[np.ndarray, list[list[int]]]]:
    """Frames of ``objects`` object renders each, pasted at a short side of ``min_side``–1.4×
    that on a table-like background; their boxes are the ROIs. Without renders: synthetic blocks."""
    rng = np.random.default_rng(seed)
    files = sorted(images.glob("*.png")) if images is not None and images.is_dir() else []
    out = []
    for _ in range(n):
        yy, xx = np.mgrid[0:height, 0:width]
        canvas = np.stack([90 + xx * 60 // width, 80 + yy * 50 // height, np.full_like(xx, 70)],
                          axis=-1).astype(np.uint8)
        boxes: list[list[int]] = []
        for j in range(objects):
            raw = cv2.imread(str(files[int(rng.integers(len(files)))])) if files else None
            if raw is not None:
                obj = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
            else:
                obj = textured_frame(160, 128, seed=int(rng.integers(1 << 30)))
            oh, ow = obj.shape[:2]
            side = int(rng.integers(min_side, int(min_side * 1.4)))
            f = side / min(oh, ow)
            nw, nh = min(width // objects, round(ow * f)), min(height, round(oh * f))
            obj = cv2.resize(obj, (nw, nh), interpolation=cv2.INTER_CUBIC)
            x0 = j * (width // objects) + int(rng.integers(0, max(1, width // objects - nw + 1)))
            y0 = int(rng.integers(0, max(1, height - nh + 1)))
            canvas[y0:y0 + nh, x0:x0 + nw] = obj
            boxes.append([x0, y0, x0 + nw, y0 + nh])
        out.append((canvas, boxes))
    return out


def run_decode_bench(model: Path, *, frames: int = 40, width: int = 1280, height: int = 720, repeats: int = 5,
                     images: Path | None = WORLD_IMAGES, min_side: int = 200, threads: int = 0,
                     backend: str = "onnxruntime") -> dict[str, Any]:
    """Decode + prepare of world-like JPEG frames, full vs the reduced scale the ROIs allow, and
    whether the model's decisions (``state`` per affordance) change between the two."""
    from a4d_edge import method
    from a4d_edge.preprocess import prepare

    from .engine import InferenceEngine
    from .intake import FrameLimits, frame_from_sample
    from .rois import reduced_scale

    engine = InferenceEngine(model, threads=threads, backend=backend)
    pcfg = engine.info.preprocess
    tau = engine.info.tau_default
    scenes = world_like_frames(frames, width, height, images, min_side=min_side)
    lim = FrameLimits()
    full_dec, red_dec, full_prep, red_prep = [], [], [], []
    flips = decisions = 0
    max_dprob = 0.0
    scales: dict[int, int] = {}
    for img, boxes in scenes:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpeg = buf.tobytes()
        scale = reduced_scale(boxes, int(pcfg.size))
        scales[scale] = scales.get(scale, 0) + 1

        def fixed(_seq: int | None, _w: int, _h: int, f: int = scale) -> int:
            return f
        for _ in range(repeats):  # alternate the two paths so drift hits both
            t0 = time.perf_counter()
            fr = frame_from_sample("c", jpeg, "image/jpeg", None, lim)
            t1 = time.perf_counter()
            bf = np.stack([prepare(fr.image, pcfg, b) for b in boxes])
            t2 = time.perf_counter()
            rr = frame_from_sample("c", jpeg, "image/jpeg", None, lim, choose_scale=fixed)
            t3 = time.perf_counter()
            br = np.stack([prepare(rr.image, pcfg, rr.in_image(b)) for b in boxes])
            t4 = time.perf_counter()
            full_dec.append((t1 - t0) * 1e3)
            full_prep.append((t2 - t1) * 1e3)
            red_dec.append((t3 - t2) * 1e3)
            red_prep.append((t4 - t3) * 1e3)
        of, orr = engine.run(bf), engine.run(br)
        sf, sr = method.state(of["prob"], tau), method.state(orr["prob"], tau)
        flips += int(np.sum(sf != sr))
        decisions += int(sf.size)
        max_dprob = max(max_dprob, float(np.max(np.abs(of["prob"] - orr["prob"]))))
    dec_f, dec_r, prep_f, prep_r = (_pct(x, 50) for x in (full_dec, red_dec, full_prep, red_prep))
    return {
        "model": str(model), "input_px": int(pcfg.size), "frame": f"{width}x{height} JPEG q90",
        "frames": frames, "rois_per_frame": len(scenes[0][1]), "roi_min_side_px": min_side,
        "images": str(images) if images is not None and images.is_dir() else "synthetic",
        "scales": {str(k): v for k, v in sorted(scales.items())},
        "decode_full_p50_ms": dec_f, "decode_reduced_p50_ms": dec_r,
        "prepare_full_p50_ms": prep_f, "prepare_reduced_p50_ms": prep_r,
        "decode_ratio": dec_f / dec_r, "decode_prepare_ratio": (dec_f + prep_f) / (dec_r + prep_r),
        "decision_flips": flips, "decisions": decisions, "max_abs_dprob": max_dprob,
    }


def format_decode_table(r: dict[str, Any]) -> str:
    rows = [
        ("model / input", f'{r["model"]} / {r["input_px"]} px'),
        ("frames", f'{r["frames"]} x {r["frame"]}, {r["rois_per_frame"]} ROIs (short side ≥ {r["roi_min_side_px"]} px)'
                   f' from {r["images"]}'),
        ("decode scale chosen (scale: frames)", ", ".join(f"1/{k}: {v}" for k, v in r["scales"].items())),
        ("decode       full / reduced  p50", f'{r["decode_full_p50_ms"]:.2f} / {r["decode_reduced_p50_ms"]:.2f} ms'
                                             f' ({r["decode_ratio"]:.2f}x)'),
        ("prepare      full / reduced  p50", f'{r["prepare_full_p50_ms"]:.2f} / {r["prepare_reduced_p50_ms"]:.2f} ms'),
        ("decode+prepare ratio", f'{r["decode_prepare_ratio"]:.2f}x'),
        ("decision flips (state per affordance)", f'{r["decision_flips"]} / {r["decisions"]}'),
        ("max |Δη|", f'{r["max_abs_dprob"]:.4f}'),
    ]
    return _two_columns(rows)


def main_decode(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    images = Path(args.images) if args.images else WORLD_IMAGES
    r = run_decode_bench(model, frames=args.frames, width=args.width, height=args.height, images=images,
                         min_side=args.min_side, threads=args.threads, backend=args.backend)
    print(format_decode_table(r))
    if args.json:
        print(json.dumps(r, indent=2))
    return 0
