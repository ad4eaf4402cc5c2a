"""``a4d-edge world ...`` (generate, camera, label) and ``a4d-edge camera`` (real sources).

Heavy imports (pybullet, zenoh, cv2) happen inside the handlers only.
"""

from __future__ import annotations

import argparse


def _csv(text: str) -> tuple[str, ...]:
    return tuple(s.strip() for s in text.split(",") if s.strip())


def _add_zenoh_args(p: argparse.ArgumentParser) -> None:
    from ..cliutil import add_endpoint_args

    p.add_argument("--robot", default="robot", help="robot name in the key expression (the runtime's default robot)")
    p.add_argument("--cam", default="cam0", help="camera name in the key expression (the runtime's default camera)")
    p.add_argument("--rate", type=float, default=10.0, help="frames per second")
    p.add_argument("--duration", type=float, default=0.0,
                   help="stop after this many seconds (default 0: until Ctrl-C)")
    add_endpoint_args(p)
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality of published frames (1-100)")


def register(subparsers) -> None:
    from ..cliutil import HelpFormatter, add_parser, add_verbose

    world = subparsers.add_parser("world", help="the synthetic affordance world (pybullet): data, labels, camera",
                                  description="The synthetic affordance world: physics labels and CPU renders.")
    wsub = world.add_subparsers(dest="world_command", metavar="WORLD_COMMAND")
    wsub.required = True

    ev = add_parser(wsub, "eval-scenes", help="accuracy on detector boxes cut from world scenes (physics labels)")
    ev.add_argument("--model", required=True, help="fused graph (.onnx)")
    ev.add_argument("--bundle", required=True, help="axis bundle whose head is fed")
    ev.add_argument("--trusted", action="append", required=True, metavar="KEY.pub",
                    help="a key (or folder of .pub keys) the bundle must verify against (repeatable)")
    ev.add_argument("--scenes", type=int, default=30, help="scenes to render and evaluate")
    ev.add_argument("--seed", type=int, default=1000, help="scene seed (the demo streams seed 0)")
    ev.set_defaults(func=_eval_scenes)

    g = add_parser(wsub, "generate", help="write a dataset (resumable, multiprocess)")
    g.add_argument("--out", required=True, help="dataset folder (created; an interrupted run resumes here)")
    g.add_argument("--objects", type=int, default=60, help="objects to sample and label")
    g.add_argument("--views", type=int, default=2, help="rendered crops per object")
    g.add_argument("--scene-views", type=int, default=0,
                   help="extra crops per object cut from scene frames, as the runtime's detector boxes cut them")
    g.add_argument("--workers", type=int, default=1, help="worker processes (pybullet renders and labels)")
    g.add_argument("--seed", type=int, default=0, help="world seed: the same seed gives the same dataset")
    g.add_argument("--unseen-classes", type=_csv, default=None, metavar="T1,T2",
                   help="object types held out as unseen classes (default: teddy,bin,ramp,lid_box,capsule)")
    g.add_argument("--unseen-affordances", type=_csv, default=None, metavar="A1,A2",
                   help="affordances held out (default: traversable,containable)")
    g.add_argument("--types", type=_csv, default=None, metavar="T1,T2", help="restrict to these object types")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(func=_cmd_generate)

    r = add_parser(wsub, "render", help="render-only foundation data: many views per object with its spec, "
                                         "no physics labels (resumable, multiprocess)")
    r.add_argument("--out", required=True, help="folder (created; an interrupted run resumes here, --objects may grow)")
    r.add_argument("--objects", type=int, default=10000, help="objects to sample and render")
    r.add_argument("--views", type=int, default=4, help="fixed-distance crops per object")
    r.add_argument("--scene-views", type=int, default=1,
                   help="crops per object cut from scene frames, as the runtime's detector boxes cut them")
    r.add_argument("--workers", type=int, default=2, help="rendering processes")
    r.add_argument("--seed", type=int, default=7100,
                   help="world seed (keep it apart from the seeds of labelled worlds you measure on)")
    r.add_argument("--exclude-classes", type=_csv, default=None, metavar="T1,T2",
                   help="object types never rendered (default: the world's unseen classes "
                        "teddy,bin,ramp,lid_box,capsule)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=_cmd_render)

    c = add_parser(wsub, "camera", help="publish rendered multi-object scenes + ROIs over zenoh")
    _add_zenoh_args(c)
    c.add_argument("--seed", type=int, default=0, help="scene seed")
    c.add_argument("--scene-seconds", type=float, default=3.0, help="show a new scene this often")
    c.add_argument("--pool", type=int, default=3, help="scenes pre-rendered before streaming")
    c.add_argument("--task", default=None, help="optional task string carried in the ROI messages")
    c.add_argument("--types", type=_csv, default=None, metavar="T1,T2",
                   help="only these object types in the scenes (the simulator oracle must be told the same)")
    c.add_argument("--min-objects", type=int, default=3, help="objects per scene, at least")
    c.add_argument("--max-objects", type=int, default=6, help="objects per scene, at most")
    c.set_defaults(func=_cmd_world_camera)

    lab = add_parser(wsub, "label", help="run one physics label test and print label and margin")
    lab.add_argument("--type", required=True, dest="object_type", help="object type (see --list-types)")
    lab.add_argument("--seed", type=int, default=0, help="seed of the sampled object")
    lab.add_argument("--affordance", default="all", help="affordance name, or 'all'")
    lab.set_defaults(func=_cmd_label)

    cam = subparsers.add_parser(
        "camera", help="publish frames from a video, image folder, V4L2 device or MCAP recording",
        description="Publish frames from a real source on a4d/<robot>/camera/<cam>/image. With the defaults it "
                    "meets `a4d-edge run` on this machine (robot 'robot', camera 'cam0', tcp/127.0.0.1:7447).",
        formatter_class=HelpFormatter)
    add_verbose(cam)
    cam.add_argument("--source", required=True,
                     help="video file, image folder, device index (0, 1, ...) or .mcap recording (rosbag2 "
                          "sensor_msgs/Image or CompressedImage, or an `a4d-edge record` file)")
    cam.add_argument("--topic", default=None,
                     help="the MCAP topic to replay, e.g. /camera/image_raw (default: its only image topic)")
    cam.add_argument("--as-fast-as-possible", action="store_true",
                     help="do not wait for the recorded times or --rate: send each frame once the runtime has "
                          "answered the previous one (no frame is skipped as stale)")
    cam.add_argument("--reply-timeout", type=float, default=5.0,
                     help="with --as-fast-as-possible: seconds to wait for the runtime's answer to a frame")
    cam.add_argument("--wait-subscriber", type=float, default=10.0,
                     help="seconds to wait for a subscriber (the runtime) before the first frame; 0 = do not wait")
    cam.add_argument("--loop", action="store_true", help="restart files/folders/recordings at the end")
    _add_zenoh_args(cam)
    cam.set_defaults(func=_cmd_source_camera)


def _needs_pybullet(what: str) -> None:
    from ..extras import require

    require("pybullet", f"`a4d-edge world {what}`")


def _cmd_generate(args) -> int:
    _needs_pybullet("generate")
    from .camera import _stop_on_sigterm
    from .generate import (
        DEFAULT_UNSEEN_AFFORDANCES,
        DEFAULT_UNSEEN_CLASSES,
        GenerateConfig,
        format_balance_table,
        generate,
    )

    config = GenerateConfig(
        out=args.out, objects=args.objects, views=args.views, scene_views=args.scene_views, workers=args.workers,
        seed=args.seed,
        unseen_classes=args.unseen_classes if args.unseen_classes is not None else DEFAULT_UNSEEN_CLASSES,
        unseen_affordances=(args.unseen_affordances if args.unseen_affordances is not None
                            else DEFAULT_UNSEEN_AFFORDANCES),
        types=args.types or (), progress_bar=not args.no_progress)
    with _stop_on_sigterm():  # SIGTERM behaves like Ctrl-C: finished objects are kept, the rest resumes later
        meta = generate(config)
    print("SYNTHETIC affordance world — positive rate per object type × affordance")
    print(format_balance_table(meta["label_balance"], meta["affordances"]))
    print(f"{meta['objects_done']} objects; timing {meta['timing']}; dataset at {config.out}")
    return 0


def _cmd_render(args) -> int:
    _needs_pybullet("render")
    import json

    from ..errors import UserInputError
    from .camera import _stop_on_sigterm
    from .pretrain_world import generate_pretrain_world

    if args.objects < 2 or args.views < 1 or args.scene_views < 0 or args.workers < 1:
        raise UserInputError("--objects ≥ 2, --views ≥ 1, --scene-views ≥ 0 and --workers ≥ 1 are needed")
    with _stop_on_sigterm():  # SIGTERM behaves like Ctrl-C: finished objects are kept, the rest resumes later
        info = generate_pretrain_world(args.out, args.objects, args.views, args.scene_views, args.seed, args.workers,
                                       progress=not args.no_progress, exclude_classes=args.exclude_classes)
    print(json.dumps(info, indent=2))
    return 0


def _cmd_label(args) -> int:
    _needs_pybullet("label")
    import numpy as np

    from .catalogue import sample_spec
    from .labels import LABEL_TESTS, label_object

    spec = sample_spec(args.object_type, np.random.default_rng(args.seed))
    names = sorted(LABEL_TESTS) if args.affordance == "all" else [args.affordance]
    print(f"object: {spec.object_type} material={spec.material} size={spec.size:.3f} m params={dict(spec.params)}")
    for name in names:
        res = label_object(spec, name)
        print(f"{name:14s} label={res.label} margin={res.margin:+.4f}")
    return 0


def _cmd_world_camera(args) -> int:
    _needs_pybullet("camera")
    from .camera import StreamConfig, stream_world_camera
    from .scenes import SceneConfig

    scene = SceneConfig(min_objects=args.min_objects, max_objects=args.max_objects, types=tuple(args.types or ()))
    return stream_world_camera(StreamConfig.from_args(args), seed=args.seed, scene_seconds=args.scene_seconds,
                               pool=args.pool, task=args.task, scene_config=scene)


def _cmd_source_camera(args) -> int:
    from .camera import StreamConfig, stream_source_camera

    return stream_source_camera(StreamConfig.from_args(args), source=args.source, loop=args.loop, topic=args.topic,
                                as_fast_as_possible=args.as_fast_as_possible, reply_timeout=args.reply_timeout,
                                wait_subscriber=args.wait_subscriber)


def _eval_scenes(args) -> int:
    _needs_pybullet("eval-scenes")
    import json

    from .. import bundle as B
    from ..keys import TrustedKeys
    from ..runtime.engine import Head, InferenceEngine
    from .scene_eval import evaluate_scenes

    eng = InferenceEngine(args.model, threads=2)
    b = B.verify(B.read(args.bundle), TrustedKeys.load(args.trusted), expect_fingerprint=eng.info.fingerprint)
    res = evaluate_scenes(eng, Head(b.axes, b.tables, b.version, b.bundle_id), scenes=args.scenes, seed=args.seed)
    print(json.dumps(res, indent=2))
    return 0
