"""``a4d-edge recipe default``: rebuild the shipped default model from nothing.

world dataset → [optional, off by default: label-free pretraining world → CLIP-style
pretraining on captions of object properties, ``a4d-edge pretrain``] → A4D fine-tuning (``a4d-edge train``) → BatchNorm
folded and every weight rounded to fp16 → calibrate the base vocabulary (signed with the
demo key) → export (fp16-stored fused graph, int8 only if it wins here) → evaluate per
setting through the graph, few-shot curves of the held-out affordances → the fp16
checkpoint (both towers, for the text learner) → model card from
``a4d_edge/templates/model_card.md``. Each step is a public command or library call a
user would make; this only strings them together and records what came out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import shutil
import string
import time
import typing
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from a4d_edge.config import write_config
from a4d_edge.dataset import TEST_SPLITS
from a4d_edge.shipped import DEMO_KEY, DEMO_PUB
from a4d_edge.train import VARIANTS, finished_epochs

log = logging.getLogger(__name__)

DEMO_COMMENT = "DEMO KEY - publicly known, shipped in the repo; never trust it on a real robot"
CHECKPOINT = "model.pt"
UNSEEN_PROBE = ("containable", "traversable")  # held-out affordances whose few-shot curves the card reports


def _opt(default: Any, help: str) -> Any:  # noqa: A002 - the argparse word
    """A recipe option: its default and its ``--help`` line, kept together as data."""
    return field(default=default, metadata={"help": help})


@dataclass
class RecipeOptions:
    out: str = _opt("models/default", "folder the shipped model is written to")
    work: str = _opt("build/default", "working folder: world, runs, logs (resumable)")
    objects: int = _opt(800, "world objects for the A4D dataset (train + calib + test splits)")
    views: int = _opt(2, "fixed-distance crops per object")
    scene_views: int = _opt(3, "crops per object cut from scene frames, as the runtime's detector boxes cut them")
    workers: int = _opt(2, "world generation processes")
    seed: int = _opt(0, "seed of the world, training and evaluation")
    arch: str = _opt("a4d-small-cnn", "model architecture (a4d-edge model list); a ViT from scratch on ~2k "
                     "crops learnt less (test_A 0.80 vs 0.85 at 600 objects)")
    # stage 1: CLIP-style pretraining, off by default: measured here it did not pay (docs/evaluation.md,
    # "Pretraining inside the world"): setting A 0.836 vs 0.863 without it, the held-out affordances
    # still near chance from 16 labels, and 43 min instead of 16. --pretrain-epochs 24 turns it on.
    pretrain_objects: int = _opt(600, "label-free pretraining world, on top of the dataset's train + calib objects")
    pretrain_views: int = _opt(2, "fixed-distance crops per pretraining object")
    pretrain_scene_views: int = _opt(2, "scene crops per pretraining object")
    pretrain_seed_offset: int = _opt(100, "pretraining world seed = --seed + this (apart from dataset and eval)")
    pretrain_epochs: int = _opt(0, "CLIP-style pretraining epochs inside the world; 0 = none (docs/evaluation.md)")
    pretrain_batch_size: int = _opt(64, "pretraining batch size")
    pretrain_lr: float = _opt(2e-3, "pretraining learning rate")
    view_weight: float = _opt(0.5, "pretraining: weight of the two-views-of-one-object term")
    foundation: str = _opt("", "image-tower weights from `a4d-edge pretrain foundation` (its foundation.pt); the "
                           "A4D fine-tuning starts from them, e.g. with --variant frozen_vision (docs/foundation.md)")
    # stage 2: A4D fine-tuning
    variant: str = _opt("frozen_text", f"which tower trains: {', '.join(VARIANTS[:-1])} or {VARIANTS[-1]} (the "
                        "shipped default: frozen_text, its text tower is random)")
    epochs: int = _opt(15, "A4D fine-tuning epochs")
    lr: float = _opt(1e-3, "A4D fine-tuning learning rate")
    batch_size: int = _opt(32, "A4D fine-tuning batch size (images)")
    caption_weight: float = _opt(0.0, "keep the pretraining's caption terms during fine-tuning at this weight")
    distill_weight: float = _opt(0.0, "keep the starting image tower's embedding (e.g. --foundation) during "
                                 "fine-tuning: weight of mean(1 − cos) to a frozen copy of it (train.distill_weight)")
    vision_lr_scale: float = _opt(1.0, "the image tower's fine-tuning learning rate is --lr × this "
                                  "(train.vision_lr_scale)")
    bf16: bool = _opt(False, "bfloat16 autocast in both training stages (fp32 weights; the export is fp32)")
    tau: float = _opt(0.1, "uncertainty band τ of the shipped graph: uncertain ⇔ τ < η < 1 − τ")
    fold_batchnorm: bool = _opt(True, "fold BatchNorm scales into convolutions so graph weights store as fp16 "
                                "(a4d_edge/train/ship.py)")
    eval_scenes: int = _opt(30, "world scenes (seed 1000, not the demo's) for the deployed-path accuracy")
    fewshot_draws: int = _opt(5, "random label draws per shot count in the few-shot table")

    def __post_init__(self) -> None:
        from a4d_edge.errors import UserInputError

        if self.objects < 2 or self.views < 1 or self.scene_views < 0 or self.workers < 1:
            raise UserInputError("--objects ≥ 2, --views ≥ 1, --scene-views ≥ 0, --workers ≥ 1 are needed")
        if self.pretrain_epochs < 0 or self.pretrain_objects < 0 or self.epochs < 1:
            raise UserInputError("--pretrain-epochs and --pretrain-objects must be ≥ 0, --epochs ≥ 1")
        if self.variant not in VARIANTS:
            raise UserInputError(f"--variant {self.variant!r}: expected {', '.join(VARIANTS[:-1])} or {VARIANTS[-1]}")
        if self.foundation and self.pretrain_epochs:
            raise UserInputError("--foundation and --pretrain-epochs are two ways to start the image tower: choose one")
        if self.distill_weight < 0 or self.vision_lr_scale <= 0:
            raise UserInputError("--distill-weight must be ≥ 0 and --vision-lr-scale > 0")
        if self.distill_weight > 0 and not (self.foundation or self.pretrain_epochs):
            raise UserInputError("--distill-weight keeps the starting image tower's embedding: it needs --foundation "
                                 "or --pretrain-epochs (train.distill_weight needs model.weights)")
        if self.variant == "frozen_vision" and (self.distill_weight > 0 or self.vision_lr_scale != 1.0):
            raise UserInputError("--distill-weight and --vision-lr-scale act on the image tower, which "
                                 "--variant frozen_vision does not train")
        if self.foundation and not Path(self.foundation).is_file():
            raise UserInputError(f"--foundation {self.foundation}: no such file (a foundation.pt from "
                                 "`a4d-edge pretrain foundation`)")


def _cli(*argv: str) -> None:
    from a4d_edge.cli import main

    log.info("$ a4d-edge %s", " ".join(argv))
    rc = main(list(argv))
    if rc != 0:
        raise RuntimeError(f"a4d-edge {' '.join(argv)} failed with exit code {rc}")


def _report_arch(run: Path) -> str | None:
    try:
        arch = (json.loads((run / "train_report.json").read_text()).get("model") or {}).get("arch")
    except (OSError, ValueError, AttributeError):
        return None
    return arch if isinstance(arch, str) else None


def pretrain_config(opts: RecipeOptions, sources: typing.Sequence[str], out: Path):
    """Stage 1's ``a4d-edge pretrain run`` config: the recipe's architecture, seed and pretraining options.

    Paths are absolute: the config file is read relative to its own folder (a source keeps its ``:roles``).
    """
    from a4d_edge.train.pretrain import PretrainConfig

    d = PretrainConfig()
    return dataclasses.replace(
        d, data=[_absolute_source(s) for s in sources], out=str(out.resolve()),
        model=dataclasses.replace(d.model, arch=opts.arch, seed=opts.seed),
        pretrain=dataclasses.replace(d.pretrain, epochs=opts.pretrain_epochs, lr=opts.pretrain_lr,
                                     batch_size=opts.pretrain_batch_size, seed=opts.seed,
                                     view_weight=opts.view_weight, bf16=opts.bf16))


def _absolute_source(source: str) -> str:
    path, sep, roles = source.rpartition(":") if ":" in source else (source, "", "")
    return f"{Path(path).resolve()}{sep}{roles}"


def train_config(opts: RecipeOptions, data: Path, out: Path, init_weights: str | None):
    """Stage 2's ``a4d-edge train`` config: the A4D fine-tuning options, from ``init_weights`` when given."""
    from a4d_edge.train.trainer import TrainConfig

    d = TrainConfig()
    model = dataclasses.replace(d.model, arch=opts.arch, seed=opts.seed,
                                weights=str(Path(init_weights).resolve()) if init_weights else d.model.weights)
    return dataclasses.replace(
        d, dataset=str(data.resolve()), out=str(out.resolve()), model=model,
        train=dataclasses.replace(d.train, variant=opts.variant, epochs=opts.epochs, lr=opts.lr,
                                  batch_size=opts.batch_size, seed=opts.seed, caption_weight=opts.caption_weight,
                                  distill_weight=opts.distill_weight, vision_lr_scale=opts.vision_lr_scale,
                                  bf16=opts.bf16))


