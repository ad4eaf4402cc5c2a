"""Can an affordance the model was never taught be learnt from a few labels?

The measurement the default model is built against: on a world's objects, draw ``n``
labelled objects (half positive, half negative; one crop each), make a prototype axis
(z_a = normalised mean of the positive embeddings, z_ā = of the negatives), decide
λ > ½ with :func:`a4d_edge.method.project` on every crop of the objects not drawn, and
repeat over several draws (the draws and the references through
:mod:`a4d_edge.fewshot_harness`). Reported next to the best constant guess and the zero-shot
axis on the same crops. Labels come from the world folder's markers
(:mod:`a4d_edge.world.folder`), which hold every object's physics labels (the dataset's
records omit held-out affordances of training objects on purpose).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..fewshot_harness import fewshot_draws, reference_figures
from ..method import AxisSet, decide, l2_normalize, project
from ..metrics import decision_metrics

log = logging.getLogger(__name__)


@dataclass
class WorldCrops:
    """Every crop of the chosen objects of a world folder, with the objects' labels."""

    root: Path
    images: list[str]              # paths relative to root
    object_ids: list[str]
    object_types: list[str]
    labels: dict[str, np.ndarray]  # affordance → [N] 0/1 per crop (the object's label)

    @property
    def n(self) -> int:
        return len(self.images)


def world_crops(root: str | Path, roles: Sequence[str] | None = None, affordances: Sequence[str] = ()) -> WorldCrops:
    """Crops of a world folder (``roles`` None: every object) with the labels of ``affordances``."""
    from ..world.folder import world_objects

    root = Path(root)
    images, oids, types = [], [], []
    labels: dict[str, list[int]] = {a: [] for a in affordances}
    for obj in world_objects(root, roles):
        missing = [a for a in affordances if a not in obj.labels]
        if missing:
            raise ValueError(f"{root}: object {obj.object_id} has no label for {missing}")
        for im in obj.images:
            images.append(im)
            oids.append(obj.object_id)
            types.append(obj.object_type)
            for a in affordances:
                labels[a].append(obj.label(a))
    return WorldCrops(root, images, oids, types, {a: np.asarray(v, np.int64) for a, v in labels.items()})


def embed_crops(crops: WorldCrops, embed: Callable[[np.ndarray], np.ndarray], size: int, preprocess,
                batch: int = 64) -> np.ndarray:
    """Unit embeddings of every crop; ``embed`` maps uint8 [B, size, size, 3] to [B, D]."""
    from ..preprocess import load_image, prepare

    out = []
    for i in range(0, crops.n, batch):
        x = np.stack([prepare(load_image(crops.root / im), preprocess) for im in crops.images[i:i + batch]])
        out.append(embed(x))
    return l2_normalize(np.concatenate(out)) if out else np.zeros((0, 0), np.float32)


def prototype_axis(name: str, z: np.ndarray, y: np.ndarray) -> AxisSet:
    """z_a, z_ā = normalised means of the positive / negative embeddings."""
    y = y.astype(bool)
    return AxisSet((name,), l2_normalize(z[y].mean(0)[None]), l2_normalize(z[~y].mean(0)[None]))


def draw_labelled(y: np.ndarray, object_ids: Sequence[str], n: int, rng: np.random.Generator) -> np.ndarray:
    """One crop from each of ``n`` objects, half positive and half negative (as far as they exist)."""
    oid = np.asarray(object_ids)
    obj_label = {o: int(v) for o, v in zip(oid, y, strict=True)}
    pools = {c: sorted(o for o, v in obj_label.items() if v == c) for c in (0, 1)}
    k1 = min(len(pools[1]), (n + 1) // 2)
    k0 = min(len(pools[0]), n - k1)
    picked = []
    for c, k in ((1, k1), (0, k0)):
        for j in rng.permutation(len(pools[c]))[:k]:
            rows = np.flatnonzero(oid == pools[c][j])
            picked.append(int(rows[rng.integers(len(rows))]))
    return np.asarray(sorted(picked), np.int64)


def fewshot_curve(name: str, z: np.ndarray, y: np.ndarray, object_ids: Sequence[str],
                  shots: Sequence[int] = (4, 8, 16, 32), draws: int = 5, seed: int = 0,
                  zero_shot: AxisSet | None = None) -> dict:
    """Prototype-axis accuracy and balanced accuracy per shot count (mean ± std over draws)."""
    oid = np.asarray(object_ids)

    def sample(n: int, d: int) -> np.ndarray:
        return draw_labelled(y, object_ids, n, np.random.default_rng([seed, n, d]))

    rows = []
    for n in shots:
        acc, bal, c_acc, c_bal, z_acc, z_bal = [], [], [], [], [], []
        for draw in fewshot_draws(y, object_ids, [n], draws, sample):
            if draw.skipped:
                continue
            idx, test = draw.train, draw.test
            axis = prototype_axis(name, z[idx], y[idx])
            m = decision_metrics(decide(project(z[test], axis)[:, 0]), y[test])
            acc.append(m["accuracy"])
            bal.append(m["balanced_accuracy"])
            refs = reference_figures(z[test], y[test], name, zero_shot)
            c_acc.append(refs["constant"]["accuracy"])
            c_bal.append(refs["constant"]["balanced_accuracy"])
            if "zero_shot" in refs:
                z_acc.append(refs["zero_shot"]["accuracy"])
                z_bal.append(refs["zero_shot"]["balanced_accuracy"])

        def agg(v):
            return {"mean": float(np.mean(v)), "std": float(np.std(v))} if v else None

        rows.append({"shots": n, "draws": len(acc), "accuracy": agg(acc), "balanced_accuracy": agg(bal),
                     "constant_accuracy": agg(c_acc), "constant_balanced_accuracy": agg(c_bal),
                     "zero_shot_accuracy": agg(z_acc), "zero_shot_balanced_accuracy": agg(z_bal)})
    return {"affordance": name, "crops": int(len(y)), "objects": int(len(set(oid))),
            "positive_objects": int(len({o for o, v in zip(oid, y, strict=True) if v})), "rows": rows}


def fewshot_table(curves: Sequence[dict]) -> str:
    """Markdown: accuracy / balanced accuracy per shot count, with constant guess and zero-shot."""
    lines = ["| affordance | labels | prototype axis: accuracy | balanced accuracy | constant guess: accuracy "
             "| balanced | zero-shot: accuracy | balanced |", "|---|---|---|---|---|---|---|---|"]

    def f(m):
        return "—" if m is None else f"{m['mean']:.3f} ± {m['std']:.3f}"

    for c in curves:
        for r in c["rows"]:
            lines.append(f"| {c['affordance']} | {r['shots']} | {f(r['accuracy'])} | {f(r['balanced_accuracy'])} | "
                         f"{f(r['constant_accuracy'])} | {f(r['constant_balanced_accuracy'])} | "
                         f"{f(r['zero_shot_accuracy'])} | {f(r['zero_shot_balanced_accuracy'])} |")
    return "\n".join(lines)
