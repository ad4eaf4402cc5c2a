"""``a4d-edge bench runtime``: the runtime end to end next to bare inference, in one run.

Starts ``python -m a4d_edge.runtime run`` as its own process on loopback, then:
1. latency: publish one JPEG frame (+ ROIs), wait for its affordance message, repeat;
   blocks of bare measurements (the same decode → prepare → ``engine.run`` in this
   process, and ``engine.run`` alone) are interleaved so drift on a shared machine hits
   both alike;
2. saturation: publish faster than the runtime can serve for a few seconds and count
   messages per second (newest-only intake drops the rest);
3. the runtime process's CPU (utime+stime from /proc/PID/stat) and resident memory;
4. the transport's own floor: the same JPEG and attachment sent to a plain Zenoh echo process
   (:mod:`.echo`, its own session on loopback), which answers with as many bytes as the
   runtime's affordance message, measured in blocks interleaved with the other two; the
   runtime's own overhead is then e2e − bare decode+prepare+run − echo round trip (p50s).
Figures only, never a pass/fail test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from a4d_edge import contract
from a4d_edge.procs import ManagedProcess, wait_for
from a4d_edge.zenoh_config import free_loopback_port

from .echo import PING, PONG
from .fixtures import (
    pct,
    proc_cpu_s,
    proc_mem_mb,
    resolve_model,
    roi_boxes,
    spawn_runtime,
    stop_runtime,
    textured_frame,
    two_columns,
    wait_alive,
)


def run_bench(model: Path, *, frames: int = 300, saturation_s: float = 5.0, width: int = 640, height: int = 480,
              crops: int = 1, threads: int = 0, backend: str = "onnxruntime",
              log: Callable[..., object] = print) -> dict[str, Any]:
    import zenoh

    from a4d_edge.preprocess import decode_image, prepare
    from a4d_edge.runtime.engine import InferenceEngine
    from a4d_edge.zenoh_config import ZenohSettings, build_config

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
    proc = spawn_runtime(cfg_path, tmp)
    echo_port = free_loopback_port()
    echo = ManagedProcess("echo", [sys.executable, "-m", "a4d_edge.bench.echo", str(echo_port)], tmp / "echo.log",
                          cwd=tmp, stdout_pipe=True)
    session = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{port}"])))
    echo_session: Any = None
    received: dict[int, float] = {}
    stages: dict[int, dict[str, float]] = {}  # the runtime's own timings_ms of each answered frame
    echoed: dict[int, float] = {}
    reply_bytes = [0]  # size of the runtime's last affordance message: the echo answers as much
    cond = threading.Condition()

    def on_msg(sample: Any) -> None:  # a zenoh.Sample
        t = time.perf_counter()
        payload = sample.payload.to_bytes()
        msg = json.loads(payload)
        seq = msg["seq"]
        with cond:
            received[seq] = t
            stages[seq] = msg.get("timings_ms", {})
            reply_bytes[0] = len(payload)
            cond.notify_all()

    def on_pong(sample: Any) -> None:  # a zenoh.Sample
        t = time.perf_counter()
        seq = json.loads(sample.attachment.to_bytes())["seq"]
        with cond:
            echoed[seq] = t
            cond.notify_all()

    try:
        if echo.proc.stdout is None or echo.proc.stdout.readline().strip() != "ready":
            raise RuntimeError(f"the echo process did not start (exit {echo.returncode}):\n{echo.tail()}")
        echo_session = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{echo_port}"])))
        echo_sub = echo_session.declare_subscriber(PONG, on_pong)
        ping_pub = echo_session.declare_publisher(PING)
        sub = session.declare_subscriber(contract.affordance_key("bench", "cam0"), on_msg)
        wait_alive(session, proc)
        startup_s = time.perf_counter() - t_spawn
        img = textured_frame(width, height)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        jpeg = buf.tobytes()
        boxes = roi_boxes(width, height, crops) if crops > 0 else None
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

        def echo_ping(seq: int) -> float | None:
            t0 = time.perf_counter()
            ping_pub.put(jpeg, encoding=zenoh.Encoding.IMAGE_JPEG,
                         attachment=json.dumps({"seq": seq, "stamp_ns": time.time_ns(),
                                                "reply_bytes": reply_bytes[0]}).encode())
            with cond:
                cond.wait_for(lambda: seq in echoed, timeout=5.0)
            return (echoed[seq] - t0) * 1e3 if seq in echoed else None

        engine = InferenceEngine(model, threads=threads, backend=backend)
        pcfg = engine.info.preprocess
        batch = np.stack([prepare(img, pcfg, b) for b in crop_boxes])
        for s in range(-20, 0):  # warm-up every path
            ping(s + 10_000_000)
            engine.run(batch)
        # the echo's subscription reaches this session (bounded)
        wait_for(lambda: ping_pub.matching_status.matching, 10.0, interval=0.01)
        for s in range(20):
            echo_ping(10_000_000 + s)
        e2e, bare_pipe, bare_inf, echo_rt = [], [], [], []
        worker: list[dict[str, float]] = []  # the runtime's timings_ms of each frame in e2e, in its order
        seq = 0
        block = 25
        while seq < frames:
            for _ in range(min(block, frames - seq)):
                lat = ping(seq)
                if lat is not None:
                    e2e.append(lat)
                    worker.append(stages[seq])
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
            for i in range(block):
                rt = echo_ping(seq * 100 + i)
                if rt is not None:
                    echo_rt.append(rt)
        lost = frames - len(e2e)
        echo_lost = len(bare_pipe) - len(echo_rt)
        del echo_sub
        del engine
        # saturation: publish every ~1 ms; the runtime takes the newest frame each time
        with cond:
            received.clear()
        cpu0, w0 = proc_cpu_s(proc.pid), time.perf_counter()
        seq = 20_000_000
        while time.perf_counter() - w0 < saturation_s:
            publish(seq)
            seq += 1
            time.sleep(0.001)
        time.sleep(0.2)
        wall = time.perf_counter() - w0
        cpu1 = proc_cpu_s(proc.pid)
        with cond:
            served = sum(1 for t in received.values() if t - w0 <= saturation_s + 0.2)
        rss, hwm = proc_mem_mb(proc.pid)
        del sub
    finally:
        if echo_session is not None:
            echo_session.close()
        echo.stop()
        stop_runtime(session, proc)
    res: dict[str, Any] = {
        "model": str(model), "frame": f"{width}x{height} JPEG {len(jpeg) // 1024} KB", "crops": max(crops, 1),
        "input_px": int(pcfg.size), "startup_s": round(startup_s, 2),
        "e2e_p50_ms": pct(e2e, 50), "e2e_p99_ms": pct(e2e, 99), "lost": lost,
        "bare_pipeline_p50_ms": pct(bare_pipe, 50), "bare_pipeline_p99_ms": pct(bare_pipe, 99),
        "bare_inference_p50_ms": pct(bare_inf, 50), "bare_inference_p99_ms": pct(bare_inf, 99),
        "published_per_s": round((seq - 20_000_000) / saturation_s, 1),
        "saturation_fps": round(served / saturation_s, 1),
        "cpu_percent_of_one_core": round(100 * (cpu1 - cpu0) / wall, 1),
        "rss_mb": round(rss, 1), "peak_rss_mb": round(hwm, 1),
        "echo_p50_ms": pct(echo_rt, 50), "echo_p99_ms": pct(echo_rt, 99), "echo_lost": echo_lost,
        "echo_payload_bytes": len(jpeg), "echo_reply_bytes": reply_bytes[0],
    }
    res["overhead_p50_ms"] = round(res["e2e_p50_ms"] - res["bare_pipeline_p50_ms"] - res["echo_p50_ms"], 3)
    # Where the overhead is, from the runtime's own timings_ms of the same frames: its
    # decode + prepare + run against the bare one (the same work, cold on the worker), the
    # rest of its worker time up to the end of inference (ROI wait, crop plan), and what lies
    # outside those stages (transport both ways, the hand-off to the worker, building and
    # publishing the message) beyond the echo's round trip.
    res.update(overhead_split(e2e, worker, res["bare_pipeline_p50_ms"], res["echo_p50_ms"]))
    res["ratio_vs_bare_pipeline"] = res["e2e_p50_ms"] / res["bare_pipeline_p50_ms"]
    res["ratio_vs_bare_inference"] = res["e2e_p50_ms"] / res["bare_inference_p50_ms"]
    return res


def overhead_split(e2e_ms: list[float], timings: list[dict[str, float]], bare_pipeline_p50: float,
                   echo_p50: float) -> dict[str, float]:
    """The overhead's three parts (p50s; they add up to about the overhead, not exactly: medians)."""
    pipe = [t.get("decode", 0.0) + t.get("preprocess", 0.0) + t.get("inference", 0.0) for t in timings]
    rest = [t.get("total", 0.0) - p for t, p in zip(timings, pipe, strict=True)]
    outside = [e - t.get("total", 0.0) for e, t in zip(e2e_ms, timings, strict=True)]
    if not pipe:
        return {}
    pipe_p50, outside_p50 = pct(pipe, 50), pct(outside, 50)
    return {"runtime_pipeline_p50_ms": pipe_p50, "overhead_pipeline_ms": round(pipe_p50 - bare_pipeline_p50, 3),
            "overhead_worker_rest_ms": pct(rest, 50),
            "outside_worker_p50_ms": outside_p50, "overhead_outside_ms": round(outside_p50 - echo_p50, 3)}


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
        ("zenoh echo round trip         p50 / p99",
         f'{r["echo_p50_ms"]:.2f} / {r["echo_p99_ms"]:.2f} ms ({r["echo_payload_bytes"] // 1024} KB out, '
         f'{r["echo_reply_bytes"]} B back, {r["echo_lost"]} lost)'),
        ("runtime's own overhead (p50)", f'{r["overhead_p50_ms"]:.2f} ms (e2e − bare pipeline − echo)'),
    ]
    if "overhead_pipeline_ms" in r:
        rows += [
            ("  decode+prepare+run on the worker", f'{r["runtime_pipeline_p50_ms"]:.2f} ms p50: '
                                                   f'{r["overhead_pipeline_ms"]:+.2f} ms against bare'),
            ("  ROI wait and crop plan", f'{r["overhead_worker_rest_ms"]:.2f} ms p50'),
            ("  outside the worker's stages", f'{r["outside_worker_p50_ms"]:.2f} ms p50: '
                                              f'{r["overhead_outside_ms"]:+.2f} ms against the echo '
                                              f'(hand-off, message, publish, transport)'),
        ]
    rows += [
        ("saturation (offered)", f'{r["saturation_fps"]:.1f} fps ({r["published_per_s"]:.0f} frames/s offered)'),
        ("runtime CPU at saturation", f'{r["cpu_percent_of_one_core"]:.0f} % of one core'),
        ("runtime resident memory", f'{r["rss_mb"]:.0f} MB (peak {r["peak_rss_mb"]:.0f} MB)'),
    ]
    return two_columns(rows)


def main(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    r = run_bench(model, frames=args.frames, saturation_s=args.saturation_s, width=args.width, height=args.height,
                  crops=args.crops, threads=args.threads, backend=getattr(args, "backend", "onnxruntime"))
    print(format_table(r))
    if args.json:
        print(json.dumps(r, indent=2))
    return 0
