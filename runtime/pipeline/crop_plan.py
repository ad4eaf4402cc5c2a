"""The crops of one frame, decided once from its ROIs and its size.

A :class:`CropPlan` is made as soon as the frame's ROI set and size are known: before its
pixels are decoded when the ROIs came first (then the plan also picks the decode scale),
else when the frame is served. Serving uses the same plan, so the ROI boxes of a frame
are clamped and checked once, and a refused box is counted once, when the frame is served.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from a4d_edge.bounded_decode import NOT_DECODED
from a4d_edge.preprocess import PreprocessCfg

from ..rois import Crop, RoiSet, crop_boxes, reduced_scale

# Resizes that average every source pixel: a crop decoded at 1/2–1/8 by libjpeg (which
# averages too) then resized gives nearly the pixels of the full crop resized. Bilinear and
# bicubic resizes sample a few pixels per output pixel, so a reduced decode changes what
# the model sees: measured, 6 % of the default model's decisions flip (docs/performance.md).
ANTIALIASED = ("area", "pil_bicubic", "pil_bilinear")


@dataclass(frozen=True)
class CropPlan:
    """Where the crops of a frame come from (``mode``), the boxes served, and the boxes refused."""

    rois: RoiSet | None
    width: int
    height: int
    mode: str  # "detector", "crop" (the camera's fixed crop) or "frame"
    crops: list[Crop]
    refused: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail) per box skipped

    def fits(self, rois: RoiSet | None, width: int, height: int) -> bool:
        """Made from this ROI set (the same object) and this frame size."""
        return self.rois is rois and self.width == width and self.height == height

    def decode_scale(self, pcfg: PreprocessCfg, decode_reduced: bool) -> int:
        """The scale to decode the frame at: :data:`NOT_DECODED` without any box to serve, else 1
        (full), or with ``decode_reduced`` and an antialiasing resize the largest scale every box allows."""
        if not self.crops:
            return NOT_DECODED
        if decode_reduced and pcfg.interpolation in ANTIALIASED:  # else the model must see a full decode's pixels
            return reduced_scale([b for b, _, _ in self.crops], int(pcfg.size))
        return 1


def plan_crops(rois: RoiSet | None, fixed_crop: Sequence[float] | None, width: int, height: int,
               min_side: int) -> CropPlan:
    """The plan of a ``width`` × ``height`` frame: detector boxes, else the fixed crop, else the whole frame."""
    refused: list[tuple[str, str]] = []

    def refuse(kind: str, detail: str) -> None:
        refused.append((kind, detail))

    mode, crops = crop_boxes(rois, fixed_crop, width, height, refuse, min_side)
    return CropPlan(rois=rois, width=width, height=height, mode=mode, crops=crops, refused=refused)


__all__ = ["ANTIALIASED", "CropPlan", "plan_crops"]
