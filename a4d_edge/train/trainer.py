"""Training loop: seeded, resumable, a checkpoint per epoch, progress bars.

Variants (docs/design.md §2): ``frozen_text`` trains the image tower, ``frozen_vision`` the
text tower (the default for discovery: the encoder stays fixed, so every update is a
small axis bundle), ``unfrozen`` both.
"""

from __future__ import annotations

import json
import logging
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..backbone import Backbone, ModelSpec, load_backbone
from ..config import ConfigError, path_field
from ..dataset import Dataset, Record, load_dataset
from ..method import AxisSet, decide, project
from ..preprocess import load_image, normalize, prepare
from ..vocabulary import PROMPT_TEMPLATE, AffordancePrompt
from . import VARIANTS, checkpoint_epoch

log = logging.getLogger(__name__)


@dataclass
class TrainParams:
    variant: str = "frozen_vision"
    epochs: int = 5
    batch_size: int = 32           # images per step (each with all its labelled axes)
    lr: float = 1e-4
    weight_decay: float = 0.01
    temperature: float = 0.07
    seed: int = 0
    threads: int = 2
    prompt_template: str = PROMPT_TEMPLATE
    max_steps_per_epoch: int = 0   # 0: the whole split
    hflip: bool = True             # mirror images at random: a mirrored object affords the same
    # Keep the pretrained foundation: also pull each image to a caption of its object's properties
    # (a4d_edge/world/captions.py; needs a world dataset). 0 = the A4D loss alone, as in the paper.
    caption_weight: float = 0.0
    caption_focuses: list[str] = field(default_factory=lambda: ["type", "material", "size", "shape"])
    bf16: bool = False             # bfloat16 autocast for the training passes (fp32 weights; evaluation stays fp32)
    # Keep the starting image tower's embedding (``model.weights``, e.g. a world foundation): add
    # distill_weight · mean(1 − cos(z, z_start)) over the batch's unit image embeddings, z_start from a
    # frozen copy of the starting tower (eval mode) on the same augmented crops. 0 = the A4D loss alone.
    distill_weight: float = 0.0
    vision_lr_scale: float = 1.0   # the image tower's learning rate is lr × this (the text tower's stays lr)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r}; expected one of {VARIANTS}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.temperature <= 0:
            raise ValueError("epochs, batch_size, lr and temperature must be positive")
        if self.caption_weight < 0:
            raise ValueError("caption_weight must be ≥ 0")
        if self.distill_weight < 0:
            raise ValueError("train.distill_weight must be ≥ 0")
        if self.distill_weight > 0 and self.variant == "frozen_vision":
            raise ValueError("train.distill_weight > 0 with variant frozen_vision: the image tower does not train, "
                             "there is nothing to keep")
        if self.vision_lr_scale <= 0:
            raise ValueError("train.vision_lr_scale must be > 0")
        if self.vision_lr_scale != 1.0 and self.variant == "frozen_vision":
            raise ValueError("train.vision_lr_scale ≠ 1 with variant frozen_vision: the image tower does not train")


@dataclass
class TrainConfig:
    dataset: str = path_field("")  # in a config file: relative to its folder, like every path field
    out: str = path_field("runs/train")
    model: ModelSpec = field(default_factory=ModelSpec)
    train: TrainParams = field(default_factory=TrainParams)


def seed_everything(seed: int) -> None:
    import torch

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def prompts_for(names, template: str) -> list[AffordancePrompt]:
    return [AffordancePrompt.default(n, template) for n in names]


class ImageCache:
    """Decoded, resized crops in memory: a dataset here is small, decoding is not free."""

    def __init__(self, ds: Dataset, cfg):
        self.ds, self.cfg = ds, cfg
        self._cache: dict[str, np.ndarray] = {}

    def get(self, rec: Record) -> np.ndarray:
        img = self._cache.get(rec.image)
        if img is None:
            try:
                img = prepare(load_image(self.ds.image_path(rec)), self.cfg)
            except ValueError as e:
                raise ValueError(f"{self.ds.image_path(rec)}: {e}") from None
            self._cache[rec.image] = img
        return img

    def batch(self, recs) -> np.ndarray:
        return np.stack([self.get(r) for r in recs])


def set_trainable(model, variant: str) -> list:
    for p in model.parameters():
        p.requires_grad_(False)
    text_params = [p for n, p in model.named_parameters() if not n.startswith("visual.")]
    vis_params = list(model.visual.parameters())
    chosen = {"frozen_text": vis_params, "frozen_vision": text_params, "unfrozen": vis_params + text_params}[variant]
    for p in chosen:
        p.requires_grad_(True)
    return chosen


