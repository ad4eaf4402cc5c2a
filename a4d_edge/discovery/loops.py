"""Discovery loops judged from outside: what the peer pushes, scored on objects it never labelled.

Why: a figure on the gate's own held-out crops is the candidate's word about itself. The
question a robot's owner asks is whether an axis the peer pushed holds on objects nobody
labelled. Each loop here runs the real peer (``DiscoveryPeer``: its SQLite store, its
labeller, its learning passes and its gate) in-process on a labelled world: half the
objects, in a random order, reach it as uncertain crops with the model's own embeddings,
the world's physics labels answer as the oracle, and the peer learns as labels arrive.
Every verdict is kept; every pushed axis is scored (η > ½ through its own table, by
object) on the other half — objects the peer never saw — beside the gate's figure and
bound. ``a4d-edge eval loops``.
"""

from __future__ import annotations

import json
import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from a4d_edge.errors import UserInputError

log = logging.getLogger("a4d_edge.discovery.loops")


@dataclass
class LoopsOptions:
    dataset: str
    model: str
    bundle: str
    trusted: Sequence[str]
    affordance: str = "traversable"
    loops: int = 10
    labelled_fraction: float = 0.5   # objects the peer may see; the rest are never labelled
    max_objects: int = 0             # 0: the whole labelled half
    learn_every: int = 4             # objects between learning passes (the peer's learn_interval_s)
    seed: int = 0
    threads: int = 2
    tau: float | None = None


class _WorldOracle:
    """The world's physics labels by object id, as the simulator oracle would answer."""

    name = "simulator"

    def __init__(self, labels: dict[str, dict[str, int]]):
        self.labels = labels

    def propose(self, crop, task, known):
        from .oracles import Proposal

        return Proposal(dict(self.labels[str(crop.object_id)]), self.name)

    def label(self, crop, affordance: str):
        from .oracles import Label, OracleCannotAnswer

        got = self.labels.get(str(crop.object_id), {})
        if affordance not in got:
            raise OracleCannotAnswer(f"no physics label of {affordance} for {crop.object_id}")
        return Label(affordance, int(got[affordance]), "high", self.name, evidence="world physics")


def _embed(ds, images: list[str], engine) -> np.ndarray:
    from a4d_edge.preprocess import load_image, prepare

    out = np.zeros((len(images), engine.info.embedding_dim), np.float32)
    for i in range(0, len(images), 32):
        batch = np.stack([prepare(load_image(ds.root / im), engine.info.preprocess) for im in images[i:i + 32]])
        out[i:i + len(batch)] = engine.run(batch, None, engine.info.tau_default)["embedding"]
    return out


