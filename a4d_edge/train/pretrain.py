"""CLIP-style pretraining inside the world: the foundation the paper takes from CLIP.

Why: a model trained from scratch with the A4D loss on seven affordances keeps only
what those seven need, so an affordance it was never taught cannot be read off its
embedding. Here both towers first learn what objects *are*: symmetric InfoNCE between
an image and a caption of its object's properties (:mod:`a4d_edge.world.captions`,
never an affordance word) with a learnable logit scale as in open_clip, plus an
image↔image InfoNCE between two views of the same object. Batches hold distinct
objects; objects whose captions come out identical count as positives of each other.

Seeded and resumable like :mod:`a4d_edge.train.trainer`: a checkpoint per epoch, the
batch order and captions depend only on (seed, epoch), tqdm progress. Data are world
dataset folders (``progress.jsonl`` holds each object's spec); labels are never read.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..backbone import ModelSpec, load_backbone
from ..errors import ConfigError, UserInputError
from ..preprocess import PreprocessCfg, load_image, normalize, prepare

log = logging.getLogger(__name__)

ALL_ROLES = ("train", "calib", "test", "unseen", "pretrain")


@dataclass
class PretrainParams:
    epochs: int = 8
    batch_size: int = 64            # objects per step; each brings two views (2 × batch images)
    lr: float = 2e-3
    min_lr: float = 1e-5            # cosine decay floor
    warmup_steps: int = 50
    weight_decay: float = 0.1       # not on gains, biases, norms, embeddings or the logit scale
    view_weight: float = 0.5        # weight of the image↔image term against the image↔caption term
    # one-property captions (a4d_edge.world.captions.FOCUSES), images of equal value are positives
    focuses: list[str] = field(default_factory=lambda: ["type", "material", "size", "shape"])
    focus_weight: float = 1.0       # weight of that term
    focus_per_object: int = 2       # one-property captions per object and step (random properties)
    init_temperature: float = 0.07  # open_clip's start: logit scale = log(1/0.07)
    max_logit_scale: float = 100.0
    seed: int = 0
    threads: int = 2
    shift_px: int = 4               # random translation (no scaling: apparent size tells real size)
    hflip: bool = True
    max_steps_per_epoch: int = 0    # 0: every object once per epoch
    bf16: bool = True               # bfloat16 autocast (fp32 weights): ~1.6× faster on CPUs with AVX512-BF16/AMX

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 2 or self.lr <= 0 or self.init_temperature <= 0:
            raise ConfigError("pretrain: epochs ≥ 1, batch_size ≥ 2, lr > 0 and init_temperature > 0 are needed")
        if self.view_weight < 0 or self.focus_weight < 0:
            raise ConfigError("pretrain: view_weight and focus_weight must be ≥ 0")
        from ..world.captions import FOCUSES

        bad = [f for f in self.focuses if f not in FOCUSES]
        if bad:
            raise ConfigError(f"pretrain.focuses {bad}; known: {', '.join(FOCUSES)}")


@dataclass
class PretrainConfig:
    """``data``: world dataset folders, each optionally ``PATH:role+role`` to keep only those roles."""

    data: list[str] = field(default_factory=list)
    out: str = "runs/pretrain"
    model: ModelSpec = field(default_factory=lambda: ModelSpec(arch="a4d-small-cnn"))
    pretrain: PretrainParams = field(default_factory=PretrainParams)


@dataclass
class PretrainObject:
    key: int               # stable integer id (for caption seeds)
    object_id: str
    source: str
    spec: Any              # world.objects.ObjectSpec (the world imports pybullet: not at import time)
    facts: Any             # world.labels.ObjectFacts
    images: list[int]      # rows of the image array


def parse_source(text: str) -> tuple[Path, tuple[str, ...]]:
    path, sep, roles = text.rpartition(":") if ":" in text else (text, "", "")
    if not sep:
        return Path(text), ALL_ROLES
    chosen = tuple(r for r in roles.split("+") if r)
    bad = [r for r in chosen if r not in ALL_ROLES]
    if bad or not chosen:
        raise UserInputError(f"pretrain data {text!r}: roles {bad or roles!r}; known: {', '.join(ALL_ROLES)}")
    return Path(path), chosen


def load_objects(sources: list[str], cfg: PreprocessCfg) -> tuple[list[PretrainObject], np.ndarray]:
    """Objects (spec, facts, image rows) of the chosen roles, and their images prepared as uint8."""
    from ..world.captions import object_facts
    from ..world.catalogue import ObjectSpec
    from ..world.generate import PROGRESS_FILE

    objects: list[PretrainObject] = []
    images: list[np.ndarray] = []
    for si, text in enumerate(sources):
        root, roles = parse_source(text)
        prog = root / PROGRESS_FILE
        if not prog.is_file():
            raise FileNotFoundError(f"{prog} does not exist: pretraining reads world folders (a4d-edge world generate)")
        by_image_dir: dict[str, list[Path]] = {}
        for p in sorted((root / "images").glob("*.png")):
            by_image_dir.setdefault(p.stem.rsplit("_", 1)[0], []).append(p)
        with open(prog) as f:
            markers = [json.loads(line) for line in f if line.strip()]
        for m in markers:
            if m.get("role") not in roles:
                continue
            files = by_image_dir.get(m["object_id"], [])
            if len(files) < 1:
                continue
            spec = ObjectSpec.from_dict(m["spec"])
            rows = []
            for p in files:
                rows.append(len(images))
                images.append(prepare(load_image(p), cfg))
            objects.append(PretrainObject(key=si * 1_000_000 + int(m["index"]), object_id=m["object_id"],
                                          source=str(root), spec=spec, facts=object_facts(spec), images=rows))
    if len(objects) < 2:
        raise UserInputError(f"pretrain data {sources}: fewer than two objects with images in the chosen roles")
    return objects, np.stack(images)


# ----------------------------------------------------------------------------- a render-only world

PRETRAIN_WORLD_FILE = "pretrain_world.json"


def _render_job(args):
    from ..world.catalogue import sample_spec
    from ..world.generate import object_streams
    from ..world.render import encode_png, render_object_scene_crops, render_object_views

    seed, job, views, scene_views, camera = args
    scene_rng, render_rng = object_streams(seed, job.index)
    spec = sample_spec(job.object_type, scene_rng)
    pngs = [(f"images/{job.object_id}_v{v}.png", encode_png(rgb))
            for v, rgb in enumerate(render_object_views(spec, render_rng, views, camera))]
    if scene_views:
        pngs += [(f"images/{job.object_id}_s{v}.png", encode_png(rgb))
                 for v, rgb in enumerate(render_object_scene_crops(spec, render_rng, scene_views, camera))]
    return job, spec, pngs


def generate_pretrain_world(out: str | Path, objects: int, views: int = 2, scene_views: int = 2, seed: int = 100,
                            workers: int = 2, progress: bool = True,
                            exclude_classes: tuple[str, ...] | None = None) -> dict:
    """Images of ``objects`` world objects (every seen type, in turn) with their specs, and no labels.

    Why not ``world generate``: pretraining never reads a label, and the physics
    experiments cost about as much as the renders. Same layout (``images/``,
    ``progress.jsonl`` with role ``pretrain``), same per-object seeding, resumable the
    same way: images first, then the object's marker line.

    ``exclude_classes`` (default: the world's unseen classes,
    ``world.generate.DEFAULT_UNSEEN_CLASSES``) never appear: a foundation that has seen
    them would make every unseen-class measurement downstream a seen one.
    """
    import multiprocessing
    import os

    from ..fsutil import atomic_write_bytes, atomic_write_text
    from ..world.generate import PROGRESS_FILE, GenerateConfig, _worker_ignores_signals, plan_objects, prepare_assets

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    from ..world.catalogue import type_names
    from ..world.generate import DEFAULT_UNSEEN_CLASSES

    excluded = tuple(DEFAULT_UNSEEN_CLASSES if exclude_classes is None else exclude_classes)
    unknown = [t for t in excluded if t not in type_names()]
    if unknown:
        raise UserInputError(f"unknown object type(s) to exclude {unknown}; known: {', '.join(type_names())}")
    kept = tuple(t for t in type_names() if t not in excluded)
    if not kept:
        raise UserInputError("every object type is excluded: nothing to render")
    cfg = GenerateConfig(out=out, objects=objects, views=views, scene_views=scene_views, seed=seed, workers=workers,
                         types=kept, unseen_classes=(), unseen_affordances=())
    ident = {"seed": seed, "views": views, "scene_views": scene_views, "types": list(cfg.types)}
    meta = out / PRETRAIN_WORLD_FILE
    if meta.is_file() and json.loads(meta.read_text()).get("generator") != ident:
        raise UserInputError(f"{out} holds a pretraining world with other settings; "
                             "use a new folder or the same settings")
    done = set()
    prog = out / PROGRESS_FILE
    if prog.is_file():
        good = []
        for line in prog.read_text().splitlines(keepends=True):
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                continue
            if line.endswith("\n") and "object_id" in d:
                done.add(d["object_id"])
                good.append(line)
        atomic_write_text(prog, "".join(good))
    jobs = [j for j in plan_objects(cfg) if j.object_id not in done]
    prepare_assets()
    t0 = time.monotonic()
    args = [(seed, j, views, scene_views, cfg.camera) for j in jobs]
    pool = None
    try:
        if workers > 1 and len(jobs) > 1:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            pool = ctx.Pool(min(workers, len(jobs)), initializer=_worker_ignores_signals)
            results: Iterator[Any] = pool.imap_unordered(_render_job, args, chunksize=1)
        else:
            results = map(_render_job, args)
        from tqdm import tqdm

        with open(prog, "a") as f:
            for job, spec, pngs in tqdm(results, total=len(jobs), desc="pretrain world", unit="obj",
                                        disable=not progress):
                for rel, data in pngs:
                    atomic_write_bytes(out / rel, data)
                f.write(json.dumps({"object_id": job.object_id, "index": job.index, "role": "pretrain",
                                    "spec": spec.to_dict(), "images": len(pngs)}, sort_keys=True) + "\n")
                f.flush()
                os.fsync(f.fileno())
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    info = {"generator": ident, "objects": objects, "synthetic": True, "labels": False,
            "seconds": round(time.monotonic() - t0, 1), "new_objects": len(jobs)}
    atomic_write_text(meta, json.dumps(info, indent=2))
    log.info("pretraining world: %d new object(s) in %.0f s at %s", len(jobs), info["seconds"], out)
    return info


def _augment(batch: np.ndarray, rng: np.random.Generator, shift: int, hflip: bool) -> np.ndarray:
    out = batch.copy()
    if hflip:
        flip = rng.random(len(out)) < 0.5
        out[flip] = out[flip][:, :, ::-1]
    if shift:
        s = out.shape[1]
        padded = np.pad(out, ((0, 0), (shift, shift), (shift, shift), (0, 0)), mode="edge")
        for i, (dy, dx) in enumerate(rng.integers(0, 2 * shift + 1, size=(len(out), 2))):
            out[i] = padded[i, dy:dy + s, dx:dx + s]
    return out


def encode_text_trimmed(model, tokens):
    """``model.encode_text`` on tokens cut after the longest caption's end token.

    Why: captions here are 5–30 tokens in a 32-token context, and the text tower's mask is
    causal, so positions after a caption's end token never reach its pooled feature:
    cutting them gives the same features for a fraction of the cost.
    """
    import torch
    from open_clip.model import text_global_pool

    mask = getattr(model, "attn_mask", None)
    if mask is None or getattr(model, "text_pool_type", "argmax") != "argmax" or not hasattr(model, "transformer"):
        return model.encode_text(tokens)
    n = int(tokens.argmax(dim=-1).max()) + 1
    t = tokens[:, :n]
    x = model.token_embedding(t) + model.positional_embedding[:n]
    x = model.transformer(x, attn_mask=mask[:n, :n])
    x = model.ln_final(x)
    x = text_global_pool(x, t, model.text_pool_type)
    if model.text_projection is not None:
        proj = model.text_projection
        x = proj(x) if isinstance(proj, torch.nn.Linear) else x @ proj
    return x


def contrastive_loss(a, b, logit_scale, positives=None):
    """Symmetric InfoNCE between rows of unit ``a`` and ``b``.

    ``positives`` [len(a), len(b)] 0/1: which pairs match (each row and column needs one);
    the target of each row (and column) is uniform over its matches. None: the diagonal.
    """
    import torch
    import torch.nn.functional as F

    logits = logit_scale * a @ b.T
    if positives is None:
        labels = torch.arange(len(a))
        return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels)) / 2
    m = positives.float()
    return (F.cross_entropy(logits, m / m.sum(1, keepdim=True))
            + F.cross_entropy(logits.T, m.T / m.T.sum(1, keepdim=True))) / 2


def caption_targets(keys: list[str]):
    """Pairs with equal keys match: identical captions (or one object's images) are not negatives."""
    import torch

    return torch.tensor([[a == b for b in keys] for a in keys], dtype=torch.float32)


def caption_terms(model, tokenizer, z_views, objects, seed: int, draw: int, focuses, scale, keys=None,
                  per_object: int = 2):
    """The image↔caption terms of one batch: (full-caption loss, one-property loss, caption embeddings).

    ``z_views``: unit image embeddings, one [B, D] tensor per view of the same B objects;
    ``objects``: (key, spec, facts) per row. Full captions match each other when their
    ``keys`` are equal (default: identical text). Each object also gets ``per_object``
    one-property captions (random properties from ``focuses``); an image matches such a
    caption when its object has the same value of that property (``property_key``).
    Captions come from ``caption_rng(seed, key, draw + i)``: deterministic.
    """
    import torch
    import torch.nn.functional as F

    from ..world.captions import caption, caption_rng, focused_caption, property_key

    texts = [caption(spec, caption_rng(seed, k, draw), facts) for k, spec, facts in objects]
    # full captions and one-property ones apart: each batch is cut at its own longest caption
    zt = F.normalize(encode_text_trimmed(model, tokenizer(texts)).float(), dim=-1)

    def all_views(z_text, pos):
        return sum(contrastive_loss(z, z_text, scale, pos) for z in z_views) / len(z_views)

    l_full = all_views(zt, caption_targets(list(keys) if keys is not None else texts))
    l_focus = torch.zeros(())
    if focuses and per_object:
        f_texts, f_of = [], []
        for j, (k, spec, facts) in enumerate(objects):
            rng = caption_rng(seed, k, draw + 1)
            for f in rng.choice(list(focuses), size=min(per_object, len(focuses)), replace=False):
                f_texts.append(focused_caption(spec, rng, facts, str(f))[0])
                f_of.append((j, str(f)))
        values = {f: [property_key(spec, facts, f) for _, spec, facts in objects] for f in set(f for _, f in f_of)}
        pos = torch.tensor([[values[f][i] == values[f][j] for j, f in f_of] for i in range(len(objects))],
                           dtype=torch.float32)
        zf = F.normalize(encode_text_trimmed(model, tokenizer(f_texts)).float(), dim=-1)
        l_focus = all_views(zf, pos)
    return l_full, l_focus, zt


def _param_groups(model, weight_decay: float):
    decay: list[Any] = []
    no_decay: list[Any] = []
    for n, p in model.named_parameters():
        if not p.requires_grad:
            continue
        exclude = p.ndim < 2 or "bn" in n or "ln" in n or "bias" in n or "logit_scale" in n or "embedding" in n
        (no_decay if exclude else decay).append(p)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]


