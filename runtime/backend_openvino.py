"""The fused graph on OpenVINO (the optional extra ``a4d-edge[openvino]``), imported only when chosen.

OpenVINO's ONNX reader folds initializers that are also graph inputs into constants, so
the graph read as it is would ignore every head fed to it (docs/performance.md). This
backend therefore compiles a copy whose head tensors (``tau`` and ``HEAD_INPUTS``) are
plain inputs with symbolic K and M, and keeps the graph's built-in head beside it, fed
when a run gives none: the contract stays "any head, every run, no rebuild".

The copy is split at the encoder's output. The encoder runs at the graph's precision
(``a4d.precision`` ``bf16`` asks for bf16 where the CPU has it); the head always runs in
f32, because bf16 there moved λ by 3e-3 on the default model, on top of the encoder's own
drift. int8 graphs (QDQ from NNCF or onnxruntime's quantiser) run their int8 kernels at
either setting.

Both graph contracts run here unchanged (``a4d.fused/v2``, and v1, which clips λ before its
tables): the v1 rule, η = ``method.calibrate`` of the graph's ``lambda`` whenever a head is
fed, is applied by ``InferenceEngine.run`` after this backend's run, as after onnxruntime's.

Nothing here is imported by the lean runtime unless ``backend = "openvino"``: openvino and
onnx are imported inside the functions that need them.
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from a4d_edge import contract as C
from a4d_edge.contract import HEAD_INPUTS, OUTPUTS
from a4d_edge.errors import UserInputError

log = logging.getLogger("a4d_edge.runtime.backend_openvino")

FEEDABLE = (C.INPUT_TAU, *HEAD_INPUTS)
#: a4d.precision → OpenVINO's inference precision for the encoder
PRECISION_HINT = {"bf16": "bf16"}


def available() -> bool:
    """True if the extra is installed (openvino and onnx import)."""
    try:
        import onnx  # noqa: F401
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def cpu_has_bf16() -> bool:
    """OpenVINO's own answer: does this CPU compute in bf16 natively (AVX512_BF16 or AMX)?"""
    import openvino as ov

    caps = ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    return "BF16" in caps


def _require() -> None:
    from a4d_edge.extras import require

    for module in ("openvino", "onnx"):
        require(module, "backend 'openvino'", extra="openvino")


def _value_info(name: str, elem_type: int, shape: list[Any]) -> Any:
    from onnx import helper

    return helper.make_tensor_value_info(name, elem_type, shape)


def _subgraph_inputs(node: Any) -> set[str]:
    """Tensors a node's subgraphs (If/Loop/Scan bodies) read from the enclosing scope."""
    from onnx import AttributeProto

    used: set[str] = set()
    for a in node.attribute:
        graphs = [a.g] if a.type == AttributeProto.GRAPH else list(a.graphs) if a.type == AttributeProto.GRAPHS else []
        for g in graphs:
            inner = {o for n in g.node for o in n.output} | {i.name for i in g.input} | {t.name for t in g.initializer}
            for n in g.node:
                used |= {i for i in n.input if i and i not in inner}
                used |= _subgraph_inputs(n) - inner
    return used


def slice_graph(model: Any, inputs: list[Any], outputs: list[Any], name: str = "slice") -> Any:
    """The part of ``model`` that computes ``outputs`` from ``inputs`` (ValueInfoProtos).

    Walks back from the outputs and stops at the inputs; the initializers the kept nodes
    read come along, except those named as inputs (so they become plain inputs). Raises
    ValueError if the kept part reads a graph input that is not listed.
    """
    import onnx
    from onnx import helper

    g = model.graph
    producer = {o: i for i, n in enumerate(g.node) for o in n.output if o}
    stop = {i.name for i in inputs}
    inits = {t.name: t for t in g.initializer}
    need: set[str] = set()
    keep: set[int] = set()
    stack = [o.name for o in outputs]
    while stack:
        t = stack.pop()
        if not t or t in need or t in stop:
            continue
        need.add(t)
        idx = producer.get(t)
        if idx is None:
            continue
        if idx not in keep:
            keep.add(idx)
            node = g.node[idx]
            stack.extend(node.input)
            stack.extend(_subgraph_inputs(node))
    missing = sorted(t for t in need if t not in producer and t not in inits)
    if missing:
        raise ValueError(f"the slice reads tensors that are neither computed nor given: {missing[:5]}")
    vi = [v for v in g.value_info if v.name in need]
    out = helper.make_model(
        helper.make_graph([g.node[i] for i in sorted(keep)], name, inputs, outputs,
                          [t for t in g.initializer if t.name in need], value_info=vi),
        opset_imports=list(model.opset_import), ir_version=model.ir_version)
    for p in model.metadata_props:
        q = out.metadata_props.add()
        q.key, q.value = p.key, p.value
    onnx.checker.check_model(out, full_check=False)
    return out


def encoder_output(model: Any) -> str:
    """The encoder's raw feature tensor: what the head normalises into ``embedding``."""
    for n in model.graph.node:
        if C.OUTPUTS[0] in n.output:  # embedding = features / max(‖features‖, eps)
            return str(n.input[0])
    raise UserInputError("not an a4d fused graph: nothing computes 'embedding'")


