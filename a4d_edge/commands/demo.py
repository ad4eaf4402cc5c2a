"""``a4d-edge demo``: world camera → runtime → live affordances and annotated frames."""

from __future__ import annotations

from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the shipped default model (world camera + runtime)")
    p.add_argument("--model-dir", default="models/default")
    p.add_argument("--out", default="out/demo", help="where annotated PNG frames go")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of streaming")
    p.add_argument("--rate", type=float, default=5.0, help="camera frames per second")
    p.add_argument("--frames", type=int, default=8, help="annotated frames to save")
    p.add_argument("--no-swap", action="store_true", help="do not push a bundle update half-way")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from ..demo import DemoOptions, run_demo

    res = run_demo(DemoOptions(model_dir=Path(args.model_dir), out=Path(args.out), duration=args.duration,
                               rate=args.rate, frames_to_save=args.frames, swap=not args.no_swap))
    return 0 if res["messages"] > 0 else 1
