"""Synthetic embeddings for the learning tests (no encoder needed)."""

import numpy as np

from a4d_edge.learning.data import LabelledSet
from a4d_edge.method import l2_normalize


def world(n_obj=300, d=32, seed=0, views=2):
    """Synthetic embeddings: hidden directions decide two affordances ("new" and "old").

    Like a real encoder's, the embeddings sit in a cone (a large common offset) and vary
    most along nuisance directions, one of them correlated with the label direction.
    """
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))
    nuis = q[:, 1:5] * np.array([1.5, 1.2, 1.0, 0.8])
    w_new = q[:, 5] + 0.6 * q[:, 1]
    w_new /= np.linalg.norm(w_new)
    w_old = q[:, 6]
    lat = rng.normal(size=(n_obj, 4)) @ nuis.T + 0.25 * rng.normal(size=(n_obj, d)) \
        + 0.5 * rng.normal(size=(n_obj, 1)) * w_new
    y_new = (lat @ w_new > 0.3).astype(int)
    y_old = (lat @ w_old > 0.0).astype(int)
    x = np.repeat(lat, views, 0) + 0.05 * rng.normal(size=(n_obj * views, d)) + 2.0 * q[:, 0]
    obj = [f"o{i:04d}" for i in range(n_obj) for _ in range(views)]
    z = l2_normalize(x)
    return {"new": LabelledSet(z, np.repeat(y_new, views), obj), "old": LabelledSet(z, np.repeat(y_old, views), obj)}
