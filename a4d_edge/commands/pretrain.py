"""``a4d-edge pretrain``: the CLIP-style foundation stage (world images ↔ property captions).

``pretrain world`` renders a label-free world (images + specs); ``pretrain run`` trains
both towers contrastively on world folders (``a4d_edge/train/pretrain.py``);
``pretrain foundation`` trains the image tower on object properties and multi-view
SupCon (``a4d_edge/train/foundation.py``).
"""

from __future__ import annotations

import json
import logging

log = logging.getLogger(__name__)


def register(sub) -> None:
    p = sub.add_parser("pretrain", help="CLIP-style pretraining on world images and property captions")
    ps = p.add_subparsers(dest="pretrain_command", metavar="WHAT")
    ps.required = True

    w = ps.add_parser("world", help="render a label-free world (images + object specs) for pretraining")
    w.add_argument("--out", required=True, help="folder (created; an interrupted run resumes here)")
    w.add_argument("--objects", type=int, default=400, help="world objects to render")
    w.add_argument("--views", type=int, default=2, help="fixed-distance crops per object")
    w.add_argument("--scene-views", type=int, default=2, help="crops cut from scene frames per object")
    w.add_argument("--seed", type=int, default=100, help="world seed (keep it apart from the datasets' seeds)")
    w.add_argument("--workers", type=int, default=2, help="rendering processes")
    w.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    w.set_defaults(func=_world)

    r = ps.add_parser("run", help="pretrain both towers (symmetric InfoNCE image↔caption + view↔view)")
    r.add_argument("--config", default=None, help="TOML with data/out keys and [model], [pretrain] tables")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set pretrain.epochs=4 --set model.arch='a4d-tiny'")
    r.add_argument("--data", action="append", default=None, metavar="DIR[:ROLE+ROLE]",
                   help="world folder, optionally only some object roles (train, calib, test, unseen, pretrain); "
                        "repeatable")
    r.add_argument("--out", default=None, help="run folder (checkpoints, report); overrides the config's out")
    r.add_argument("--no-resume", action="store_true", help="start again even if checkpoints exist")
    r.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    r.set_defaults(func=_run)

    f = ps.add_parser("foundation", help="train the image tower on what objects are: type/material/size/shape "
                                         "heads + multi-view SupCon, on `world render` folders")
    f.add_argument("--config", default=None, help="TOML with data/out keys and [model], [foundation] tables")
    f.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set foundation.epochs=4 --set model.arch='a4d-cnn-128'")
    f.add_argument("--data", action="append", default=None, metavar="DIR",
                   help="world folder (a4d-edge world render); repeatable")
    f.add_argument("--out", default=None, help="run folder (checkpoints, report); overrides the config's out")
    f.add_argument("--no-resume", action="store_true", help="start again even if a checkpoint exists")
    f.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    f.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    f.set_defaults(func=_foundation)


def _world(args) -> int:
    from ..errors import UserInputError
    from ..world.pretrain_world import generate_pretrain_world

    if args.objects < 2 or args.views < 1 or args.scene_views < 0 or args.workers < 1:
        raise UserInputError("--objects ≥ 2, --views ≥ 1, --scene-views ≥ 0 and --workers ≥ 1 are needed")
    info = generate_pretrain_world(args.out, args.objects, args.views, args.scene_views, args.seed, args.workers,
                                   progress=not args.no_progress)
    print(json.dumps(info, indent=2))
    return 0


def _run(args) -> int:
    from ..config import load_config
    from ..errors import UserInputError
    from ..train.pretrain import PretrainConfig, pretrain

    overrides = list(args.overrides)
    if args.data:
        overrides.append(f"data={json.dumps(list(args.data))}")
    if args.out is not None:
        overrides.append(f"out={json.dumps(args.out)}")
    cfg = load_config(PretrainConfig, args.config, overrides)
    if not cfg.data:
        raise UserInputError("no data: pass --data DIR (repeatable) or set data in the config")
    report = pretrain(cfg, resume=not args.no_resume, progress=not args.no_progress)
    last = report["history"][-1] if report["history"] else {}
    print(json.dumps({"weights": report["weights"], "objects": report["objects"], "last_epoch": last}, indent=2))
    return 0


def _foundation(args) -> int:
    import dataclasses

    from ..config import load_config
    from ..errors import UserInputError
    from ..train.foundation import FoundationConfig, train_foundation

    overrides = list(args.overrides)
    if args.data:
        overrides.append(f"data={json.dumps(list(args.data))}")
    if args.out is not None:
        overrides.append(f"out={json.dumps(args.out)}")
    cfg = load_config(FoundationConfig, args.config, overrides)
    if args.print_config:
        print(json.dumps(dataclasses.asdict(cfg), indent=2))
        return 0
    if not cfg.data:
        raise UserInputError("no data: pass --data DIR (repeatable) or set data in the config")
    report = train_foundation(cfg, resume=not args.no_resume, progress=not args.no_progress)
    last = report["history"][-1] if report["history"] else {}
    print(json.dumps({"weights": report.get("weights"), "steps": report.get("steps", report.get("total_steps")),
                      "last_epoch": last}, indent=2))
    return 0