def param_groups(model, params: list, lr: float, vision_lr_scale: float) -> list:
    """The optimizer's parameters: one group at ``lr``, or the image tower's at ``lr × vision_lr_scale``."""
    if vision_lr_scale == 1.0:
        return params
    vis = {id(p) for p in model.visual.parameters()}
    groups = [{"params": [p for p in params if id(p) in vis], "lr": lr * vision_lr_scale},
              {"params": [p for p in params if id(p) not in vis], "lr": lr}]
    return [g for g in groups if g["params"]]


class _Teacher:
    """A frozen copy of the starting image tower: the ``distill_weight`` term's targets."""

    def __init__(self, spec: ModelSpec):
        import torch

        self.bb = load_backbone(spec)
        self.bb.model.eval()
        for p in self.bb.model.parameters():
            p.requires_grad_(False)
        self.bb.model.visual.to(memory_format=torch.channels_last)

    def loss(self, x, z):
        """mean(1 − cos) between the student's unit embeddings ``z`` and the teacher's on crops ``x``."""
        import torch

        with torch.no_grad():
            zt = torch.nn.functional.normalize(self.bb.model.encode_image(x).float(), dim=-1)
        return (1.0 - (z * zt).sum(-1)).mean()


def set_train_mode(model, variant: str) -> None:
    """Train mode for the towers being trained only: a frozen CNN tower in train mode would
    still move its BatchNorm statistics (part of the encoder fingerprint) and embed with
    batch statistics instead of the ones the export uses."""
    model.train()
    if variant == "frozen_vision":
        model.visual.eval()
    elif variant == "frozen_text":
        for name, module in model.named_children():
            if name != "visual":
                module.eval()


def text_axes(bb: Backbone, prompts):
    import torch.nn.functional as F

    toks_pos = bb.tokenizer([p.positive for p in prompts])
    toks_neg = bb.tokenizer([p.negative for p in prompts])
    return F.normalize(bb.model.encode_text(toks_pos), dim=-1), F.normalize(bb.model.encode_text(toks_neg), dim=-1)


def image_embeddings(bb: Backbone, images_uint8: np.ndarray, batch: int = 64) -> np.ndarray:
    """Unnormalised image features from torch, in eval mode, as the export sees them."""
    import torch

    bb.model.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(images_uint8), batch):
            x = torch.from_numpy(normalize(images_uint8[i:i + batch], bb.preprocess))
            out.append(bb.model.encode_image(x).float().numpy())
    return np.concatenate(out) if out else np.zeros((0, bb.embed_dim), np.float32)


def evaluate(bb: Backbone, ds: Dataset, cache: ImageCache, axes: AxisSet, split: str,
             features: FrozenFeatures | None = None) -> dict:
    """Decision accuracy (λ > ½ vs label) on a split, per affordance and overall.

    ``features``: the image features of a frozen encoder, computed once (frozen-vision training).
    """
    recs = [r for r in ds.split(split) if r.affordance in axes.names]
    if not recs:
        return {"n": 0}
    first: dict[str, Record] = {}
    for r in recs:
        first.setdefault(r.image, r)
    images = sorted(first)
    idx = {name: i for i, name in enumerate(images)}
    if features is not None:
        z = features.get(images)
    else:
        z = image_embeddings(bb, cache.batch([first[im] for im in images]))
    from ..method import l2_normalize

    lam = project(l2_normalize(z), axes)
    per: dict[str, list[bool]] = {}
    correct = []
    for r in recs:
        k = axes.names.index(r.affordance)
        ok = bool(decide(lam[idx[r.image], k]) == bool(r.label))
        correct.append(ok)
        per.setdefault(r.affordance, []).append(ok)
    return {"n": len(recs), "accuracy": float(np.mean(correct)),
            "per_affordance": {a: float(np.mean(v)) for a, v in sorted(per.items())}}


