"""A tiny synthetic dataset of coloured shapes, for tests and smoke runs.

Labels follow from what is drawn (a disc rolls, a square stacks, a small thing is
graspable, a hollow ring contains, ...), so a model can learn them; it is no stand-in
for the physics world (``a4d_edge.world``), only a fast fixture that exercises the same
dataset format and code paths.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .dataset import SPLIT_LETTERS, Record, append_records, write_meta

SHAPES = ("disc", "square", "triangle", "ring", "bar")
# what each affordance means in shape-world
RULES = {
    "rollable": lambda s, small: s in ("disc", "ring"),
    "stackable": lambda s, small: s in ("square", "bar"),
    "graspable": lambda s, small: small,
    "containable": lambda s, small: s == "ring",
    "movable": lambda s, small: small or s == "disc",
    "liftable": lambda s, small: small and s != "bar",
}


def draw(shape: str, small: bool, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    bg = rng.integers(0, 80, 3)
    img = np.empty((size, size, 3), np.uint8)
    img[:] = bg
    colour = tuple(int(c) for c in rng.integers(120, 256, 3))
    c = size // 2 + rng.integers(-4, 5, 2)
    r = int(size * (0.16 if small else 0.36))
    if shape in ("disc", "ring"):
        cv2.circle(img, (int(c[0]), int(c[1])), r, colour, -1 if shape == "disc" else max(2, r // 3))
    elif shape == "square":
        cv2.rectangle(img, (int(c[0] - r), int(c[1] - r)), (int(c[0] + r), int(c[1] + r)), colour, -1)
    elif shape == "bar":
        cv2.rectangle(img, (int(c[0] - r), int(c[1] - r // 3)), (int(c[0] + r), int(c[1] + r // 3)), colour, -1)
    else:
        pts = np.array([[c[0], c[1] - r], [c[0] - r, c[1] + r], [c[0] + r, c[1] + r]], np.int32)
        cv2.fillPoly(img, [pts], colour)
    noise = rng.integers(-8, 9, img.shape)
    return np.clip(img.astype(np.int16) + noise, 0, 255).astype(np.uint8)


def make_shapes_dataset(root, n_per_class: int = 12, seed: int = 0, size: int = 64,
                        affordances=tuple(RULES), unseen_shapes=("triangle",)) -> Path:
    """Write an ``a4d.dataset/v1`` folder; objects are split into train/calib/test_A."""
    root = Path(root)
    (root / "images").mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    records = []
    obj = 0
    for shape in SHAPES:
        for i in range(n_per_class):
            small = bool(i % 2)
            name = f"images/{shape}_{i:03d}.png"
            cv2.imwrite(str(root / name), cv2.cvtColor(draw(shape, small, rng, size), cv2.COLOR_RGB2BGR))
            if shape in unseen_shapes:
                split = "test_C"  # unseen classes × seen affordances (the paper's C)
            else:
                split = ("train", "train", "calib", "test_A")[i % 4] if i >= 2 else ("train", "calib")[i]
            for aff in affordances:
                records.append(Record(image=name, affordance=aff, label=int(RULES[aff](shape, small)),
                                      object_class=shape, split=split, object_id=f"obj{obj:04d}"))
            obj += 1
    write_meta(root, {"affordances": list(affordances), "synthetic": True, "source": "a4d_edge.synthetic shapes",
                      "split_letters": SPLIT_LETTERS,
                      "seen_affordances": list(affordances), "unseen_affordances": [],
                      "seen_classes": [s for s in SHAPES if s not in unseen_shapes],
                      "unseen_classes": list(unseen_shapes), "seed": seed})
    (root / "labels.jsonl").unlink(missing_ok=True)
    append_records(root, records)
    return root


def shape_images(n: int, size: int, seed: int = 0) -> np.ndarray:
    """``n`` shape images as a uint8 batch ``[n, size, size, 3]`` (export verification)."""
    rng = np.random.default_rng(seed)
    return np.stack([draw(SHAPES[i % len(SHAPES)], bool(i % 2), rng, size) for i in range(n)])
