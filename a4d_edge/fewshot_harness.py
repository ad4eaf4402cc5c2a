"""The few-shot harness: draw labelled objects, learn from them, score on every crop of the objects not drawn.

One protocol behind every few-shot figure (``a4d-edge fewshot``, ``a4d-edge probe``, the
acquisition section of ``a4d-edge eval report``): for each shot count and draw, a sampler
picks the labelled crops (one per object, stratified by label), the test set is every crop
of the objects not drawn (an object never sits on both sides), a draw the figures could
not be read from is skipped with the reason, and the references — the best constant guess
and the zero-shot axis — are scored on the very same test crops
(``a4d_edge.metrics``). The callers choose the sampler and the learners.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from a4d_edge.method import AxisSet, decide, project
from a4d_edge.metrics import constant_guess, decision_metrics

# A sampler: (shot count, draw) → the indices of the labelled crops of that draw.
Sampler = Callable[[int, int], np.ndarray]

ONE_CLASS = "one_class"            # the draw lacks a class, or no crop is left to test on
FEW_TEST_OBJECTS = "few_test_objects"  # too few objects (of a class, or in all) left to test on


@dataclass(frozen=True)
class FewShotDraw:
    """One draw: the labelled crops it learns from and every crop of the objects it did not draw."""

    shots: int
    draw: int
    train: np.ndarray            # indices of the drawn crops
    test: np.ndarray             # indices of every crop of the objects not drawn
    skipped: str | None = None   # ONE_CLASS or FEW_TEST_OBJECTS: not measured
    test_objects: tuple[int, int] = (0, 0)  # (negative, positive) objects left to test on


def fewshot_draws(labels: np.ndarray, object_ids: Sequence[str], shots: Sequence[int], draws: int,
                  sample: Sampler, *, min_objects_per_class: int = 0, min_objects: int = 0) -> Iterator[FewShotDraw]:
    """Every (shot count, draw) in order, each with its train and test indices or why it is skipped.

    Skipped: a draw without both classes or without a crop left (``ONE_CLASS``); fewer than
    ``min_objects_per_class`` objects of a class, or ``min_objects`` objects in all, left to
    test on (``FEW_TEST_OBJECTS``).
    """
    y = np.asarray(labels).astype(np.int64).ravel()
    oid = np.asarray([str(o) for o in object_ids], dtype=object)
    for n in shots:
        for d in range(draws):
            train = np.asarray(sample(n, d), dtype=np.int64)
            test = np.flatnonzero(~np.isin(oid, oid[train]))
            left = tuple(len({o for o, c in zip(oid[test], y[test], strict=True) if c == k}) for k in (0, 1))
            skipped = None
            if len(set(y[train].tolist())) < 2 or not test.size:
                skipped = ONE_CLASS
            elif min(left) < min_objects_per_class or len(set(oid[test])) < min_objects:
                skipped = FEW_TEST_OBJECTS
            yield FewShotDraw(n, d, train, test, skipped, (left[0], left[1]))


def reference_figures(embeddings: np.ndarray, labels: np.ndarray, name: str,
                      zero_shot: AxisSet | None = None) -> dict[str, dict]:
    """What a few-shot axis is read against on the same crops: the constant guess, and the zero-shot axis."""
    refs = {"constant": constant_guess(labels)}
    if zero_shot is not None and name in zero_shot.names:
        lam = project(embeddings, zero_shot)[:, zero_shot.names.index(name)]
        refs["zero_shot"] = decision_metrics(decide(lam), labels)
    return refs
