"""The model flags of every command that loads an encoder (calibrate, export, bench export, ...):
``--arch``, ``--weights`` and friends, a train report's model and prompts, the random-weights guard.

Imports nothing heavy at import time; the encoder is loaded in :func:`backbone_and_prompts`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from .backbone import ModelSpec
from .cliutil import quiet_open_clip
from .errors import UserInputError


def add_model_args(p: argparse.ArgumentParser, random_ok: bool = False) -> None:
    """``--arch``, ``--weights`` and friends; ``random_ok`` (benchmarks) allows a random encoder silently."""
    g = p.add_argument_group("model")
    g.add_argument("--arch", default=None,
                   help="open_clip architecture name (ViT-B-32 unless a train report says otherwise; "
                        "list them with `a4d-edge model list`)")
    g.add_argument("--weights", default=None,
                   help="local weights file (open_clip checkpoint, state dict or A4D checkpoint)")
    g.add_argument("--quick-gelu", action=argparse.BooleanOptionalAction, default=None,
                   help="force QuickGELU (OpenAI-trained weights need it); default: from the arch name")
    g.add_argument("--model-config", default=None, help="extra open_clip JSON model config to register")
    g.add_argument("--seed", type=int, default=0, help="seed for random initialisation")
    if not random_ok:
        g.add_argument("--random-weights", action="store_true",
                       help="allow a randomly initialised encoder (no --weights, no --train-report): "
                            "for smoke tests only, its bundles and graphs mean nothing")


def spec_from_args(args, default_arch: str = "ViT-B-32") -> ModelSpec:
    return ModelSpec(arch=args.arch or default_arch, weights=args.weights, quick_gelu=args.quick_gelu,
                     config_file=args.model_config, seed=args.seed)


def refuse_random(spec: ModelSpec, args, what: str) -> None:
    """A signed bundle or shipped graph for a random encoder only with ``--random-weights``."""
    if spec.weights is None and not getattr(args, "random_weights", True):
        raise UserInputError(f"no --weights and no --train-report: this would {what} for a randomly initialised "
                             f"{spec.arch} encoder; pass --weights FILE or --train-report FILE "
                             "(or --random-weights for a smoke test)")


def report_path(report: str | Path, value: str | None) -> str | None:
    """A path from a train report: absolute, else relative to the report's folder, else relative to
    where train ran (a report that stores paths as train saw them), else the report's folder by name."""
    if value is None:
        return None
    p = Path(value)
    if p.is_absolute():
        return str(p)
    base = Path(report).resolve().parent
    for cand in (base / p, Path.cwd() / p, base / p.name):
        if cand.exists():
            return str(cand)
    return str(base / p)


def model_conflicts(args, model: dict) -> list[str]:
    """Model flags that contradict the train report's model."""
    out = []
    if args.arch is not None and args.arch != model.get("arch"):
        out.append(f"--arch {args.arch} (the report says {model.get('arch')})")
    if args.quick_gelu is not None and model.get("quick_gelu") is not None and args.quick_gelu != model["quick_gelu"]:
        out.append(f"--{'' if args.quick_gelu else 'no-'}quick-gelu (the report says {model['quick_gelu']})")
    if args.model_config is not None and args.model_config != model.get("config_file"):
        out.append(f"--model-config {args.model_config} (the report says {model.get('config_file')})")
    return out


def backbone_and_prompts(args, names, what: str = "sign a bundle"):
    """The encoder and the prompts of ``names``: from ``--train-report`` if given (its model, weights and
    trained prompts), else from the model flags with the default template."""
    from .backbone import load_backbone
    from .train.trainer import load_report, prompts_for
    from .vocabulary import PROMPT_TEMPLATE, AffordancePrompt

    prompts = None
    spec = spec_from_args(args)
    if getattr(args, "train_report", None):
        try:
            rep = load_report(args.train_report)
        except ValueError as e:
            raise UserInputError(str(e)) from None
        bad = model_conflicts(args, rep["model"])
        if bad:
            raise UserInputError(f"{args.train_report} fixes the model; conflicting flags: {', '.join(bad)}")
        model = dict(rep["model"])
        model["config_file"] = report_path(args.train_report, model.get("config_file"))
        spec = ModelSpec(**model)
        spec.weights = args.weights or report_path(args.train_report, rep["weights"])
        trained = {d["name"]: AffordancePrompt.from_dict(d) for d in rep["prompts"]}
        prompts = [trained.get(n) or prompts_for([n], PROMPT_TEMPLATE)[0] for n in names]
    refuse_random(spec, args, what)
    with quiet_open_clip():
        bb = load_backbone(spec)
    if prompts is None:
        prompts = prompts_for(names, PROMPT_TEMPLATE)
    return bb, prompts