@dataclass
class OpenVinoParts:
    """The fused graph cut for OpenVINO: encoder, head with explicit inputs, built-in head."""

    encoder: bytes
    head: bytes
    builtin: dict[str, np.ndarray]
    features: str
    metadata: dict[str, str]
    inputs: tuple[str, ...]


def split_fused(model: Any) -> OpenVinoParts:
    """Encoder (``image`` → features) and head (features, ``tau``, head arrays → outputs)."""
    from onnx import TensorProto, numpy_helper

    g = model.graph
    meta = {p.key: p.value for p in model.metadata_props}
    by_name = {i.name: i for i in g.input}
    inits = {t.name: t for t in g.initializer}
    missing = [n for n in (C.INPUT_IMAGE, *FEEDABLE) if n not in by_name]
    if missing:
        raise UserInputError(f"graph lacks inputs {missing}")
    absent = [n for n in FEEDABLE if n not in inits]
    if absent:
        raise UserInputError(f"graph inputs {absent} carry no built-in default")
    feats = encoder_output(model)
    d: Any = int(meta[C.META_EMBEDDING_DIM]) if C.META_EMBEDDING_DIM in meta else "D"
    feats_vi = _value_info(feats, TensorProto.FLOAT, ["N", d])
    outputs = list(g.output)
    encoder = slice_graph(model, [by_name[C.INPUT_IMAGE]], [feats_vi], "a4d_encoder")
    head = slice_graph(model, [feats_vi, *(by_name[n] for n in FEEDABLE)], outputs, "a4d_head")
    builtin = {n: numpy_helper.to_array(inits[n]) for n in FEEDABLE}
    return OpenVinoParts(encoder.SerializeToString(), head.SerializeToString(), builtin, feats, meta,
                         tuple(i.name for i in g.input))


def compile_config(threads: int, precision: str) -> dict[str, Any]:
    """One stream, latency hint, our thread count, an explicit precision (OpenVINO's default is
    bf16 on a CPU that has it, which would change answers silently)."""
    cfg: dict[str, Any] = {"PERFORMANCE_HINT": "LATENCY", "NUM_STREAMS": 1, "INFERENCE_PRECISION_HINT": precision,
                           "ENABLE_CPU_PINNING": False}
    if threads > 0:
        cfg["INFERENCE_NUM_THREADS"] = int(threads)
    return cfg


class OpenVinoSession:
    """Runs one fused graph on OpenVINO's CPU plugin; ``run(feeds)`` returns OUTPUTS in order."""

    def __init__(self, model: str | os.PathLike[str] | bytes, threads: int = 0, precision: str | None = None):
        _require()
        import onnx
        import openvino as ov

        proto = onnx.load_from_string(bytes(model)) if isinstance(model, (bytes, bytearray)) else onnx.load(
            os.fspath(model))
        self.parts = split_fused(proto)
        del proto
        graph_precision = self.parts.metadata.get(C.META_PRECISION, "fp32")
        self.precision = precision or PRECISION_HINT.get(graph_precision, "f32")
        if self.precision not in ("f32", "bf16"):
            raise UserInputError(f"OpenVINO precision must be f32 or bf16, got {self.precision!r}")
        core = ov.Core()
        self._enc = core.compile_model(core.read_model(self.parts.encoder), "CPU",
                                       compile_config(threads, self.precision))
        self._head = core.compile_model(core.read_model(self.parts.head), "CPU", compile_config(threads, "f32"))
        # an infer request is not thread-safe, a compiled model is: one request pair per calling
        # thread (the runtime runs one worker per camera on one engine, as onnxruntime allows)
        self._local = threading.local()
        self._head_names = [o.get_any_name() for o in self._head.outputs]
        if sorted(self._head_names) != sorted(OUTPUTS):
            raise UserInputError(f"graph outputs {self._head_names} are not the contract's {list(OUTPUTS)}")
        log.info("OpenVINO %s: encoder at %s, head at f32, %s threads", ov.__version__, self.precision,
                 threads or "default")

    @property
    def metadata(self) -> dict[str, str]:
        return dict(self.parts.metadata)

    @property
    def input_names(self) -> tuple[str, ...]:
        return self.parts.inputs

    def _requests(self) -> tuple[Any, Any]:
        reqs: tuple[Any, Any] | None = getattr(self._local, "reqs", None)
        if reqs is None:
            reqs = self._local.reqs = (self._enc.create_infer_request(), self._head.create_infer_request())
        return reqs

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        enc_req, head_req = self._requests()
        image = feeds[C.INPUT_IMAGE]
        # share_inputs skips a copy but needs a writeable array; outputs are copies (share_outputs=False)
        feats = enc_req.infer({C.INPUT_IMAGE: image}, share_inputs=bool(image.flags.writeable))[0]
        head = {self.parts.features: feats}
        for name in FEEDABLE:
            head[name] = feeds.get(name, self.parts.builtin[name])
        res = head_req.infer(head)
        by_name = dict(zip(self._head_names, (res[o] for o in self._head.outputs), strict=True))
        return [by_name[n] for n in OUTPUTS]