def zero_shot_baseline(arch: str, seed: int, dataset: Path, weights: str | None = None,
                       names: typing.Sequence[str] | None = None) -> dict:
    """Zero-shot axes (default prompts) of a model that never saw the A4D loss, per split."""
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.dataset import load_dataset
    from a4d_edge.train.trainer import ImageCache, evaluate, prompts_for
    from a4d_edge.vocabulary import PROMPT_TEMPLATE

    ds = load_dataset(dataset)
    bb = load_backbone(ModelSpec(arch=arch, seed=seed, weights=weights))
    axes = bb.axes(prompts_for(list(names or ds.affordances), PROMPT_TEMPLATE))
    cache = ImageCache(ds, bb.preprocess)
    return {s: evaluate(bb, ds, cache, axes, s) for s in TEST_SPLITS}


def constant_baseline(ds, splits=TEST_SPLITS, names=None) -> dict:
    """The best constant guess per affordance, chosen on the split itself: an upper bound for
    anything that ignores the image (labels are imbalanced; a rare affordance is mostly 0)."""
    from a4d_edge.metrics import constant_guess

    out = {}
    for split in splits:
        recs = [r for r in ds.split(split) if names is None or r.affordance in names]
        if not recs:
            continue
        guess = constant_guess([r.label for r in recs], [r.affordance for r in recs])
        out[split] = {"n": len(recs), "accuracy": guess["accuracy"], "per_affordance": guess["per_group"]}
    return out


