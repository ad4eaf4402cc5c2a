"""``a4d-edge demo``: the whole A4D loop — unknown affordance, discovery, new bundle, the planner's pick."""

from __future__ import annotations

from pathlib import Path

from ..learning import LEARNERS, PROTOTYPE
from .cliutil import add_parser

CHECKOUT_MODELS = Path(__file__).resolve().parents[2] / "models" / "default"


def register(sub) -> None:
    p = add_parser(sub, "demo", help="run the main job: the discovery loop on the shipped default model")
    p.add_argument("--model-dir", default=None,
                   help=f"a folder laid out like models/default (default: the checkout's, {CHECKOUT_MODELS})")
    p.add_argument("--out", default="out/demo", help="where annotated PNG frames go")
    p.add_argument("--duration", type=float, default=150.0, help="upper bound in seconds (the story ends earlier)")
    p.add_argument("--rate", type=float, default=5.0, help="camera frames per second")
    p.add_argument("--frames", type=int, default=8, help="annotated frames to save")
    p.add_argument("--task", default="drive onto the low platform", help="the planner's task")
    p.add_argument("--affordance", default="traversable", help="the affordance the task needs")
    p.add_argument("--learner", choices=LEARNERS, default=PROTOTYPE, help="discovery learner")
    p.add_argument("--min-labels", type=int, default=16, help="labels before a new axis is learned")
    p.add_argument("--seed", type=int, default=0, help="world camera seed")
    p.add_argument("--work", default=None, help="keep configs, stores and logs here (default: a temp folder)")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from ..apps.demo import DemoOptions, run_demo

    # Absolute paths: the demo's processes run in their own folder, and it may start from any directory.
    model_dir = (Path(args.model_dir) if args.model_dir else CHECKOUT_MODELS).resolve()
    res = run_demo(DemoOptions(model_dir=model_dir, out=Path(args.out).resolve(), duration=args.duration,
                               rate=args.rate, frames_to_save=args.frames, task=args.task,
                               affordance=args.affordance, learner=args.learner, min_labels=args.min_labels,
                               seed=args.seed, work=Path(args.work).resolve() if args.work else None))
    # The loop ran when crops reached the peer and the gate gave its verdicts. Whether it stood behind an
    # axis (and the planner could pick) is the demo's result, said in the summary — not a failure.
    ran = bool(res.get("crops_stored")) and bool(res.get("verdicts")) and res.get("base_unchanged") is not False
    return 0 if ran else 1
