"""Parity of the fused graph with torch + the numpy reference, measured on decisions."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from a4d_edge import method as m


@dataclass
class ParityReport:
    n_images: int
    k: int
    max_abs_embedding: float
    max_abs_lambda: float
    max_abs_prob: float
    decision_flips: int
    uncertain_flips: int
    min_decision_margin: float   # min |λ − ½| in the reference: how close the closest call was
    p99_abs_prob: float = 0.0    # the 99th percentile of |Δη|: the max is set by the steepest table segment

    @property
    def decisions(self) -> int:
        return self.n_images * self.k

    @property
    def flip_rate(self) -> float:
        return self.decision_flips / max(1, self.decisions)

    def to_dict(self) -> dict:
        return {**asdict(self), "decisions": self.decisions, "flip_rate": self.flip_rate}

    def line(self, name: str) -> str:
        return (f"{name}: {self.n_images} images × {self.k} axes | max|Δ| embedding {self.max_abs_embedding:.2e} "
                f"λ {self.max_abs_lambda:.2e} η {self.max_abs_prob:.2e} | decision flips {self.decision_flips}/"
                f"{self.decisions} uncertain flips {self.uncertain_flips} | "
                f"closest call |λ−½| {self.min_decision_margin:.2e}")


def compare(out: dict, ref: m.Prediction) -> ParityReport:
    return ParityReport(
        n_images=int(ref.lam.shape[0]), k=int(ref.lam.shape[1]),
        max_abs_embedding=float(np.max(np.abs(out["embedding"] - ref.embedding))),
        max_abs_lambda=float(np.max(np.abs(out["lambda"] - ref.lam))),
        max_abs_prob=float(np.max(np.abs(out["prob"] - ref.prob))),
        decision_flips=int(np.sum(out["label"] != ref.label)),
        uncertain_flips=int(np.sum(out["uncertain"] != ref.uncertain)),
        min_decision_margin=float(np.min(np.abs(ref.lam - 0.5))),
        p99_abs_prob=float(np.percentile(np.abs(out["prob"] - ref.prob), 99)),
    )


def verify_graph(engine, features_fn, images: np.ndarray, axes, tables, tau: float, batch: int = 16) -> ParityReport:
    """Run the graph (engine) and torch (``features_fn``: uint8 batch → raw features) on ``images``."""
    from a4d_edge.runtime.engine import Head

    head = Head(axes, tables)
    outs = [engine.run(images[i:i + batch], head, tau) for i in range(0, len(images), batch)]
    out = {k: np.concatenate([o[k] for o in outs]) for k in outs[0]}
    ref = m.predict(features_fn(images), axes, tables, tau)
    return compare(out, ref)


def verify_against(engine, images: np.ndarray, ref: m.Prediction, head, tau: float, batch: int = 16) -> ParityReport:
    """Like :func:`verify_graph` with the reference computed once (many candidates, one torch run)."""
    outs = [engine.run(images[i:i + batch], head, tau) for i in range(0, len(images), batch)]
    return compare({k: np.concatenate([o[k] for o in outs]) for k in outs[0]}, ref)
