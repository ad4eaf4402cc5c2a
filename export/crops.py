"""Real crops for calibrating int8 and for the parity gate, from an ``a4d.dataset/v1`` folder.

Calibration reads the dataset's ``calib`` split (objects disjoint from ``train``);
verification reads the other splits, so the gate is never measured on the images the
quantiser was fitted to.
"""

from __future__ import annotations

import numpy as np

from a4d_edge.preprocess import PreprocessCfg, load_image, normalize, prepare


def dataset_crops(root: str, cfg: PreprocessCfg, n: int, splits: tuple[str, ...] | None = None,
                  exclude_splits: tuple[str, ...] = (), seed: int = 0) -> np.ndarray:
    """``n`` distinct images (fewer if the splits hold fewer), prepared as the runtime does: uint8 [n, S, S, 3]."""
    from a4d_edge.dataset import load_dataset
    from a4d_edge.errors import UserInputError

    ds = load_dataset(root, check_images=False)
    recs = ds.split(*splits) if splits else [r for r in ds.records if r.split not in exclude_splits]
    paths = sorted({r.image for r in recs})
    if not paths:
        raise UserInputError(f"{root}: no images in split(s) {', '.join(splits or ())}")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(paths), size=min(n, len(paths)), replace=False))
    return np.stack([prepare(load_image(ds.root / paths[i]), cfg) for i in pick])


def calibration_crops(root: str, cfg: PreprocessCfg, n: int = 64, seed: int = 0) -> np.ndarray:
    return dataset_crops(root, cfg, n, splits=("calib",), seed=seed)


def verification_crops(root: str, cfg: PreprocessCfg, n: int = 64, seed: int = 0) -> np.ndarray:
    return dataset_crops(root, cfg, n, exclude_splits=("calib",), seed=seed)


def calibration_pixels(crops: np.ndarray, cfg: PreprocessCfg) -> np.ndarray:
    """uint8 crops → the encoder's normalised float NCHW input (what the graph's preprocessing computes)."""
    return normalize(crops, cfg)
