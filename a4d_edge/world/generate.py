"""Generate an affordance-world dataset (``a4d.dataset/v1``) with the paper's four settings.

Splits: whole object *types* are held out (unseen classes) and whole *affordances* are
held out (unseen affordances). Seen-type objects are assigned train / calib / test by a
fixed cycle (≈ 60/20/20). The split names carry the letters of the paper's Table 1: test
objects of seen types give test_A (seen affordances) and test_B (unseen affordances);
unseen-type objects give test_C (seen affordances) and test_D (unseen affordances).
``calib`` holds seen types × seen affordances on objects disjoint from train (it fits the
isotonic tables). dataset.json says so with ``split_letters = "paper"``
(``a4d_edge.dataset.SPLIT_LETTERS``); folders written before carry no marker and are read
with their B and C swapped back (``a4d_edge/dataset.py``).

Resumable by construction: per finished object the images are written atomically, its
records are appended as whole fsync'd lines, and only then a done-marker line goes to
``progress.jsonl``. On restart, records of objects without a marker are dropped and
those objects are redone; marked objects are never redone. Object ``i`` depends only on
``(seed, i)``, so ``--objects`` may grow between runs.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset import LABELS_FILE, META_FILE, SPLIT_LETTERS, Record, append_records, write_meta
from ..errors import UserInputError
from ..fsutil import atomic_write_bytes, atomic_write_text
from ..vocabulary import BASE_AFFORDANCES
from .catalogue import MESHES, ObjectSpec, _first_good_blob, sample_spec, type_names, vhacd_file
from .folder import PROGRESS_FILE, parse_markers
from .labels import RobotLimits, label_object
from .render import CameraConfig, encode_png, render_object_scene_crops, render_object_views

log = logging.getLogger(__name__)

DEFAULT_AFFORDANCES: tuple[str, ...] = (*BASE_AFFORDANCES, "traversable")
DEFAULT_UNSEEN_AFFORDANCES: tuple[str, ...] = ("traversable", "containable")
DEFAULT_UNSEEN_CLASSES: tuple[str, ...] = ("teddy", "bin", "ramp", "lid_box", "capsule")
# Seen-type objects cycle through these roles (60 % train, 20 % calib, 20 % test); any 6 in a row cover all three.
ROLE_CYCLE: tuple[str, ...] = ("train", "calib", "test", "train", "train", "test", "calib", "train", "train", "train")


@dataclass
class GenerateConfig:
    out: Path
    objects: int
    views: int = 2
    scene_views: int = 0  # extra crops per object cut from scene frames as a detector box would
    workers: int = 1
    seed: int = 0
    affordances: tuple[str, ...] = DEFAULT_AFFORDANCES
    unseen_affordances: tuple[str, ...] = DEFAULT_UNSEEN_AFFORDANCES
    unseen_classes: tuple[str, ...] = DEFAULT_UNSEEN_CLASSES
    types: tuple[str, ...] = ()  # empty = every catalogue type
    limits: RobotLimits = field(default_factory=RobotLimits)
    camera: CameraConfig = field(default_factory=CameraConfig)
    progress_bar: bool = True

    def __post_init__(self) -> None:
        self.out = Path(self.out)
        self.types = tuple(self.types) or tuple(type_names())
        unknown = [t for t in (*self.types, *self.unseen_classes) if t not in type_names()]
        if unknown:
            raise UserInputError(f"unknown object type(s) {unknown}; known: {', '.join(type_names())}")
        missing = [c for c in self.unseen_classes if c not in self.types]
        if missing:
            raise UserInputError(f"unseen classes {missing} are not among the generated types")
        bad = [a for a in self.unseen_affordances if a not in self.affordances]
        if bad:
            raise UserInputError(f"unseen affordances {bad} are not among the affordances {list(self.affordances)}")
        from .labels import LABEL_TESTS

        untested = [a for a in self.affordances if a not in LABEL_TESTS]
        if untested:
            raise UserInputError(f"no physics label test for {untested}; known: {', '.join(sorted(LABEL_TESTS))}")
        if self.objects < 1 or self.views < 1 or self.workers < 1:
            raise UserInputError("--objects, --views and --workers must be ≥ 1")
        if len(self.seen_classes) == 0:
            raise UserInputError("every type is unseen: nothing left to train on")

    @property
    def seen_classes(self) -> list[str]:
        return [t for t in self.types if t not in self.unseen_classes]

    @property
    def seen_affordances(self) -> list[str]:
        return [a for a in self.affordances if a not in self.unseen_affordances]

    def identity(self) -> dict:
        """What must match for a resume to be valid (objects may grow, workers may change)."""
        return {"seed": self.seed, "views": self.views, "scene_views": self.scene_views,
                "affordances": list(self.affordances),
                "unseen_affordances": list(self.unseen_affordances), "unseen_classes": list(self.unseen_classes),
                "types": list(self.types), "limits": asdict(self.limits), "camera": asdict(self.camera)}


@dataclass(frozen=True)
class ObjectJob:
    index: int
    object_id: str
    object_type: str
    role: str  # train | calib | test | unseen


def plan_objects(config: GenerateConfig) -> list[ObjectJob]:
    """Deterministic, prefix-stable assignment of types and roles to object indices."""
    seen, unseen = config.seen_classes, list(config.unseen_classes)
    period = max(2, round(len(config.types) / len(unseen))) if unseen else 0
    type_rng = np.random.default_rng(np.random.SeedSequence(config.seed, spawn_key=(2**31 - 1,)))
    seen_order: list[str] = []
    unseen_order: list[str] = []
    jobs, n_seen = [], 0
    for i in range(config.objects):
        if unseen and i % period == 1:
            if not unseen_order:
                unseen_order = list(type_rng.permutation(unseen))
            t, role = unseen_order.pop(0), "unseen"
        else:
            if not seen_order:
                seen_order = list(type_rng.permutation(seen))
            t, role = seen_order.pop(0), ROLE_CYCLE[n_seen % len(ROLE_CYCLE)]
            n_seen += 1
        jobs.append(ObjectJob(i, f"obj{i:05d}", str(t), role))
    return jobs


def object_streams(seed: int, index: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(scene, render) streams of object ``index``: independent, and independent of the object count."""
    scene_ss, render_ss = np.random.SeedSequence(seed, spawn_key=(index,)).spawn(2)
    return np.random.default_rng(scene_ss), np.random.default_rng(render_ss)


