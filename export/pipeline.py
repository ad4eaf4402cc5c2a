"""``a4d-edge export``: fused graph, optional int8, parity proof, report.

int8 is kept only when it is faster on *this* machine and its decision flips and η
drift against the fp32 torch reference stay within the printed limits; otherwise the
fp32 graph ships and the report says why.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnx

from a4d_edge.errors import UserInputError
from a4d_edge.fsutil import atomic_write_bytes, atomic_write_text
from a4d_edge.method import AxisSet, CalibrationTables
from a4d_edge.runtime.engine import Head, InferenceEngine

from .encoder import export_encoder
from .graph import build_fused
from .timing import interleaved
from .verify import ParityReport, verify_graph

log = logging.getLogger(__name__)


@dataclass
class ExportOptions:
    out: str = "out/export"
    int8: str = "auto"          # auto: keep when it wins and passes the gate | off | force
    tau: float = 0.1
    verify_images: int = 32
    threads: int = 2
    max_flip_rate: float = 0.01      # int8 gate: decision flips / decisions vs torch fp32
    max_prob_drift: float = 0.05     # int8 gate: max |Δη|
    min_speedup: float = 1.05        # int8 must be at least this much faster at batch 1
    timing_repeats: int = 15
    weights_fp16: bool = False       # round encoder weights to fp16 and store them so (half the file)

    def __post_init__(self):
        if self.int8 not in ("auto", "off", "force"):
            raise UserInputError(f"int8 must be auto, off or force, got {self.int8!r}")


def export_fused(bb, axes: AxisSet, tables: CalibrationTables, opts: ExportOptions, images: np.ndarray,
                 bundle_version: int = 0, bundle_id: str = "") -> dict:
    """Export, verify and pick the precision; returns (and writes) the report."""
    import torch

    from a4d_edge.train.trainer import image_embeddings

    torch.set_num_threads(opts.threads)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    rounding = None
    if opts.weights_fp16:
        from a4d_edge import method as m

        from .compact import round_weights_to_fp16
        from .verify import compare

        before = m.predict(image_embeddings(bb, images), axes, tables, opts.tau)
        round_weights_to_fp16(bb.model.visual)
        after = m.predict(image_embeddings(bb, images), axes, tables, opts.tau)
        rounding = compare({"embedding": after.embedding, "lambda": after.lam, "prob": after.prob,
                            "label": after.label, "uncertain": after.uncertain}, before).to_dict()
        log.info("fp16 weight rounding: %d decision flips of %d, max |Δη| %.2e", rounding["decision_flips"],
                 rounding["decisions"], rounding["max_abs_prob"])
    fp = bb.encoder_fingerprint()
    enc = export_encoder(bb.model, bb.preprocess.size)
    if opts.weights_fp16:
        from .compact import store_fp16

        enc = store_fp16(enc)
    common = dict(fingerprint=fp, tau_default=opts.tau, bundle_version=bundle_version, bundle_id=bundle_id)
    fused = {"fp32": build_fused(enc, bb.preprocess, axes, tables, precision="fp32", **common)}
    if opts.int8 != "off":
        from .quantize import quantize_encoder_dynamic

        fused["int8"] = build_fused(quantize_encoder_dynamic(enc), bb.preprocess, axes, tables, precision="int8",
                                    **common)
    blobs = {k: v.SerializeToString() for k, v in fused.items()}
    engines = {k: InferenceEngine(b, threads=opts.threads) for k, b in blobs.items()}

    def torch_features(batch):
        return image_embeddings(bb, batch)

    parity: dict[str, ParityReport] = {k: verify_graph(e, torch_features, images, axes, tables, opts.tau)
                                      for k, e in engines.items()}
    for k, p in parity.items():
        log.info(p.line(k))
    one = images[:1]
    head = Head(axes, tables)
    timing = interleaved({k: (lambda e=e: e.run(one, head, opts.tau)) for k, e in engines.items()},
                         repeats=opts.timing_repeats)
    chosen, why = "fp32", "int8 not built (--int8 off)"
    if "int8" in parity:
        p8 = parity["int8"]
        speedup = timing["fp32"]["median_ms"] / timing["int8"]["median_ms"]
        gate_ok = p8.flip_rate <= opts.max_flip_rate and p8.max_abs_prob <= opts.max_prob_drift
        fast_ok = speedup >= opts.min_speedup
        why = (f"int8 {speedup:.2f}× fp32 at batch 1 (needs ≥ {opts.min_speedup}); flip rate {p8.flip_rate:.4f} "
               f"(limit {opts.max_flip_rate}); max |Δη| {p8.max_abs_prob:.4f} (limit {opts.max_prob_drift})")
        if opts.int8 == "force" or (gate_ok and fast_ok):
            chosen = "int8"
    if parity["fp32"].decision_flips:
        raise RuntimeError(f"fp32 graph disagrees with the reference on {parity['fp32'].decision_flips} decisions: "
                           + parity["fp32"].line("fp32"))
    atomic_write_bytes(out / "model.onnx", blobs[chosen])
    if chosen != "fp32":
        atomic_write_bytes(out / "model.fp32.onnx", blobs["fp32"])
    report = {
        "arch": bb.spec.arch, "encoder_fingerprint": fp, "embedding_dim": bb.embed_dim,
        "preprocess": bb.preprocess.to_dict(), "affordances": list(axes.names), "threads": opts.threads,
        "parity": {k: v.to_dict() for k, v in parity.items()}, "timing_batch1": timing,
        "chosen": chosen, "int8_decision": why, "options": asdict(opts),
        "size_bytes": {k: len(b) for k, b in blobs.items()},
        "fp16_weight_rounding": rounding,
        "weights_stored_fp16": stored_fp16_fraction(fused[chosen]),
    }
    atomic_write_text(out / "export_report.json", json.dumps(report, indent=2))
    log.info("wrote %s (%s): %s", out / "model.onnx", chosen, why)
    return report


def stored_fp16_fraction(model: onnx.ModelProto) -> float:
    """Share of the graph's float weights stored as fp16 (BatchNorm folded into a Conv by the
    exporter is no longer fp16-exact, so it stays float32)."""
    from onnx import TensorProto

    n16 = n_all = 0
    for t in model.graph.initializer:
        if t.data_type in (TensorProto.FLOAT, TensorProto.FLOAT16):
            n = int(np.prod(t.dims)) if t.dims else 1
            n_all += n
            n16 += n if t.data_type == TensorProto.FLOAT16 else 0
    return n16 / max(1, n_all)


def load_graph(path) -> onnx.ModelProto:
    return onnx.load(str(path))