class _Captioner:
    """The pretraining's image↔caption terms on a fine-tuning batch (the ``caption_weight`` term).

    With ``frozen_text`` the caption embeddings are fixed targets, so the image tower keeps
    the property structure new affordances are read from while it learns the A4D axes.
    Images of the same object in a batch are positives of each other.
    """

    def __init__(self, ds: Dataset, seed: int, focuses):
        from ..world.captions import object_facts
        from ..world.folder import is_world, progress_path, world_objects

        if not is_world(ds.root):
            raise ValueError(f"train.caption_weight needs a world dataset ({progress_path(ds.root)} holds the "
                             "object specs)")
        self.seed, self.focuses = seed, list(focuses)
        self.objects: dict[str, tuple] = {}
        for obj in world_objects(ds.root):
            spec = obj.object_spec()
            self.objects[obj.object_id] = (obj.index, spec, object_facts(spec))
        self.object_of = {r.image: r.object_id for r in ds.records}

    def loss(self, bb: Backbone, z, batch_images: list[str], draw: int):
        import torch

        from .caption_loss import caption_terms

        oids = [self.object_of[im] for im in batch_images]
        text_trains = any(p.requires_grad for n, p in bb.model.named_parameters() if not n.startswith("visual."))
        with torch.set_grad_enabled(text_trains):
            scale = bb.model.logit_scale.exp().clamp(max=100.0)
            l_full, l_focus, _ = caption_terms(bb.model, bb.tokenizer, [z], [self.objects[o] for o in oids],
                                               self.seed, draw, self.focuses, scale, keys=oids)
        return l_full + l_focus


class FrozenFeatures:
    """Image features of an encoder that does not train, each image (and its mirror) encoded once.

    Why: frozen-vision training only moves the text tower, so encoding every batch and
    every evaluation again would spend almost all the time recomputing the same features.
    """

    def __init__(self, bb: Backbone, ds: Dataset, cache: ImageCache):
        self.bb, self.ds, self.cache = bb, ds, cache
        self._z: dict[tuple[str, bool], np.ndarray] = {}
        self.first = {r.image: r for r in ds.records}

    def get(self, images, flips=None) -> np.ndarray:
        flips = [False] * len(images) if flips is None else [bool(f) for f in flips]
        missing = sorted({(im, f) for im, f in zip(images, flips, strict=True) if (im, f) not in self._z})
        if missing:
            crops = self.cache.batch([self.first[im] for im, _ in missing])
            for i, (_, f) in enumerate(missing):
                if f:
                    crops[i] = crops[i][:, ::-1]
            for key, z in zip(missing, image_embeddings(self.bb, crops), strict=True):
                self._z[key] = z
        return np.stack([self._z[(im, f)] for im, f in zip(images, flips, strict=True)])


def _latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted(out.glob("checkpoint_epoch*.pt"), key=checkpoint_epoch)
    return ckpts[-1] if ckpts else None


