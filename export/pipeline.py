"""``a4d-edge export``: fused graph, candidate precisions and backends, parity proof, report.

The encoder is reparameterised first where it has train-time branches (export/reparam.py).
A reduced-precision or other-backend candidate (export/candidates.py) replaces onnxruntime
fp32 only when it is faster on *this* machine and its decision flips and η drift against
the fp32 torch reference stay within the printed limits; otherwise fp32 ships and the
report says why.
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
from a4d_edge.runtime.engine import Head

from .encoder import export_encoder
from .graph import build_fused
from .timing import interleaved
from .verify import ParityReport, verify_against

log = logging.getLogger(__name__)


@dataclass
class ExportOptions:
    out: str = "out/export"
    int8: str = "auto"          # auto: keep when it wins and passes the gate | off | force
    tau: float = 0.1
    verify_images: int = 32
    threads: int = 2
    max_flip_rate: float = 0.01      # gate: decision flips / decisions vs torch fp32
    max_prob_drift: float = 0.05     # gate: max |Δη|
    min_speedup: float = 1.05        # a candidate must be at least this much faster at batch 1
    timing_repeats: int = 15
    weights_fp16: bool = False       # round encoder weights to fp16 and store them so (half the file)
    backends: tuple[str, ...] | str = "auto"   # auto: every backend installed here
    reparameterize: bool = True      # fold train-time branches (MobileCLIP) before export

    def __post_init__(self):
        if self.int8 not in ("auto", "off", "force"):
            raise UserInputError(f"int8 must be auto, off or force, got {self.int8!r}")


def export_fused(bb, axes: AxisSet, tables: CalibrationTables, opts: ExportOptions, images: np.ndarray,
                 bundle_version: int = 0, bundle_id: str = "", calib: np.ndarray | None = None,
                 dedup_set: tuple[np.ndarray, list[str]] | None = None) -> dict:
    """Export, verify and pick backend and precision; returns (and writes) the report.

    ``images`` (uint8 crops) prove parity; ``calib`` (uint8 crops of the dataset's ``calib``
    split) calibrates static and NNCF int8, which are not built without it. ``dedup_set``
    (uint8 crops and their object ids) measures the chosen graph's same-object and
    different-object cosines; the threshold they validate goes into its metadata
    (``a4d.dedup_cosine``, export/dedup.py) and the figures into the report's ``dedup``.
    """
    import torch

    from a4d_edge import method as m
    from a4d_edge.preprocess import normalize
    from a4d_edge.train.trainer import image_embeddings

    from . import candidates as cand
    from .flops import graph_flops
    from .quantize import encoder_input_name
    from .reparam import reparameterizable
    from .sensitivity import calib_score

    torch.set_num_threads(opts.threads)
    backends = cand.resolve_backends(opts.backends)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    rounding = None
    if opts.weights_fp16:
        from .compact import round_weights_to_fp16
        from .verify import compare

        before = m.predict(image_embeddings(bb, images), axes, tables, opts.tau)
        round_weights_to_fp16(bb.model.visual)
        after = m.predict(image_embeddings(bb, images), axes, tables, opts.tau)
        rounding = compare({"embedding": after.embedding, "lambda": after.lam, "prob": after.prob,
                            "label": after.label, "uncertain": after.uncertain}, before).to_dict()
        log.info("fp16 weight rounding: %d decision flips of %d, max |Δη| %.2e", rounding["decision_flips"],
                 rounding["decisions"], rounding["max_abs_prob"])
    fp = bb.encoder_fingerprint()  # of the trained (unfolded) weights: what bundles are checked against
    folded = reparameterizable(bb.model.visual) if opts.reparameterize else 0
    enc = export_encoder(bb.model, bb.preprocess.size, reparameterize=opts.reparameterize)
    flops = graph_flops(enc, {encoder_input_name(enc): normalize(images[:1], bb.preprocess)})
    if opts.weights_fp16:
        from .compact import store_fp16

        enc = store_fp16(enc)
    common = dict(fingerprint=fp, tau_default=opts.tau, bundle_version=bundle_version, bundle_id=bundle_id)

    def wrap(e: onnx.ModelProto, precision: str) -> bytes:
        data: bytes = build_fused(e, bb.preprocess, axes, tables, precision=precision, **common).SerializeToString()
        return data

    calib_px = normalize(calib, bb.preprocess) if calib is not None and len(calib) else None
    head = Head(axes, tables)
    limits = cand.Limits(opts.max_flip_rate, opts.max_prob_drift, opts.min_speedup)
    fp32 = wrap(enc, "fp32")  # the baseline candidate and the int8 scan's reference: serialised once
    score = None if calib_px is None else calib_score(wrap, fp32, calib, head, opts.tau, opts.threads)
    scanned: list = []
    graphs, notes = cand.build_graphs(enc, wrap, int8=opts.int8, conv_share=flops["conv_share"],
                                      calib_pixels=calib_px, backends=backends, score=score, limits=limits,
                                      sensitivity_out=scanned, baseline=fp32)
    cands = cand.candidates(graphs, backends, notes)
    engines = cand.engines(cands, opts.threads)
    ref = m.predict(image_embeddings(bb, images), axes, tables, opts.tau)
    parity: dict[str, ParityReport] = {k: verify_against(e, images, ref, head, opts.tau) for k, e in engines.items()}
    for k, p in parity.items():
        log.info(p.line(k))
    if parity["fp32"].decision_flips:
        raise RuntimeError(f"fp32 graph disagrees with the reference on {parity['fp32'].decision_flips} decisions: "
                           + parity["fp32"].line("fp32"))
    one = images[:1]
    timing = interleaved({k: (lambda e=e: e.run(one, head, opts.tau)) for k, e in engines.items()},
                         repeats=opts.timing_repeats)
    decision = cand.choose(cands, parity, timing, limits, opts.int8)
    chosen = next(c for c in cands if c.name == decision.chosen)
    dedup = None
    if dedup_set is not None:  # on the graph that ships, batch by batch
        from .dedup import measure, with_threshold

        eng, crops = engines[decision.chosen], dedup_set[0]
        emb = np.concatenate([eng.run(crops[i:i + 16], head, opts.tau)["embedding"] for i in range(0, len(crops), 16)])
        dedup = measure(emb, list(dedup_set[1]))
        log.info("dedup: %s", f"cosine {dedup['threshold']} (same-object pairs caught {dedup['same_pairs_caught']})"
                 if dedup["threshold"] is not None else f"no threshold stored: {dedup['why']}")
    atomic_write_bytes(out / "model.onnx", chosen.blob if dedup is None else with_threshold(chosen.blob,
                                                                                             dedup["threshold"]))
    if chosen.graph != "fp32":  # an int8 graph ships: keep the fp32 one beside it
        atomic_write_bytes(out / "model.fp32.onnx", graphs["fp32"])
    reduced = [ln for c, ln in zip(cands, decision.lines, strict=True) if c.reduced]
    report = {
        "arch": bb.spec.arch, "encoder_fingerprint": fp, "embedding_dim": bb.embed_dim,
        "preprocess": bb.preprocess.to_dict(), "affordances": list(axes.names), "threads": opts.threads,
        "reparameterized_blocks": folded,
        "parity": {k: v.to_dict() for k, v in parity.items()}, "timing_batch1": timing,
        "chosen": decision.chosen, "backend": decision.backend, "decision": decision.to_dict(),
        "int8_decision": "; ".join(reduced) if reduced else notes.get("int8", "no reduced-precision candidate"),
        "candidates": {c.name: {"backend": c.backend, "graph": c.graph, "note": c.note} for c in cands},
        "graph_notes": notes, "backends": list(backends), "options": asdict(opts),
        "size_bytes": {k: len(b) for k, b in graphs.items()},
        "gflops_per_image": flops["gflops"], "gflops_by_op": flops["by_op"],
        "weight_bytes": candidate_weight_bytes(cands, graphs),
        "calibration_crops": 0 if calib_px is None else len(calib_px),
        "fp16_weight_rounding": rounding,
        "weights_stored_fp16": stored_fp16_fraction(onnx.load_from_string(graphs["fp32"])),
        "dedup": dedup,
        "int8_sensitivity": [r.to_dict() for r in scanned],
    }
    atomic_write_text(out / "export_report.json", json.dumps(report, indent=2))
    log.info("wrote %s (%s): %s", out / "model.onnx", decision.chosen, decision.why)
    return report


def candidate_weight_bytes(cands, graphs: dict[str, bytes]) -> dict[str, int]:
    """Weight bytes each candidate reads per inference (export/flops.py), each graph parsed once."""
    from .flops import weight_bytes

    out: dict[str, int] = {}
    for key, blob in graphs.items():
        model = onnx.load_from_string(blob)
        for c in cands:
            if c.graph == key:
                out[c.name] = weight_bytes(model, 2.0 if c.bf16 else 4.0)
    return out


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
