"""The ``text`` learner (the paper's frozen-vision update) and the measurement of what it forgets.

Why this module: the text tower is shared by every axis, so fine-tuning it for one new
affordance moves every other prompt's text embedding too, and with it every base axis the
robots already act on: training every text weight (40 steps, lr 1e-4, 8 replay crops per
earlier affordance) with no guard lost base affordances 4–62 points, and the gate refused all 7
candidates of a 300 s peer run. Two ways to keep the base axes are offered:

- ``update = "tokens"`` (the default): train only the token-embedding rows of the tokens that
  appear in the changed affordance's two prompts and in no other prompt. The text tower is
  causal per prompt — a prompt's embedding depends on its own tokens only — so every other
  prompt's embedding, and every other axis, stays bit for bit where it was: no forgetting by
  construction, not by tuning. When the prompts have no token of their own (or the model has
  no token-embedding table) the learner falls back to ``"full"`` and says so in its log.
- ``update = "full"`` with ``anchor > 0``: all text weights, plus a penalty
  ``anchor · mean ‖e_i − e_i⁰‖²`` keeping the other prompts' unit text embeddings near their
  starting point (a distillation on the old axes' endpoints), besides the stratified replay.

:func:`measure_forgetting` is the protocol behind the figures in ``docs/discovery.md``
(``a4d-edge fewshot --forgetting``): labels of the new affordance drawn by object, a labelled
pool for replay, and balanced accuracy (λ > ½, ``a4d_edge.method``) of the new axis and of
every base axis on objects never labelled, before and after, over several draws.
"""

from __future__ import annotations

import copy
import dataclasses
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.method import AxisSet
from a4d_edge.metrics import axis_metrics
from a4d_edge.vocabulary import AffordancePrompt

from .data import LabelledSet, stratified_sample
from .prototype import PrototypeLearner

log = logging.getLogger("a4d_edge.learning.text_learner")

UPDATES = ("tokens", "full")
SPECIAL_TOKENS = (0, 49406, 49407)  # open_clip's padding, start and end of text: shared by every prompt


@dataclass
class TextLearnerConfig:
    """Frozen-vision fine-tuning of the text tower on given image embeddings (``[learn.text]``).

    ``update``: ``"tokens"`` trains only the changed prompts' own token embeddings (other axes
    cannot move); ``"full"`` trains every text weight (``anchor`` > 0 then penalises the other
    prompts' embeddings for moving). ``temperature`` None takes T = 1/exp(logit_scale).
    """

    update: str = "tokens"
    steps: int = 40
    lr: float = 1e-2
    weight_decay: float = 0.01
    temperature: float | None = 0.07
    anchor: float = 0.0
    replay_per_affordance: int = 8
    batch_size: int = 0        # 0: every example in every step (the sets are tiny)
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        if self.update not in UPDATES:
            raise ConfigError(f"learn.text.update {self.update!r}; expected one of {UPDATES}")
        if self.steps < 1 or self.lr <= 0 or self.weight_decay < 0 or self.replay_per_affordance < 0:
            raise ConfigError("text.steps ≥ 1, text.lr > 0, text.weight_decay ≥ 0 and "
                              "text.replay_per_affordance ≥ 0")
        if self.temperature is not None and self.temperature <= 0:
            raise ConfigError(f"text.temperature must be positive, got {self.temperature}")
        if not (self.anchor >= 0 and np.isfinite(self.anchor)):
            raise ConfigError(f"text.anchor must be a finite weight ≥ 0, got {self.anchor}")
        if self.batch_size < 0 or self.threads < 1:
            raise ConfigError("text.batch_size ≥ 0 and text.threads ≥ 1")


@dataclass
class TextFit:
    """A trained copy of the model (only its text tower differs), its K axes and the log.

    ``unchanged``: the axes whose endpoints are exactly the starting model's (with
    ``update = "tokens"``, every axis but the changed one): their tables need no refit.
    """

    axes: AxisSet
    log: dict
    model: Any  # torch.nn.Module: adopt it (``backbone(bb)``) if the candidate is accepted
    unchanged: tuple[str, ...] = ()

    def backbone(self, bb):
        return dataclasses.replace(bb, model=self.model)