def _lr_at(step: int, total: int, p: PretrainParams) -> float:
    if step < p.warmup_steps:
        return p.lr * (step + 1) / p.warmup_steps
    t = (step - p.warmup_steps) / max(1, total - p.warmup_steps)
    return p.min_lr + 0.5 * (p.lr - p.min_lr) * (1 + math.cos(math.pi * min(1.0, t)))


def _latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted(out.glob("pretrain_epoch*.pt"), key=lambda q: int(q.stem.split("epoch")[1]))
    return ckpts[-1] if ckpts else None


def probe_types(bb, objects: list[PretrainObject], images: np.ndarray, limit: int = 400) -> dict:
    """Zero-shot type and material accuracy (caption-style prompts) on the first view of some objects."""
    from ..method import l2_normalize
    from ..train.trainer import image_embeddings
    from ..world.captions import MATERIAL_WORDS, TYPE_NOUNS

    objs = objects[:limit]
    z = l2_normalize(image_embeddings(bb, images[[o.images[0] for o in objs]]))
    out = {}
    for what, names, prompt in (
            ("type", sorted(TYPE_NOUNS), lambda n: f"a photo of a {TYPE_NOUNS[n][0]}"),
            ("material", sorted(MATERIAL_WORDS), lambda n: f"an object made of {MATERIAL_WORDS[n][1][0]}")):
        zt = l2_normalize(bb.text_embeddings([prompt(n) for n in names]))
        pred = np.asarray(names)[np.argmax(z @ zt.T, axis=1)]
        truth = np.asarray([o.spec.object_type if what == "type" else o.spec.material for o in objs])
        out[f"{what}_accuracy"] = float(np.mean(pred == truth))
    return out


