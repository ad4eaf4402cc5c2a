"""The world foundation: an image tower that knows what objects are.

Why: an embedding trained only with the A4D loss on seven affordances collapses onto
them, and a new affordance cannot be read off it from a few labels. Here the image
tower learns what objects *are* from many label-free renders
(``a4d-edge world render``): supervised property heads — object type (CE), material
(CE), log size and the type's shape parameters (standardised regression) — on the unit
embedding, plus instance-level multi-view SupCon (views of one object are positives,
every other crop in the batch a negative). Never an affordance word, never a physics
label. Augmentation is strong but plausible (random resized crop of moderate scale,
flip, colour jitter, blur, low resolution, JPEG) so features survive the runtime's crops.

Deterministic by seed: the batch of step ``s`` (objects, views, augmentation) depends only
on ``(seed, s)`` and the data, so a resumed run takes the very same batches. Checkpoints
every ``checkpoint_every`` steps and at every epoch's end (model, heads, optimizer); an
epoch snapshot of the tower alone (``foundation_epoch{k}.pt``, loadable as ``--weights``)
is kept for the probe. ``grow=true`` re-reads the folders at each epoch's start, so a
run can start while the render is still writing (then the run depends on timing; the
objects per epoch are in the history).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..backbone import ModelSpec, load_backbone
from ..config import path_field
from ..errors import ConfigError, UserInputError
from ..preprocess import PreprocessCfg, load_image, normalize, prepare

log = logging.getLogger(__name__)

# Shape parameters no camera can see (joint friction) or that name a mesh rather than measure one.
HIDDEN_PARAMS = ("drawer_friction", "lid_friction", "blob")
CHECKPOINT = "foundation_last.pt"
FINAL = "foundation.pt"
REPORT = "foundation_report.json"


def cpu_has_bf16() -> bool:
    """AVX512-BF16 or AMX on this CPU (Linux): where bf16 autocast pays; elsewhere it is emulated and slow."""
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    return any(f in flags.split() for f in ("avx512_bf16", "amx_bf16"))


@dataclass
class FoundationParams:
    epochs: int = 12
    max_steps: int = 0                  # > 0: stop the schedule here instead of epochs × steps per epoch
    batch_objects: int = 64             # objects per step
    views_per_object: int = 2           # crops of each (distinct views where the object has them)
    lr: float = 3e-3
    min_lr: float = 1e-5
    warmup_steps: int = 100
    weight_decay: float = 0.05          # not on gains, biases or norms
    temperature: float = 0.1            # SupCon
    supcon_weight: float = 1.0
    # SupCon's positives: "instance" (the views of one object; other objects of its type are
    # negatives, which spreads each type apart) or "type" (every crop of the same type in the
    # batch: supervised contrast, which pulls a type together for a probe fitted on few objects)
    supcon_positives: str = "instance"
    type_weight: float = 1.0
    material_weight: float = 0.5
    size_weight: float = 0.5
    shape_weight: float = 0.5
    colour_weight: float = 0.0          # RGB regression (colour jitter blurs it; off by default)
    head_scale: float = 16.0            # cosine classifier: logits = scale × cos(z, w_class)
    crop_scale: list[float] = field(default_factory=lambda: [0.55, 1.0])   # area fraction of the stored crop
    crop_ratio: list[float] = field(default_factory=lambda: [0.8, 1.25])
    store_margin: float = 1.25          # crops are stored at this × the model's input size
    hflip: bool = True
    jitter_p: float = 0.8
    brightness: float = 0.3
    contrast: float = 0.3
    saturation: float = 0.3
    hue_deg: float = 8.0
    blur_p: float = 0.3
    lowres_p: float = 0.2               # down to 35–70 % and back up: small detector boxes
    jpeg_p: float = 0.4
    jpeg_quality: list[int] = field(default_factory=lambda: [35, 92])
    val_fraction: float = 0.05          # last objects (by index) held out of training, for the log
    seed: int = 0
    threads: int = 2
    bf16: bool | None = None            # None: where the CPU has AVX512-BF16/AMX
    checkpoint_every: int = 200
    grow: bool = False
    # > 0: the schedule runs on training time instead of steps, and the run ends after this many
    # minutes (for a shared machine whose speed is unknown; the run then depends on timing)
    time_budget_min: float = 0.0
    exclude_classes: list[str] | None = None  # None: the world's default unseen classes; refused if present

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_objects < 2 or self.views_per_object < 2 or self.lr <= 0:
            raise ConfigError("foundation: epochs ≥ 1, batch_objects ≥ 2, views_per_object ≥ 2 and lr > 0 are needed")
        if self.temperature <= 0 or self.head_scale <= 0:
            raise ConfigError("foundation: temperature and head_scale must be > 0")
        lo, hi = self.crop_scale
        if not 0 < lo <= hi <= 1:
            raise ConfigError("foundation.crop_scale: 0 < low ≤ high ≤ 1")
        if not 0 <= self.val_fraction < 0.5:
            raise ConfigError("foundation.val_fraction must be in [0, 0.5)")
        if self.supcon_positives not in ("instance", "type"):
            raise ConfigError("foundation.supcon_positives must be 'instance' or 'type', "
                              f"not {self.supcon_positives!r}")


@dataclass
class FoundationConfig:
    """``data``: folders written by ``a4d-edge world render`` (or ``world generate``: its labels are never read)."""

    data: list[str] = path_field(default_factory=list)
    out: str = path_field("runs/foundation")
    model: ModelSpec = field(default_factory=lambda: ModelSpec(arch="a4d-small-cnn"))
    foundation: FoundationParams = field(default_factory=FoundationParams)


# ----------------------------------------------------------------------------- data


@dataclass
class Obj:
    object_id: str
    source: str
    index: int
    spec: dict
    crops: np.ndarray  # [V, S, S, 3] uint8


class FoundationData:
    """Objects of the folders with their stored crops; ``refresh`` adds objects written since."""

    def __init__(self, sources: list[str], store: PreprocessCfg, exclude: tuple[str, ...]):
        self.sources = [Path(s) for s in sources]
        self.store = store
        self.exclude = exclude
        self.objects: list[Obj] = []
        self._seen: set[tuple[str, str]] = set()

    def refresh(self) -> int:
        from ..world.folder import is_world, progress_path, world_objects

        added = 0
        for root in self.sources:
            if not is_world(root):
                raise UserInputError(f"{progress_path(root)} does not exist: foundation data are world folders "
                                     "(a4d-edge world render)")
            for obj in world_objects(root):  # objects still being written have no marker yet
                key = (str(root), obj.object_id)
                if key in self._seen:
                    continue
                if obj.object_type in self.exclude:
                    raise UserInputError(f"{root}: object {obj.object_id} is a {obj.object_type}, a class "
                                         "held out of the foundation (foundation.exclude_classes)")
                if not obj.images:
                    continue
                crops = np.stack([prepare(load_image(p), self.store) for p in obj.image_paths()])
                self.objects.append(Obj(obj.object_id, str(root), obj.index, obj.spec, crops))
                self._seen.add(key)
                added += 1
        return added


@dataclass
class Targets:
    """Property vocabularies and standardisation, fixed at the start of a run (stored in checkpoints)."""

    types: list[str]
    materials: list[str]
    shape_columns: list[str]            # "type.param"
    size_mean: float
    size_std: float
    shape_mean: list[float]
    shape_std: list[float]

    @classmethod
    def fit(cls, objects: list[Obj], exclude: tuple[str, ...]) -> Targets:
        from ..world.catalogue import MATERIALS, type_names

        types = [t for t in type_names() if t not in exclude]
        cols: dict[str, list[float]] = {}
        for o in objects:
            for k, v in o.spec["params"].items():
                if k not in HIDDEN_PARAMS:
                    cols.setdefault(f"{o.spec['object_type']}.{k}", []).append(float(v))
        names = sorted(c for c, v in cols.items() if np.std(v) > 0)
        logs = np.log([o.spec["size"] for o in objects])
        return cls(types, sorted(MATERIALS), names, float(logs.mean()), float(logs.std() + 1e-6),
                   [float(np.mean(cols[c])) for c in names], [float(np.std(cols[c]) + 1e-9) for c in names])

    def encode(self, objs: list[Obj]) -> dict[str, np.ndarray]:
        col = {c: i for i, c in enumerate(self.shape_columns)}
        shape = np.zeros((len(objs), len(col)), np.float32)
        mask = np.zeros_like(shape)
        for r, o in enumerate(objs):
            for k, v in o.spec["params"].items():
                c = col.get(f"{o.spec['object_type']}.{k}")
                if c is not None:
                    shape[r, c] = (float(v) - self.shape_mean[c]) / self.shape_std[c]
                    mask[r, c] = 1
        return {"type": np.array([self.types.index(o.spec["object_type"]) for o in objs]),
                "material": np.array([self.materials.index(o.spec["material"]) for o in objs]),
                "size": ((np.log([o.spec["size"] for o in objs]) - self.size_mean) / self.size_std).astype(np.float32),
                "shape": shape, "shape_mask": mask,
                "colour": np.array([o.spec["rgba"][:3] for o in objs], np.float32)}


# ----------------------------------------------------------------------------- augmentation


def augment(crop: np.ndarray, size: int, rng: np.random.Generator, p: FoundationParams) -> np.ndarray:
    """One plausible view of a stored crop (uint8 [S, S, 3] → [size, size, 3])."""
    import cv2

    s = crop.shape[0]
    area = s * s * rng.uniform(p.crop_scale[0], p.crop_scale[1])
    ratio = math.exp(rng.uniform(math.log(p.crop_ratio[0]), math.log(p.crop_ratio[1])))
    w = int(round(min(s, math.sqrt(area * ratio))))
    h = int(round(min(s, math.sqrt(area / ratio))))
    y, x = int(rng.integers(0, s - h + 1)), int(rng.integers(0, s - w + 1))
    img = cv2.resize(crop[y:y + h, x:x + w], (size, size), interpolation=cv2.INTER_AREA if w > size
                     else cv2.INTER_CUBIC)
    if p.hflip and rng.random() < 0.5:
        img = img[:, ::-1]
    if rng.random() < p.jitter_p:
        f = img.astype(np.float32)
        f *= rng.uniform(1 - p.brightness, 1 + p.brightness)
        mean = f.mean()
        f = (f - mean) * rng.uniform(1 - p.contrast, 1 + p.contrast) + mean
        grey = f @ np.array([0.299, 0.587, 0.114], np.float32)
        f = (f - grey[..., None]) * rng.uniform(1 - p.saturation, 1 + p.saturation) + grey[..., None]
        img = np.clip(f, 0, 255).astype(np.uint8)
        if p.hue_deg:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
            shift = int(round(rng.uniform(-p.hue_deg, p.hue_deg) / 2))  # OpenCV hue: 0–180
            hsv[..., 0] = ((hsv[..., 0].astype(np.int16) + shift) % 180).astype(np.uint8)
            img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if rng.random() < p.blur_p:
        img = cv2.GaussianBlur(img, (0, 0), float(rng.uniform(0.3, 1.3)))
    if rng.random() < p.lowres_p:
        k = int(round(size * rng.uniform(0.35, 0.7)))
        img = cv2.resize(cv2.resize(img, (k, k), interpolation=cv2.INTER_AREA), (size, size),
                         interpolation=cv2.INTER_LINEAR)
    if rng.random() < p.jpeg_p:
        q = int(rng.integers(p.jpeg_quality[0], p.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(img[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, q])
        back = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
        if back is not None:
            img = back[:, :, ::-1]
    return np.ascontiguousarray(img)


def make_batch(objs: list[Obj], size: int, rng: np.random.Generator, p: FoundationParams) -> np.ndarray:
    """[views_per_object × B, size, size, 3]: view v of object i at row v·B + i."""
    out = np.empty((p.views_per_object, len(objs), size, size, 3), np.uint8)
    for i, o in enumerate(objs):
        n = len(o.crops)
        pick = rng.choice(n, size=p.views_per_object, replace=n < p.views_per_object)
        for v, j in enumerate(pick):
            out[v, i] = augment(o.crops[j], size, rng, p)
    return out.reshape(-1, size, size, 3)


# ----------------------------------------------------------------------------- losses and heads


def supcon_loss(z, instance, temperature: float):
    """SupCon (Khosla et al.) over unit rows ``z``; rows with equal ``instance`` are positives."""
    import torch

    logits = z @ z.T / temperature
    n = len(z)
    self_mask = torch.eye(n, dtype=torch.bool)
    logits = logits.masked_fill(self_mask, float("-inf"))
    log_prob = logits - torch.logsumexp(logits, dim=1, keepdim=True)
    pos = (instance[:, None] == instance[None, :]) & ~self_mask
    return -(log_prob.masked_fill(~pos, 0).sum(1) / pos.sum(1).clamp(min=1)).mean()


def build_heads(dim: int, targets: Targets):
    import torch

    class Heads(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.type_w = torch.nn.Parameter(torch.randn(len(targets.types), dim) * 0.02)
            self.material_w = torch.nn.Parameter(torch.randn(len(targets.materials), dim) * 0.02)
            self.regress = torch.nn.Linear(dim, 1 + len(targets.shape_columns) + 3)

    return Heads()


def head_losses(heads, z, t: dict, p: FoundationParams) -> dict:
    """Per-property losses of unit embeddings ``z`` (targets ``t`` repeated per view)."""
    import torch
    import torch.nn.functional as F

    type_logits = p.head_scale * z @ F.normalize(heads.type_w, dim=-1).T
    mat_logits = p.head_scale * z @ F.normalize(heads.material_w, dim=-1).T
    reg = heads.regress(z)
    k = t["shape"].shape[1]
    mask = t["shape_mask"]
    shape = (((reg[:, 1:1 + k] - t["shape"]) ** 2 * mask).sum() / mask.sum().clamp(min=1)) if k else torch.zeros(())
    return {"type": F.cross_entropy(type_logits, t["type"]), "material": F.cross_entropy(mat_logits, t["material"]),
            "size": F.mse_loss(reg[:, 0], t["size"]), "shape": shape,
            "colour": F.mse_loss(torch.sigmoid(reg[:, 1 + k:]), t["colour"]),
            "type_accuracy": (type_logits.argmax(1) == t["type"]).float().mean()}


def _param_groups(modules, weight_decay: float):
    decay: list[Any] = []
    no_decay: list[Any] = []
    for m in modules:
        for n, prm in m.named_parameters():
            if not prm.requires_grad:
                continue
            (no_decay if prm.ndim < 2 or "bn" in n or "norm" in n or n.endswith("bias") else decay).append(prm)
    return [{"params": no_decay, "weight_decay": 0.0}, {"params": decay, "weight_decay": weight_decay}]


def lr_at(step: int, total: int, p: FoundationParams, elapsed_s: float = 0.0) -> float:
    """Linear warm-up over ``warmup_steps``, then cosine to ``min_lr`` over the steps (or the time budget)."""
    if step < p.warmup_steps:
        return p.lr * (step + 1) / p.warmup_steps
    t = (step - p.warmup_steps) / max(1, total - p.warmup_steps)
    if p.time_budget_min > 0:
        t = max(t, elapsed_s / (60 * p.time_budget_min))
    return p.min_lr + 0.5 * (p.lr - p.min_lr) * (1 + math.cos(math.pi * min(1.0, t)))


class _Prefetch:
    """Builds the next batches in a thread (OpenCV releases the GIL) while torch runs the step."""

    def __init__(self, make, steps, depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()

        def run():
            try:
                for s in steps:
                    if self._stop.is_set():
                        return
                    self._q.put((s, make(s)))
            except BaseException as e:  # handed to the consumer, raised there
                self._q.put(e)
                return
            self._q.put(None)

        self._t = threading.Thread(target=run, daemon=True)
        self._t.start()

    def __iter__(self):
        while (item := self._q.get()) is not None:
            if isinstance(item, BaseException):
                raise item
            yield item

    def close(self):
        self._stop.set()
        while self._t.is_alive():
            with contextlib.suppress(queue.Empty):
                self._q.get(timeout=0.1)


# ----------------------------------------------------------------------------- training


def _split(objects: list[Obj], val_fraction: float) -> tuple[list[Obj], list[Obj]]:
    """Validation = every ``1/val_fraction``-th object by index: stable while the folders grow."""
    if not val_fraction:
        return objects, []
    every = max(2, int(round(1 / val_fraction)))
    return ([o for o in objects if o.index % every != every - 1], [o for o in objects if o.index % every == every - 1])


def _val_type_accuracy(model, heads, targets: Targets, val: list[Obj], size: int, pp: PreprocessCfg) -> float | None:
    """Type head on the first stored crop (whole, no augmentation) of held-out objects."""
    import cv2
    import torch
    import torch.nn.functional as F

    if not val:
        return None
    val = val[:600]
    x = np.stack([cv2.resize(o.crops[0], (size, size), interpolation=cv2.INTER_AREA) for o in val])
    model.eval()
    with torch.no_grad():
        z = torch.cat([F.normalize(model.encode_image(torch.from_numpy(normalize(x[i:i + 128], pp))).float(), dim=-1)
                       for i in range(0, len(x), 128)])
        pred = (z @ F.normalize(heads.type_w, dim=-1).T).argmax(1).numpy()
    model.train()
    truth = np.array([targets.types.index(o.spec["object_type"]) for o in val])
    return float((pred == truth).mean())


def train_foundation(cfg: FoundationConfig, resume: bool = True, progress: bool = True,
                     stop_after_steps: int | None = None) -> dict:
    """Train the image tower; returns the report written to ``out/foundation_report.json``.

    ``stop_after_steps`` ends this call after that many steps (tests simulate an
    interruption with it; the schedule still spans the whole run).
    """
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from ..world.generate import DEFAULT_UNSEEN_CLASSES
    from .trainer import seed_everything

    p = cfg.foundation
    if not cfg.data:
        raise UserInputError("foundation: no data folders")
    torch.set_num_threads(p.threads)
    seed_everything(p.seed)
    bf16 = cpu_has_bf16() if p.bf16 is None else p.bf16
    exclude = tuple(DEFAULT_UNSEEN_CLASSES if p.exclude_classes is None else p.exclude_classes)
    bb = load_backbone(cfg.model)
    model = bb.model
    size = int(bb.preprocess.size)
    store = PreprocessCfg(size=int(round(size * p.store_margin)), mean=bb.preprocess.mean, std=bb.preprocess.std,
                          interpolation=bb.preprocess.interpolation, resize_mode=bb.preprocess.resize_mode)
    data = FoundationData(cfg.data, store, exclude)
    t_load = time.monotonic()
    data.refresh()
    log.info("foundation data: %d objects, %d crops in %.0f s (stored at %d px)", len(data.objects),
             sum(len(o.crops) for o in data.objects), time.monotonic() - t_load, store.size)
    if len(_split(data.objects, p.val_fraction)[0]) < max(2, p.batch_objects):
        raise UserInputError(f"foundation: {len(data.objects)} objects in {cfg.data}; a batch needs "
                             f"{p.batch_objects} for training")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ck_path = out / CHECKPOINT
    state = torch.load(ck_path, map_location="cpu", weights_only=False) if resume and ck_path.is_file() else None
    targets = Targets(**state["targets"]) if state else Targets.fit(data.objects, exclude)
    for prm in model.parameters():
        prm.requires_grad_(False)
    for prm in model.visual.parameters():
        prm.requires_grad_(True)
    model.visual.to(memory_format=torch.channels_last)
    heads = build_heads(bb.embed_dim, targets)
    opt = torch.optim.AdamW(_param_groups([model.visual, heads], p.weight_decay), lr=p.lr, betas=(0.9, 0.98),
                            eps=1e-6)
    train_objs, val_objs = _split(data.objects, p.val_fraction)
    steps_per_epoch = max(1, len(train_objs) // p.batch_objects)
    total = p.max_steps or steps_per_epoch * p.epochs
    history: list[dict] = []
    step, epoch_of_step, done_s = 0, [], 0.0
    if state is not None:
        model.visual.load_state_dict(state["visual"])
        heads.load_state_dict(state["heads"])
        opt.load_state_dict(state["optimizer"])
        step, history, total = state["step"], state["history"], state["total"]
        epoch_of_step = state.get("epoch_starts", [])
        done_s = float(state.get("train_s", 0.0))
        log.info("resumed from %s at step %d of %d", ck_path, step, total)
    if not epoch_of_step:
        epoch_of_step = [0]
    meta = {"model": cfg.model.to_dict(), "foundation": asdict(p), "data": list(cfg.data),
            "targets": asdict(targets), "bf16": bf16}

    def save(path: Path, full: bool) -> None:
        tmp = path.with_name(f".{path.name}.tmp")
        obj: dict[str, Any] = {"model": {k: v.contiguous() for k, v in model.state_dict().items()}, "step": step,
                               "config": meta}
        if full:
            obj.update(visual=model.visual.state_dict(), heads=heads.state_dict(), optimizer=opt.state_dict(),
                       history=history, total=total, targets=asdict(targets), epoch_starts=epoch_of_step,
                       train_s=elapsed(), epoch_stats=stats)
        torch.save(obj, tmp)
        tmp.replace(path)

    t0 = time.monotonic()

    def elapsed() -> float:
        return done_s + time.monotonic() - t0

    def out_of_time() -> bool:
        return p.time_budget_min > 0 and elapsed() >= 60 * p.time_budget_min

    # this epoch's running losses: kept in the checkpoint, so a resumed epoch reports the same means
    stats: dict[str, list[float]] = state.get("epoch_stats", {}) if state is not None else {}
    stop = total if stop_after_steps is None else min(total, step + stop_after_steps)
    model.train()
    pp = bb.preprocess

    def epoch_order(e: int) -> np.ndarray:
        return np.random.default_rng([p.seed, e, 7]).permutation(len(train_objs))

    # read once per epoch, where the epoch is recorded: a run that stops there on time records the
    # schedule's end (min_lr), one that does not goes on for at least one more step
    budget_spent = out_of_time()
    while step < stop and not budget_spent:
        # the epoch of this step, and its object order
        epoch = len(epoch_of_step) - 1
        in_epoch = step - epoch_of_step[-1]
        if in_epoch >= steps_per_epoch:
            epoch_of_step.append(step)
            epoch, in_epoch = epoch + 1, 0
            if p.grow:
                n_new = data.refresh()
                if n_new:
                    train_objs, val_objs = _split(data.objects, p.val_fraction)
                    steps_per_epoch = max(1, len(train_objs) // p.batch_objects)
                    log.info("grow: %d new objects, %d in training", n_new, len(train_objs))
        order = epoch_order(epoch)
        n_here = min(steps_per_epoch - in_epoch, stop - step)
        objs_now = train_objs

        def make(s, order=order, base=step - in_epoch, objs_now=objs_now):
            k = s - base
            idx = order[k * p.batch_objects:(k + 1) * p.batch_objects]
            objs = [objs_now[i] for i in idx]
            rng = np.random.default_rng([p.seed, s])
            return objs, make_batch(objs, size, rng, p)

        pre = _Prefetch(make, range(step, step + n_here))
        bar = tqdm(pre, total=n_here, desc=f"foundation e{epoch + 1} s{step}/{total}", disable=not progress,
                   unit="step", mininterval=10)
        try:
            for s, (objs, batch) in bar:
                for g in opt.param_groups:
                    g["lr"] = lr_at(s, total, p, elapsed())
                b = len(objs)
                enc = targets.encode(objs)
                t = {k: torch.from_numpy(np.concatenate([v] * p.views_per_object)) for k, v in enc.items()}
                x = torch.from_numpy(normalize(batch, pp)).contiguous(memory_format=torch.channels_last)
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    feats = model.encode_image(x)
                z = F.normalize(feats.float(), dim=-1)
                inst = torch.arange(b).repeat(p.views_per_object)
                losses = head_losses(heads, z, t, p)
                losses["supcon"] = supcon_loss(z, t["type"] if p.supcon_positives == "type" else inst, p.temperature)
                loss = (p.supcon_weight * losses["supcon"] + p.type_weight * losses["type"]
                        + p.material_weight * losses["material"] + p.size_weight * losses["size"]
                        + p.shape_weight * losses["shape"] + p.colour_weight * losses["colour"])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step = s + 1
                for k, v in (("loss", loss), *losses.items()):
                    stats.setdefault(k, []).append(float(v.detach()))
                bar.set_postfix(loss=f"{np.mean(stats['loss'][-20:]):.3f}",
                                type=f"{np.mean(stats['type_accuracy'][-20:]):.2f}")
                if step % p.checkpoint_every == 0:
                    save(ck_path, full=True)
                    log.info("step %d/%d: loss %.3f (supcon %.3f, type %.3f, material %.3f, size %.3f, shape %.3f), "
                             "batch type accuracy %.2f, %.0f s", step, total, np.mean(stats["loss"][-50:]),
                             np.mean(stats["supcon"][-50:]), np.mean(stats["type"][-50:]),
                             np.mean(stats["material"][-50:]), np.mean(stats["size"][-50:]),
                             np.mean(stats["shape"][-50:]), np.mean(stats["type_accuracy"][-50:]),
                             elapsed())
                if out_of_time():
                    break
        finally:
            pre.close()
        now = elapsed()
        budget_spent = p.time_budget_min > 0 and now >= 60 * p.time_budget_min
        if step - epoch_of_step[-1] >= steps_per_epoch or step >= total or budget_spent:
            val = _val_type_accuracy(model, heads, targets, val_objs, size, pp)
            history.append({"epoch": len(epoch_of_step), "step": step, "objects": len(train_objs),
                            **{k: float(np.mean(v)) for k, v in stats.items()}, "val_type_accuracy": val,
                            "lr": lr_at(step - 1, total, p, now), "elapsed_s": round(now, 1)})
            stats = {}
            log.info("epoch %d (step %d/%d, %d objects): loss %.3f, batch type accuracy %.2f, held-out type "
                     "accuracy %s", history[-1]["epoch"], step, total, len(train_objs), history[-1]["loss"],
                     history[-1]["type_accuracy"], "—" if val is None else f"{val:.3f}")
            save(out / f"foundation_epoch{history[-1]['epoch']}.pt", full=False)
        save(ck_path, full=True)
    if step < total and not out_of_time():
        return {"history": history, "stopped_at_step": step, "total_steps": total}
    model.visual.to(memory_format=torch.contiguous_format)
    save(out / FINAL, full=False)
    report = {"data": list(cfg.data), "objects": len(data.objects), "training_objects": len(train_objs),
              "crops": int(sum(len(o.crops) for o in data.objects)), "steps": step, "history": history,
              "train_s": round(elapsed(), 1),
              "weights": str(out / FINAL), "model": cfg.model.to_dict(), "params": asdict(p), "bf16": bf16,
              "targets": asdict(targets), "encoder_fingerprint": bb.encoder_fingerprint(),
              "excluded_classes": list(exclude), "synthetic": True,
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / REPORT).write_text(json.dumps(report, indent=2))
    return report
