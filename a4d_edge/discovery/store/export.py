"""The labelled crops as an ``a4d.dataset/v1`` folder (``a4d-edge discover export``)."""

from __future__ import annotations

import logging
import os
import random
import shutil
import time
from collections.abc import Iterable
from pathlib import Path

from ...errors import UserInputError
from .base import StoreBase
from .labels import _LATEST_LABELS

log = logging.getLogger("a4d_edge.discovery.store")


class ExportMixin(StoreBase):
    def export_dataset(self, out_dir: str | os.PathLike, affordances: Iterable[str] | None = None,
                       calib_fraction: float = 0.25, seed: int = 0, *, synthetic: bool = False) -> Path:
        """Write the labelled crops as an ``a4d.dataset/v1`` folder that ``load_dataset`` reads.

        One ``labels.jsonl`` line per (crop, affordance) with the latest label; images are the
        stored JPEGs (``images/crop<id>.jpg``); ``object_id`` is the robot's object id or
        ``crop<id>``; splits ``train``/``calib`` are disjoint by object, chosen by ``seed``.
        The folder appears whole (written aside, then renamed); an existing non-empty
        ``out_dir`` is refused.
        """
        from ...dataset import Record, append_records, write_meta
        from ...fsutil import atomic_write_bytes

        out = Path(out_dir)
        if not (0.0 <= float(calib_fraction) < 1.0):
            raise UserInputError(f"calib_fraction must lie in [0, 1), got {calib_fraction!r}")
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise UserInputError(f"{out}: exists and is not an empty folder; export needs a new one")
        wanted = None if affordances is None else sorted(set(affordances))
        # A second connection: one snapshot for the whole export without blocking this store's writers.
        conn = self._db.snapshot_connection()
        try:
            conn.execute(self._db.begin_read)
            sql = (f"SELECT l.crop_id, l.affordance, l.value FROM ({_LATEST_LABELS}) l"
                   + (f" WHERE l.affordance IN ({', '.join('?' * len(wanted))})" if wanted else "")
                   + " ORDER BY l.crop_id, l.affordance")
            labels = conn.execute(sql, wanted or []).fetchall()
            if wanted:
                missing = sorted(set(wanted) - {r[1] for r in labels})
                if missing:
                    raise UserInputError(f"no labels for affordance(s) {missing} in {self.path}")
            if not labels:
                raise UserInputError(f"{self.path}: no labelled crops to export")
            crop_ids = sorted({r[0] for r in labels})
            info = {}
            for cid in crop_ids:
                r = conn.execute("SELECT object_id, detector_label FROM crops WHERE id = ?", (cid,)).fetchone()
                obj = f"crop{cid}" if r[0] is None or r[0] == "" else str(r[0])
                info[cid] = (obj, r[1] or "unknown")
            antonyms = {r[0]: r[1] for r in conn.execute("SELECT name, antonym FROM vocabulary") if r[1]}
            objects = sorted({o for o, _ in info.values()})
            rng = random.Random(seed)
            rng.shuffle(objects)
            n_calib = round(float(calib_fraction) * len(objects))
            if calib_fraction > 0 and len(objects) >= 2:
                n_calib = min(max(n_calib, 1), len(objects) - 1)
            elif len(objects) < 2:
                n_calib = 0
            calib = set(objects[:n_calib])
            tmp = out.with_name(f".{out.name}.tmp{os.getpid()}")
            if tmp.exists():
                shutil.rmtree(tmp)
            (tmp / "images").mkdir(parents=True)
            try:
                for cid in crop_ids:
                    jpeg = conn.execute("SELECT jpeg FROM crops WHERE id = ?", (cid,)).fetchone()[0]
                    atomic_write_bytes(tmp / "images" / f"crop{cid}.jpg", bytes(jpeg))
                records = [Record(image=f"images/crop{cid}.jpg", affordance=aff, label=int(v),
                                  object_class=info[cid][1], split="calib" if info[cid][0] in calib else "train",
                                  object_id=info[cid][0]) for cid, aff, v in labels]
                affs = sorted({r.affordance for r in records})
                append_records(tmp, records)
                write_meta(tmp, {
                    "affordances": affs, "synthetic": bool(synthetic), "source": "a4d-edge discovery store",
                    "store": str(self.path), "exported_ns": time.time_ns(), "seed": int(seed),
                    "calib_fraction": float(calib_fraction),
                    "antonyms": {a: antonyms[a] for a in affs if a in antonyms},
                    "counts": {"images": len(crop_ids), "labels": len(records), "objects": len(objects),
                               "calib_objects": len(calib)},
                })
                if out.exists():
                    out.rmdir()
                os.replace(tmp, out)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            conn.close()
        log.info("exported %d labels on %d crops to %s", len(records), len(crop_ids), out)
        return out