def object_spec(seed: int, job: ObjectJob) -> ObjectSpec:
    return sample_spec(job.object_type, object_streams(seed, job.index)[0])


def _worker_ignores_signals() -> None:
    """Workers leave Ctrl-C/SIGTERM to the parent, which terminates the pool (finished objects are kept)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _process_object(args: tuple[GenerateConfig, ObjectJob]) -> dict:
    """Worker: sample, label (all affordances), render; returns everything the writer needs."""
    config, job = args
    t0 = time.perf_counter()
    scene_rng, render_rng = object_streams(config.seed, job.index)
    spec = sample_spec(job.object_type, scene_rng)
    labels = {a: label_object(spec, a, config.limits) for a in config.affordances}
    t_label = time.perf_counter() - t0
    images = render_object_views(spec, render_rng, config.views, config.camera)
    pngs = [(f"images/{job.object_id}_v{v}.png", encode_png(rgb)) for v, rgb in enumerate(images)]
    if config.scene_views:
        # drawn after the fixed-distance views, so adding scene views never changes those
        crops = render_object_scene_crops(spec, render_rng, config.scene_views, config.camera)
        pngs += [(f"images/{job.object_id}_s{v}.png", encode_png(rgb)) for v, rgb in enumerate(crops)]
    return {"job": job, "spec": spec, "labels": labels, "images": pngs,
            "label_s": t_label, "render_s": time.perf_counter() - t0 - t_label}


def _records_for(job: ObjectJob, spec: ObjectSpec, labels: dict, images: list[str], config: GenerateConfig):
    seen_aff = set(config.seen_affordances)
    for aff in config.affordances:
        if job.role == "unseen":  # unseen classes: C (seen affordances), D (unseen affordances)
            split = "test_C" if aff in seen_aff else "test_D"
        elif aff in seen_aff:
            split = {"train": "train", "calib": "calib", "test": "test_A"}[job.role]
        elif job.role == "test":  # seen classes × unseen affordances: B
            split = "test_B"
        else:
            continue  # unseen affordances of train/calib objects are never written: no leak
        lab, margin = labels[aff]
        for img in images:
            yield Record(image=img, affordance=aff, label=int(lab), object_class=spec.object_type, split=split,
                         object_id=job.object_id, margin=float(margin))


def _append_line(path: Path, line: str) -> None:
    with path.open("a") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())


def _read_progress(out: Path) -> dict[str, dict]:
    """Done markers; lines every reader skips (a torn last line after a kill) are trimmed."""
    path = out / PROGRESS_FILE
    if not path.is_file():
        return {}
    text = path.read_text()
    markers, kept = parse_markers(text)
    if kept != text:
        atomic_write_text(path, kept)
    return {m["object_id"]: m for m in markers}


def _reconcile_labels(out: Path, done: dict[str, dict]) -> int:
    """Keep only whole record lines of marked objects, once each; return how many lines were dropped."""
    path = out / LABELS_FILE
    if not path.is_file():
        path.touch()
        return 0
    text = path.read_text()
    kept, seen_lines, dropped = [], set(), 0
    for line in text.splitlines(keepends=True):
        try:
            d = json.loads(line)
            ok = line.endswith("\n") and d.get("object_id") in done and line not in seen_lines
        except json.JSONDecodeError:
            ok = False
        if ok:
            kept.append(line)
            seen_lines.add(line)
        else:
            dropped += 1
    if dropped:
        atomic_write_text(path, "".join(kept))
        log.info("resume: dropped %d record line(s) of unfinished objects", dropped)
    return dropped


def prepare_assets() -> None:
    """Decompose concave meshes and probe blobs once, before workers race for them."""
    for asset in MESHES.values():
        if asset.collision == "vhacd":
            vhacd_file(asset.visual)
    _first_good_blob()


def label_balance(done: dict[str, dict], affordances) -> dict:
    per_aff = {a: {"positive": 0, "total": 0} for a in affordances}
    per_type: dict[str, dict[str, dict[str, int]]] = {}
    for d in done.values():
        t = d["spec"]["object_type"]
        row = per_type.setdefault(t, {a: {"positive": 0, "total": 0} for a in affordances})
        for a in affordances:
            if a in d["labels"]:
                lab = int(d["labels"][a][0])
                for cell in (per_aff[a], row[a]):
                    cell["positive"] += lab
                    cell["total"] += 1
    return {"per_affordance": per_aff, "per_type": dict(sorted(per_type.items()))}


def format_balance_table(balance: dict, affordances) -> str:
    """Positive rate per type × affordance (what fraction of objects have the affordance)."""
    cols = [a[:6] for a in affordances]
    lines = [f"{'type':16s} {'n':>3s} " + " ".join(f"{c:>6s}" for c in cols)]
    for t, row in balance["per_type"].items():
        n = next(iter(row.values()))["total"]
        lines.append(f"{t:16s} {n:3d} " + " ".join(
            f"{row[a]['positive'] / max(row[a]['total'], 1):6.2f}" for a in affordances))
    pa = balance["per_affordance"]
    n = max((v["total"] for v in pa.values()), default=0)
    lines.append(f"{'ALL':16s} {n:3d} " + " ".join(f"{pa[a]['positive'] / max(pa[a]['total'], 1):6.2f}"
                                                 for a in affordances))
    return "\n".join(lines)


def _meta(config: GenerateConfig, done: dict[str, dict], complete: bool, timing: dict) -> dict:
    return {
        "name": "a4d affordance world",
        "synthetic": True,
        "split_letters": SPLIT_LETTERS,
        "note": "Synthetic benchmark: pybullet renders (ER_TINY_RENDERER) and physics-experiment labels.",
        "affordances": list(config.affordances),
        "seen_affordances": config.seen_affordances,
        "unseen_affordances": list(config.unseen_affordances),
        "seen_classes": config.seen_classes,
        "unseen_classes": list(config.unseen_classes),
        "seed": config.seed,
        "objects": config.objects,
        "objects_done": len(done),
        "complete": complete,
        "views": config.views,
        "scene_views": config.scene_views,
        "generator": config.identity(),
        "label_balance": label_balance(done, config.affordances),
        "timing": timing,
    }


def generate(config: GenerateConfig, stop_after: int | None = None) -> dict:
    """Generate (or resume) the dataset at ``config.out``; returns the final dataset.json content.

    ``stop_after`` finishes at most that many new objects and returns (tests use it to
    simulate an interrupted run).
    """
    out = config.out
    (out / "images").mkdir(parents=True, exist_ok=True)
    meta_path = out / META_FILE
    if meta_path.is_file():
        old = json.loads(meta_path.read_text()).get("generator")
        if old is not None and old != json.loads(json.dumps(config.identity())):
            raise UserInputError(f"{out} holds a run with different settings (seed/types/splits/limits/camera); "
                             "use a new --out or the same settings")
    done = _read_progress(out)
    _reconcile_labels(out, done)
    jobs = [j for j in plan_objects(config) if j.object_id not in done]
    if stop_after is not None:
        jobs = jobs[:stop_after]
    timing: dict[str, Any] = {"label_s_per_object": None, "render_s_per_view": None, "wall_s_per_object": None}
    write_meta(out, _meta(config, done, complete=False, timing=timing))
    if done:
        log.info("resuming: %d object(s) already done, %d to go", len(done), len(jobs))
    prepare_assets()

    label_s, render_s, t_start, n_new = [], [], time.perf_counter(), 0
    pool = None
    try:
        args = [(config, j) for j in jobs]
        results: Iterator[dict[str, Any]]
        if config.workers > 1 and len(jobs) > 1:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            pool = ctx.Pool(min(config.workers, len(jobs)), initializer=_worker_ignores_signals)
            results = pool.imap_unordered(_process_object, args, chunksize=1)
        else:
            results = map(_process_object, args)
        bar = None
        if config.progress_bar:
            from tqdm import tqdm

            bar = tqdm(total=config.objects, initial=len(done), unit="obj", desc="world", dynamic_ncols=True)
        try:
            for res in results:
                job, spec = res["job"], res["spec"]
                for rel, data in res["images"]:
                    atomic_write_bytes(out / rel, data)
                recs = list(_records_for(job, spec, res["labels"], [r for r, _ in res["images"]], config))
                if recs:
                    append_records(out, recs)
                marker = {"object_id": job.object_id, "index": job.index, "role": job.role, "spec": spec.to_dict(),
                          "labels": {a: [int(r.label), float(r.margin)] for a, r in res["labels"].items()},
                          "records": len(recs)}
                _append_line(out / PROGRESS_FILE, json.dumps(marker, sort_keys=True))
                done[job.object_id] = marker
                label_s.append(res["label_s"])
                render_s.append(res["render_s"] / (config.views + config.scene_views))
                n_new += 1
                if bar is not None:
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    wall = time.perf_counter() - t_start
    if n_new:
        timing = {"label_s_per_object": round(float(np.mean(label_s)), 4),
                  "render_s_per_view": round(float(np.mean(render_s)), 4),
                  "wall_s_per_object": round(wall / n_new, 4), "workers": config.workers}
        log.info("%d object(s) in %.1f s: labels %.2f s/object, render %.3f s/view, wall %.2f s/object",
                 n_new, wall, timing["label_s_per_object"], timing["render_s_per_view"], timing["wall_s_per_object"])
    complete = len(done) >= config.objects
    meta = _meta(config, done, complete=complete, timing=timing)
    write_meta(out, meta)
    return {"format": "a4d.dataset/v1", **meta}
