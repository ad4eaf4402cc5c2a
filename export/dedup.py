"""The export's side of the embedding-dedup threshold: crops with object ids, and the metadata entry.

The measurement itself is lean (:mod:`a4d_edge.dedup_threshold`, also used by
``a4d-edge bench dedup``): on crops of the verify dataset whose ``object_id`` is known, the
smallest cosine that at most 1 % of different-object pairs reach is stored in the shipped
graph's metadata as ``a4d.dedup_cosine``; without enough pairs nothing is stored and the
runtime's embedding dedup stays off.
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from a4d_edge.contract import META_DEDUP_COSINE
from a4d_edge.dedup_threshold import measure

__all__ = ["object_crops", "measure", "with_threshold"]


def object_crops(root: str, cfg, max_objects: int = 64, max_views: int = 4, seed: int = 0,
                 exclude_splits: tuple[str, ...] = ("calib",)) -> tuple[np.ndarray, list[str]]:
    """Crops of up to ``max_objects`` objects (up to ``max_views`` images each) with their object ids,
    prepared as the runtime does; from the splits the parity check reads (not ``calib``)."""
    from a4d_edge.dataset import load_dataset
    from a4d_edge.errors import UserInputError
    from a4d_edge.preprocess import load_image, prepare

    ds = load_dataset(root, check_images=False)
    views: dict[str, set[str]] = defaultdict(set)
    for r in ds.records:
        if r.split not in exclude_splits and r.object_id:
            views[r.object_id].add(r.image)
    if len(views) < 2:
        raise UserInputError(f"{root}: fewer than two objects with an object_id outside {', '.join(exclude_splits)}")
    rng = np.random.default_rng(seed)
    objs = sorted(views)
    pick = [objs[i] for i in sorted(rng.choice(len(objs), size=min(max_objects, len(objs)), replace=False))]
    images, ids = [], []
    for o in pick:
        for path in sorted(views[o])[:max_views]:
            images.append(prepare(load_image(ds.root / path), cfg))
            ids.append(o)
    return np.stack(images), ids


def with_threshold(blob: bytes, threshold: float | None) -> bytes:
    """The graph ``blob`` with ``a4d.dedup_cosine`` set (unchanged when there is no threshold)."""
    if threshold is None:
        return blob
    import onnx

    from .graph import set_metadata

    model = onnx.load_from_string(blob)
    set_metadata(model, {META_DEDUP_COSINE: repr(float(threshold))})
    data: bytes = model.SerializeToString()
    return data
