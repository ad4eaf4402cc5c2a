"""Arguments several subcommands share (model spec, config overrides)."""

from __future__ import annotations

import argparse

from ..backbone import ModelSpec


def add_model_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("model")
    g.add_argument("--arch", default=None,
                   help="open_clip architecture name (e.g. ViT-B-32, MobileCLIP2-S0, a4d-small)")
    g.add_argument("--weights", default=None,
                   help="local weights file (open_clip checkpoint, state dict or A4D checkpoint)")
    g.add_argument("--quick-gelu", action=argparse.BooleanOptionalAction, default=None,
                   help="force QuickGELU (OpenAI-trained weights need it); default: from the arch name")
    g.add_argument("--model-config", default=None, help="extra open_clip JSON model config to register")
    g.add_argument("--seed", type=int, default=0, help="seed for random initialisation")


def spec_from_args(args, default_arch: str = "ViT-B-32") -> ModelSpec:
    return ModelSpec(arch=args.arch or default_arch, weights=args.weights, quick_gelu=args.quick_gelu,
                     config_file=args.model_config, seed=args.seed)
