"""Training loop: seeded, resumable, a checkpoint per epoch, progress bars.

Variants (DESIGN §2): ``frozen_text`` trains the image tower, ``frozen_vision`` the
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
from ..dataset import Dataset, Record, load_dataset
from ..method import AxisSet, decide, project
from ..preprocess import load_image, normalize, prepare
from ..vocabulary import AffordancePrompt

log = logging.getLogger(__name__)
VARIANTS = ("frozen_text", "frozen_vision", "unfrozen")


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
    prompt_template: str = "a photo of an object that is {word}"
    max_steps_per_epoch: int = 0   # 0: the whole split
    hflip: bool = True             # mirror images at random: a mirrored object affords the same

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r}; expected one of {VARIANTS}")
        if self.epochs < 1 or self.batch_size < 1 or self.lr <= 0 or self.temperature <= 0:
            raise ValueError("epochs, batch_size, lr and temperature must be positive")


@dataclass
class TrainConfig:
    dataset: str = ""
    out: str = "runs/train"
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
        self.ds, self.cfg, self._cache = ds, cfg, {}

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


def evaluate(bb: Backbone, ds: Dataset, cache: ImageCache, axes: AxisSet, split: str) -> dict:
    """Decision accuracy (λ > ½ vs label) on a split, per affordance and overall."""
    recs = [r for r in ds.split(split) if r.affordance in axes.names]
    if not recs:
        return {"n": 0}
    first = {}
    for r in recs:
        first.setdefault(r.image, r)
    images = sorted(first)
    idx = {name: i for i, name in enumerate(images)}
    z = image_embeddings(bb, cache.batch([first[im] for im in images]))
    from ..method import l2_normalize

    lam = project(l2_normalize(z), axes)
    per = {}
    correct = []
    for r in recs:
        k = axes.names.index(r.affordance)
        ok = bool(decide(lam[idx[r.image], k]) == bool(r.label))
        correct.append(ok)
        per.setdefault(r.affordance, []).append(ok)
    return {"n": len(recs), "accuracy": float(np.mean(correct)),
            "per_affordance": {a: float(np.mean(v)) for a, v in sorted(per.items())}}


def _latest_checkpoint(out: Path) -> Path | None:
    ckpts = sorted(out.glob("checkpoint_epoch*.pt"), key=lambda p: int(p.stem.split("epoch")[1]))
    return ckpts[-1] if ckpts else None


def train(cfg: TrainConfig, resume: bool = True, progress: bool = True) -> dict:
    """Fine-tune; returns the report also written to ``out/train_report.json``."""
    import torch
    from tqdm import tqdm

    from .loss import a4d_loss

    p = cfg.train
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
    opt = torch.optim.AdamW(params, lr=p.lr, weight_decay=p.weight_decay)
    history, start_epoch = [], 0
    ck = _latest_checkpoint(out) if resume else None
    if ck is not None:
        state = torch.load(ck, map_location="cpu", weights_only=False)
        bb.model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history, start_epoch = state["history"], state["epoch"]
        log.info("resumed from %s (epoch %d)", ck, start_epoch)
    aff_index = {n: i for i, n in enumerate(names)}
    # Each image goes through the encoder once per step, with all of its labelled axes.
    by_image: dict[str, list[Record]] = {}
    for r in train_recs:
        by_image.setdefault(r.image, []).append(r)
    images = sorted(by_image)
    zero_shot = evaluate(bb, ds, cache, bb.axes(prompts), "test_A") if start_epoch == 0 else None
    for epoch in range(start_epoch, p.epochs):
        rng = np.random.default_rng([p.seed, epoch])  # order depends on seed and epoch only
        order = rng.permutation(len(images))
        steps = range(0, len(order), p.batch_size)
        if p.max_steps_per_epoch:
            steps = list(steps)[: p.max_steps_per_epoch]
        torch.manual_seed(p.seed * 1000 + epoch)
        bb.model.train()
        losses = []
        bar = tqdm(steps, desc=f"epoch {epoch + 1}/{p.epochs}", disable=not progress, unit="batch")
        for s in bar:
            batch_images = [images[i] for i in order[s:s + p.batch_size]]
            pairs = [(j, aff_index[r.affordance], r.label) for j, im in enumerate(batch_images) for r in by_image[im]]
            crops = cache.batch([by_image[im][0] for im in batch_images])
            if p.hflip:
                flip = rng.random(len(crops)) < 0.5
                crops[flip] = crops[flip][:, :, ::-1]
            x = torch.from_numpy(normalize(crops, bb.preprocess))
            img_idx = torch.tensor([q[0] for q in pairs])
            aff = torch.tensor([q[1] for q in pairs])
            lab = torch.tensor([q[2] for q in pairs])
            with torch.set_grad_enabled(True):
                z = torch.nn.functional.normalize(bb.model.encode_image(x), dim=-1)
                zp, zn = text_axes(bb, prompts)
                loss = a4d_loss(z[img_idx], zp, zn, aff, lab, p.temperature)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-20:]):.4f}")
        axes = bb.axes(prompts)
        ev = {split: evaluate(bb, ds, cache, axes, split) for split in ("train", "calib", "test_A")}
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), **{k: v.get("accuracy") for k, v in ev.items()}})
        log.info("epoch %d: loss %.4f, accuracy train %s calib %s test_A %s", epoch + 1, history[-1]["loss"],
                 ev["train"].get("accuracy"), ev["calib"].get("accuracy"), ev["test_A"].get("accuracy"))
        tmp = out / f".checkpoint_epoch{epoch + 1}.pt.tmp"
        torch.save({"model": bb.model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch + 1,
                    "history": history, "config": {"model": cfg.model.to_dict(), "train": asdict(p)}}, tmp)
        tmp.replace(out / f"checkpoint_epoch{epoch + 1}.pt")
    final = out / "model.pt"
    torch.save(bb.model.state_dict(), final)
    report = {"dataset": str(cfg.dataset), "synthetic": bool(ds.meta.get("synthetic")), "variant": p.variant,
              "affordances": names, "prompts": [pr.to_dict() for pr in prompts], "history": history,
              "zero_shot_test_A": zero_shot, "weights": str(final), "model": cfg.model.to_dict(),
              "encoder_fingerprint": bb.encoder_fingerprint(), "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "train_report.json").write_text(json.dumps(report, indent=2))
    return report


def embed_dataset(bb: Backbone, ds: Dataset, splits=None) -> dict[str, np.ndarray]:
    """Raw image features per image path, for the splits asked (all by default)."""
    recs = ds.records if splits is None else ds.split(*splits)
    cache = ImageCache(ds, bb.preprocess)
    images = sorted({r.image for r in recs})
    by_image = {r.image: r for r in recs}
    z = image_embeddings(bb, np.stack([cache.get(by_image[im]) for im in images])) if images else []
    return dict(zip(images, z))


def load_report(path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: cannot read the training report ({e})") from None
