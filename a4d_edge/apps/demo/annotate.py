"""The demo's annotated frames: each crop's box and a label panel of its likely affordances."""

from __future__ import annotations

import cv2
import numpy as np

FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.4
PANEL_BG = (24, 24, 24)  # BGR: the dark panel behind every label, so the text needs no outline


def line_metrics() -> tuple[int, int]:
    """(line pitch, cap height) of the label font, one for every line."""
    (_, th), base = cv2.getTextSize("Ag?", FONT, FONT_SCALE, 1)
    return th + base + 3, th


def _overlap(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> bool:
    return a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]


def place_labels(boxes: list[tuple[int, int, int, int]], sizes: list[tuple[int, int]],
                 width: int, height: int, taken: list[tuple[int, int, int, int]] | None = None
                 ) -> list[tuple[int, int, int, int]]:
    """One panel (x0, y0, x1, y1) per box, inside the picture and overlapping no other panel where there is room.

    Each panel of ``sizes[i]`` (w, h) goes at the first free place among: above its box, below it,
    inside its top edge, right of it, left of it; failing those, slid down from above the box a line
    at a time; failing that, wherever it overlaps the fewest panels. ``taken`` holds areas to keep free.
    """
    placed: list[tuple[int, int, int, int]] = list(taken or [])
    out: list[tuple[int, int, int, int]] = []

    def clamp(x: int, y: int, w: int, h: int) -> tuple[int, int, int, int]:
        x = min(max(0, x), max(0, width - w))
        y = min(max(0, y), max(0, height - h))
        return (x, y, x + w, y + h)

    for (x0, y0, x1, y1), (w, h) in zip(boxes, sizes, strict=True):
        spots = [clamp(x0, y0 - h - 1, w, h), clamp(x0, y1 + 2, w, h), clamp(x0 + 3, y0 + 3, w, h),
                 clamp(x1 + 2, y0, w, h), clamp(x0 - w - 2, y0, w, h)]
        spots += [clamp(x0, y, w, h) for y in range(max(0, y0 - h - 1), height - h + 1, 4)]
        spots += [clamp(x, y, w, h) for y in range(0, height - h + 1, 8) for x in range(0, width - w + 1, 16)]
        free = next((r for r in spots if not any(_overlap(r, p) for p in placed)), None)
        if free is None:
            free = min(spots[:5], key=lambda r: sum(_overlap(r, p) for p in placed))
        placed.append(free)
        out.append(free)
    return out


def annotate(image: np.ndarray, msg: dict, top: int = 3, highlight: str | None = None) -> np.ndarray:
    """Each crop's box and one label panel with its likely affordances ('?' marks uncertain ones,
    ``highlight`` first); panels are placed so they do not overlap one another or the footer."""
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    h_img, w_img = img.shape[:2]
    names = msg["names"]
    lh, th = line_metrics()
    footer = f"bundle v{msg['bundle']['version']}  (synthetic world)"
    fw = cv2.getTextSize(footer, FONT, FONT_SCALE, 1)[0][0] + 8
    footer_box = (0, h_img - lh - 4, min(w_img, fw), h_img)
    boxes, sizes, texts, colours = [], [], [], []
    for crop in msg["crops"]:
        x0, y0, x1, y1 = (int(v) for v in crop["box"])
        colour = (0, 165, 255) if any(crop["uncertain"]) else (60, 200, 60)
        cv2.rectangle(img, (x0, y0), (x1, y1), colour, 2)
        order = [int(i) for i in np.argsort(-np.asarray(crop["prob"]), kind="stable")]
        if highlight in names:
            k = names.index(highlight)
            order = [k] + [i for i in order if i != k]
        lines = [f"{names[i]} {crop['prob'][i]:.2f}{'?' if crop['uncertain'][i] else ''}" for i in order[:top]]
        tw = max(cv2.getTextSize(t, FONT, FONT_SCALE, 1)[0][0] for t in lines) if lines else 0
        boxes.append((x0, y0, x1, y1))
        sizes.append((tw + 8, lh * len(lines) + 4))
        texts.append(lines)
        colours.append(colour)
    for (px0, py0, px1, py1), lines, colour in zip(place_labels(boxes, sizes, w_img, h_img, [footer_box]),
                                                   texts, colours, strict=True):
        if not lines:
            continue
        cv2.rectangle(img, (px0, py0), (px1 - 1, py1 - 1), PANEL_BG, -1)
        cv2.rectangle(img, (px0, py0), (px1 - 1, py1 - 1), colour, 1)
        for j, text in enumerate(lines):
            cv2.putText(img, text, (px0 + 4, py0 + 3 + lh * j + th), FONT, FONT_SCALE, (255, 255, 255), 1,
                        cv2.LINE_AA)
    cv2.rectangle(img, footer_box[:2], (footer_box[2] - 1, footer_box[3] - 1), PANEL_BG, -1)
    cv2.putText(img, footer, (4, h_img - 6), FONT, FONT_SCALE, (255, 255, 255), 1, cv2.LINE_AA)
    return img


__all__ = ["FONT", "FONT_SCALE", "PANEL_BG", "annotate", "line_metrics", "place_labels"]
