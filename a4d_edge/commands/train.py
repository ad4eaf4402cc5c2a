"""``a4d-edge train``: fine-tune with the A4D loss (config TOML + --set overrides)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from ..errors import UserInputError
from ..train import VARIANTS, checkpoint_epoch, finished_epochs
from .cliutil import add_parser, quiet_open_clip

# What a resumed run must share with the run whose checkpoints it finds.
RESUME_KEYS = ("arch", "quick_gelu", "image_size", "config_file")


def register(sub) -> None:
    p = add_parser(sub, "train", help="fine-tune a backbone on an a4d dataset with the A4D contrastive loss")
    p.add_argument("--config", default=None, help="TOML with [model] and [train] tables and dataset/out keys")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=3 --set model.arch='a4d-tiny' "
                        "(all keys: --print-config)")
    p.add_argument("--dataset", default=None, help="= --set dataset=DIR (an a4d.dataset/v1 folder)")
    p.add_argument("--out", default=None, help="= --set out=DIR (checkpoints, model.pt, train_report.json)")
    p.add_argument("--variant", choices=VARIANTS, default=None,
                   help="= --set train.variant=V: which tower trains (default: frozen_vision)")
    p.add_argument("--no-resume", action="store_true", help="start again even if checkpoints exist")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    p.add_argument("--print-config", action="store_true", help="print the resolved config (every key) and exit")
    p.set_defaults(func=_train)


def check_resume(cfg) -> None:
    """Refuse what resuming ``cfg.out`` would get wrong: a finished run, another model."""
    out = Path(cfg.out)
    ckpts = sorted(out.glob("checkpoint_epoch*.pt"), key=checkpoint_epoch)
    if not ckpts:
        return
    last = ckpts[-1]
    done = checkpoint_epoch(last)
    finished = finished_epochs(out)
    if finished is not None and finished >= cfg.train.epochs:
        raise UserInputError(f"{out} is a finished run ({done} epoch(s), train.epochs = {cfg.train.epochs}); its "
                             "results stay as they are: pass --no-resume to train again from the start, raise "
                             "train.epochs to train on, or choose another --out")
    import torch

    try:
        state = torch.load(last, map_location="cpu", weights_only=False, mmap=True)
    except Exception as e:  # noqa: BLE001 - torch raises several kinds for a broken file
        raise UserInputError(f"{last}: cannot read the checkpoint to resume from ({type(e).__name__}); "
                             "pass --no-resume to start again") from None
    was = (state.get("config") or {}).get("model") or {}
    now = cfg.model.to_dict()
    diff = [f"{k} {was.get(k)!r} → {now.get(k)!r}" for k in RESUME_KEYS if k in was and was.get(k) != now.get(k)]
    if diff:
        raise UserInputError(f"{out} holds checkpoints of another model ({', '.join(diff)}); pass --no-resume to "
                             "start again there, or choose another --out")


def _train(args) -> int:
    from ..extras import require

    require("torch", "`a4d-edge train`")
    from ..config import load_config
    from ..train.trainer import TrainConfig, train

    overrides = list(args.overrides)
    for key, val in (("dataset", args.dataset), ("out", args.out), ("train.variant", args.variant)):
        if val is not None:
            overrides.append(f"{key}={json.dumps(val)}")
    try:
        cfg = load_config(TrainConfig, args.config, overrides)
    except UserInputError:
        raise
    except ValueError as e:  # TrainParams' own checks (variant, epochs, lr) are plain ValueErrors
        raise UserInputError(f"train config: {e}") from None
    if args.print_config:
        print(json.dumps(dataclasses.asdict(cfg), indent=2))
        return 0
    if not cfg.dataset:
        raise UserInputError("no dataset: pass --dataset DIR or set dataset in the config")
    if not args.no_resume:
        check_resume(cfg)
    with quiet_open_clip():
        report = train(cfg, resume=not args.no_resume, progress=not args.no_progress)
    last = report["history"][-1] if report["history"] else {}
    print(json.dumps({"weights": report["weights"], "last_epoch": last,
                      "zero_shot_test_A": (report["zero_shot_test_A"] or {}).get("accuracy")}, indent=2))
    return 0
