"""What one served frame hands to every output: :class:`ServedFrame`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..active import Active
from ..intake import Frame
from ..rois import Crop, RoiSet
from .crop_plan import CropPlan


@dataclass(frozen=True)
class ServedFrame:
    """One frame as served: its input, its crops, the engine's rows and the message built from them.

    ``timings_ms`` holds the stages of the frame and ``total`` read once from the clock;
    ``message`` is the checked ``a4d.affordance/v1`` message (``timings_ms`` included).
    ``frame.image`` and ``outputs`` may be buffers the runtime reuses for the next frame:
    they are valid while :meth:`FrameSink.serve <.sinks.FrameSink.serve>` runs, and a sink
    that keeps them for later copies them.
    """

    camera: str
    seq: int  # the frame's seq, else the camera's own count
    frame: Frame
    rois: RoiSet | None
    plan: CropPlan
    crops: list[Crop]  # the plan's crops that were prepared, in the order of the outputs' rows
    outputs: Mapping[str, np.ndarray] | None  # the engine's dict ([n, ...] per key); None without crops
    active: Active
    timings_ms: Mapping[str, float]
    message: Mapping[str, Any]

    @property
    def task(self) -> str | None:
        return self.rois.task if self.rois is not None else None


__all__ = ["ServedFrame"]
