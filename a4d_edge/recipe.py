"""``a4d-edge recipe default``: rebuild the shipped default model from nothing.

world dataset → train (a4d-small) → round encoder weights to fp16 → calibrate (signed
with the demo key) → export (fp16-stored fused graph, int8 only if it wins here) →
evaluate per setting A–D against the untrained model's zero-shot axes → model card.
Every step is the public command a user would run; this only strings them together.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

log = logging.getLogger(__name__)

DEMO_KEY = "demo_key.DEMO-ONLY.pem"
DEMO_PUB = "demo_key.pub"
DEMO_COMMENT = "DEMO KEY - publicly known, shipped in the repo; never trust it on a real robot"


@dataclass
class RecipeOptions:
    out: str = "models/default"
    work: str = "build/default"
    objects: int = 800
    views: int = 2
    scene_views: int = 3          # crops cut from scene frames, as the runtime's detector boxes cut them
    workers: int = 2
    seed: int = 0
    arch: str = "a4d-small-cnn"   # a ViT from scratch on ~2k crops learnt less (test_A 0.80 vs 0.85 at 600 objects)
    variant: str = "frozen_text"
    epochs: int = 15
    lr: float = 1e-3
    batch_size: int = 32
    tau: float = 0.1
    eval_scenes: int = 30         # world scenes (seed 1000, not the demo's) for the deployed-path accuracy


def _cli(*argv: str) -> None:
    from .cli import main

    log.info("$ a4d-edge %s", " ".join(argv))
    rc = main(list(argv))
    if rc != 0:
        raise RuntimeError(f"a4d-edge {' '.join(argv)} failed with exit code {rc}")


def round_checkpoint_fp16(src: Path, dst: Path) -> None:
    """Encoder weights rounded to fp16 before calibration, so the shipped fp16 graph is the calibrated encoder."""
    import torch

    sd = torch.load(src, map_location="cpu", weights_only=True)
    out = {k: (v.half().float() if k.startswith("visual.") and v.is_floating_point() else v) for k, v in sd.items()}
    torch.save(out, dst)


def zero_shot_baseline(opts: RecipeOptions, dataset: Path) -> dict:
    """The untrained model's zero-shot axes (same architecture and seed), per split."""
    from .backbone import ModelSpec, load_backbone
    from .dataset import load_dataset
    from .train.trainer import ImageCache, evaluate, prompts_for
    from .vocabulary import PROMPT_TEMPLATE

    ds = load_dataset(dataset)
    bb = load_backbone(ModelSpec(arch=opts.arch, seed=opts.seed))
    axes = bb.axes(prompts_for(ds.affordances, PROMPT_TEMPLATE))
    cache = ImageCache(ds, bb.preprocess)
    return {s: evaluate(bb, ds, cache, axes, s) for s in ("test_A", "test_B", "test_C", "test_D")}


def constant_baseline(ds, splits=("test_A", "test_B", "test_C", "test_D")) -> dict:
    """The best constant guess per affordance, chosen on the split itself: an upper bound for
    anything that ignores the image (labels are imbalanced; a rare affordance is mostly 0)."""
    import numpy as np

    out = {}
    for split in splits:
        recs = ds.split(split)
        if not recs:
            continue
        by_aff = {}
        for r in recs:
            by_aff.setdefault(r.affordance, []).append(r.label)
        correct = sum(max(sum(v), len(v) - sum(v)) for v in by_aff.values())
        out[split] = {"n": len(recs), "accuracy": correct / len(recs),
                      "per_affordance": {a: float(max(np.mean(v), 1 - np.mean(v))) for a, v in sorted(by_aff.items())}}
    return out


