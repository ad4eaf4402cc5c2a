"""Labelled crops of one affordance and the object-level splits every learner and measurement uses.

Crops of one object are not independent, so every split, fold and draw here works on
objects: the same object never sits on both sides. Deterministic in the seed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.method import l2_normalize

F32 = np.float32

@dataclass
class LabelledSet:
    """One affordance's labelled crops: unit-norm embeddings [N, D], labels [N] in {0, 1}, object ids.

    Object ids matter because crops of one object are not independent: splits and folds
    never put the same object on both sides.
    """

    embeddings: np.ndarray
    labels: np.ndarray
    object_ids: list[str]

    def __post_init__(self) -> None:
        z = np.asarray(self.embeddings, dtype=F32)
        if z.ndim != 2:
            raise UserInputError(f"embeddings must be [N, D], got shape {z.shape}")
        y = np.asarray(self.labels).ravel()
        if y.size and not np.isin(y, (0, 1)).all():
            raise UserInputError("labels must be 0 or 1")
        ids = [str(o) for o in self.object_ids]
        if not (len(z) == len(y) == len(ids)):
            raise UserInputError(f"{len(z)} embeddings, {len(y)} labels and {len(ids)} object ids")
        if not np.isfinite(z).all():
            raise UserInputError("embeddings contain NaN or infinity")
        self.embeddings = l2_normalize(z) if len(z) else z
        self.labels = y.astype(np.int64)
        self.object_ids = ids

    @property
    def n(self) -> int:
        return len(self.labels)

    @property
    def n_pos(self) -> int:
        return int(self.labels.sum())

    @property
    def n_neg(self) -> int:
        return self.n - self.n_pos

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def subset(self, idx: np.ndarray | Sequence[int]) -> LabelledSet:
        idx = np.asarray(idx, dtype=np.int64)
        return LabelledSet(self.embeddings[idx], self.labels[idx], [self.object_ids[i] for i in idx])

    def concat(self, other: LabelledSet) -> LabelledSet:
        return LabelledSet(np.concatenate([self.embeddings, other.embeddings]),
                           np.concatenate([self.labels, other.labels]), self.object_ids + other.object_ids)


# What the peer hands over: every affordance's labelled crops (the new one, and the earlier
# ones for replay and for the gate's forgetting check).
Examples = Mapping[str, LabelledSet]


def labelled_sets(embeddings: np.ndarray, labels: np.ndarray, object_ids: Sequence[str],
                  names: Sequence[str]) -> dict[str, LabelledSet]:
    """Per-affordance sets from one label matrix [N, K] (−1 = not labelled for that affordance)."""
    y = np.asarray(labels)
    if y.ndim != 2 or y.shape[1] != len(names) or y.shape[0] != len(embeddings):
        raise UserInputError(f"labels must be [N={len(embeddings)}, K={len(names)}], got {y.shape}")
    out = {}
    for k, n in enumerate(names):
        m = y[:, k] >= 0
        ids = [o for o, keep in zip(object_ids, m, strict=True) if keep]
        out[n] = LabelledSet(np.asarray(embeddings)[m], y[m, k], ids)
    return out


def _object_labels(labels: np.ndarray, object_ids: Sequence[str]) -> dict[str, int]:
    """Each object's label for stratifying: the majority of its crops (ties count as 1)."""
    tally: dict[str, list[int]] = {}
    for y, o in zip(labels, object_ids, strict=True):
        tally.setdefault(str(o), [0, 0])[int(y)] += 1
    return {o: int(c[1] >= c[0]) for o, c in tally.items()}


def stratified_split(labels: np.ndarray, object_ids: Sequence[str], held_out_fraction: float,
                     seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, held-out) sample indices: split by object, stratified by label.

    In each class, ``round(fraction · objects)`` objects are held out, at least one and at
    most all but one when the class has two or more objects (a class with one object stays
    in training). Deterministic in ``seed``.
    """
    if not 0.0 < held_out_fraction < 1.0:
        raise ConfigError(f"held_out_fraction must lie in (0, 1), got {held_out_fraction}")
    labels = np.asarray(labels).ravel()
    obj_label = _object_labels(labels, object_ids)
    rng = np.random.default_rng(seed)
    held_objects: set[str] = set()
    for c in (0, 1):
        objs = sorted(o for o, y in obj_label.items() if y == c)
        if len(objs) < 2:
            continue
        k = int(round(held_out_fraction * len(objs)))
        k = min(max(k, 1), len(objs) - 1)
        perm = rng.permutation(len(objs))
        held_objects.update(objs[i] for i in perm[:k])
    held = np.array([i for i, o in enumerate(object_ids) if str(o) in held_objects], dtype=np.int64)
    train = np.array([i for i, o in enumerate(object_ids) if str(o) not in held_objects], dtype=np.int64)
    return train, held


def object_folds(labels: np.ndarray, object_ids: Sequence[str], folds: int, seed: int) -> np.ndarray:
    """Fold id per sample for cross-fitting: objects dealt round-robin per class after a shuffle."""
    if folds < 2:
        raise ConfigError(f"cross-fitting needs at least 2 folds, got {folds}")
    obj_label = _object_labels(np.asarray(labels).ravel(), object_ids)
    rng = np.random.default_rng(seed)
    fold_of: dict[str, int] = {}
    start = 0
    for c in (0, 1):
        objs = sorted(o for o, y in obj_label.items() if y == c)
        for j, i in enumerate(rng.permutation(len(objs))):
            fold_of[objs[i]] = (start + j) % folds
        start = (start + len(objs)) % folds  # the next class continues where this one stopped
    return np.array([fold_of[str(o)] for o in object_ids], dtype=np.int64)


def stratified_sample(labels: np.ndarray, object_ids: Sequence[str], n: int, seed: int,
                      balance: str = "equal") -> np.ndarray:
    """Indices of ``n`` crops from ``n`` distinct objects, stratified by label.

    ``balance="equal"``: half positives, half negatives (as far as the classes allow; the
    paper's "stratified few-shot" updates). ``"proportional"``: the classes' own ratio, at
    least one of each when both exist.
    """
    if balance not in ("equal", "proportional"):
        raise ConfigError(f"balance must be 'equal' or 'proportional', got {balance!r}")
    labels = np.asarray(labels).ravel()
    rng = np.random.default_rng(seed)
    obj_label = _object_labels(labels, object_ids)
    by_obj: dict[str, list[int]] = {}
    for i, o in enumerate(object_ids):
        by_obj.setdefault(str(o), []).append(i)
    pools = {c: sorted(o for o, y in obj_label.items() if y == c) for c in (0, 1)}
    avail = {c: len(pools[c]) for c in (0, 1)}
    n = min(n, avail[0] + avail[1])
    if balance == "equal":
        want1 = min(avail[1], (n + 1) // 2)
    else:
        frac = avail[1] / max(1, avail[0] + avail[1])
        want1 = min(avail[1], max(1 if avail[1] else 0, int(round(frac * n))))
    want0 = min(avail[0], n - want1)
    want1 = min(avail[1], n - want0)
    out = []
    for c, k in ((0, want0), (1, want1)):
        for j in rng.permutation(avail[c])[:k]:
            crops = [i for i in by_obj[pools[c][j]] if labels[i] == c] or by_obj[pools[c][j]]
            out.append(crops[int(rng.integers(len(crops)))])
    return np.array(sorted(out), dtype=np.int64)
