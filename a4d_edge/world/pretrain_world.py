"""A render-only world (``a4d-edge world render``): images and specs of world objects, no labels.

Why not ``world generate``: pretraining (:mod:`a4d_edge.train.pretrain`) and the
foundation (:mod:`a4d_edge.train.foundation`) never read a label, and the physics
experiments cost about as much as the renders. Same layout (``images/``, ``progress.jsonl``
with role ``pretrain``, read by :mod:`a4d_edge.world.folder`), same per-object seeding,
resumable the same way: images first, then the object's marker line.
pybullet is imported by the renderer, inside the functions that need it.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..errors import UserInputError
from ..fsutil import atomic_write_bytes, atomic_write_text
from .folder import PROGRESS_FILE, parse_markers

log = logging.getLogger(__name__)

PRETRAIN_WORLD_FILE = "pretrain_world.json"


def _render_job(args):
    from .catalogue import sample_spec
    from .generate import object_streams
    from .render import encode_png, render_object_scene_crops, render_object_views

    seed, job, views, scene_views, camera = args
    scene_rng, render_rng = object_streams(seed, job.index)
    spec = sample_spec(job.object_type, scene_rng)
    pngs = [(f"images/{job.object_id}_v{v}.png", encode_png(rgb))
            for v, rgb in enumerate(render_object_views(spec, render_rng, views, camera))]
    if scene_views:
        pngs += [(f"images/{job.object_id}_s{v}.png", encode_png(rgb))
                 for v, rgb in enumerate(render_object_scene_crops(spec, render_rng, scene_views, camera))]
    return job, spec, pngs


def generate_pretrain_world(out: str | Path, objects: int, views: int = 2, scene_views: int = 2, seed: int = 100,
                            workers: int = 2, progress: bool = True,
                            exclude_classes: tuple[str, ...] | None = None) -> dict:
    """Images of ``objects`` world objects (every seen type, in turn) with their specs, and no labels.

    ``exclude_classes`` (default: the world's unseen classes,
    ``world.generate.DEFAULT_UNSEEN_CLASSES``) never appear: a foundation that has seen
    them would make every unseen-class measurement downstream a seen one.
    """
    from .catalogue import type_names
    from .generate import DEFAULT_UNSEEN_CLASSES, GenerateConfig, _worker_ignores_signals, plan_objects, prepare_assets

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    excluded = tuple(DEFAULT_UNSEEN_CLASSES if exclude_classes is None else exclude_classes)
    unknown = [t for t in excluded if t not in type_names()]
    if unknown:
        raise UserInputError(f"unknown object type(s) to exclude {unknown}; known: {', '.join(type_names())}")
    kept = tuple(t for t in type_names() if t not in excluded)
    if not kept:
        raise UserInputError("every object type is excluded: nothing to render")
    cfg = GenerateConfig(out=out, objects=objects, views=views, scene_views=scene_views, seed=seed, workers=workers,
                         types=kept, unseen_classes=(), unseen_affordances=())
    ident = {"seed": seed, "views": views, "scene_views": scene_views, "types": list(cfg.types)}
    meta = out / PRETRAIN_WORLD_FILE
    if meta.is_file() and json.loads(meta.read_text()).get("generator") != ident:
        raise UserInputError(f"{out} holds a pretraining world with other settings; "
                             "use a new folder or the same settings")
    done: set[str] = set()
    prog = out / PROGRESS_FILE
    if prog.is_file():
        markers, kept_text = parse_markers(prog.read_text())
        done = {m["object_id"] for m in markers}
        atomic_write_text(prog, kept_text)
    jobs = [j for j in plan_objects(cfg) if j.object_id not in done]
    prepare_assets()
    t0 = time.monotonic()
    args = [(seed, j, views, scene_views, cfg.camera) for j in jobs]
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            pool = ctx.Pool(min(workers, len(jobs)), initializer=_worker_ignores_signals)
            results: Iterator[Any] = pool.imap_unordered(_render_job, args, chunksize=1)
        else:
            results = map(_render_job, args)
        from tqdm import tqdm

        with open(prog, "a") as f:
            for job, spec, pngs in tqdm(results, total=len(jobs), desc="pretrain world", unit="obj",
                                        disable=not progress):
                for rel, data in pngs:
                    atomic_write_bytes(out / rel, data)
                f.write(json.dumps({"object_id": job.object_id, "index": job.index, "role": "pretrain",
                                    "spec": spec.to_dict(), "images": len(pngs)}, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    info = {"generator": ident, "objects": objects, "synthetic": True, "labels": False,
            "seconds": round(time.monotonic() - t0, 1), "new_objects": len(jobs)}
    atomic_write_text(meta, json.dumps(info, indent=2))
    log.info("pretraining world: %d new object(s) in %.0f s at %s", len(jobs), info["seconds"], out)
    return info