def train(cfg: TrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Fine-tune; returns the report also written to ``out/train_report.json``."""
    import torch
    from tqdm import tqdm

    from .loss import a4d_loss

    p = cfg.train
    if p.distill_weight > 0 and not cfg.model.weights:
        raise ConfigError("train.distill_weight > 0 needs starting weights (model.weights): distillation keeps "
                         "the embedding of the tower the run starts from, a random tower has none")
    torch.set_num_threads(p.threads)
    seed_everything(p.seed)
    ds = load_dataset(cfg.dataset)
    train_recs = ds.split("train")
    if not train_recs:
        raise ValueError(f"{cfg.dataset}: no records in split 'train'")
    names = sorted({r.affordance for r in train_recs}, key=ds.affordances.index)
    bb = load_backbone(cfg.model)
    prompts = prompts_for(names, p.prompt_template)
    cache = ImageCache(ds, bb.preprocess)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    params = set_trainable(bb.model, p.variant)
    bb.model.visual.to(memory_format=torch.channels_last)  # ~1.5× faster CPU convolutions; same weights
    opt = torch.optim.AdamW(param_groups(bb.model, params, p.lr, p.vision_lr_scale), lr=p.lr,
                            weight_decay=p.weight_decay)
    teacher = _Teacher(cfg.model) if p.distill_weight > 0 else None
    history, start_epoch, zero_shot = [], 0, None
    ck = _latest_checkpoint(out) if resume else None
    if ck is not None:
        state = torch.load(ck, map_location="cpu", weights_only=False)
        bb.model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history, start_epoch = state["history"], state["epoch"]
        zero_shot = state.get("zero_shot")  # measured once, before the first epoch
        log.info("resumed from %s (epoch %d)", ck, start_epoch)
    aff_index = {n: i for i, n in enumerate(names)}
    # Each image goes through the encoder once per step, with all of its labelled axes.
    by_image: dict[str, list[Record]] = {}
    for r in train_recs:
        by_image.setdefault(r.image, []).append(r)
    images = sorted(by_image)
    captioner = _Captioner(ds, p.seed, p.caption_focuses) if p.caption_weight > 0 else None
    frozen = FrozenFeatures(bb, ds, cache) if p.variant == "frozen_vision" and not p.caption_weight else None
    if start_epoch == 0:
        zero_shot = evaluate(bb, ds, cache, bb.axes(prompts), "test_A", frozen)
    for epoch in range(start_epoch, p.epochs):
        rng = np.random.default_rng([p.seed, epoch])  # order depends on seed and epoch only
        order = rng.permutation(len(images))
        steps = list(range(0, len(order), p.batch_size))
        if p.max_steps_per_epoch:
            steps = steps[: p.max_steps_per_epoch]
        torch.manual_seed(p.seed * 1000 + epoch)
        set_train_mode(bb.model, p.variant)
        losses, distills = [], []
        bar = tqdm(steps, desc=f"epoch {epoch + 1}/{p.epochs}", disable=not progress, unit="batch")
        for s in bar:
            batch_images = [images[i] for i in order[s:s + p.batch_size]]
            pairs = [(j, aff_index[r.affordance], r.label) for j, im in enumerate(batch_images) for r in by_image[im]]
            flip = rng.random(len(batch_images)) < 0.5 if p.hflip else np.zeros(len(batch_images), bool)
            if frozen is None:
                crops = cache.batch([by_image[im][0] for im in batch_images])
                crops[flip] = crops[flip][:, :, ::-1]
                x = torch.from_numpy(normalize(crops, bb.preprocess)).contiguous(memory_format=torch.channels_last)
            img_idx = torch.tensor([q[0] for q in pairs])
            aff = torch.tensor([q[1] for q in pairs])
            lab = torch.tensor([q[2] for q in pairs])
            with torch.set_grad_enabled(True):
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=p.bf16):
                    if frozen is None:
                        z = torch.nn.functional.normalize(bb.model.encode_image(x).float(), dim=-1)
                    else:
                        z = torch.nn.functional.normalize(torch.from_numpy(frozen.get(batch_images, flip)), dim=-1)
                    cap = (captioner.loss(bb, z, batch_images, epoch * 100_000 + s)
                           if captioner is not None else None)
                    dist = teacher.loss(x, z) if teacher is not None else None
                # the axes in float32: z_a − z_ā can be short, and bfloat16 would round it away
                zp, zn = text_axes(bb, prompts)
                loss = a4d_loss(z[img_idx], zp, zn, aff, lab, p.temperature)
                if cap is not None:
                    loss = loss + p.caption_weight * cap
                if dist is not None:
                    loss = loss + p.distill_weight * dist
                    distills.append(dist.item())
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        axes = bb.axes(prompts)
        ev = {split: evaluate(bb, ds, cache, axes, split, frozen) for split in ("train", "calib", "test_A")}
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)),
                        **({"distill": float(np.mean(distills))} if distills else {}),
                        **{k: v.get("accuracy") for k, v in ev.items()}})
        log.info("epoch %d: loss %.4f, accuracy train %s calib %s test_A %s", epoch + 1, history[-1]["loss"],
                 ev["train"].get("accuracy"), ev["calib"].get("accuracy"), ev["test_A"].get("accuracy"))
        tmp = out / f".checkpoint_epoch{epoch + 1}.pt.tmp"
        torch.save({"model": bb.model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                    "history": history, "zero_shot": zero_shot,
                    "config": {"model": cfg.model.to_dict(), "train": asdict(p)}}, tmp)
        tmp.replace(out / f"checkpoint_epoch{epoch + 1}.pt")
    final = out / "model.pt"
    bb.model.visual.to(memory_format=torch.contiguous_format)
    torch.save(bb.model.state_dict(), final)
    # Absolute paths: calibrate and export may run from any directory.
    report = {"dataset": str(Path(cfg.dataset).resolve()), "synthetic": bool(ds.meta.get("synthetic")),
              "variant": p.variant, "epochs": p.epochs, "lr": p.lr, "train": asdict(p),
              "affordances": names, "prompts": [pr.to_dict() for pr in prompts], "history": history,
              "zero_shot_test_A": zero_shot, "weights": str(final.resolve()), "model": cfg.model.to_dict(),
              "encoder_fingerprint": bb.encoder_fingerprint(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "train_report.json").write_text(json.dumps(report, indent=2))
    return report


def embed_dataset(bb: Backbone, ds: Dataset, splits=None) -> dict[str, np.ndarray]:
    """Raw image features per image path, for the splits asked (all by default)."""
    recs = ds.records if splits is None else ds.split(*splits)
    cache = ImageCache(ds, bb.preprocess)
    images = sorted({r.image for r in recs})
    by_image = {r.image: r for r in recs}
    z: np.ndarray | list[np.ndarray] = (image_embeddings(bb, np.stack([cache.get(by_image[im]) for im in images]))
                                         if images else [])
    return dict(zip(images, z, strict=True))


def load_report(path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the training report ({e})") from None