def run_loops(opts: LoopsOptions, progress: bool = True) -> dict:
    import cv2

    from a4d_edge import bundle as B
    from a4d_edge import schema
    from a4d_edge.contract import uncertain_key
    from a4d_edge.dataset import load_dataset
    from a4d_edge.keys import SigningKey, TrustedKeys
    from a4d_edge.method import calibrate, predict, project
    from a4d_edge.metrics import balanced_by_object
    from a4d_edge.runtime.engine import InferenceEngine

    from .config import DiscoveryConfig
    from .peer import DiscoveryPeer

    if not 0 < opts.labelled_fraction < 1 or opts.loops < 1 or opts.learn_every < 1:
        raise UserInputError("labelled_fraction in (0, 1), loops ≥ 1 and learn_every ≥ 1")
    ds = load_dataset(opts.dataset)
    trusted = TrustedKeys.load(list(opts.trusted))
    base = B.verify(B.read(opts.bundle), trusted)
    a = opts.affordance
    if a in base.names:
        raise UserInputError(f"{opts.bundle} already has {a!r}: loops measure learning a new affordance")
    labels: dict[str, dict[str, int]] = {}
    images: dict[str, list[str]] = {}
    for r in ds.records:
        oid = r.object_id or r.image
        labels.setdefault(oid, {})[r.affordance] = int(r.label)
        if r.image not in images.setdefault(oid, []):
            images[oid].append(r.image)
    objects = sorted(o for o in labels if a in labels[o])
    if len(objects) < 20:
        raise UserInputError(f"{opts.dataset}: only {len(objects)} objects labelled for {a!r}; loops need 20+")
    engine = InferenceEngine(opts.model, threads=opts.threads)
    if engine.info.fingerprint != base.fingerprint:
        raise UserInputError(f"{opts.bundle} is for encoder {base.fingerprint[:16]}, {opts.model} is "
                             f"{engine.info.fingerprint[:16]}")
    all_images = sorted({im for o in objects for im in images[o]})
    where = {im: i for i, im in enumerate(all_images)}
    t0 = time.monotonic()
    emb = _embed(ds, all_images, engine)
    log.info("embedded %d crops of %d objects in %.1f s", len(all_images), len(objects), time.monotonic() - t0)
    tau = opts.tau if opts.tau is not None else base.tau_default
    jpeg = {}
    for im in all_images:
        img = cv2.imread(str(ds.root / im))
        if img is None:
            raise UserInputError(f"{ds.root / im}: not an image OpenCV can read")
        jpeg[im] = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    pred_base = predict(emb, base.axes, base.tables, tau)
    results: list[dict[str, Any]] = []
    from tqdm import tqdm

    for loop in tqdm(range(opts.loops), desc=f"loops ({a})", unit="loop", disable=not progress):
        rng = np.random.default_rng(opts.seed + loop)
        order = [objects[i] for i in rng.permutation(len(objects))]
        n_lab = int(round(opts.labelled_fraction * len(order)))
        seen, unseen = order[:n_lab], order[n_lab:]
        if opts.max_objects:
            seen = seen[:opts.max_objects]
        with tempfile.TemporaryDirectory(prefix="a4d-loops-") as tmp:
            key = SigningKey.generate("eval loops")
            key.save(Path(tmp) / "peer")
            cfg = DiscoveryConfig(peer="eval", store=str(Path(tmp) / "store.sqlite"), key=str(Path(tmp) / "peer"),
                                  base_bundle=str(opts.bundle), trusted_keys=list(opts.trusted), refit_every=0,
                                  tau=tau)
            cfg.labeling.label_uncertain = False
            cfg.labeling.resolution = False  # no robot listens here
            peer = DiscoveryPeer(cfg, oracle=_WorldOracle(labels))
            verdicts: list[dict] = []
            pushes: list[dict] = []
            try:
                seq = 0
                for j, oid in enumerate(seen):
                    for im in images[oid]:
                        i = where[im]
                        meta = {"schema": schema.UNCERTAIN, "reason": "uncertain", "robot": "eval", "camera": "cam0",
                                "seq": seq, "stamp_ns": time.time_ns(), "object_id": oid, "box": [0, 0, 8, 8],
                                "names": list(base.names), "probs": [float(p) for p in pred_base.prob[i]],
                                "uncertain": [bool(u) for u in pred_base.uncertain[i]],
                                "embedding": [float(v) for v in emb[i]], "encoder": base.fingerprint,
                                "bundle": {"id": base.bundle_id, "version": base.version, "kind": "axis"},
                                "encoding": "jpeg", "task": None}
                        seq += 1
                        cid, new = peer.ingest(uncertain_key("eval", "cam0"), jpeg[im], json.dumps(meta).encode(),
                                               time.time_ns())
                        if new:
                            peer.discover(cid)
                    if (j + 1) % opts.learn_every and j + 1 < len(seen):
                        continue
                    for cand in peer.learn_once():
                        if cand.name != a:
                            continue
                        act = (cand.figures.get("gate", {}).get("per_affordance", {}).get(a) or {}).get("acting") or {}
                        ev = (cand.figures.get("gate", {}).get("per_affordance", {}).get(a) or {}).get("evidence") or {}
                        v = {"after_objects": j + 1, "verdict": cand.verdict, "labels": cand.figures.get("labels"),
                             "objects": [ev.get("pos_objects"), ev.get("neg_objects")],
                             "gate_balanced": act.get("balanced_accuracy"), "gate_lower": act.get("lower"),
                             "coverage": act.get("coverage"), "reasons": cand.reasons[:3]}
                        verdicts.append(v)
                        if cand.accepted and a in peer.current.names:
                            b = peer.current
                            idx = [where[im] for o in unseen for im in images[o]]
                            obj = [o for o in unseen for _ in images[o]]
                            y = np.array([labels[o][a] for o in obj])
                            k = b.names.index(a)
                            eta = calibrate(project(emb[idx], b.axes), b.tables)[:, k]
                            fresh = balanced_by_object((eta > 0.5) == y.astype(bool), y, obj)
                            st = np.where(eta >= 1 - tau, 1, np.where(eta <= tau, 0, -1))
                            dec = st >= 0
                            pushes.append({**v, "version": b.version, "never_labelled": fresh,
                                           "never_labelled_coverage": float(dec.mean()),
                                           "never_labelled_decided_accuracy":
                                               float((st[dec] == y[dec]).mean()) if dec.any() else None})
                    if pushes:
                        break
            finally:
                peer.store.close()
        results.append({"loop": loop, "seed": opts.seed + loop, "seen_objects": len(seen),
                        "never_labelled_objects": len(unseen), "verdicts": verdicts, "pushes": pushes})
    return {"dataset": str(opts.dataset), "synthetic": bool(ds.meta.get("synthetic")), "model": str(opts.model),
            "bundle": str(opts.bundle), "affordance": a, "tau": tau, "loops": results,
            "options": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in vars(opts).items()},
            "seconds": round(time.monotonic() - t0, 1)}