def split_meanings(ds) -> dict[str, dict]:
    """What each test split holds, read from its records (not from its name): seen/unseen classes and affordances."""
    seen_c, seen_a = set(ds.meta.get("seen_classes", [])), set(ds.meta.get("seen_affordances", []))
    out = {}
    for split in TEST_SPLITS:
        recs = ds.split(split)
        if not recs:
            continue
        cls = {r.object_class in seen_c for r in recs}
        aff = {r.affordance in seen_a for r in recs}
        c = "seen classes" if cls == {True} else "unseen classes" if cls == {False} else "mixed classes"
        a = "seen affordances" if aff == {True} else "unseen affordances" if aff == {False} else "mixed affordances"
        letter = {("seen classes", "seen affordances"): "A", ("seen classes", "unseen affordances"): "B",
                  ("unseen classes", "seen affordances"): "C",
                  ("unseen classes", "unseen affordances"): "D"}.get((c, a), "—")
        out[split] = {"meaning": f"{c} × {a}", "paper": letter}
    return out


def calibrate_base(data: Path, train_report: Path, key: Path, out: Path, tau: float, plot: Path,
                   names: typing.Sequence[str]) -> dict:
    """``a4d-edge calibrate`` with an explicit axis list: the base bundle holds exactly ``names``.

    Why not the command: it takes every affordance of the dataset, which would put the
    held-out ``traversable`` into the base bundle that discovery is meant to teach.
    Names without calibration records (held-out ``containable``) keep identity tables.
    """
    from a4d_edge import bundle
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.calibrate import calibrate, reliability_diagram
    from a4d_edge.dataset import load_dataset
    from a4d_edge.keys import SigningKey
    from a4d_edge.train.trainer import embed_dataset, load_report, prompts_for
    from a4d_edge.vocabulary import PROMPT_TEMPLATE, AffordancePrompt

    rep = load_report(train_report)
    spec = ModelSpec(**{**rep["model"], "weights": rep["weights"]})
    trained = {d["name"]: AffordancePrompt.from_dict(d) for d in rep["prompts"]}
    prompts = [trained.get(n) or prompts_for([n], PROMPT_TEMPLATE)[0] for n in names]
    bb = load_backbone(spec)
    ds = load_dataset(data)
    axes = bb.axes(prompts)
    z = embed_dataset(bb, ds)
    res = calibrate(z, ds, axes)
    b = bundle.build(axes, res.tables, prompts=prompts, encoder_fingerprint=bb.encoder_fingerprint(), version=1,
                     key=SigningKey.load(key), lineage="base", tau_default=tau,
                     calibration={**res.provenance(), "dataset": str(data),
                                  "synthetic": bool(ds.meta.get("synthetic"))})
    bundle.write(b, out)
    reliability_diagram(z, ds, axes, res.tables, plot)
    return {"summary": b.summary(), "names": list(names), "ece_before": res.ece_before, "ece_after": res.ece_after}


