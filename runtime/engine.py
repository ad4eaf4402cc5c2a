"""One onnxruntime session of the fused graph, fed a head on every run.

A hot-swap of an axis bundle replaces the :class:`Head` this engine feeds; the session
itself is only built again when the encoder changes (a model bundle).

Graph contracts: ``a4d.fused/v2`` computes η = iso(λ) (``method.calibrate``) itself. An
``a4d.fused/v1`` graph clips λ to [0, 1] before its tables, which is exact only for tables
fitted on the clipped r; so for a v1 graph fed a head, ``run`` recomputes ``prob`` from the
graph's own ``lambda`` with ``method.calibrate`` and ``uncertain`` from that η (a few µs).
A v1 graph's built-in tables were fitted on r (knots in [0, 1]), where both rules agree bit
for bit, so its built-in head is served as the graph computes it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import onnxruntime as ort

from a4d_edge import contract as C
from a4d_edge.contract import HEAD_INPUTS, OUTPUTS
from a4d_edge.errors import UserInputError
from a4d_edge.method import AxisSet, CalibrationTables, calibrate, check_tau, uncertain
from a4d_edge.preprocess import PreprocessCfg

CONTRACT = C.GRAPH_CONTRACT  # what export writes; GraphInfo reads every one of C.GRAPH_CONTRACTS
BACKENDS = ("onnxruntime", "openvino")


@dataclass(frozen=True)
class Head:
    """The arrays a bundle contributes to every run, plus who they came from."""

    axes: AxisSet
    tables: CalibrationTables
    version: int = 0
    bundle_id: str = ""

    def __post_init__(self) -> None:
        if self.tables.k != self.axes.k:
            raise UserInputError(f"{self.tables.k} calibration tables for {self.axes.k} axes")

    @property
    def names(self) -> tuple[str, ...]:
        return self.axes.names

    def feeds(self) -> dict[str, np.ndarray]:
        return {"axis_pos": self.axes.axis_pos, "axis_neg": self.axes.axis_neg,
                "calib_x": self.tables.x, "calib_y": self.tables.y}


@dataclass(frozen=True)
class GraphInfo:
    """What the graph's metadata says about itself (docs/design.md §4)."""

    fingerprint: str
    preprocess: PreprocessCfg
    affordances: tuple[str, ...]
    bundle_version: int
    bundle_id: str
    embedding_dim: int
    tau_default: float
    precision: str
    contract: str = CONTRACT

    @property
    def clips_lambda(self) -> bool:
        """A v1 graph: its ``prob`` is iso(clip(λ, 0, 1)), recomputed from ``lambda`` when a head is fed."""
        return self.contract == C.GRAPH_CONTRACT_V1

    @classmethod
    def from_metadata(cls, meta: dict[str, str], where: str) -> GraphInfo:
        contract = meta.get(C.META_CONTRACT)
        if contract not in C.GRAPH_CONTRACTS:
            raise UserInputError(f"{where}: not an a4d fused graph (contract {contract!r}, "
                             f"expected one of {', '.join(C.GRAPH_CONTRACTS)})")
        try:
            return cls(
                fingerprint=meta[C.META_FINGERPRINT],
                preprocess=PreprocessCfg.from_dict(json.loads(meta[C.META_PREPROCESS])),
                affordances=tuple(json.loads(meta[C.META_AFFORDANCES])),
                bundle_version=int(meta[C.META_BUNDLE_VERSION]),
                bundle_id=meta.get(C.META_BUNDLE_ID, ""),
                embedding_dim=int(meta[C.META_EMBEDDING_DIM]),
                tau_default=float(meta[C.META_TAU_DEFAULT]),
                precision=meta.get(C.META_PRECISION, "fp32"),
                contract=str(contract),
            )
        except (KeyError, ValueError) as e:
            raise UserInputError(f"{where}: graph metadata is incomplete or malformed ({e})") from None


def session_options(threads: int = 0) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.log_severity_level = 3
    return so


class InferenceEngine:
    """The fused graph on the CPU; ``run`` takes prepared uint8 crops and a head.

    ``backend`` is ``onnxruntime`` (the base install) or ``openvino`` (the optional extra,
    :mod:`a4d_edge.runtime.backend_openvino`, imported only when chosen). Both run the same
    graph under the same contract: any head, fed on any run.
    """

    def __init__(self, model: str | os.PathLike[str] | bytes, threads: int = 0, backend: str = "onnxruntime"):
        where = "<bytes>" if isinstance(model, (bytes, bytearray)) else str(model)
        src = bytes(model) if isinstance(model, (bytes, bytearray)) else os.fspath(model)
        if backend not in BACKENDS:
            raise UserInputError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        self.backend = backend
        self._run: Callable[[dict[str, np.ndarray]], list[np.ndarray]]
        if backend == "openvino":
            from .backend_openvino import OpenVinoSession

            ov = OpenVinoSession(src, threads=threads)
            meta, names = ov.metadata, set(ov.input_names)
            self._run = ov.run
        else:
            self.session = ort.InferenceSession(src, sess_options=session_options(threads),
                                                providers=["CPUExecutionProvider"])
            meta = self.session.get_modelmeta().custom_metadata_map
            # ORT lists initializers that are also inputs apart from the plain inputs
            names = {i.name for i in self.session.get_inputs()}
            names |= {i.name for i in self.session.get_overridable_initializers()}
            session = self.session
            self._run = lambda feeds: list(session.run(list(OUTPUTS), feeds))
        self.info = GraphInfo.from_metadata(meta, where)
        self.metadata: dict[str, str] = dict(meta)  # every key, the optional ones too (a4d.dedup_cosine)
        missing = {C.INPUT_IMAGE, C.INPUT_TAU, *HEAD_INPUTS} - names
        if missing:
            raise UserInputError(f"{where}: graph lacks inputs {sorted(missing)}")
        self.threads = threads

    @property
    def size(self) -> int:
        return int(self.info.preprocess.size)

    def check_head(self, head: Head) -> None:
        if head.axes.dim != self.info.embedding_dim:
            raise UserInputError(f"head axes are {head.axes.dim}-D, "
                                 f"the graph's encoder gives {self.info.embedding_dim}-D")

    def run(self, images: np.ndarray, head: Head | None = None, tau: float | None = None) -> dict[str, np.ndarray]:
        """``images`` uint8 [N, S, S, 3] → every graph output, [N, ...]."""
        s = self.size
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (s, s, 3):
            raise UserInputError(f"images must be uint8 [N, {s}, {s}, 3], got {images.dtype} {images.shape}")
        feeds: dict[str, np.ndarray] = {"image": np.ascontiguousarray(images)}
        if tau is not None:
            feeds["tau"] = np.asarray(check_tau(tau), np.float32)
        if head is not None:
            self.check_head(head)
            feeds.update(head.feeds())
        out = dict(zip(OUTPUTS, self._run(feeds), strict=True))
        if head is not None and self.info.clips_lambda:
            # a v1 graph clipped λ before the tables: η = iso(λ) from the graph's λ, as method.predict
            out["prob"] = calibrate(out["lambda"], head.tables)
            out["uncertain"] = uncertain(out["prob"], self.info.tau_default if tau is None else tau)
        return out