def own_tokens(tokens: np.ndarray, rows: Sequence[int]) -> list[int]:
    """Token ids found in the prompt rows ``rows`` of ``tokens`` [P, L] and in no other row."""
    t = np.asarray(tokens)
    mine = np.zeros(len(t), bool)
    mine[list(rows)] = True
    inside = set(np.unique(t[mine]).tolist())
    outside = set(np.unique(t[~mine]).tolist()) if (~mine).any() else set()
    return sorted(int(x) for x in inside - outside - set(SPECIAL_TOKENS))


def _token_embedding(model) -> Any:
    import torch

    for owner in (model, getattr(model, "text", None)):
        emb = getattr(owner, "token_embedding", None)
        if isinstance(emb, torch.nn.Embedding):
            return emb
    return None


class TextLearner:
    """Fine-tune ONLY the text tower (frozen-vision) with the A4D loss on image embeddings.

    No image goes through the encoder: the embeddings are the robots' (same encoder), so
    the encoder fingerprint cannot change — checked after training. The backbone passed in
    is not modified; :attr:`TextFit.model` is a trained copy.
    """

    kind = "text"

    def __init__(self, backbone, prompts: Sequence[AffordancePrompt], config: TextLearnerConfig | None = None,
                 replay: Mapping[str, LabelledSet] | None = None):
        if not hasattr(backbone.model, "encode_text"):
            raise UserInputError("the text learner needs a model with a text tower; use learner = 'prototype'")
        names = [p.name for p in prompts]
        if len(set(names)) != len(names):
            raise UserInputError(f"duplicate affordance prompts: {names}")
        self.backbone = backbone
        self.prompts = list(prompts)
        self.config = config or TextLearnerConfig()
        self.replay_source = dict(replay or {})

    def replay_set(self, changed: str) -> dict[str, LabelledSet]:
        """A stratified sample of ``replay_per_affordance`` crops of every earlier affordance."""
        n = self.config.replay_per_affordance
        out = {}
        for p in self.prompts:
            src = self.replay_source.get(p.name)
            if p.name == changed or src is None or src.n == 0 or n == 0:
                continue
            out[p.name] = src.subset(stratified_sample(src.labels, src.object_ids, n, self.config.seed))
        return out

    def fit(self, name: str, data: LabelledSet) -> TextFit:
        import torch
        import torch.nn.functional as F

        from a4d_edge.backbone import Backbone, state_fingerprint
        from a4d_edge.train.loss import a4d_loss
        from a4d_edge.train.trainer import set_trainable

        cfg = self.config
        names = [p.name for p in self.prompts]
        if name not in names:
            raise UserInputError(f"no prompt for {name!r} among {names}")
        bb = self.backbone
        if data.dim != bb.embed_dim:
            raise UserInputError(f"embeddings are {data.dim}-D, the model's are {bb.embed_dim}-D")
        replay = self.replay_set(name)
        parts = [(name, data)] + list(replay.items())
        z = np.concatenate([d.embeddings for _, d in parts])
        aff = np.concatenate([np.full(d.n, names.index(a)) for a, d in parts])
        lab = np.concatenate([d.labels for _, d in parts])
        k, j = len(self.prompts), names.index(name)
        t0 = time.monotonic()
        prev_threads = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        hook = None
        note = ""
        try:
            torch.manual_seed(cfg.seed)
            model = copy.deepcopy(bb.model)
            model.eval()  # no dropout: the same text features the axes are later computed with
            fp_before = state_fingerprint(model.visual.state_dict())
            tok = bb.tokenizer([p.positive for p in self.prompts] + [p.negative for p in self.prompts])
            update, rows = cfg.update, []
            emb_layer: Any = _token_embedding(model) if update == "tokens" else None
            if update == "tokens":
                rows = own_tokens(np.asarray(tok), [j, k + j])
                if not rows or emb_layer is None:
                    note = (f"the prompts of {name!r} have no token of their own" if emb_layer is not None
                            else "the model has no token-embedding table")
                    log.warning("text learner: %s; falling back to update = 'full' (anchor %g)", note, cfg.anchor)
                    update = "full"
            for p in model.parameters():
                p.requires_grad_(False)
            delta = None
            if update == "tokens":
                rows_t = torch.tensor(rows, dtype=torch.long)
                delta = torch.zeros(len(rows), emb_layer.embedding_dim, requires_grad=True)

                def add_delta(_module, inputs, out):
                    sel = (inputs[0].unsqueeze(-1) == rows_t).to(out.dtype)  # [B, L, R]: which own token sits where
                    return out + sel @ delta.to(out.dtype)

                hook = emb_layer.register_forward_hook(add_delta)
                params = [delta]
            else:
                params = set_trainable(model, "frozen_vision")
                skip = {id(p) for n_, p in model.named_parameters() if n_.startswith("logit_")}
                params = [p for p in params if id(p) not in skip]
                for p in model.parameters():
                    if id(p) in skip:
                        p.requires_grad_(False)
            opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
            temp = cfg.temperature
            if temp is None:
                temp = float(1.0 / model.logit_scale.detach().exp())
            zt, at, lt = torch.from_numpy(z), torch.from_numpy(aff), torch.from_numpy(lab)
            rng = np.random.default_rng(cfg.seed)
            others = torch.ones(2 * k, dtype=torch.bool)
            others[[j, k + j]] = False

            with torch.no_grad():
                e0 = F.normalize(model.encode_text(tok), dim=-1)
            mine = torch.tensor([j, k + j])

            def embed():
                if update != "tokens":
                    return F.normalize(model.encode_text(tok), dim=-1)
                # only the changed prompts depend on the trained rows: the others are e0, exactly
                e = e0.clone()
                e[mine] = F.normalize(model.encode_text(tok[mine]), dim=-1)
                return e

            with torch.no_grad():
                loss0 = float(a4d_loss(zt, e0[:k], e0[k:], at, lt, temp))

            def anchor_term(e):
                if cfg.anchor <= 0 or update == "tokens" or not bool(others.any()):
                    return None
                return cfg.anchor * ((e[others] - e0[others]) ** 2).sum(-1).mean()

            losses = []
            for _ in range(cfg.steps):
                if cfg.batch_size and cfg.batch_size < len(lab):
                    idx = torch.from_numpy(np.sort(rng.choice(len(lab), cfg.batch_size, replace=False)))
                    zb, ab, lb = zt[idx], at[idx], lt[idx]
                else:
                    zb, ab, lb = zt, at, lt
                e = embed()
                loss = a4d_loss(zb, e[:k], e[k:], ab, lb, temp)
                pen = anchor_term(e)
                total = loss if pen is None else loss + pen
                opt.zero_grad(set_to_none=True)
                total.backward()
                opt.step()
                losses.append(float(loss.detach()))
            with torch.no_grad():
                if hook is not None and delta is not None:  # fold the trained rows into the copy's table
                    hook.remove()
                    hook = None
                    emb_layer.weight[rows_t] += delta.detach()
                e = F.normalize(model.encode_text(tok), dim=-1)  # every prompt, from the folded table
                loss_end = float(a4d_loss(zt, e[:k], e[k:], at, lt, temp))
                shift = (e - e0).norm(dim=-1).numpy()
            for p in model.parameters():
                p.requires_grad_(False)
            fp_after = state_fingerprint(model.visual.state_dict())
        finally:
            if hook is not None:
                hook.remove()
            torch.set_num_threads(prev_threads)
        if fp_after != fp_before:  # cannot happen unless set_trainable changed: never ship such axes
            raise RuntimeError("the image encoder changed during frozen-vision training")
        before_axes = bb.axes(self.prompts)
        trained = Backbone(model, bb.tokenizer, bb.preprocess, bb.spec, bb.embed_dim)
        axes = trained.axes(self.prompts)
        unchanged = tuple(a for i, a in enumerate(names) if i != j
                          and np.array_equal(axes.axis_pos[i], before_axes.axis_pos[i])
                          and np.array_equal(axes.axis_neg[i], before_axes.axis_neg[i]))
        acc = {a: {"before": axis_metrics(before_axes, a, d)["accuracy"], "after": axis_metrics(axes, a, d)["accuracy"]}
               for a, d in parts}
        other_shift = shift[others.numpy()]
        tlog = {"learner": "text", "variant": "frozen_vision", "update": update, "changed": name,
                "steps": cfg.steps, "lr": cfg.lr, "weight_decay": cfg.weight_decay, "temperature": temp,
                "anchor": cfg.anchor, "seed": cfg.seed, "trained_tokens": rows if update == "tokens" else None,
                "examples": {a: {"n": d.n, "n_pos": d.n_pos} for a, d in parts},
                "loss_start": loss0, "loss_end": loss_end, "loss": losses, "train_accuracy": acc,
                "changed_prompt_shift": float(shift[[j, k + j]].max()),  # ‖e − e⁰‖ of the unit embeddings
                "other_prompts_max_shift": float(other_shift.max()) if other_shift.size else 0.0,
                "unchanged_axes": list(unchanged), "encoder_fingerprint": fp_after,
                "seconds": round(time.monotonic() - t0, 3)}
        if note:
            tlog["fallback"] = note
        log.info("text learner (%s) on %s: %d examples (+%d replay), loss %.4f → %.4f in %d steps; "
                 "other prompts moved ≤ %.2e", update, name, data.n, len(lab) - data.n, loss0, loss_end, cfg.steps,
                 tlog["other_prompts_max_shift"])
        return TextFit(axes, tlog, model, unchanged)

    def fit_axis(self, name: str, data: LabelledSet) -> AxisSet:
        return self.fit(name, data).axes.select([name])