def fewshot_stage(engine, data: Path, checkpoint: Path, arch: str, names: typing.Sequence[str] = UNSEEN_PROBE,
                  draws: int = 5, shots: typing.Sequence[int] = (4, 8, 16, 32)) -> dict:
    """Few-shot curves of held-out affordances on the dataset's test objects, through the graph's embedding.

    Test and unseen-class objects never reached pretraining or fine-tuning, and the
    world folder keeps every object's labels (``progress.jsonl``).
    """
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.train.probe import embed_crops, fewshot_curve, world_crops
    from a4d_edge.train.trainer import prompts_for
    from a4d_edge.vocabulary import PROMPT_TEMPLATE

    crops = world_crops(data, roles=("test", "unseen"), affordances=names)
    z = embed_crops(crops, lambda x: engine.run(x)["embedding"], engine.size, engine.info.preprocess)
    bb = load_backbone(ModelSpec(arch=arch, weights=str(checkpoint)))
    zero = bb.axes(prompts_for(list(names), PROMPT_TEMPLATE))
    return {"objects": "test and unseen-class objects of the dataset", "crops": crops.n,
            "curves": [fewshot_curve(n, z, crops.labels[n], crops.object_ids, shots, draws, seed=0, zero_shot=zero)
                       for n in names]}


def ship_checkpoint(src: Path, out: Path, arch: str) -> dict:
    """The fp16 checkpoint (both towers) and its model config, next to the graph."""
    import torch

    from a4d_edge.backbone import CONFIG_DIR
    from a4d_edge.train.ship import save_fp16

    save_fp16(torch.load(src, map_location="cpu", weights_only=True), out / CHECKPOINT)
    cfg = CONFIG_DIR / f"{arch}.json"
    if cfg.is_file():
        shutil.copyfile(cfg, out / cfg.name)
    return {"checkpoint": CHECKPOINT, "config": cfg.name if cfg.is_file() else None,
            "size_bytes": (out / CHECKPOINT).stat().st_size}


