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
folders, read by :mod:`a4d_edge.world.folder` (each object's spec and crops); labels are
never read. The loss terms are :mod:`a4d_edge.train.caption_loss`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..backbone import ModelSpec, load_backbone
from ..config import path_field
from ..errors import ConfigError, UserInputError
from ..preprocess import PreprocessCfg, load_image, normalize, prepare
from .caption_loss import caption_terms, contrastive_loss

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

    data: list[str] = path_field(default_factory=list)
    out: str = path_field("runs/pretrain")
    model: ModelSpec = field(default_factory=lambda: ModelSpec(arch="a4d-small-cnn"))
    pretrain: PretrainParams = field(default_factory=PretrainParams)


@dataclass
class PretrainObject:
    key: int               # stable integer id (for caption seeds)
    object_id: str
    source: str
    spec: Any              # world.catalogue.ObjectSpec (the world is imported inside functions)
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
    from ..world.folder import world_objects

    objects: list[PretrainObject] = []
    images: list[np.ndarray] = []
    for si, text in enumerate(sources):
        root, roles = parse_source(text)
        for obj in world_objects(root, roles):
            if not obj.images:
                continue
            spec = obj.object_spec()
            rows = []
            for p in obj.image_paths():
                rows.append(len(images))
                images.append(prepare(load_image(p), cfg))
            objects.append(PretrainObject(key=si * 1_000_000 + obj.index, object_id=obj.object_id,
                                          source=str(root), spec=spec, facts=object_facts(spec), images=rows))
    if len(objects) < 2:
        raise UserInputError(f"pretrain data {sources}: fewer than two objects with images in the chosen roles")
    return objects, np.stack(images)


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
    from ..world.captions import MATERIAL_WORDS, TYPE_NOUNS
    from .trainer import image_embeddings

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