def pretrain(cfg: PretrainConfig, resume: bool = True, progress: bool = True, stop_after: int | None = None) -> dict:
    """Pretrain both towers; returns the report also written to ``out/pretrain_report.json``.

    ``stop_after`` ends after that many epochs of this call (tests use it to simulate an
    interrupted run; the learning-rate schedule still spans ``epochs``).
    """
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from .trainer import seed_everything

    p = cfg.pretrain
    torch.set_num_threads(p.threads)
    seed_everything(p.seed)
    bb = load_backbone(cfg.model)
    model = bb.model
    objects, images = load_objects(cfg.data, bb.preprocess)
    log.info("pretraining on %d objects, %d images from %s", len(objects), len(images), ", ".join(cfg.data))
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    model.visual.to(memory_format=torch.channels_last)  # ~1.5× faster convolutions on CPU; same weights
    for prm in model.parameters():
        prm.requires_grad_(True)
    with torch.no_grad():
        model.logit_scale.fill_(math.log(1 / p.init_temperature))
    opt = torch.optim.AdamW(_param_groups(model, p.weight_decay), lr=p.lr, betas=(0.9, 0.98), eps=1e-6)
    n_steps = len(range(0, len(objects) - 1, p.batch_size))
    if p.max_steps_per_epoch:
        n_steps = min(n_steps, p.max_steps_per_epoch)
    total = n_steps * p.epochs
    history, start_epoch = [], 0
    ck = _latest_checkpoint(out) if resume else None
    if ck is not None:
        state = torch.load(ck, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history, start_epoch = state["history"], state["epoch"]
        log.info("resumed from %s (epoch %d)", ck, start_epoch)
    t0 = time.monotonic()
    last_epoch = p.epochs if stop_after is None else min(p.epochs, start_epoch + stop_after)
    for epoch in range(start_epoch, last_epoch):
        rng = np.random.default_rng([p.seed, epoch])
        order = rng.permutation(len(objects))
        torch.manual_seed(p.seed * 1000 + epoch)
        model.train()
        stats: dict[str, list[float]] = {"loss": [], "image_text": [], "focused": [], "image_image": [],
                                         "accuracy": []}
        bar = tqdm(range(n_steps), desc=f"pretrain {epoch + 1}/{p.epochs}", disable=not progress, unit="batch")
        for s in bar:
            step = epoch * n_steps + s
            idx = order[s * p.batch_size:(s + 1) * p.batch_size]
            if len(idx) < 2:
                continue
            objs = [objects[i] for i in idx]
            rows = [rng.choice(o.images, size=2, replace=len(o.images) < 2) for o in objs]
            v = _augment(images[np.concatenate([[r[0] for r in rows], [r[1] for r in rows]])], rng, p.shift_px,
                         p.hflip)
            for g in opt.param_groups:
                g["lr"] = _lr_at(step, total, p)
            x = torch.from_numpy(normalize(v, bb.preprocess)).contiguous(memory_format=torch.channels_last)
            b = len(objs)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p.bf16):
                zi = F.normalize(model.encode_image(x).float(), dim=-1)
                scale = model.logit_scale.exp().clamp(max=p.max_logit_scale)
                l_it, l_f, zt = caption_terms(model, bb.tokenizer, [zi[:b], zi[b:]],
                                              [(o.key, o.spec, o.facts) for o in objs], p.seed,
                                              (epoch * 1000 + s) * 16, p.focuses, scale,
                                              per_object=p.focus_per_object)
            l_ii = contrastive_loss(zi[:b], zi[b:], scale) if p.view_weight else torch.zeros(())
            loss = l_it + p.focus_weight * l_f + p.view_weight * l_ii
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            with torch.no_grad():
                model.logit_scale.clamp_(0, math.log(p.max_logit_scale))
                acc = float(((zi[:b] @ zt.T).argmax(1) == torch.arange(b)).float().mean())
            for k, val in (("loss", loss.item()), ("image_text", l_it.item()), ("focused", l_f.item()),
                           ("image_image", l_ii.item()), ("accuracy", acc)):
                stats[k].append(val)
            bar.set_postfix(loss=f"{np.mean(stats['loss'][-20:]):.3f}", T=f"{1 / scale.item():.3f}")
        probe = probe_types(bb, objects, images)
        history.append({"epoch": epoch + 1, **{k: float(np.mean(v)) for k, v in stats.items() if v},
                        "temperature": float(1 / model.logit_scale.exp().clamp(max=p.max_logit_scale).item()),
                        **probe, "elapsed_s": time.monotonic() - t0})
        log.info("pretrain epoch %d: loss %.3f (image-text %.3f, one-property %.3f, image-image %.3f), batch accuracy "
                 "%.2f, zero-shot type %.2f material %.2f", epoch + 1, history[-1]["loss"], history[-1]["image_text"],
                 history[-1]["focused"], history[-1]["image_image"], history[-1]["accuracy"], probe["type_accuracy"],
                 probe["material_accuracy"])
        tmp = out / f".pretrain_epoch{epoch + 1}.pt.tmp"
        torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                    "history": history, "config": {"model": cfg.model.to_dict(), "pretrain": asdict(p),
                                                   "data": list(cfg.data)}}, tmp)
        tmp.replace(out / f"pretrain_epoch{epoch + 1}.pt")
    if last_epoch < p.epochs:
        return {"history": history, "stopped_at_epoch": last_epoch}
    final = out / "pretrained.pt"
    model.visual.to(memory_format=torch.contiguous_format)
    torch.save(model.state_dict(), final)
    report = {"data": list(cfg.data), "objects": len(objects), "images": int(len(images)), "history": history,
              "weights": str(final), "model": cfg.model.to_dict(), "params": asdict(p),
              "encoder_fingerprint": bb.encoder_fingerprint(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "pretrain_report.json").write_text(json.dumps(report, indent=2))
    return report
