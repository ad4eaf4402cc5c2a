"""What every experiment of the report shares: the options, the dataset, the models it trains,
their embeddings, the shipped model's graph, a cache keyed by inputs, and the progress bar.

Why a cache by hash of inputs: the full report trains a dozen models; an interrupted run
must resume without redoing finished work, and a changed option must redo exactly what
depends on it. Every cached item's key is the sha256 of the JSON of everything it was
computed from (dataset files, model files, options, code version).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..dataset import FORMAT, LABELS_FILE, META_FILE, Dataset, Record, load_dataset
from ..errors import UserInputError
from ..fsutil import atomic_write_text
from ..train import VARIANTS

log = logging.getLogger("a4d_edge.evaluation")

CODE_VERSION = "eval-report/1"  # bump when a section's arithmetic changes: its cached results are redone
SECTIONS = ("settings", "per_affordance", "acquisition", "noise", "incremental", "uncertainty", "conformal",
            "fidelity")
INCREMENTAL_ADDED = ("graspable", "movable", "supportable")  # the paper's three rounds, where the dataset has them


@dataclass
class ReportConfig:
    """``a4d-edge eval report`` options; ``quick()`` shrinks every experiment."""

    dataset: str
    out: str
    quick: bool = False
    model: str | None = None              # model folder: model.onnx (+ model.fp32.onnx), bundle.a4db, *.pub, model.pt
    trusted: list[str] = field(default_factory=list)  # keys for the bundle (default: the model folder's *.pub)
    checkpoint: str | None = None         # torch weights of the shipped graph (default: <model>/model.pt)
    arch: str | None = None               # default: the model folder's export_report.json, else a4d-small-cnn
    init_weights: str | None = None       # what the variants start from (default: random initialisation)
    variant: str | None = None            # the variant the single-model experiments train (default: the recipe's)
    epochs: int | None = None
    lr: float | None = None
    batch_size: int | None = None
    max_steps_per_epoch: int = 0
    train_set: dict = field(default_factory=dict)  # extra TrainParams fields (e.g. caption_weight)
    seed: int = 0
    seeds: int = 5
    threads: int = 2
    backend: str = "onnxruntime"         # what the shipped graph runs on (runtime/engine.py BACKENDS)
    tau: float = 0.1
    alpha: float = 0.1
    alphas: tuple[float, ...] = (0.05, 0.1, 0.2)
    shots: tuple[int, ...] = (0, 4, 8, 16, 32, 64, 128)
    noise_levels: tuple[int, ...] = (0, 5, 10, 15, 20, 30)
    loo: int = 0                          # held-out affordances in the acquisition experiment (0 = every seen one)
    text_steps: int = 40
    oracle_checks: int = 50
    latency_repeats: int = 50
    sections: tuple[str, ...] = SECTIONS
    progress: bool = True

    def __post_init__(self) -> None:
        bad = [s for s in self.sections if s not in SECTIONS]
        if bad:
            raise UserInputError(f"unknown report section(s) {bad}; known: {', '.join(SECTIONS)}")
        if self.variant is not None and self.variant not in VARIANTS:
            raise UserInputError(f"--variant {self.variant!r}; expected one of {VARIANTS}")
        if not 0 < self.alpha < 1 or not all(0 < a < 1 for a in self.alphas):
            raise UserInputError("--alpha must lie in (0, 1)")
        if self.seeds < 1 or self.threads < 1:
            raise UserInputError("--seeds and --threads must be ≥ 1")

    def quick_version(self) -> ReportConfig:
        """Every experiment shrunk (trainings, draws, label counts) for trying the command; not the data: every
        model still embeds every image, so the time grows with the dataset (docs/evaluation.md)."""
        return replace(self, quick=True, epochs=1 if self.epochs is None else min(self.epochs, 1),
                       max_steps_per_epoch=self.max_steps_per_epoch or 4, batch_size=self.batch_size or 16,
                       seeds=min(self.seeds, 2), shots=tuple(s for s in self.shots if s <= 32) or (0, 4),
                       noise_levels=tuple(n for n in self.noise_levels if n in (0, 15, 30)) or (0, 30),
                       loo=self.loo or 2, text_steps=min(self.text_steps, 8), oracle_checks=min(self.oracle_checks, 3),
                       latency_repeats=min(self.latency_repeats, 5), alphas=(0.1, 0.2))


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def key_of(obj: Any) -> str:
    return hashlib.sha256(json.dumps([CODE_VERSION, obj], sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class TrainedModel:
    key: str
    arch: str
    weights: str
    names: list[str]
    variant: str
    history: list = field(default_factory=list)
    seconds: float | None = None


class Progress:
    """One bar per report section (``stage``), each over that section's own planned work units.

    A unit is one piece of the section's work of similar cost within that section (a training
    and the embeddings of its model; a few-shot fit is a small fraction of one), so each bar's
    ETA is its own section's rate and never another section's. A section's steps never move its
    bar past its total (no float drift over it: the bar is clamped and set to the total when the
    section ends); a section that does not step shows its elapsed time only.
    """

    BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} [{elapsed}<{remaining}]{postfix}"

    def __init__(self, total: float = 0.0, enabled: bool = False, stages: int = 0, file: Any = None) -> None:
        self.done = 0.0
        self.total = total
        self.enabled = enabled
        self.stages = stages
        self.file = file
        self.index = 0
        self.bar: Any = None
        self._stage_total = 0.0
        self._stage_done = 0.0

    def stage(self, title: str, total: float) -> None:
        """Start the next section's bar (the previous one is finished first)."""
        self.end_stage()
        self.index += 1
        self._stage_total, self._stage_done = max(0.0, float(total)), 0.0
        if self.enabled:
            from tqdm import tqdm

            of = f"/{self.stages}" if self.stages else ""
            name = title.split(". ", 1)[1] if title[:1].isdigit() and ". " in title else title
            self.bar = tqdm(total=self._stage_total or 1.0, desc=f"report {self.index}{of}: {name}"[:60],
                            unit="unit", dynamic_ncols=True, bar_format=self.BAR_FORMAT, file=self.file, leave=True)

    def step(self, units: float, what: str = "") -> None:
        units = max(0.0, float(units))
        if self.index:  # inside a section: never past its total
            units = min(units, self._stage_total - self._stage_done)
        self._stage_done += units
        self.done += units
        if self.bar is not None:
            if self._stage_done >= self._stage_total:
                self.bar.n = self.bar.total  # the exact total, not a sum of floats a hair over or under it
                self.bar.refresh()
            else:
                self.bar.update(units)
            if what:
                self.bar.set_postfix_str(what[:60])

    def note(self, what: str) -> None:
        if self.bar is not None:
            self.bar.set_postfix_str(what[:60])

    def end_stage(self) -> None:
        """The current section is done: its bar at its total, closed."""
        self.done += self._stage_total - self._stage_done
        self._stage_done = self._stage_total
        if self.bar is not None:
            self.bar.n = self.bar.total
            self.bar.set_postfix_str("done")
            self.bar.close()
            self.bar = None

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class Context:
    def __init__(self, cfg: ReportConfig) -> None:
        import torch

        self.cfg = cfg
        self.out = Path(cfg.out)
        self.cache = self.out / "cache"
        self.cache.mkdir(parents=True, exist_ok=True)
        torch.set_num_threads(cfg.threads)
        self.ds: Dataset = load_dataset(cfg.dataset)
        self.dataset_key = key_of({"meta": sha256_file(Path(cfg.dataset) / META_FILE),
                                   "labels": sha256_file(Path(cfg.dataset) / LABELS_FILE)})
        self.model_dir = Path(cfg.model) if cfg.model else None
        self.export_report: dict = {}
        self.recipe_options: dict = {}
        if self.model_dir is not None:
            if not (self.model_dir / "model.onnx").is_file():
                raise UserInputError(f"{self.model_dir}: no model.onnx (pass the folder `a4d-edge export` wrote)")
            for name, attr in (("export_report.json", "export_report"), ("recipe_report.json", "recipe_options")):
                p = self.model_dir / name
                if p.is_file():
                    d = json.loads(p.read_text())
                    setattr(self, attr, d.get("options", {}) if attr == "recipe_options" else d)
        self.arch = cfg.arch or self.export_report.get("arch") or self.recipe_options.get("arch") or "a4d-small-cnn"
        self.variant = cfg.variant or self.recipe_options.get("variant") or "frozen_text"
        self.epochs = cfg.epochs if cfg.epochs is not None else int(self.recipe_options.get("epochs", 10))
        self.lr = cfg.lr if cfg.lr is not None else float(self.recipe_options.get("lr", 1e-3))
        self.batch_size = cfg.batch_size or int(self.recipe_options.get("batch_size", 32))
        self.init_key = sha256_file(cfg.init_weights) if cfg.init_weights else None
        self.progress = Progress(0.0, False)
        self._bb_cache: dict[str, Any] = {}
        self._emb_cache: dict[str, dict[str, np.ndarray]] = {}
        self._engine: Any = None
        self._head: Any = None

    # ---------------------------------------------------------------- caching

    def cached(self, name: str, inputs: Any, compute: Callable[[], dict]) -> dict:
        """``compute()`` once per distinct ``inputs``; the result (JSON) is kept under ``cache/``."""
        key = key_of({"name": name, "inputs": inputs})
        path = self.cache / f"{name}-{key}.json"
        if path.is_file():
            res: dict = json.loads(path.read_text())
            res.setdefault("_meta", {})["cached"] = True
            return res
        t0 = time.monotonic()
        res = compute()
        res["_meta"] = {"key": key, "compute_s": round(time.monotonic() - t0, 2), "cached": False,
                        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        atomic_write_text(path, json.dumps(res, indent=1, default=_json_default))
        return res

    # ---------------------------------------------------------------- datasets

    def derived_dataset(self, tag: str, records: Iterable[Record], meta_changes: dict | None = None) -> Path:
        """An ``a4d.dataset/v1`` folder with other records over the same images (linked, not copied)."""
        from ..dataset import append_records, write_meta

        recs = list(records)
        meta = {k: v for k, v in self.ds.meta.items() if k != "format"}
        meta.update(meta_changes or {})
        body = "".join(r.to_json() + "\n" for r in recs)
        key = key_of({"tag": tag, "meta": meta, "labels": hashlib.sha256(body.encode()).hexdigest()})
        out = self.cache / f"data-{tag}-{key}"
        if (out / LABELS_FILE).is_file() and (out / META_FILE).is_file():
            return out
        tmp = out.with_name(out.name + ".tmp")
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        root = Path(self.ds.root).resolve()
        for top in sorted({Path(r.image).parts[0] for r in recs}):
            (tmp / top).symlink_to(root / top)
        write_meta(tmp, {**meta, "derived_from": str(root), "derived_tag": tag})
        append_records(tmp, recs)
        tmp.rename(out)
        return out

    def dataset_key_of(self, path: Path) -> str:
        if Path(path).resolve() == Path(self.ds.root).resolve():
            return self.dataset_key
        return key_of({"labels": sha256_file(Path(path) / LABELS_FILE), "meta": sha256_file(Path(path) / META_FILE)})

    # ---------------------------------------------------------------- models

    def train_params(self, variant: str) -> dict:
        return {"variant": variant, "epochs": self.epochs, "lr": self.lr, "batch_size": self.batch_size,
                "seed": self.cfg.seed, "threads": self.cfg.threads, "max_steps_per_epoch": self.cfg.max_steps_per_epoch,
                **self.cfg.train_set}

    def train(self, data: Path, variant: str, what: str) -> TrainedModel:
        """``a4d_edge.train.trainer.train`` on ``data``, once per inputs (it resumes its own checkpoints)."""
        from ..backbone import ModelSpec
        from ..train.trainer import TrainConfig, TrainParams, train

        params = self.train_params(variant)
        key = key_of({"data": self.dataset_key_of(data), "arch": self.arch, "init": self.init_key, "params": params})
        out = self.cache / f"train-{key}"
        rep_path = out / "train_report.json"
        done = out / "DONE"
        if not done.is_file():
            self.progress.note(f"training {what}")
            log.info("training %s (%s, %s) → %s", what, self.arch, variant, out)
            t0 = time.monotonic()
            spec = ModelSpec(arch=self.arch, weights=self.cfg.init_weights, seed=self.cfg.seed)
            train(TrainConfig(dataset=str(data), out=str(out), model=spec, train=TrainParams(**params)),
                  resume=True, progress=False)
            rep = json.loads(rep_path.read_text())
            rep["report_seconds"] = round(time.monotonic() - t0, 1)
            rep_path.write_text(json.dumps(rep, indent=2))
            done.write_text("ok\n")
        rep = json.loads(rep_path.read_text())
        return TrainedModel(key, self.arch, str(out / "model.pt"), list(rep["affordances"]), variant,
                            rep.get("history", []), rep.get("report_seconds"))

    def backbone(self, model: TrainedModel | None, weights: str | None = None) -> Any:
        """The torch model (``None``: the starting point of training, ``weights`` overrides)."""
        from ..backbone import ModelSpec, load_backbone

        w = model.weights if model is not None else weights
        key = f"{self.arch}:{w}:{self.cfg.seed}"
        if key not in self._bb_cache:
            if len(self._bb_cache) >= 2:
                self._bb_cache.pop(next(iter(self._bb_cache)))
            self._bb_cache[key] = load_backbone(ModelSpec(arch=self.arch, weights=w, seed=self.cfg.seed))
        return self._bb_cache[key]

    def embeddings(self, key: str, bb: Any, images: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Raw image features of every dataset image (or ``images``) through ``bb``, cached on disk by ``key``."""
        from ..preprocess import load_image, prepare
        from ..train.trainer import image_embeddings

        imgs = sorted(set(images) if images is not None else {r.image for r in self.ds.records})
        mkey = key_of({"model": key, "preprocess": bb.preprocess.to_dict(), "data": self.dataset_key})
        have = self._emb_cache.setdefault(mkey, {})
        path = self.cache / f"emb-{mkey}.npz"
        if not have and path.is_file():
            with np.load(path, allow_pickle=False) as f:
                have.update(zip(f["images"].tolist(), f["z"], strict=True))
        todo = [im for im in imgs if im not in have]
        if todo:
            self.progress.note(f"embedding {len(todo)} images")
            for i in range(0, len(todo), 256):
                part = todo[i:i + 256]
                x = np.stack([prepare(load_image(self.ds.root / im), bb.preprocess) for im in part])
                have.update(zip(part, image_embeddings(bb, x), strict=True))
            names = sorted(have)
            np.savez(path, images=np.array(names), z=np.stack([have[n] for n in names]))
        return {im: have[im] for im in imgs}

    # ---------------------------------------------------------------- the shipped model

    def model_files_key(self) -> str | None:
        if self.model_dir is None:
            return None
        files = {}
        for name in ("model.onnx", "model.fp32.onnx", "bundle.a4db"):
            p = self.model_dir / name
            if p.is_file():
                files[name] = sha256_file(p)
        ck = self.checkpoint_path()
        if ck is not None:
            files["checkpoint"] = sha256_file(ck)
        return key_of(files)

    def checkpoint_path(self) -> Path | None:
        if self.cfg.checkpoint:
            return Path(self.cfg.checkpoint)
        if self.model_dir is not None and (self.model_dir / "model.pt").is_file():
            return self.model_dir / "model.pt"
        return None

    def engine(self, name: str = "model.onnx") -> Any:
        from ..runtime.engine import InferenceEngine

        assert self.model_dir is not None
        if name != "model.onnx":
            return InferenceEngine(self.model_dir / name, threads=self.cfg.threads, backend=self.cfg.backend)
        if self._engine is None:
            self._engine = InferenceEngine(self.model_dir / name, threads=self.cfg.threads, backend=self.cfg.backend)
        return self._engine

    def head(self) -> Any:
        """The model folder's bundle, verified against its keys (``--trusted`` or the folder's ``*.pub``)."""
        from .. import bundle as B
        from ..keys import TrustedKeys
        from ..runtime.engine import Head

        if self._head is None:
            assert self.model_dir is not None
            path = self.model_dir / "bundle.a4db"
            if not path.is_file():
                raise UserInputError(f"{self.model_dir}: no bundle.a4db to feed the graph")
            keys = self.cfg.trusted or [str(p) for p in sorted(self.model_dir.glob("*.pub"))]
            if not keys:
                raise UserInputError(f"{self.model_dir}: no *.pub key to verify bundle.a4db (pass --trusted)")
            eng = self.engine()
            b = B.verify(B.read(path), TrustedKeys.load(keys), expect_fingerprint=eng.info.fingerprint,
                         expect_dim=eng.info.embedding_dim)
            self._head = (Head(b.axes, b.tables, b.version, b.bundle_id), b)
        return self._head

    # ---------------------------------------------------------------- description

    def describe(self) -> dict:
        return {"dataset": str(self.cfg.dataset), "dataset_key": self.dataset_key, "arch": self.arch,
                "variant": self.variant, "epochs": self.epochs, "lr": self.lr, "batch_size": self.batch_size,
                "init_weights": self.cfg.init_weights, "model": str(self.model_dir) if self.model_dir else None,
                "config": {k: v for k, v in asdict(self.cfg).items() if k not in ("dataset", "out", "progress")}}


def seen_lists(ds: Dataset) -> tuple[list[str], list[str]]:
    """(seen affordances, unseen affordances) from dataset.json, else from which have training records."""
    seen = ds.meta.get("seen_affordances")
    if seen is None:
        trained = {r.affordance for r in ds.split("train")}
        seen = [a for a in ds.affordances if a in trained]
    unseen = ds.meta.get("unseen_affordances") or [a for a in ds.affordances if a not in seen]
    return list(seen), list(unseen)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serialisable")


def records_without(ds: Dataset, affordances: Sequence[str], splits: Sequence[str] = ("train",)) -> list[Record]:
    """The dataset's records minus those of ``affordances`` in ``splits`` (what a held-out model trains on)."""
    drop = set(affordances)
    return [r for r in ds.records if not (r.affordance in drop and r.split in splits)]


__all__ = ["Context", "FORMAT", "INCREMENTAL_ADDED", "ReportConfig", "SECTIONS", "TrainedModel", "VARIANTS",
           "key_of", "records_without", "seen_lists"]
