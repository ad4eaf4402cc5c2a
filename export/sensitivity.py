"""Which blocks of an encoder int8 hurts, and a mixed-precision graph that keeps them float.

Dynamic int8 of every MatMul can move η past the gate on a transformer even when most blocks
are harmless. The scan quantises one block at a time (all other MatMuls float) and scores each
graph on the dataset's ``calib`` crops against the float graph; the mixed candidate then keeps
the most sensitive blocks float, one more at a time, until it passes the gate's limits on those
crops. The gate itself runs on other crops (the verification set), so the choice is not tuned
on what judges it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import onnx

from .verify import ParityReport

log = logging.getLogger(__name__)

# a block index in exported node names: /visual/transformer/resblocks.7/mlp/c_fc/MatMul, /blocks.3/…, /layers.2/…
_BLOCK = re.compile(r"(?:resblocks|blocks|layers?|stages?)[./_](\d+)")
OUTSIDE = "outside blocks"


def matmul_groups(encoder: onnx.ModelProto) -> dict[str, list[str]]:
    """MatMul node names by block (in block order), the rest under ``OUTSIDE``; nodes without a name are skipped."""
    groups: dict[str, list[str]] = {}
    for n in encoder.graph.node:
        if n.op_type != "MatMul" or not n.name:
            continue
        m = _BLOCK.search(n.name)
        groups.setdefault(f"block {int(m.group(1))}" if m else OUTSIDE, []).append(n.name)
    return {k: groups[k] for k in sorted(groups, key=block_order)}


def block_order(group: str) -> tuple[bool, int]:
    """Blocks by index, ``OUTSIDE`` last."""
    return (group == OUTSIDE, int(group.split()[1]) if group != OUTSIDE else 0)


@dataclass
class Sensitivity:
    group: str
    matmuls: int
    flips: int
    decisions: int
    max_abs_prob: float
    p99_abs_prob: float

    @property
    def flip_rate(self) -> float:
        return self.flips / max(1, self.decisions)

    def to_dict(self) -> dict:
        return {**asdict(self), "flip_rate": self.flip_rate}


Score = Callable[[onnx.ModelProto], ParityReport]  # an int8 encoder → its parity on the calib crops


def scan(plain: onnx.ModelProto, score: Score, groups: dict[str, list[str]] | None = None) -> list[Sensitivity]:
    """One graph per block with only that block's MatMuls in int8, scored; most sensitive first."""
    from .quantize import quantize_encoder_dynamic

    groups = groups if groups is not None else matmul_groups(plain)
    rows = []
    for name, nodes in groups.items():
        p = score(quantize_encoder_dynamic(plain, only=tuple(nodes)))
        rows.append(Sensitivity(name, len(nodes), p.decision_flips, p.decisions, p.max_abs_prob, p.p99_abs_prob))
        log.info("sensitivity %s (%d MatMuls): %d/%d flips, max |Δη| %.4f", name, len(nodes), p.decision_flips,
                 p.decisions, p.max_abs_prob)
    return sorted(rows, key=lambda r: (r.flips, r.max_abs_prob), reverse=True)


def mixed(plain: onnx.ModelProto, score: Score, rows: list[Sensitivity], groups: dict[str, list[str]],
          max_flip_rate: float, max_prob_drift: float, max_float: int | None = None,
          full: onnx.ModelProto | None = None) -> tuple[onnx.ModelProto, list[str], ParityReport]:
    """int8 except the most sensitive blocks, kept float one more at a time until the calib crops pass
    (at most ``max_float`` blocks, default half); the last graph tried, the blocks kept float, its parity.
    ``full``: ``plain`` already quantised whole (the ``int8`` candidate), so it is not quantised again."""
    from .quantize import quantize_encoder_dynamic

    limit = max_float if max_float is not None else max(1, len(rows) // 2)
    kept: list[str] = []
    graph = full if full is not None else quantize_encoder_dynamic(plain)
    p = score(graph)
    for r in rows[:limit]:
        if p.flip_rate <= max_flip_rate and p.max_abs_prob <= max_prob_drift:
            break
        kept.append(r.group)
        graph = quantize_encoder_dynamic(plain, exclude=tuple(n for g in kept for n in groups[g]))
        p = score(graph)
        log.info("mixed precision, float %s: %d/%d flips, max |Δη| %.4f on calib", ", ".join(kept),
                 p.decision_flips, p.decisions, p.max_abs_prob)
    return graph, kept, p


def format_sensitivity(rows: list[Sensitivity]) -> str:
    head = f"{'int8 only in':<16} {'MatMuls':>7} {'flips':>11} {'max |Δη|':>9} {'p99 |Δη|':>9}"
    lines = [head, "-" * len(head)]
    for r in sorted(rows, key=lambda r: block_order(r.group)):
        lines.append(f"{r.group:<16} {r.matmuls:>7} {f'{r.flips}/{r.decisions}':>11} {r.max_abs_prob:>9.4f} "
                     f"{r.p99_abs_prob:>9.4f}")
    return "\n".join(lines)


def plot_sensitivity(rows: list[Sensitivity], path: str | Path, title: str = "",
                     max_prob_drift: float | None = None) -> None:
    """max |Δη| and flip rate per block quantised alone (matplotlib, the train extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = sorted(rows, key=lambda r: block_order(r.group))
    labels = [r.group.replace("block ", "") if r.group != OUTSIDE else "other" for r in rows]
    fig, ax = plt.subplots(figsize=(max(6.0, 0.45 * len(rows) + 2), 4.2))
    ax.bar(range(len(rows)), [r.max_abs_prob for r in rows], color="tab:blue", label="max |Δη|")
    ax.bar(range(len(rows)), [r.p99_abs_prob for r in rows], color="tab:cyan", label="p99 |Δη|")
    if max_prob_drift is not None:
        ax.axhline(max_prob_drift, color="tab:red", linestyle="--", label=f"gate max |Δη| {max_prob_drift}")
    ax.set_xticks(range(len(rows)), labels)
    ax.set_xlabel("block quantised to int8 alone")
    ax.set_ylabel("|Δη| against the float graph (calib crops)")
    ax2 = ax.twinx()
    ax2.plot(range(len(rows)), [r.flip_rate for r in rows], color="tab:orange", marker="o", label="flip rate")
    ax2.set_ylabel("decision flip rate")
    ax2.set_ylim(bottom=0)
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper right")
    ax.set_title(title or "int8 sensitivity per block")
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


def calib_score(wrap: Callable[[onnx.ModelProto, str], bytes], reference: bytes, images, head,
                tau: float, threads: int = 2) -> Score:
    """A :data:`Score` on uint8 ``images``: each int8 encoder fused with the head (``wrap``) against
    ``reference``, the float graph fused the same way (the one export ships as ``fp32``), both on
    onnxruntime (the reference is run once, on the first call: a CNN, which is never scanned, pays nothing)."""
    import numpy as np

    from a4d_edge import method as m
    from a4d_edge.runtime.engine import InferenceEngine

    from .verify import verify_against

    def embed(engine) -> np.ndarray:
        return np.concatenate([engine.run(images[i:i + 16], head, tau)["embedding"] for i in range(0, len(images), 16)])

    ref: list = []

    def score(encoder: onnx.ModelProto) -> ParityReport:
        if not ref:
            ref.append(m.predict(embed(InferenceEngine(reference, threads=threads)), head.axes,
                                 head.tables, tau))
        return verify_against(InferenceEngine(wrap(encoder, "int8"), threads=threads), images, ref[0], head, tau)

    return score
