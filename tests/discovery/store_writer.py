"""Subprocess for the kill -9 test: add crops in a tight loop, report each one after add_crop returns.

Usage: store_writer.py STORE START COUNT. Prints ``stored <id> <k> <sha256>`` (flushed) per
crop; crop k's JPEG and embedding are reproducible from k (see :func:`crop_for`).
"""

from __future__ import annotations

import hashlib
import sys
import time

import cv2
import numpy as np

from a4d_edge.discovery.store import DiscoveryStore

DIM = 32


def crop_for(k: int) -> tuple[bytes, np.ndarray, dict]:
    rng = np.random.default_rng(k)
    img = rng.integers(0, 256, (24, 24, 3), dtype=np.uint8)
    ok, jpg = cv2.imencode(".jpg", img)
    if not ok:
        raise RuntimeError("cv2 could not encode a JPEG")
    emb = rng.standard_normal(DIM).astype(np.float32)
    meta = {"schema": "a4d.uncertain/v1", "robot": "r1", "camera": "cam0", "seq": k, "stamp_ns": k * 1000,
            "object_id": k % 17, "box": [0, 0, 24, 24], "task": None, "names": ["movable"],
            "probs": [float(rng.random())], "uncertain": [True], "embedding": emb.tolist(),
            "bundle": {"id": "b1", "version": 1, "kind": "axis"}, "encoder": "fp-test", "encoding": "jpeg"}
    return jpg.tobytes(), emb, meta


def main() -> None:
    path, start, count = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    with DiscoveryStore(path) as store:
        for k in range(start, start + count):
            jpeg, emb, meta = crop_for(k)
            crop_id, _ = store.add_crop(jpeg, meta, emb, time.time_ns())
            print(f"stored {crop_id} {k} {hashlib.sha256(jpeg).hexdigest()}", flush=True)


if __name__ == "__main__":
    main()