# ---------------------------------------------------------------- start-up check

def startup_warnings(config: TextLearnerConfig, backbone=None, axes: AxisSet | None = None,
                     prompts: Sequence[AffordancePrompt] | None = None) -> list[str]:
    """What the peer says at start when ``learner = "text"`` (each line a WARNING).

    - ``update = "full"`` without an anchor: not recommended — measured on the shipped default
      (``docs/discovery.md``), its worst base axis lost 14–25 balanced-accuracy points on average
      over draws, up to 37;
    - measured here: axes of the running bundle that are not this text tower's axes of their
      prompts (a prototype axis, another tower). Every text candidate recomputes all axes from
      the prompts, so each would replace them and the gate would judge the loss.
    """
    out = []
    if config.update == "full" and config.anchor <= 0:
        out.append("learn.text.update = 'full' with no anchor is not recommended for this model: every base axis "
                   "moves with the shared text tower (on the shipped default the worst base axis lost 14-25 "
                   "balanced-accuracy points on average, up to 37; docs/discovery.md), so the gate refuses its "
                   "candidates. Use update = 'tokens' (the default: base axes stay bit for bit) or anchor ≥ 100")
    if backbone is not None and axes is not None and prompts is not None and len(prompts) == axes.k:
        mine = backbone.axes(list(prompts))
        moved = [n for i, n in enumerate(axes.names)
                 if not (np.allclose(mine.axis_pos[i], axes.axis_pos[i], atol=1e-4)
                         and np.allclose(mine.axis_neg[i], axes.axis_neg[i], atol=1e-4))]
        if moved:
            out.append(f"the running bundle's axes {moved} are not the text tower's axes of their prompts: every "
                       "text candidate recomputes them from the prompts (replacing them); the learner 'prototype' "
                       "keeps them")
    return out


