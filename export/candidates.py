"""Backend × precision candidates for one encoder: build, gate, time side by side, choose.

A candidate is one fused graph run by one backend. Every candidate passes the same gate
as export's int8 always did — decision flip rate and max |Δη| against the reference (the
fp32 torch model, or the fp32 graph when no torch model is at hand) — and only a
candidate at least ``min_speedup`` × faster than onnxruntime fp32 at batch 1, on this
machine, replaces it. An OpenVINO candidate must also pass when its graph runs on
onnxruntime (the robot's default backend), so what ships is safe either way.

Names: onnxruntime candidates keep the graph's name (``fp32``, ``int8`` = dynamic
MatMul-only, ``int8-pc`` = the same with per-channel weights, ``int8-mixed`` = dynamic except
the blocks a per-block scan found sensitive (export/sensitivity.py), ``int8-static`` = QDQ
per-channel, ``int8-nncf``); OpenVINO ones are
``openvino:<graph>`` plus ``openvino:bf16`` (the fp32 graph, encoder computed in bf16).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import onnx

from a4d_edge.errors import UserInputError
from a4d_edge.runtime import backend_openvino
from a4d_edge.runtime.engine import BACKENDS, InferenceEngine

from .verify import ParityReport

log = logging.getLogger(__name__)

BASELINE = "fp32"
ORT, OV = "onnxruntime", "openvino"
DYNAMIC = ("int8", "int8-pc", "int8-mixed")  # onnxruntime's dynamic-quantisation kernels: no OpenVINO twin


@dataclass
class Candidate:
    name: str
    backend: str
    graph: str     # which graph it runs (a key of the graphs dict)
    blob: bytes
    note: str = ""

    @property
    def bf16(self) -> bool:
        return self.name == f"{OV}:bf16"

    @property
    def reduced(self) -> bool:
        """Computes below fp32 (an int8 graph, or bf16)."""
        return self.graph != BASELINE or self.bf16


@dataclass
class Limits:
    max_flip_rate: float = 0.01
    max_prob_drift: float = 0.05
    min_speedup: float = 1.05


@dataclass
class Decision:
    chosen: str
    backend: str
    lines: list[str] = field(default_factory=list)   # one per candidate: speed, gate, verdict
    why: str = ""

    def to_dict(self) -> dict:
        return {"chosen": self.chosen, "backend": self.backend, "why": self.why, "candidates": self.lines}


def resolve_backends(requested: Sequence[str] | str = "auto") -> tuple[str, ...]:
    """``auto``: every backend installed here; otherwise the list asked for (refused if not installed)."""
    if requested == "auto" or list(requested) == ["auto"]:
        return (ORT, OV) if backend_openvino.available() else (ORT,)
    out = tuple(dict.fromkeys(requested))
    bad = [b for b in out if b not in BACKENDS]
    if bad:
        raise UserInputError(f"unknown backend(s) {bad}; known: {', '.join(BACKENDS)}")
    if OV in out and not backend_openvino.available():
        raise UserInputError("backend 'openvino' is not installed here: pip install 'a4d-edge[openvino]'")
    if ORT not in out:  # the reference graph and the robot's default always run on onnxruntime
        out = (ORT, *out)
    return out


def _nncf_available() -> bool:
    try:
        import nncf  # noqa: F401
    except ImportError:
        return False
    return True


def build_graphs(encoder: onnx.ModelProto, wrap: Callable[[onnx.ModelProto, str], bytes], *, int8: str,
                 conv_share: float, calib_pixels: np.ndarray | None, backends: Sequence[str],
                 score: Callable[[onnx.ModelProto], ParityReport] | None = None, limits: Limits | None = None,
                 sensitivity_out: list | None = None,
                 baseline: bytes | None = None) -> tuple[dict[str, bytes], dict[str, str]]:
    """The graphs worth trying for this encoder, and a note for each one tried or skipped.

    ``wrap(encoder, precision)`` fuses an encoder with the head (bytes). ``conv_share`` is the
    Conv share of the encoder's FLOPs: static QDQ over every op is for convolutional encoders,
    static MatMul-only and the per-block scan for transformers. Static and NNCF int8 need
    ``calib_pixels`` (normalised crops of the dataset's ``calib`` split); the scan and the mixed
    graph need ``score`` (an int8 encoder → its parity on those crops, export/sensitivity.py),
    and append the scan's rows to ``sensitivity_out``. ``baseline``: ``wrap(encoder, "fp32")`` when
    the caller has made it already (the score's reference), so it is not serialised twice.
    """
    from . import sensitivity
    from .compact import expand_fp16
    from .quantize import quantize_encoder_dynamic, quantize_encoder_nncf, quantize_encoder_static

    graphs = {BASELINE: wrap(encoder, "fp32") if baseline is None else baseline}
    notes = {BASELINE: "the exported encoder"}
    if int8 == "off":
        notes["int8"] = "not built (--int8 off)"
        return graphs, notes
    plain = expand_fp16(encoder)  # quantisers must see the weights where a Conv or MatMul reads them
    full_int8 = quantize_encoder_dynamic(plain)
    graphs["int8"] = wrap(full_int8, "int8")
    notes["int8"] = "dynamic, MatMul-only"
    transformer = conv_share < 0.5
    if transformer:
        graphs["int8-pc"] = wrap(quantize_encoder_dynamic(plain, per_channel=True), "int8")
        notes["int8-pc"] = "dynamic, MatMul-only, per-channel weights"
    if calib_pixels is None or not len(calib_pixels):
        notes["int8-static"] = notes["int8-nncf"] = "not built: no calibration dataset (--calib-dataset)"
        if transformer:
            notes["int8-mixed"] = "not built: no calibration dataset (--calib-dataset)"
        return graphs, notes
    n = len(calib_pixels)
    if not transformer:
        graphs["int8-static"] = wrap(quantize_encoder_static(plain, calib_pixels), "int8")
        notes["int8-static"] = f"static QDQ, per-channel int8 weights, uint8 activations, MinMax over {n} calib crops"
    else:
        graphs["int8-static"] = wrap(quantize_encoder_static(plain, calib_pixels, op_types=("MatMul",)), "int8")
        notes["int8-static"] = (f"static QDQ MatMul-only, per-channel int8 weights, uint8 activations, MinMax over "
                                f"{n} calib crops")
        if score is None:
            notes["int8-mixed"] = "not built: nothing to score blocks with"
        else:
            lim = limits or Limits()
            groups = sensitivity.matmul_groups(plain)
            rows = sensitivity.scan(plain, score, groups)
            if sensitivity_out is not None:
                sensitivity_out.extend(rows)
            graph, kept, p = sensitivity.mixed(plain, score, rows, groups, lim.max_flip_rate, lim.max_prob_drift,
                                               full=full_int8)
            if not kept:
                notes["int8-mixed"] = "not built: every block in int8 already passes on the calib crops (= int8)"
            else:
                graphs["int8-mixed"] = wrap(graph, "int8")
                notes["int8-mixed"] = (f"dynamic int8 except {', '.join(kept)} (the most sensitive on {n} calib "
                                       f"crops; there {p.decision_flips}/{p.decisions} flips, max |Δη| "
                                       f"{p.max_abs_prob:.4f})")
    if OV not in backends:
        notes["int8-nncf"] = "not built: openvino not among the backends"
    elif not _nncf_available():
        notes["int8-nncf"] = "not built: nncf is not installed (pip install 'a4d-edge[openvino]')"
    else:
        graphs["int8-nncf"] = wrap(quantize_encoder_nncf(plain, calib_pixels, transformer=transformer), "int8")
        notes["int8-nncf"] = (f"NNCF post-training quantisation ({'transformer' if transformer else 'CNN'} preset, "
                              f"{n} calib crops)")
    return graphs, notes


def candidates(graphs: dict[str, bytes], backends: Sequence[str], notes: dict[str, str] | None = None,
               bf16: bool | None = None) -> list[Candidate]:
    """Every (backend, graph) pair worth running; ``bf16`` None = if this CPU has it."""
    from .surgery import with_precision

    notes = notes or {}
    out = [Candidate(k, ORT, k, b, notes.get(k, "")) for k, b in graphs.items()]
    if OV in backends:
        for k, b in graphs.items():
            if k in DYNAMIC:  # dynamic quantisation is an onnxruntime kernel; OpenVINO has its own int8 (NNCF)
                continue
            out.append(Candidate(f"{OV}:{k}", OV, k, b, notes.get(k, "")))
        if bf16 is None:
            bf16 = backend_openvino.cpu_has_bf16()
        if bf16:
            out.append(Candidate(f"{OV}:bf16", OV, BASELINE, with_precision(graphs[BASELINE], "bf16"),
                                 "the fp32 graph, encoder in bf16, head in f32"))
        else:
            log.info("openvino:bf16 skipped: this CPU has no native bf16")
    return out


def engines(cands: Sequence[Candidate], threads: int) -> dict[str, InferenceEngine]:
    return {c.name: InferenceEngine(c.blob, threads=threads, backend=c.backend) for c in cands}


def passes(p: ParityReport, limits: Limits) -> bool:
    return p.flip_rate <= limits.max_flip_rate and p.max_abs_prob <= limits.max_prob_drift


def choose(cands: Sequence[Candidate], parity: dict[str, ParityReport], timing: dict[str, dict],
           limits: Limits, int8: str = "auto") -> Decision:
    """The fastest candidate within the gate (``int8="force"``: the fastest reduced one, gate or not)."""
    by_name = {c.name: c for c in cands}
    base_ms = timing[BASELINE]["median_ms"]
    lines, ok = [], []
    for c in cands:
        p, t = parity[c.name], timing[c.name]
        speed = base_ms / t["median_ms"]
        gate_ok = c.name == BASELINE or passes(p, limits)
        # the same graph on onnxruntime (a bf16 candidate's graph is the fp32 one)
        twin_ok = c.backend == ORT or c.graph == BASELINE or passes(parity[c.graph], limits)
        fast_ok = c.name == BASELINE or speed >= limits.min_speedup
        verdict = ("reference" if c.name == BASELINE else "eligible" if gate_ok and twin_ok and fast_ok else
                   "fails the gate" if not gate_ok else f"its graph fails the gate on {ORT}" if not twin_ok else
                   f"not ≥ {limits.min_speedup}× faster")
        lines.append(f"{c.name}: {t['median_ms']:.2f} ms = {speed:.2f}× {ORT} fp32 at batch 1; flip rate "
                     f"{p.flip_rate:.4f} ({p.decision_flips}/{p.decisions}, limit {limits.max_flip_rate}); max |Δη| "
                     f"{p.max_abs_prob:.4f} (limit {limits.max_prob_drift}; p99 {p.p99_abs_prob:.4f}) → {verdict}")
        if verdict == "eligible":
            ok.append(c.name)
    if int8 == "force":
        forced = [c.name for c in cands if c.reduced]
        if forced:
            best = min(forced, key=lambda k: timing[k]["median_ms"])
            return Decision(best, by_name[best].backend, lines, f"{best} forced (--int8 force), gate or not")
    if not ok:
        return Decision(BASELINE, ORT, lines, f"{ORT} fp32: no other candidate is within the gate and "
                                               f"≥ {limits.min_speedup}× faster here")
    best = min(ok, key=lambda k: timing[k]["median_ms"])
    c = by_name[best]
    return Decision(best, c.backend, lines,
                    f"{best}: {base_ms / timing[best]['median_ms']:.2f}× {ORT} fp32 at batch 1 and within the gate "
                    f"(flip rate {parity[best].flip_rate:.4f}, max |Δη| {parity[best].max_abs_prob:.4f})"
                    + (f"; run it with backend = \"{OV}\"" if c.backend == OV else ""))
