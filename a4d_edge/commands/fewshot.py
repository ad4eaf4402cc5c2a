"""``a4d-edge fewshot``: how a new affordance's accuracy grows with labels, on the deployed encoder.

Embeddings come from the fused graph (what robots send in their uncertain messages), the
labels from an ``a4d.dataset/v1`` folder; each affordance is learned as if it were new
(``a4d_edge/discovery/fewshot.py``). With ``--weights`` the model's text tower is loaded
too, for the ``text`` learner and the text zero-shot axis.
"""

from __future__ import annotations

import argparse
import json
import logging
from typing import Any


def register(sub) -> None:
    p = sub.add_parser("fewshot", help="accuracy of a new affordance learned from 4, 8, 16, 32 labels",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", required=True, help="an a4d.dataset/v1 folder (e.g. a generated world)")
    p.add_argument("--model", required=True, help="the fused graph whose embeddings the robots send")
    p.add_argument("--affordance", action="append", required=True, metavar="NAME", help="repeatable")
    p.add_argument("--shots", default="4,8,16,32", help="comma-separated label counts")
    p.add_argument("--learners", default="prototype,text", help="comma-separated: prototype, text")
    p.add_argument("--seeds", type=int, default=5, help="random draws per shot count")
    p.add_argument("--arch", default=None, help="open_clip architecture of the model (for the text learner)")
    p.add_argument("--weights", default=None, help="the model's checkpoint with its text tower")
    p.add_argument("--bundle", default=None, help="a bundle whose axis is the zero-shot reference, if it has one")
    p.add_argument("--trusted", action="append", default=[], help="keys --bundle verifies against (repeatable)")
    p.add_argument("--splits", default="", help="comma-separated splits to use (default: all)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--forgetting", action="store_true",
                   help="instead of the curve: the text learner's new axis and every base axis of --bundle (needs "
                        "--weights) on never-labelled objects, before and after, per --variant")
    p.add_argument("--variant", action="append", default=[], metavar="K=V,...",
                   help="--forgetting: a [learn.text] variant, e.g. 'update=full,lr=1e-4' or 'default' "
                        "(repeatable; none given: the default and the original full update)")
    p.add_argument("--labelled-objects", type=int, default=48,
                   help="--forgetting: objects labelled per draw (the replay pool; the rest are tested)")
    p.set_defaults(func=_fewshot)

    q = sub.add_parser("probe", help="does the encoder know what objects are? type of unseen objects (linear "
                                     "probe) and held-out affordances from 4-32 labels, per model",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    q.add_argument("--world", required=True, help="a labelled world folder (a4d-edge world generate) at a seed "
                                                  "no model was trained on")
    q.add_argument("--model", action="append", default=None, metavar="MODEL",
                   help="a fused graph (.onnx) or a torch checkpoint (.pt, e.g. from a4d-edge pretrain "
                        "foundation); repeatable")
    q.add_argument("--baseline", default="models/default/model.onnx",
                   help="measured beside the models (the shipped default); 'none' to skip")
    q.add_argument("--arch", default=None, help="architecture of checkpoints that do not name theirs")
    q.add_argument("--affordance", action="append", default=None, metavar="NAME",
                   help="held-out affordance to learn (repeatable; default: the world's unseen affordances)")
    q.add_argument("--shots", default="4,8,16,32", help="comma-separated label counts")
    q.add_argument("--draws", type=int, default=20, help="object-level draws per label count")
    q.add_argument("--seed", type=int, default=0, help="seed of the halves and the draws")
    q.add_argument("--threads", type=int, default=2, help="threads for the embeddings")
    q.add_argument("--out", default=None, help="write the results as JSON here")
    q.set_defaults(func=_probe)


def _forgetting(args, ds, eng) -> int:
    """``--forgetting``: ``a4d_edge.learning.text_learner.measure_forgetting`` on every labelled crop."""
    import numpy as np

    from .. import bundle as B
    from ..backbone import ModelSpec, load_backbone
    from ..errors import UserInputError
    from ..keys import TrustedKeys
    from ..learning.data import LabelledSet
    from ..learning.text_learner import format_forgetting, measure_forgetting, parse_variant
    from ..preprocess import load_image, prepare
    from ..train.probe import world_crops
    from ..vocabulary import AffordancePrompt
    from ..world.folder import is_world

    if not args.weights or not args.bundle:
        raise UserInputError("--forgetting needs --weights (the text tower) and --bundle (the base axes)")
    base = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted))
    bb = load_backbone(ModelSpec(arch=args.arch or "a4d-small-cnn", weights=args.weights))
    if bb.encoder_fingerprint() != base.fingerprint:
        raise UserInputError(f"{args.weights}: encoder {bb.encoder_fingerprint()[:12]}, the bundle's is "
                             f"{base.fingerprint[:12]}")
    # a generated world knows every object's physics label for every affordance (the simulator
    # oracle's answers); its dataset records hold the unseen affordances on test objects only
    world = is_world(ds.root)
    labels: dict[str, list[tuple[str, int, str]]] = {}  # affordance → (image, label, object id)
    if world:
        names = list(ds.meta.get("affordances") or sorted({r.affordance for r in ds.records}))
        crops = world_crops(ds.root, None, names)
        for a, y in crops.labels.items():
            labels[a] = list(zip(crops.images, y.tolist(), crops.object_ids, strict=True))
    else:
        for r in ds.records:
            labels.setdefault(r.affordance, []).append((r.image, int(r.label), r.object_id or r.image))
    images = sorted({im for rows in labels.values() for im, _, _ in rows})
    idx = {im: i for i, im in enumerate(images)}
    emb = np.zeros((len(images), eng.info.embedding_dim), np.float32)
    for i in range(0, len(images), 32):
        batch = np.stack([prepare(load_image(ds.root / im), eng.info.preprocess) for im in images[i:i + 32]])
        emb[i:i + len(batch)] = eng.run(batch, None, eng.info.tau_default)["embedding"]
    sets = {a: LabelledSet(emb[[idx[im] for im, _, _ in rows]], np.array([y for _, y, _ in rows]),
                           [o for _, _, o in rows]) for a, rows in labels.items()}
    variants = {v: parse_variant(v) for v in (args.variant or ["default", "update=full,lr=1e-4"])}
    shots = [int(s) for s in args.shots.split(",") if s]
    out: dict = {"dataset": str(args.dataset), "model": str(args.model), "weights": str(args.weights),
                 "bundle": str(args.bundle), "labels": "world physics, every object" if world else "dataset records",
                 "affordances": {}}
    for name in args.affordance:
        keep = [i for i, n in enumerate(base.names) if n != name]
        prompts = [base.prompts[i] for i in keep]
        new = base.prompts[base.names.index(name)] if name in base.names else AffordancePrompt.default(name)
        res = measure_forgetting(sets, bb, prompts, new, variants, shots=shots, draws=args.seeds,
                                 labelled_objects=args.labelled_objects,
                                 base_axes=base.axes.select([base.names[i] for i in keep]))
        out["affordances"][name] = res
        print("\n" + format_forgetting(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2, default=str)
    return 0


def _fewshot(args) -> int:
    import numpy as np

    from ..dataset import load_dataset
    from ..discovery.fewshot import format_table, measure_fewshot
    from ..errors import UserInputError
    from ..preprocess import load_image, prepare
    from ..vocabulary import AffordancePrompt
    from .cliutil import load_engine

    eng = load_engine(args.model, threads=args.threads)  # a missing or non-ONNX model: one line, exit 2
    ds = load_dataset(args.dataset)
    if args.forgetting:
        return _forgetting(args, ds, eng)
    splits = [s for s in args.splits.split(",") if s]
    recs = [r for r in (ds.split(*splits) if splits else ds.records) if r.affordance in args.affordance]
    if not recs:
        raise UserInputError(f"{args.dataset}: no labels for {args.affordance}")
    images = sorted({r.image for r in recs})
    idx = {im: i for i, im in enumerate(images)}
    emb = np.zeros((len(images), eng.info.embedding_dim), np.float32)
    for i in range(0, len(images), 32):
        batch = np.stack([prepare(load_image(ds.root / im), eng.info.preprocess) for im in images[i:i + 32]])
        emb[i:i + len(batch)] = eng.run(batch, None, eng.info.tau_default)["embedding"]
    backbone = None
    if args.weights:
        from ..backbone import ModelSpec, load_backbone

        backbone = load_backbone(ModelSpec(arch=args.arch or "a4d-small-cnn", weights=args.weights))
    ref = None
    if args.bundle:
        from .. import bundle as B
        from ..keys import TrustedKeys

        ref = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted))
    out: dict[str, Any] = {"dataset": str(args.dataset), "model": str(args.model),
                           "synthetic": bool(ds.meta.get("synthetic")), "affordances": {}}
    shots = [int(s) for s in args.shots.split(",") if s]
    learners = [s for s in args.learners.split(",") if s]
    unmeasured: list[str] = []
    for name in args.affordance:
        rows = [r for r in recs if r.affordance == name]
        sel = np.array([idx[r.image] for r in rows])
        zero_shot = None
        if ref is not None and name in ref.names:
            zero_shot = ref.axes.select([name])
        elif backbone is not None:
            zero_shot = backbone.axes([AffordancePrompt.default(name)])
        prompts = [AffordancePrompt.default(name)]
        res = measure_fewshot(emb[sel], np.array([r.label for r in rows]), [r.object_id for r in rows],
                              shots=shots, learners=learners if backbone is not None else
                              [x for x in learners if x != "text"], seeds=args.seeds, name=name,
                              zero_shot_axes=zero_shot, backbone=backbone, prompts=prompts)
        out["affordances"][name] = res
        print(f"\n## {name} ({len(rows)} labelled crops, {len({r.object_id for r in rows})} objects)")
        if res["results"]:
            print(format_table(res))
        else:
            unmeasured.append(_nothing_measured(name, rows, args.shots))
            print(unmeasured[-1])
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=2, default=str)
    if unmeasured:
        raise UserInputError(" ".join(unmeasured))
    return 0