def format_loops(res: dict) -> str:
    """One row per loop: the verdicts in order, and each push beside what it did on unseen objects."""
    short = {"accepted": "A", "rejected": "R", "insufficient_evidence": "I"}
    lines = [f"## discovery loops: {res['affordance']} ({'synthetic world' if res['synthetic'] else 'dataset'}, "
             f"τ = {res['tau']})", "",
             "| loop | verdicts (I insufficient, R rejected, A accepted) | push | labels | gate balanced | "
             "gate lower bound | never-labelled balanced (objects) | coverage there | last refusal |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in res["loops"]:
        seq = " ".join(short.get(v["verdict"], "?") for v in r["verdicts"]) or "—"
        if r["pushes"]:
            p = r["pushes"][0]
            nl = p["never_labelled"]
            lines.append(f"| {r['loop']} | {seq} | v{p['version']} | {p['labels']['n']} ({p['labels']['n_pos']}+) | "
                         f"{p['gate_balanced']:.3f} | {p['gate_lower']:.3f} | {nl['balanced_accuracy']:.3f} "
                         f"({nl['pos_objects']}+{nl['neg_objects']}) | {p['never_labelled_coverage']:.2f} | — |")
        else:
            last = r["verdicts"][-1] if r["verdicts"] else {}
            lab = (last.get("labels") or {}).get("n", "—")
            codes = ", ".join(sorted({str(x).split(":", 1)[0] for x in last.get("reasons") or []})) or "—"
            lines.append(f"| {r['loop']} | {seq} | none | {lab} | "
                         f"{_f(last.get('gate_balanced'))} | {_f(last.get('gate_lower'))} | — | — | {codes} |")
    pushed = [r for r in res["loops"] if r["pushes"]]
    held = [r for r in pushed
            if r["pushes"][0]["never_labelled"]["balanced_accuracy"] >= r["pushes"][0]["gate_lower"]]
    lines += ["", f"{len(pushed)} of {len(res['loops'])} loops pushed; {len(held)} of those held the gate's lower "
                  "bound on objects never labelled."]
    return "\n".join(lines)


def _f(x) -> str:
    return "—" if x is None else f"{x:.3f}"