# ---------------------------------------------------------------- measuring forgetting

def parse_variant(spec: str, base: TextLearnerConfig | None = None) -> TextLearnerConfig:
    """``"update=full,lr=1e-4,anchor=10"`` → a config (``""`` or ``"default"``: ``base`` as is)."""
    fields = {f.name: f for f in dataclasses.fields(TextLearnerConfig)}
    out = dict((base or TextLearnerConfig()).__dict__)
    for item in [s for s in spec.split(",") if s.strip() and s.strip() != "default"]:
        key, eq, value = item.partition("=")
        key = key.strip()
        if not eq or key not in fields:
            raise UserInputError(f"text learner variant {spec!r}: {item!r} is not key=value with a key of "
                                 f"{sorted(fields)}")
        old = out[key]
        try:
            out[key] = (None if value.strip().lower() == "none" else value.strip() if isinstance(old, str)
                        else int(value) if isinstance(old, int) and not isinstance(old, bool) else float(value))
        except ValueError:
            raise UserInputError(f"text learner variant {spec!r}: {key} = {value!r} is not a number") from None
    return TextLearnerConfig(**out)


def measure_forgetting(sets: Mapping[str, LabelledSet], backbone, base_prompts: Sequence[AffordancePrompt],
                       new_prompt: AffordancePrompt, variants: Mapping[str, TextLearnerConfig], *,
                       shots: Sequence[int] = (16, 32), draws: int = 5, labelled_objects: int = 48,
                       base_axes: AxisSet | None = None, prototype: bool = True) -> dict:
    """The text learner's new axis and its forgetting, per (variant, shots), over ``draws`` draws.

    ``sets``: every affordance's labelled crops (all objects of a world: the base names and
    ``new_prompt.name``). Per draw: ``shots`` labels of the new affordance on distinct objects
    (half positive), a labelled pool of ``labelled_objects`` objects (those plus others drawn at
    random) whose base labels are the replay source, and every crop of the remaining objects as
    the test set. Reported per variant: the new axis's balanced accuracy on the test set and each
    base axis's before (``base_axes``, default the backbone's own prompts' axes) minus after, in
    points; ``worst_drop`` is the largest base-axis drop of a draw. The prototype learner on
    the same labels is the reference for what the embedding allows.
    """

    new = new_prompt.name
    base_names = [p.name for p in base_prompts]
    if new in base_names:
        raise UserInputError(f"{new} is among the base prompts; measure it as new on a base without it")
    missing = [n for n in [new, *base_names] if n not in sets]
    if missing:
        raise UserInputError(f"no labels for {missing}")
    before = base_axes if base_axes is not None else backbone.axes(list(base_prompts))
    zero_shot = backbone.axes([new_prompt])
    data = sets[new]
    prompts = [*base_prompts, new_prompt]
    t0 = time.monotonic()
    runs: list[dict] = []
    notes: list[str] = []
    for n_shots in shots:
        for d in range(draws):
            idx = stratified_sample(data.labels, data.object_ids, n_shots, seed=1000 * n_shots + d)
            train = data.subset(idx)
            if train.n_pos < 2 or train.n_neg < 2:
                notes.append(f"{n_shots} shots, draw {d}: fewer than 2 labels of a class")
                continue
            rng = np.random.default_rng([n_shots, d])
            every = sorted({o for s in sets.values() for o in s.object_ids})
            rest = [o for o in every if o not in set(train.object_ids)]
            pool = set(train.object_ids) | {rest[i] for i in rng.permutation(len(rest))[:max(0, labelled_objects
                                                                                            - n_shots)]}

            replay = {a: _part(sets[a], pool, True) for a in base_names}
            test = {a: _part(sets[a], pool, False) for a in [new, *base_names]}
            if min(test[new].n_pos, test[new].n_neg) == 0:
                notes.append(f"{n_shots} shots, draw {d}: the test objects have one class of {new}")
                continue
            ba_before = {a: axis_metrics(before, a, test[a])["balanced_accuracy"] for a in base_names}
            run = {"shots": n_shots, "draw": d, "test_objects": len(set(test[new].object_ids)),
                   "test_crops": test[new].n, "labelled_objects": len(pool),
                   "zero_shot": axis_metrics(zero_shot, new, test[new])["balanced_accuracy"], "variants": {}}
            if prototype:
                axis = PrototypeLearner().fit_axis(new, train)
                run["prototype"] = axis_metrics(axis, new, test[new])["balanced_accuracy"]
            for label, cfg in variants.items():
                cfg = dataclasses.replace(cfg, seed=d)
                fit = TextLearner(backbone, prompts, cfg, replay=replay).fit(new, train)
                drops = {a: 100.0 * (ba_before[a] - axis_metrics(fit.axes, a, test[a])["balanced_accuracy"])
                         for a in base_names}
                run["variants"][label] = {
                    "new": axis_metrics(fit.axes, new, test[new])["balanced_accuracy"], "drops": drops,
                    "worst_drop": max(drops.values()) if drops else 0.0,
                    "other_prompts_max_shift": fit.log["other_prompts_max_shift"],
                    "update": fit.log["update"], "seconds": fit.log["seconds"]}
            runs.append(run)
            log.info("forgetting: %s, %d shots, draw %d: %s", new, n_shots, d,
                     {v: (round(r["new"], 3), round(r["worst_drop"], 1)) for v, r in run["variants"].items()})
    rows = []
    for n_shots in shots:
        rs = [r for r in runs if r["shots"] == n_shots]
        if not rs:
            continue
        refs = {"zero-shot (untrained prompt)": [r["zero_shot"] for r in rs]}
        if prototype:
            refs["prototype (reference)"] = [r["prototype"] for r in rs]
        for label, v in refs.items():
            rows.append({"variant": label, "shots": n_shots, "new_ba": _stats(v), "worst_drop": None})
        for label in variants:
            vs = [r["variants"][label] for r in rs]
            rows.append({"variant": label, "shots": n_shots, "update": vs[0]["update"],
                         "new_ba": _stats([v["new"] for v in vs]),
                         "worst_drop": _stats([v["worst_drop"] for v in vs]),
                         "worst_drop_max": max(v["worst_drop"] for v in vs),
                         "mean_drop_by_axis": {a: float(np.mean([v["drops"][a] for v in vs])) for a in base_names},
                         "other_prompts_max_shift": max(v["other_prompts_max_shift"] for v in vs),
                         "seconds_per_fit": float(np.mean([v["seconds"] for v in vs]))})
    return {"new": new, "base": base_names, "draws": draws, "shots": list(shots),
            "labelled_objects": labelled_objects,
            "test_objects": _stats([r["test_objects"] for r in runs]), "rows": rows, "runs": runs,
            "variants": {k: dataclasses.asdict(v) for k, v in variants.items()}, "notes": notes,
            "seconds": round(time.monotonic() - t0, 1)}