def _nothing_measured(name: str, rows, shots: str) -> str:
    """Why no shot count of ``name`` could be measured, and the fix."""
    from ..discovery.fewshot import MIN_TEST_OBJECTS

    pos = len({r.object_id for r in rows if r.label == 1})
    neg = len({r.object_id for r in rows if r.label != 1})
    few = "positive" if pos <= neg else "negative"
    return (f"{name}: nothing measured: {pos} positive and {neg} negative object(s), and every shot count of "
            f"--shots {shots} needs its draw plus {MIN_TEST_OBJECTS} objects of each class left to test; "
            f"label more {few} objects or pass smaller --shots")


def _probe(args) -> int:
    from pathlib import Path

    from ..discovery.fewshot import format_probe, probe_world
    from ..errors import UserInputError

    models = list(args.model or [])
    if args.baseline and args.baseline != "none":
        from ..shipped import resolve_model

        base = Path(resolve_model(args.baseline))  # the shipped default, from any directory and any install
        if not base.is_file():
            raise UserInputError(f"baseline {args.baseline} does not exist (--baseline none to skip it)")
        models.insert(0, str(base))
    if not models:
        raise UserInputError("nothing to probe: pass --model (or keep the --baseline)")
    try:
        shots = [int(s) for s in args.shots.split(",") if s]
    except ValueError:
        raise UserInputError(f"--shots {args.shots!r}: comma-separated integers") from None
    if not shots or min(shots) < 2 or args.draws < 1:
        raise UserInputError("--shots ≥ 2 each and --draws ≥ 1 are needed")
    res = probe_world(args.world, models, args.affordance, shots, args.draws, args.seed, args.arch, args.threads)
    print(format_probe(res))
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2, default=str)
    unmeasured = _probe_unmeasured(res)
    if unmeasured and len(unmeasured) == len(res["affordances"]):
        raise UserInputError("; ".join(unmeasured))
    for line in unmeasured:
        logging.getLogger("a4d_edge.fewshot").warning("%s", line)
    return 0


def _probe_unmeasured(res: dict) -> list[str]:
    """One line per affordance whose few-shot curve has no measured draw at any shot count, with the fix."""
    lines = []
    for name in res["affordances"]:
        curves = [m["fewshot"][name] for m in res["models"] if name in m.get("fewshot", {})]
        if curves and all(r["draws"] == 0 for c in curves for r in c["rows"]):
            c = curves[0]
            lines.append(f"{name}: no few-shot draw measured: {c['positive_objects']} positive of {c['objects']} "
                         f"objects; each draw needs both classes among its labels and objects left to test: "
                         f"generate a world with more objects (or one where {name} is less rare) or pass smaller "
                         f"--shots")
    return lines