def build_default(opts: RecipeOptions) -> dict:
    from .dataset import load_dataset
    from .evaluate import SETTINGS, evaluate_graph
    from . import bundle as B
    from .keys import SigningKey, TrustedKeys
    from .runtime.engine import Head, InferenceEngine

    t0 = time.monotonic()
    out, work = Path(opts.out), Path(opts.work)
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    timings = {}
    key = out / DEMO_KEY
    if not key.exists():
        SigningKey.generate(DEMO_COMMENT).save(key)
        shutil.move(str(key) + ".pub", out / DEMO_PUB)
    data = work / "data"
    _cli("world", "generate", "--out", str(data), "--objects", str(opts.objects), "--views", str(opts.views),
         "--scene-views", str(opts.scene_views), "--workers", str(opts.workers), "--seed", str(opts.seed), "--no-progress")
    timings["world_generate_s"] = time.monotonic() - t0
    run = work / "train"
    _cli("train", "--dataset", str(data), "--out", str(run), "--variant", opts.variant,
         "--set", f"model.arch={json.dumps(opts.arch)}", "--set", f"model.seed={opts.seed}",
         "--set", f"train.epochs={opts.epochs}", "--set", f"train.lr={opts.lr}",
         "--set", f"train.batch_size={opts.batch_size}", "--set", f"train.seed={opts.seed}")
    timings["train_s"] = time.monotonic() - t0 - timings["world_generate_s"]
    report = json.loads((run / "train_report.json").read_text())
    rounded = run / "model_fp16_encoder.pt"
    round_checkpoint_fp16(Path(report["weights"]), rounded)
    report["weights"] = str(rounded)
    report_path = run / "train_report_fp16.json"
    report_path.write_text(json.dumps(report, indent=2))
    t1 = time.monotonic()
    _cli("calibrate", "--dataset", str(data), "--train-report", str(report_path), "--key", str(key),
         "--out", str(out / "bundle.a4db"), "--tau", str(opts.tau), "--plot", str(out / "reliability.png"))
    _cli("export", "--train-report", str(report_path), "--bundle", str(out / "bundle.a4db"), "--trusted",
         str(out / DEMO_PUB), "--out", str(out), "--weights-fp16", "--int8", "auto", "--verify-dataset", str(data),
         "--verify-images", "64", "--tau", str(opts.tau))
    timings["calibrate_export_s"] = time.monotonic() - t1
    trusted = TrustedKeys.load([out / DEMO_PUB])
    b = B.verify(B.read(out / "bundle.a4db"), trusted)
    eng = InferenceEngine(out / "model.onnx", threads=2)
    ds = load_dataset(data)
    trained = evaluate_graph(eng, Head(b.axes, b.tables, b.version, b.bundle_id), ds)
    baseline = zero_shot_baseline(opts, data)
    from .world.scene_eval import evaluate_scenes

    scenes = evaluate_scenes(eng, Head(b.axes, b.tables, b.version, b.bundle_id), scenes=opts.eval_scenes)
    timings["total_s"] = time.monotonic() - t0
    export_report = json.loads((out / "export_report.json").read_text())
    result = {"options": asdict(opts), "timings": timings, "trained": {k: vars(v) for k, v in trained.items()},
              "zero_shot_untrained": baseline, "constant_baseline": constant_baseline(ds),
              "scene_crops": scenes, "train_history": report["history"],
              "calibration": b.manifest["calibration"], "export": {k: export_report[k] for k in
              ("chosen", "int8_decision", "parity", "timing_batch1", "size_bytes", "weights_stored_fp16")
              if k in export_report},
              "dataset": {k: ds.meta[k] for k in ("objects", "views", "scene_views", "seen_classes", "unseen_classes",
                                                  "seen_affordances", "unseen_affordances", "label_balance")
                          if k in ds.meta},
              "bundle": b.summary()}
    (out / "recipe_report.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "MODEL_CARD.md").write_text(model_card(result, SETTINGS))
    return result


def model_card(r: dict, settings: dict) -> str:
    o, t = r["options"], r["timings"]
    ex = r["export"]
    lines = [
        "# a4d-edge default model (`models/default`)",
        "",
        "**Synthetic.** Trained and evaluated only on the project's own pybullet affordance world",
        "(no pretrained weights or public datasets could be downloaded where it was built). It shows the",
        "pipeline works end to end; it is not a model of real-world affordances. Bring your own",
        "checkpoint (e.g. the A4D ViT-B-32) and photos through the same commands for real use.",
        "",
        "## Reproduce from nothing",
        "",
        "```sh",
        f"a4d-edge recipe default --out {o['out']} --objects {o['objects']} --views {o['views']} "
        f"--scene-views {o['scene_views']} --epochs {o['epochs']} --seed {o['seed']}",
        "```",
        f"Measured on this machine (2 vCPUs, shared): world {t['world_generate_s'] / 60:.1f} min, "
        f"training {t['train_s'] / 60:.1f} min, calibrate + export {t['calibrate_export_s'] / 60:.1f} min, "
        f"total {t['total_s'] / 60:.1f} min.",
        "",
        "## What it is",
        "",
        f"- Architecture `{o['arch']}` (open_clip-style CLIP, config `a4d_edge/model_configs/{o['arch']}.json`),",
        f"  trained from random initialisation with the A4D loss, variant `{o['variant']}`, {o['epochs']} epochs,",
        f"  lr {o['lr']}, batch {o['batch_size']} images, seed {o['seed']}.",
        "- Encoder weights rounded to fp16 before calibration (the bundle and the graph share that",
        f"  encoder's fingerprint); {100 * ex.get('weights_stored_fp16', 0):.0f} % of the graph's weights are stored as fp16 "
        "(arithmetic stays float32;",
        "  convolutions with BatchNorm folded in by the exporter are no longer fp16-exact and stay float32).",
        f"- Graph precision shipped: **{ex['chosen']}** — {ex['int8_decision']}.",
        f"- Base axis bundle: {r['bundle']}, signed by the **demo key** `{DEMO_KEY}` "
        "(publicly known: never trust it on a real robot; make your own with `a4d-edge keys new`).",
        "",
        "## Data it saw",
        "",
    ]
    d = r["dataset"]
    lines += [
        f"- {d.get('objects')} objects × ({d.get('views')} fixed-distance crops + {d.get('scene_views', 0)} crops cut "
        f"from scene frames) from `a4d-edge world generate --seed {o['seed']}`.",
        f"- Seen classes: {', '.join(d.get('seen_classes', []))}.",
        f"- Unseen classes (settings B, D): {', '.join(d.get('unseen_classes', []))}.",
        f"- Seen affordances: {', '.join(d.get('seen_affordances', []))}; unseen (settings C, D): "
        f"{', '.join(d.get('unseen_affordances', []))}.",
        "- Labels come from physics experiments with the robot's limits as thresholds (`docs/world.md`).",
        "",
        "## Accuracy per setting (decision λ > ½ vs physics label), measured through the fused graph",
        "",
        "| setting | n | default model | untrained zero-shot | best constant guess | ECE (calibrated) | uncertain rate (τ) |",
        "|---|---|---|---|---|---|---|",
    ]
    for split, label in settings.items():
        tr = r["trained"].get(split)
        zs = r["zero_shot_untrained"].get(split, {})
        if not tr:
            lines.append(f"| {label} | 0 | — | — | — | — | — |")
            continue
        cb = r["constant_baseline"].get(split, {})
        lines.append(f"| {label} | {tr['n']} | {tr['accuracy']:.3f} | {zs.get('accuracy', float('nan')):.3f} | "
                     f"{cb.get('accuracy', float('nan')):.3f} | {tr['ece']:.3f} | {tr['uncertain_rate']:.3f} |")
    lines += ["", "The constant guess is the better of always-0 / always-1 per affordance, chosen on the test split",
              "itself: labels are imbalanced, so accuracy has to be read against it."]
    sc = r.get("scene_crops")
    if sc and sc.get("accuracy") is not None:
        lines += ["", "## Accuracy on detector boxes cut from world scenes (what the demo runtime sees)", "",
                  f"{sc['scenes']} scenes (seed {sc['seed']}, not the demo's), {sc['n']} (object, affordance) pairs,",
                  f"physics labels from the simulator oracle: accuracy **{sc['accuracy']:.3f}** vs "
                  f"{sc['constant_guess_accuracy']:.3f} for the best constant guess; uncertain rate "
                  f"{sc['uncertain_rate']:.3f}. Per affordance: "
                  + ", ".join(f"{k} {v:.2f}" for k, v in sc["per_affordance"].items()) + "."]
    cal = r["calibration"]
    lines += [
        "",
        "Unseen affordances (C, D) have no calibration data (identity tables) and rely on the text tower's",
        "zero-shot axes; a text tower trained from scratch on eight words has little to transfer, so expect",
        "near-chance there. That is what discovery (new axes from a few labels) is for.",
        "",
        "## Calibration (isotonic per axis, fitted on `calib`, disjoint from `train`)",
        "",
        "| split | ECE before (raw r) | ECE after (η) |",
        "|---|---|---|",
    ]
    for split in cal.get("ece_before", {}):
        lines.append(f"| {split} | {cal['ece_before'][split]:.3f} | {cal['ece_after'][split]:.3f} |")
    p = ex["parity"]["fp32"]
    lines += [
        "",
        "Reliability diagram: `reliability.png`.",
        "",
        "## Export parity (fused graph vs torch + numpy reference, on dataset crops)",
        "",
        f"fp32: max |Δ| embedding {p['max_abs_embedding']:.1e}, λ {p['max_abs_lambda']:.1e}, η {p['max_abs_prob']:.1e}; "
        f"decision flips {p['decision_flips']}/{p['decisions']}, uncertain flips {p['uncertain_flips']}.",
    ]
    if "int8" in ex["parity"]:
        q = ex["parity"]["int8"]
        lines.append(f"int8: decision flips {q['decision_flips']}/{q['decisions']}, max |Δη| {q['max_abs_prob']:.1e}.")
    lines += ["", "Batch-1 latency here (ms, median): " + ", ".join(
        f"ORT {k} {v['median_ms']:.2f}" for k, v in ex["timing_batch1"].items()), "",
        "Training history (loss, accuracy on train / calib / test_A per epoch) is in `recipe_report.json`.", ""]
    return "\n".join(lines)


def register(sub) -> None:
    p = sub.add_parser("recipe", help="rebuild a shipped model from nothing")
    rs = p.add_subparsers(dest="recipe_command", metavar="NAME")
    rs.required = True
    d = rs.add_parser("default", help="the default model in models/default (world → train → calibrate → export)")
    for f in RecipeOptions.__dataclass_fields__.values():
        d.add_argument("--" + f.name.replace("_", "-"), type=type(f.default), default=f.default)
    d.set_defaults(func=lambda args: (build_default(RecipeOptions(**{k: getattr(args, k) for k in
                                                                    RecipeOptions.__dataclass_fields__})), 0)[1])