def _part(s: LabelledSet, pool: set[str], inside: bool) -> LabelledSet:
    return s.subset([i for i, o in enumerate(s.object_ids) if (o in pool) == inside])


def _stats(v: Sequence[float]) -> dict:
    a = np.asarray(v, np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "n": int(a.size)} if a.size else \
        {"mean": None, "std": None, "n": 0}


def format_forgetting(result: dict) -> str:
    """Markdown: variant × shots → new-axis balanced accuracy, worst base-axis drop (mean, max)."""
    t = result["test_objects"]
    lines = [f"{result['new']} as a new affordance, base {len(result['base'])} axes; {result['draws']} draws; "
             f"{result['labelled_objects']} labelled objects, tested on {t['mean']:.0f} never-labelled objects "
             "(balanced accuracy of λ > ½; drop = before − after, points)",
             "| variant | labels | new axis BA | worst base drop, mean | worst base drop, max |",
             "|---|---|---|---|---|"]
    for r in result["rows"]:
        nb = r["new_ba"]
        wd = r["worst_drop"]
        drop = "—" if wd is None else f"{wd['mean']:+.1f}"
        worst = "—" if wd is None else f"{r['worst_drop_max']:+.1f}"
        lines.append(f"| {r['variant']} | {r['shots']} | {nb['mean']:.3f}±{nb['std']:.3f} | {drop} | {worst} |")
    return "\n".join(lines)
