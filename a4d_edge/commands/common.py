"""Arguments several subcommands share (model spec, config overrides)."""

from __future__ import annotations

import argparse

from ..backbone import ModelSpec
from ..errors import UserInputError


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
