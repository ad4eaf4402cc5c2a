"""``a4d-edge bench dedup``: which objects the forwarder's dedup merges on a world pass, rule by rule.

The crops of a dataset whose ``labels.jsonl`` carries object ids (``a4d-edge world generate``)
go through the runtime's own :class:`~a4d_edge.runtime.forward.Dedup` with the model's real
embeddings (the fused graph on onnxruntime), as a simulated pass: objects one after another in
a seeded order, the views of one object consecutive, one crop every ``--interval-s`` seconds
of a simulated clock, with the runtime's window and size (``limits.dedup_window_s``,
``limits.dedup_max``). Dedup only: no token bucket, no queue (they drop for other causes).

Rules, side by side on the same pass:
- ``old``: embedding cosine ≥ 0.97 alone, a fixed threshold with no identity keys (the baseline);
- ``ids``: the detector's object id (the world camera's ROIs carry them), the rule in force
  when a detector sends ids;
- ``pixels``: no ids — the crop's pixel hash, plus the graph's ``a4d.dedup_cosine`` when it
  has one (the runtime's default without ids);
- ``pixels+measured``: no ids, pixel hash plus the cosine the export would store, measured
  (:mod:`a4d_edge.dedup_threshold`) on the objects of ``--measure-split`` (default ``calib``), which
  the pass then leaves out for every rule.

Per rule: crops, distinct objects, forwarded, dropped as duplicates, merges (dropped crops
whose matched crop was a *different* object) and objects lost (no crop of theirs forwarded).
Figures only, never a pass/fail test.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from a4d_edge.dedup_threshold import OLD_RULE, measure
from a4d_edge.errors import UserInputError
from a4d_edge.runtime.forward import Dedup, graph_dedup_cosine, identity_key

from .fixtures import resolve_model


def load_pass(root: Path, preprocess: Any, exclude_objects: set[str], seed: int) -> tuple[
        list[str], list[np.ndarray], np.ndarray]:
    """(object id per crop, source pixels per crop, prepared model inputs) in pass order."""
    from a4d_edge.dataset import load_dataset
    from a4d_edge.preprocess import load_image, prepare

    ds = load_dataset(root, check_images=False)
    views: dict[str, set[str]] = defaultdict(set)
    for r in ds.records:
        if r.object_id and r.object_id not in exclude_objects:
            views[r.object_id].add(r.image)
    if not views:
        raise UserInputError(f"{root}: no crops with an object_id (labels.jsonl's object_id field)")
    order = sorted(views)
    np.random.default_rng(seed).shuffle(order)
    ids: list[str] = []
    pixels: list[np.ndarray] = []
    for o in order:
        for path in sorted(views[o]):
            pixels.append(load_image(ds.root / path))
            ids.append(o)
    inputs = np.stack([prepare(p, preprocess) for p in pixels])
    return ids, pixels, inputs


def objects_of_split(root: Path, split: str) -> set[str]:
    from a4d_edge.dataset import load_dataset

    return {r.object_id for r in load_dataset(root, check_images=False).split(split) if r.object_id}


def run_rule(ids: list[str], pixels: list[np.ndarray], emb: np.ndarray, *, use_ids: bool, threshold: float | None,
             graph_cosine: float | None, window_s: float, max_items: int, interval_s: float) -> dict[str, Any]:
    """One pass through a fresh :class:`Dedup` on a simulated clock, the way ``UncertainForwarder.offer`` uses it."""
    t = [0.0]
    d = Dedup(window_s, threshold, max_items, clock=lambda: t[0])
    forwarded: set[str] = set()
    sent = dropped = merges = 0
    by_rule: dict[str, int] = defaultdict(int)
    for i, (oid, px) in enumerate(zip(ids, pixels, strict=True)):
        t[0] = i * interval_s
        key = identity_key("cam0", oid if use_ids else None, px)
        found = d.match_item(emb[i], key, "enc", graph_cosine)
        if found is None:
            d.add(emb[i], key, "enc", tag=oid)
            forwarded.add(oid)
            sent += 1
            continue
        dropped += 1
        by_rule[found[0]] += 1
        merges += int(found[1].tag != oid)
    objects = set(ids)
    return {"crops": len(ids), "objects": len(objects), "forwarded": sent, "dropped_duplicate": dropped,
            "merges": merges, "objects_lost": len(objects - forwarded), "dropped_by_rule": dict(by_rule),
            "embedding_threshold": d.cosine(graph_cosine)}


def run_dedup_bench(model: Path, dataset: Path, *, window_s: float, max_items: int, interval_s: float,
                    measure_split: str | None, seed: int = 0, threads: int = 0,
                    backend: str = "onnxruntime") -> dict[str, Any]:
    from a4d_edge.runtime.engine import InferenceEngine

    eng = InferenceEngine(model, threads=threads, backend=backend)

    def embed(x: np.ndarray) -> np.ndarray:
        return np.concatenate([eng.run(x[i:i + 16])["embedding"] for i in range(0, len(x), 16)])

    measured: dict[str, Any] | None = None
    held: set[str] = set()
    if measure_split:
        held = objects_of_split(dataset, measure_split)
        if held:
            m_ids, _, m_inputs = load_pass(dataset, eng.info.preprocess, set(), seed)
            keep = [i for i, o in enumerate(m_ids) if o in held]
            measured = measure(embed(m_inputs[keep]), [m_ids[i] for i in keep])
            measured["split"] = measure_split
    ids, pixels, inputs = load_pass(dataset, eng.info.preprocess, held, seed)
    emb = embed(inputs)
    graph_cos = graph_dedup_cosine(getattr(eng, "metadata", None))
    common: dict[str, Any] = dict(window_s=window_s, max_items=max_items, interval_s=interval_s)
    rules: dict[str, dict[str, Any]] = {
        "old": run_rule(ids, pixels, emb, use_ids=False, threshold=OLD_RULE, graph_cosine=None, **common)}
    # the baseline has no identity keys: embedding only (a pixel hash never matches across views anyway)
    rules["ids"] = run_rule(ids, pixels, emb, use_ids=True, threshold=None, graph_cosine=graph_cos, **common)
    rules["pixels"] = run_rule(ids, pixels, emb, use_ids=False, threshold=None, graph_cosine=graph_cos, **common)
    if measured is not None and measured.get("threshold") is not None:
        rules["pixels+measured"] = run_rule(ids, pixels, emb, use_ids=False, threshold=float(measured["threshold"]),
                                            graph_cosine=None, **common)
    return {"model": str(model), "dataset": str(dataset), "graph_dedup_cosine": graph_cos, "window_s": window_s,
            "dedup_max": max_items, "interval_s": interval_s, "left_out_objects": len(held),
            "measured": measured, "rules": rules}


def format_table(r: dict[str, Any]) -> str:
    head = (f"{'rule':<16} {'cosine':>7} {'crops':>6} {'objects':>8} {'forwarded':>10} {'dropped':>8} "
            f"{'merges':>7} {'lost':>5}")
    lines = [head, "-" * len(head)]
    for name, x in r["rules"].items():
        thr = "-" if x["embedding_threshold"] is None else f"{x['embedding_threshold']:.4f}"
        lines.append(f"{name:<16} {thr:>7} {x['crops']:>6} {x['objects']:>8} {x['forwarded']:>10} "
                     f"{x['dropped_duplicate']:>8} {x['merges']:>7} {x['objects_lost']:>5}")
    lines.append(f"pass: one crop every {r['interval_s']} s, window {r['window_s']} s / {r['dedup_max']} crops; "
                 f"graph a4d.dedup_cosine: {r['graph_dedup_cosine']}; merges = dropped crops matched to a "
                 f"different object; lost = objects with no crop forwarded")
    m = r["measured"]
    if m is not None:
        if m.get("threshold") is None:
            lines.append(f"measured on {m['split']} ({m['objects']} objects, left out of the pass): no threshold "
                         f"({m.get('why')})")
        else:
            lines.append(f"measured on {m['split']} ({m['objects']} objects, {m['crops']} crops, left out of the "
                         f"pass): cosine {m['threshold']} — different-object pairs at or above "
                         f"{m['different_pairs_merged']:.2%}, same-object pairs caught {m['same_pairs_caught']:.2%}; "
                         f"at 0.97: {m['old_rule']['different_pairs_merged']:.2%} / "
                         f"{m['old_rule']['same_pairs_caught']:.2%}")
    return "\n".join(lines)


def main_dedup(args: argparse.Namespace) -> int:
    model = resolve_model(args.model)
    if not (Path(args.dataset) / "labels.jsonl").is_file():
        raise UserInputError(f"{args.dataset}: not a dataset folder (no labels.jsonl); "
                             "make one with a4d-edge world generate")
    if args.interval_s <= 0 or args.window_s < 0 or args.max < 1:
        raise UserInputError("--interval-s must be > 0, --window-s ≥ 0 and --max ≥ 1")
    r = run_dedup_bench(model, Path(args.dataset), window_s=args.window_s, max_items=args.max,
                        interval_s=args.interval_s, measure_split=args.measure_split or None, seed=args.seed,
                        threads=args.threads, backend=args.backend)
    print(format_table(r))
    if args.json:
        print(json.dumps(r, indent=2))
    return 0

