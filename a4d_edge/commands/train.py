"""``a4d-edge train``: fine-tune with the A4D loss (config TOML + --set overrides)."""

from __future__ import annotations

import json

from ..errors import UserInputError


def register(sub) -> None:
    p = sub.add_parser("train", help="fine-tune a backbone on an a4d dataset with the A4D contrastive loss")
    p.add_argument("--config", default=None, help="TOML with [model] and [train] tables and dataset/out keys")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.epochs=3 --set model.arch='a4d-tiny'")
    p.add_argument("--dataset", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--variant", choices=["frozen_text", "frozen_vision", "unfrozen"], default=None)
    p.add_argument("--no-resume", action="store_true", help="start again even if checkpoints exist")
    p.set_defaults(func=_train)


def _train(args) -> int:
    from ..config import load_config
    from ..train.trainer import TrainConfig, train

    overrides = list(args.overrides)
    for key, val in (("dataset", args.dataset), ("out", args.out), ("train.variant", args.variant)):
        if val is not None:
            overrides.append(f"{key}={json.dumps(val)}")
    cfg = load_config(TrainConfig, args.config, overrides)
    if not cfg.dataset:
        raise UserInputError("no dataset: pass --dataset DIR or set dataset in the config")
    report = train(cfg, resume=not args.no_resume)
    last = report["history"][-1] if report["history"] else {}
    print(json.dumps({"weights": report["weights"], "last_epoch": last,
                      "zero_shot_test_A": (report["zero_shot_test_A"] or {}).get("accuracy")}, indent=2))
    return 0
