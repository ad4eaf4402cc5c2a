"""``a4d-edge bench cameras``: N cameras at a rate against one runtime, per inference mode.

One runtime process per (camera count, variant) on loopback; every camera publishes JPEG
frames with ROIs at ``--hz`` for ``--seconds``: fps, publish → message latency, stale skips
and frame errors (the runtime's own status counters), the runtime's CPU and memory.
Figures only, never a pass/fail test.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2

from a4d_edge import contract
from a4d_edge.procs import query_status
from a4d_edge.zenoh_config import free_loopback_port

from .fixtures import (
    pct,
    proc_cpu_s,
    proc_mem_mb,
    resolve_model,
    roi_boxes,
    spawn_runtime,
    stop_runtime,
    textured_frame,
    wait_alive,
)

VARIANTS = ("per_camera", "shared", "per_camera+reduced", "shared+reduced")


def _variant_settings(variant: str) -> tuple[str, bool]:
    """``shared+reduced`` → (inference mode, decode_reduced)."""
    mode, _, extra = variant.partition("+")
    if variant not in VARIANTS:
        raise ValueError(f"variant {variant!r}; expected one of {VARIANTS}")
    return mode, extra == "reduced"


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
    proc = spawn_runtime(cfg_path, tmp)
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
        wait_alive(session, proc)
        jpegs, pubs = [], []
        boxes = roi_boxes(width, height, crops) if crops > 0 else None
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
        st0 = query_status(session, contract.status_key("bench"))
        with lock:
            received.clear()
            sent.clear()
        cpu0, w0 = proc_cpu_s(proc.pid), time.perf_counter()
        per_cam = stream(seconds, 1_000_000)
        time.sleep(0.3)  # the last frames' answers
        wall = time.perf_counter() - w0
        cpu1 = proc_cpu_s(proc.pid)
        st1 = query_status(session, contract.status_key("bench"))
        rss, hwm = proc_mem_mb(proc.pid)
        del sub
    finally:
        stop_runtime(session, proc)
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
        "latency_p50_ms": round(pct(lat, 50), 2), "latency_p99_ms": round(pct(lat, 99), 2),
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