def build_default(opts: RecipeOptions) -> dict:
    from a4d_edge import bundle as B
    from a4d_edge.dataset import load_dataset
    from a4d_edge.evaluate import evaluate_graph
    from a4d_edge.keys import SigningKey, TrustedKeys
    from a4d_edge.runtime.engine import Head, InferenceEngine
    from a4d_edge.train.ship import shippable_checkpoint
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    t_start = time.monotonic()
    out, work = Path(opts.out), Path(opts.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}
    clock = [time.monotonic()]

    def lap(name: str) -> None:
        now = time.monotonic()
        timings[name] = round(now - clock[0], 1)
        clock[0] = now

    key = out / DEMO_KEY
    if not key.exists():
        SigningKey.generate(DEMO_COMMENT).save(key)
        shutil.move(str(key) + ".pub", out / DEMO_PUB)
    data = work / "data"
    _cli("world", "generate", "--out", str(data), "--objects", str(opts.objects), "--views", str(opts.views),
         "--scene-views", str(opts.scene_views), "--workers", str(opts.workers), "--seed", str(opts.seed),
         "--no-progress")
    lap("world_generate_s")
    pre_report = None
    init_weights = None
    foundation_report = None
    if opts.foundation:
        init_weights = str(Path(opts.foundation).resolve())
        found = Path(opts.foundation).with_name("foundation_report.json")
        if found.is_file():
            rep = json.loads(found.read_text())
            foundation_report = {k: rep.get(k) for k in ("data", "objects", "training_objects", "crops", "steps")}
            foundation_report["last"] = (rep.get("history") or [{}])[-1]
    if opts.pretrain_epochs:
        sources = [f"{data}:train+calib"]
        if opts.pretrain_objects:
            pre_world = work / "pretrain_world"
            _cli("pretrain", "world", "--out", str(pre_world), "--objects", str(opts.pretrain_objects),
                 "--views", str(opts.pretrain_views), "--scene-views", str(opts.pretrain_scene_views),
                 "--seed", str(opts.seed + opts.pretrain_seed_offset), "--workers", str(opts.workers), "--no-progress")
            sources.append(str(pre_world))
        lap("pretrain_world_s")
        pre_run = work / "pretrain"
        _cli("pretrain", "run", "--config", str(write_config(pretrain_config(opts, sources, pre_run),
                                                             work / "pretrain.toml")), "--no-progress")
        pre_report = json.loads((pre_run / "pretrain_report.json").read_text())
        init_weights = pre_report["weights"]
        lap("pretrain_s")
    run = work / "train"
    cfg = write_config(train_config(opts, data, run, init_weights), work / "train.toml")
    done = finished_epochs(run)
    if done is not None and done >= opts.epochs and _report_arch(run) == opts.arch:
        log.info("training: %s is a finished run of %d epochs; resuming the recipe after it", run, done)
    else:
        _cli("train", "--config", str(cfg), "--no-progress")
    lap("train_s")
    report = json.loads((run / "train_report.json").read_text())
    rounded = run / "model_shippable.pt"
    ship = shippable_checkpoint(Path(report["weights"]), rounded, opts.arch, fold_bn=opts.fold_batchnorm,
                                seed=opts.seed)
    report["weights"] = str(rounded)
    report_path = run / "train_report_shippable.json"
    report_path.write_text(json.dumps(report, indent=2))
    cal = calibrate_base(data, report_path, key, out / "bundle.a4db", opts.tau, out / "reliability.png",
                         list(BASE_AFFORDANCES))
    # export writes a whole folder (renamed into place); the model folder already holds the bundle and keys,
    # so the graph is exported into the work folder and its files moved beside them
    exported = work / "export"
    _cli("export", "--train-report", str(report_path), "--bundle", str(out / "bundle.a4db"), "--trusted",
         str(out / DEMO_PUB), "--out", str(exported), "--force", "--weights-fp16", "--int8", "auto",
         "--verify-dataset", str(data), "--verify-images", "64", "--tau", str(opts.tau),
         "--backends", "onnxruntime")  # robots run the base install (no openvino): choose among what they have
    for f in sorted(exported.iterdir()):
        if f.name != "bundle.a4db":  # the calibrated bundle in the model folder is the one shipped
            os.replace(f, out / f.name)
    shipped = ship_checkpoint(rounded, out, opts.arch)
    lap("calibrate_export_s")
    trusted = TrustedKeys.load([out / DEMO_PUB])
    b = B.verify(B.read(out / "bundle.a4db"), trusted)
    eng = InferenceEngine(out / "model.onnx", threads=2)
    ds = load_dataset(data)
    head = Head(b.axes, b.tables, b.version, b.bundle_id)
    trained = evaluate_graph(eng, head, ds)
    untrained = zero_shot_baseline(opts.arch, opts.seed, data, names=b.names)
    foundation = zero_shot_baseline(opts.arch, opts.seed, data, init_weights, names=b.names) if init_weights else {}
    from a4d_edge.world.scene_eval import evaluate_scenes

    scenes = evaluate_scenes(eng, head, scenes=opts.eval_scenes)
    lap("evaluate_s")
    fewshot = fewshot_stage(eng, data, out / CHECKPOINT, opts.arch, draws=opts.fewshot_draws)
    lap("fewshot_s")
    timings["total_s"] = round(time.monotonic() - t_start, 1)
    export_report = json.loads((out / "export_report.json").read_text())
    result = {"options": asdict(opts), "timings": timings, "trained": {k: vars(v) for k, v in trained.items()},
              "settings": split_meanings(ds),
              "zero_shot_untrained": untrained, "zero_shot_foundation": foundation,
              "constant_baseline": constant_baseline(ds, names=b.names),
              "scene_crops": scenes, "fewshot": fewshot, "train_history": report["history"],
              "pretrain": ({k: pre_report[k] for k in ("data", "objects", "images", "history", "params")}
                           if pre_report else None),
              "foundation": ({"weights": init_weights, **(foundation_report or {})} if opts.foundation else None),
              "shippable": ship, "shipped_checkpoint": shipped,
              "calibration": b.manifest["calibration"], "calibrated_names": cal["names"],
              "export": {k: export_report[k] for k in
                         ("chosen", "int8_decision", "parity", "timing_batch1", "size_bytes", "weights_stored_fp16",
                          "encoder_fingerprint") if k in export_report},
              "dataset": {k: ds.meta[k] for k in ("objects", "views", "scene_views", "seen_classes", "unseen_classes",
                                                  "seen_affordances", "unseen_affordances", "label_balance")
                          if k in ds.meta},
              "bundle": b.summary(), "bundle_names": list(b.names),
              "files": {p.name: p.stat().st_size for p in sorted(out.iterdir()) if p.is_file()}}
    (out / "recipe_report.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "MODEL_CARD.md").write_text(model_card(result))
    result["files"] = {p.name: p.stat().st_size for p in sorted(out.iterdir()) if p.is_file()}
    (out / "recipe_report.json").write_text(json.dumps(result, indent=2, default=str))
    return result


# ----------------------------------------------------------------------------- model card

FILE_NOTES = {
    "model.onnx": "fused graph the robot runs (encoder + axis head + calibration), onnxruntime only",
    "bundle.a4db": "signed base axis bundle (demo key)",
    CHECKPOINT: "both towers (open_clip state dict, fp16): torch side, discovery's `text` learner",
    "MODEL_CARD.md": "this card",
    "recipe_report.json": "every figure below, the options and the training histories",
    "export_report.json": "export: precision decision, parity, timing, sizes",
    "reliability.png": "reliability diagram before/after calibration",
    DEMO_KEY: "demo signing key (publicly known)",
    DEMO_PUB: "its public key",
}


def _file_note(name: str) -> str:
    if name in FILE_NOTES:
        return FILE_NOTES[name]
    return "model config (open_clip JSON), for `ModelSpec(config_file=...)`" if name.endswith(".json") else ""


def _f(x, digits: int = 3) -> str:
    return "—" if x is None or x != x else f"{x:.{digits}f}"


def load_template(name: str = "model_card.md") -> string.Template:
    return string.Template(resources.files("a4d_edge").joinpath("templates").joinpath(name).read_text(encoding="utf-8"))


def _foundation_text(o: dict, pre: dict | None, last: dict, world: dict | None = None) -> str:
    """Stage 1 of the model card: the pretraining that ran, or that none did."""
    if world:
        end = world.get("last") or {}
        return (f"**World foundation.** Architecture `{o['arch']}`, image tower from `a4d-edge pretrain foundation` "
                f"(`{world['weights']}`): supervised object-property heads (type, material, size, shape) and "
                f"multi-view instance contrast on label-free renders — never an affordance word "
                f"(docs/foundation.md); {world.get('steps', '?')} steps on {world.get('objects', '?')} objects / "
                f"{world.get('crops', '?')} crops of seen classes only, held-out type accuracy "
                f"{_f(end.get('val_type_accuracy'), 2)} at the end. The A4D fine-tuning below starts from it "
                f"(variant `{o['variant']}`).")
    if not pre:
        return (f"**No foundation stage.** Architecture `{o['arch']}` (open_clip CLIP, config "
                f"`a4d_edge/model_configs/{o['arch']}.json`), both towers from random initialisation (seed "
                f"{o['seed']}): nothing can be downloaded where it is built, and CLIP-style pretraining inside the "
                "world (`--pretrain-epochs 24`) did not pay when measured here (docs/evaluation.md). The text "
                "tower stays at its random initialisation, so zero-shot axes are uninformative; held-out "
                "affordances are learnt from labels (below).")
    return (f"**Foundation (CLIP-style pretraining inside the world).** Architecture `{o['arch']}` (open_clip "
            f"CLIP, config `a4d_edge/model_configs/{o['arch']}.json`), both towers from random initialisation, "
            "trained with symmetric InfoNCE between each image and a caption of its object's properties plus an "
            f"image↔image InfoNCE between two views of one object (weight {o['view_weight']}), learnable logit "
            f"scale (temperature {_f(last.get('temperature'))} at the end). Captions (`a4d_edge/world/captions.py`) "
            "say object type, material, colour, size, height, weight and the type's visible shape parameters in "
            "varied wording — never an affordance or antonym word of `a4d_edge/vocabulary.py`, so affordances "
            f"held out below stay unseen. {o['pretrain_epochs']} epochs, batch {o['pretrain_batch_size']} objects "
            f"× 2 views, lr {o['pretrain_lr']} (cosine), seed {o['seed']}, on {pre['objects']} objects / "
            f"{pre['images']} images: " + ", ".join(f"`{s}`" for s in pre["data"]) + ". No test object of the "
            f"dataset below is among them. At the end: zero-shot object type from a caption prompt "
            f"{_f(last.get('type_accuracy'), 2)}, material {_f(last.get('material_accuracy'), 2)}.")


def model_card(r: dict) -> str:
    """Fill ``a4d_edge/templates/model_card.md`` from a recipe report."""
    o, t, ex, d = r["options"], r["timings"], r["export"], r["dataset"]
    defaults = RecipeOptions()
    flags = [f"--out {o['out']}"] + [f"--{k.replace('_', '-')} {v}" for k, v in o.items()
                                      if k not in ("out", "work") and v != getattr(defaults, k)
                                      and not isinstance(v, bool)]
    flags += [f"--{'' if v else 'no-'}{k.replace('_', '-')}" for k, v in o.items()
              if isinstance(v, bool) and v != getattr(defaults, k)]
    stage_names = {"world_generate_s": "world", "pretrain_world_s": "pretraining world", "pretrain_s": "pretraining",
                   "train_s": "A4D fine-tuning", "calibrate_export_s": "calibrate + export", "evaluate_s": "evaluation",
                   "fewshot_s": "few-shot curves"}
    stage_times = ", ".join(f"{stage_names[k]} {v / 60:.1f} min" for k, v in t.items() if k in stage_names)
    rows = []
    for split, m in r.get("settings", {}).items():
        tr = r["trained"].get(split)
        zs = r["zero_shot_untrained"].get(split, {})
        fz = (r.get("zero_shot_foundation") or {}).get(split, {})
        cb = r["constant_baseline"].get(split, {})
        if not tr:
            rows.append(f"| {m['meaning']} | {m['paper']} | `{split}` | 0 | — | — | — | — | — | — |")
            continue
        rows.append(f"| {m['meaning']} | {m['paper']} | `{split}` | {tr['n']} | **{_f(tr['accuracy'])}** | "
                    f"{_f(fz.get('accuracy'))} | {_f(zs.get('accuracy'))} | {_f(cb.get('accuracy'))} | "
                    f"{_f(tr['ece'])} | {_f(tr['uncertain_rate'])} |")
    pre = r.get("pretrain")
    last = pre["history"][-1] if pre and pre.get("history") else {}
    fs = r.get("fewshot")
    if fs:
        from a4d_edge.train.probe import fewshot_table

        fewshot_intro = (f"Held-out affordances (never in any caption, label or prompt during training), learnt from n "
                         f"labelled objects (half positive; one crop each) of the {fs['objects']} ({fs['crops']} "
                         "crops) with a prototype axis — z_a, z_ā = normalised means of the positive and negative "
                         "embeddings from `model.onnx`, decision λ > ½ (`a4d_edge.method.project`) — evaluated on "
                         f"every crop of the other objects; mean ± std over {o['fewshot_draws']} draws. Constant guess "
                         "and the zero-shot axis (default prompts through the shipped text tower) on the same crops.")
        fewshot_table_text = fewshot_table(fs["curves"])
    else:
        fewshot_intro, fewshot_table_text = "Not measured.", ""
    sc = r.get("scene_crops") or {}
    if sc.get("accuracy") is not None:
        scene_text = (f"{sc['scenes']} scenes (seed {sc['seed']}, not the demo's), {sc['n']} (object, affordance) "
                      "pairs of the bundle's axes, physics labels from the simulator oracle: accuracy "
                      f"**{sc['accuracy']:.3f}** "
                      f"vs {sc['constant_guess_accuracy']:.3f} for the best constant guess; uncertain rate "
                      f"{sc['uncertain_rate']:.3f}. Per affordance: "
                      + ", ".join(f"{k} {v:.2f}" for k, v in sc["per_affordance"].items()) + ".")
    else:
        scene_text = "Not measured."
    cal = r["calibration"]
    cal_rows = [f"| {s} | {cal['ece_before'][s]:.3f} | {cal['ece_after'][s]:.3f} |" for s in cal.get("ece_before", {})]
    p = ex["parity"]["fp32"]
    parity = (f"fp32: max |Δ| embedding {p['max_abs_embedding']:.1e}, λ {p['max_abs_lambda']:.1e}, "
              f"η {p['max_abs_prob']:.1e}; decision flips {p['decision_flips']}/{p['decisions']}, "
              f"uncertain flips {p['uncertain_flips']}.")
    if "int8" in ex["parity"]:
        q = ex["parity"]["int8"]
        parity += f"\nint8: decision flips {q['decision_flips']}/{q['decisions']}, max |Δη| {q['max_abs_prob']:.1e}."
    names = r.get("bundle_names", [])
    extra = [n for n in d.get("unseen_affordances", []) if n not in names]
    bundle_note = (f"Not in it: {', '.join(extra)} (held out; the demo teaches it through discovery)." if extra else "")
    files_table = "\n".join(f"| `{n}` | {_file_note(n)} ({size / 1e6:.2f} MB) |"
                            for n, size in r.get("files", {}).items())
    ship = r.get("shippable") or {}
    fields_ = {
        "command": "a4d-edge recipe default " + " ".join(flags),
        "stage_times": stage_times, "total_min": f"{t['total_s'] / 60:.1f}",
        "arch": o["arch"], "foundation_text": _foundation_text(o, pre, last, r.get("foundation")),
        "seed": o["seed"], "variant": o["variant"], "epochs": o["epochs"], "lr": o["lr"], "batch_size": o["batch_size"],
        "finetune_extra": (f", with the pretraining's caption terms kept at weight {o['caption_weight']} so the image "
                           "tower keeps the property structure new affordances are read from"
                           if o.get("caption_weight") else "")
                          + (f", with a distillation term (weight {o['distill_weight']}, mean 1 − cosine) towards "
                             "a frozen copy of the starting image tower, to keep its embedding"
                             if o.get("distill_weight") else "")
                          + (f", the image tower at {o['vision_lr_scale']} × the learning rate"
                             if o.get("vision_lr_scale", 1.0) != 1.0 else ""),
        "bf16": "yes" if o.get("bf16") else "no",
        "fold_note": (f" after folding the scale of {ship['batchnorm_folded']} BatchNorm layers into their "
                      "convolutions (`a4d_edge/train/ship.py`; eval-mode function unchanged)"
                      if ship.get("batchnorm_folded") else ""),
        "fingerprint": str(ex.get("encoder_fingerprint", ""))[:12],
        "fp16_pct": f"{100 * ex.get('weights_stored_fp16', 0):.0f}",
        "precision": ex["chosen"], "int8_decision": ex["int8_decision"],
        "bundle": r["bundle"], "demo_key": DEMO_KEY, "bundle_names": ", ".join(f"`{n}`" for n in names),
        "bundle_note": bundle_note, "files_table": files_table, "out": o["out"], "checkpoint": CHECKPOINT,
        "objects": d.get("objects"), "views": d.get("views"), "scene_views": d.get("scene_views", 0),
        "seen_classes": ", ".join(d.get("seen_classes", [])), "unseen_classes": ", ".join(d.get("unseen_classes", [])),
        "seen_affordances": ", ".join(d.get("seen_affordances", [])),
        "unseen_affordances": ", ".join(d.get("unseen_affordances", [])),
        "settings_table": "\n".join(rows), "fewshot_intro": fewshot_intro, "fewshot_table": fewshot_table_text,
        "scene_text": scene_text, "calibration_table": "\n".join(cal_rows), "parity_text": parity,
        "latency": ", ".join(f"ORT {k} {v['median_ms']:.2f}" for k, v in ex["timing_batch1"].items()),
    }
    return load_template().substitute(fields_)


# ----------------------------------------------------------------------------- CLI


def _add_option(parser: argparse.ArgumentParser, name: str, tp, default, help: str) -> None:  # noqa: A002
    flag = "--" + name.replace("_", "-")
    if tp is bool:
        parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=help)
    else:
        parser.add_argument(flag, type=tp, default=default, metavar=tp.__name__.upper(), help=help)


def register(sub) -> None:
    p = sub.add_parser("recipe", help="rebuild a shipped model from nothing")
    rs = p.add_subparsers(dest="recipe_command", metavar="NAME")
    rs.required = True
    d = rs.add_parser("default", help="the default model in models/default (world → [pretrain] → train → calibrate "
                                      "→ export → evaluate)")
    hints = typing.get_type_hints(RecipeOptions)
    for f in fields(RecipeOptions):
        _add_option(d, f.name, hints[f.name], f.default, f.metadata["help"])
    d.set_defaults(func=lambda args: (build_default(RecipeOptions(**{f.name: getattr(args, f.name)
                                                                    for f in fields(RecipeOptions)})), 0)[1])
