"""Build the runtime's outgoing messages; each is checked against ``a4d_edge.schema``.

Key expressions live in :mod:`a4d_edge.contract` (re-exported here for the runtime's
own modules).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from a4d_edge import method, schema
from a4d_edge.contract import (
    BUNDLE_KEYS,
    ack_key,
    affordance_key,
    alive_key,
    bundle_key,
    discovery_request_key,
    image_key,
    resolution_key,
    rois_key,
    status_key,
    uncertain_key,
)

from .active import Active
from .rois import Crop

__all__ = ["BUNDLE_KEYS", "ack_key", "affordance_key", "alive_key", "bundle_key", "discovery_request_key", "image_key",
           "resolution_key", "rois_key", "status_key", "uncertain_key", "affordance_message", "uncertain_meta",
           "ack_message", "status_message"]


def affordance_message(*, robot: str, camera: str, seq: int, stamp_ns: int, source: str, active: Active,
                       task: str | None, rois_mode: str, image_size: Sequence[int], crops: Sequence[Crop],
                       outputs: Mapping[str, np.ndarray] | None, timings: Mapping[str, float],
                       include_embedding: bool) -> dict[str, Any]:
    """``crops`` is [(box, object_id, detector_label)], ``outputs`` the engine's dict (None without crops)."""
    out_crops = []
    if crops:
        if outputs is None:
            raise ValueError("crops without engine outputs")
        # whole arrays to Python lists at once (floats, bools, strs), then one row per crop
        n = len(crops)
        probs = outputs["prob"][:n]
        prob_rows = probs.tolist()
        label_rows = np.asarray(outputs["label"][:n], dtype=bool).tolist()
        unc_rows = np.asarray(outputs["uncertain"][:n], dtype=bool).tolist()
        # What planners act on (a4d_edge.method.state): from η and the τ the graph was run with.
        state_rows = method.state(probs, active.tau).tolist()
        emb_rows = outputs["embedding"][:n].tolist() if include_embedding else None
        for i, (box, oid, label) in enumerate(crops):
            c: dict[str, Any] = {
                "box": [int(v) for v in box],
                "object_id": oid,
                "prob": prob_rows[i],
                "label": label_rows[i],
                "uncertain": unc_rows[i],
                "state": state_rows[i],
            }
            if label is not None:
                c["detector_label"] = label
            if emb_rows is not None:
                c["embedding"] = emb_rows[i]
            out_crops.append(c)
    msg = {
        "schema": schema.AFFORDANCE,
        "robot": robot,
        "camera": camera,
        "seq": int(seq),
        "stamp_ns": int(stamp_ns),
        "source": source,
        "bundle": active.ref(),
        "encoder": active.fingerprint,
        "names": list(active.names),
        "tau": float(active.tau),
        "task": task,
        "rois": rois_mode,
        "image_size": [int(image_size[0]), int(image_size[1])],
        "crops": out_crops,
        "timings_ms": {k: round(float(v), 4) for k, v in timings.items()},
    }
    return schema.validate(schema.AFFORDANCE, msg)


def uncertain_meta(*, robot: str, camera: str, seq: int, stamp_ns: int, box: Sequence[float], object_id: Any,
                   detector_label: str | None, task: str | None, active: Active, prob: npt.ArrayLike,
                   unc: Sequence[bool] | np.ndarray, embedding: npt.ArrayLike,
                   reason: str = "uncertain") -> dict[str, Any]:
    return {
        "reason": reason,
        "schema": schema.UNCERTAIN,
        "robot": robot,
        "camera": camera,
        "seq": int(seq),
        "stamp_ns": int(stamp_ns),
        "object_id": object_id,
        "detector_label": detector_label,
        "box": [int(v) for v in box],
        "task": task,
        "names": list(active.names),
        "probs": np.asarray(prob).tolist(),
        "uncertain": [bool(v) for v in unc],
        "embedding": np.asarray(embedding).tolist(),
        "bundle": active.ref(),
        "encoder": active.fingerprint,
        "encoding": "jpeg",
    }


def ack_message(*, robot: str, accepted: bool, bundle_id: str | None, version: int | None, kind: str | None,
                reason: str | None, detail: str, active: Active) -> dict[str, Any]:
    return schema.validate(schema.ACK, {
        "schema": schema.ACK, "robot": robot, "accepted": bool(accepted), "bundle_id": bundle_id,
        "version": version, "kind": kind, "reason": reason, "detail": str(detail)[:4000],
        "active": active.ref(), "stamp_ns": time.time_ns(),
    })


def status_message(*, robot: str, active: Active, snapshot: dict[str, Any]) -> dict[str, Any]:
    return schema.validate(schema.STATUS, {
        "schema": schema.STATUS, "robot": robot,
        "active": {**active.ref(), "names": list(active.names), "encoder": active.fingerprint,
                   "tau": float(active.tau)},
        **snapshot,
    })
