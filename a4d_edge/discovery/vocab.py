"""Affordance names from oracles: canonical spelling, the naming rules, synonyms, antonyms.

Why: an oracle (a VLM above all) spells the same affordance many ways — ``Open-able``,
``can be opened``, ``drivable_over`` — and also proposes keys that are no affordance at
all (``has_handle``, ``red_metal_lid``, ``graspable_handle`` when ``graspable`` is 1).
Every spelling that reaches the learners becomes an axis, so names are cleaned here, once:

1. :func:`canonicalise` — spelling only (rules below); never decides whether a name is good.
2. :func:`check_style` — the naming rules of the generation prompt (the paper's
   ``_VLM_NAMING_CONSTRAINTS``); returns why a name is refused, or ``None``.
3. :class:`VocabularyMemory` — the batch memory: support counts, synonym merges (a data
   table, ``synonyms.toml``, and optionally cosine similarity in a text tower), antonyms,
   provenance. After each discovery batch the batch's accepted proposals join the base
   memory (:meth:`VocabularyMemory.end_batch`), which names the known affordances in the
   next generation prompt.

Canonicalisation rules, in order (each is a pure spelling change):

- lower-case, strip; every run of characters outside ``a-z0-9`` becomes one ``_``;
  leading/trailing ``_`` dropped; a word repeated in a row is kept once
  (``graspable graspable`` → ``graspable``);
- a split suffix is joined: ``open_able`` → ``openable`` (``-able``/``-ible``);
- modal phrases become the ``-able`` adjective the base names use: ``can_be_opened``,
  ``can_be_open``, ``can_open``, ``able_to_open`` → ``openable`` (only when one word, or one
  word plus a particle, follows the modal: ``can_hold_water`` is left for the rules to refuse);
- a trailing particle after a verb or ``-able`` word is dropped: ``drive_over`` and
  ``drivable_over`` → ``drivable``; ``climbable_on`` → ``climbable``. Defence: the base
  names never carry the spatial relation (``supportable``, not ``supportable_on``); the
  particle only says *where* the robot interacts, and the synonym table then maps the
  verb to the memory name (``drivable`` → ``traversable``);
- a verb becomes ``-able`` with English spelling: silent ``e`` dropped (``move`` →
  ``movable``, but ``change`` → ``changeable``), consonant ``y`` → ``i`` (``carry`` →
  ``carriable``), a final consonant doubled after one short vowel (``sit`` → ``sittable``);
  a participle loses ``-ed`` first (``opened`` → ``openable``, ``dropped`` → ``droppable``),
  irregular participles come from the table (``driven`` → ``drivable``).
"""

from __future__ import annotations

import logging
import re
import sys
import time
from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from a4d_edge.errors import ConfigError
from a4d_edge.vocabulary import (
    BASE_AFFORDANCES,
    BASE_ANTONYMS,
    KNOWN_EXTRAS,
    PROMPT_TEMPLATE,
    AffordancePrompt,
    check_name,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

log = logging.getLogger("a4d_edge.discovery.vocab")

DATA_PACKAGE = "a4d_edge.discovery"
DATA_FILE = "synonyms.toml"

# Codes of StyleViolation, in the order check_style tests them.
STYLE_CODES = ("not_snake_case", "too_short", "too_long", "bad_prefix", "bad_word", "bad_suffix",
               "too_many_words", "repeats_base", "descriptor", "not_adjective")

EVENT_KINDS = ("known", "new", "merged", "rejected")

_VOWELS = set("aeiou")
_SNAKE_RE = re.compile(r"^[a-z]+(_[a-z]+)*$")


# ---------------------------------------------------------------- data (synonyms.toml)

@dataclass(frozen=True)
class VocabData:
    """The word lists behind the rules; loaded from ``synonyms.toml`` (or a reviewed copy)."""

    synonyms: Mapping[str, str]
    antonyms: Mapping[str, str]
    particles: frozenset[str]
    modals: frozenset[str]
    irregular: Mapping[str, str]
    forbidden_prefixes: frozenset[str]
    forbidden_words: frozenset[str]
    forbidden_suffixes: frozenset[str]
    descriptor_prefixes: frozenset[str]
    descriptor_fragments: tuple[str, ...]
    descriptor_words: frozenset[str]
    adjective_endings: tuple[str, ...]
    adjective_allow: frozenset[str]
    source: str = ""


def _strs(d: Mapping, key: str, source: str) -> list[str]:
    v = d.get(key, [])
    if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
        raise ConfigError(f"{source}: {key} must be a list of strings")
    return v


def _table(d: Mapping, key: str, source: str) -> dict[str, str]:
    v = d.get(key, {})
    if not isinstance(v, dict) or not all(isinstance(x, str) for x in v.values()):
        raise ConfigError(f"{source}: [{key}] must be a table of strings")
    return dict(v)


def parse_vocab_data(text: str, source: str = DATA_FILE) -> VocabData:
    """Parse and check a vocabulary data file: synonym keys must already be canonical."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: {e}") from None
    morph = raw.get("morphology", {})
    style = raw.get("style", {})
    data = VocabData(
        synonyms=_table(raw, "synonyms", source),
        antonyms=_table(raw, "antonyms", source),
        particles=frozenset(_strs(morph, "particles", source)),
        modals=frozenset(_strs(morph, "modals", source)),
        irregular=_table(morph, "irregular_participles", source),
        forbidden_prefixes=frozenset(_strs(style, "forbidden_prefixes", source)),
        forbidden_words=frozenset(_strs(style, "forbidden_words", source)),
        forbidden_suffixes=frozenset(_strs(style, "forbidden_suffixes", source)),
        descriptor_prefixes=frozenset(_strs(style, "descriptor_prefixes", source)),
        descriptor_fragments=tuple(_strs(style, "descriptor_fragments", source)),
        descriptor_words=frozenset(_strs(style, "descriptor_words", source)),
        adjective_endings=tuple(_strs(style, "adjective_endings", source)),
        adjective_allow=frozenset(_strs(style, "adjective_allow", source)),
        source=source,
    )
    for k, v in data.synonyms.items():
        if canonicalise(k, data) != k or not _SNAKE_RE.match(v):
            raise ConfigError(f"{source}: synonym {k!r} = {v!r} is not in canonical snake_case")
        if v in data.synonyms:
            raise ConfigError(f"{source}: synonym target {v!r} is itself a synonym (chains are not followed)")
    return data


_DEFAULT: VocabData | None = None


def load_vocab_data(path: str | Path | None = None) -> VocabData:
    """The packaged ``synonyms.toml`` (parsed once), or a reviewed copy given by path."""
    global _DEFAULT
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"vocabulary data file {p} does not exist")
        return parse_vocab_data(p.read_text(encoding="utf-8"), str(p))
    if _DEFAULT is None:
        res = resources.files(DATA_PACKAGE) / DATA_FILE
        _DEFAULT = parse_vocab_data(res.read_text(encoding="utf-8"), f"{DATA_PACKAGE}/{DATA_FILE}")
    return _DEFAULT


# ---------------------------------------------------------------- canonicalisation

def _double_final(word: str) -> bool:
    """One short vowel then one consonant, one syllable: ``sit``, ``grab``, ``drop``, ``step``."""
    if len(word) < 3 or word[-1] in _VOWELS or word[-1] in "wxy":
        return False
    if word[-2] not in _VOWELS or word[-3] in _VOWELS:
        return False
    groups = len(re.findall(r"[aeiou]+", word))
    return groups == 1


def able_form(word: str, data: VocabData | None = None) -> str:
    """``open`` → ``openable``, ``opened`` → ``openable``, ``move`` → ``movable``; ``-able`` words unchanged."""
    d = data or load_vocab_data()
    if word.endswith(("able", "ible")):
        return word
    if word in d.irregular:
        word = d.irregular[word]
    elif word.endswith("ied") and len(word) > 4:
        return word[:-3] + "iable"
    elif word.endswith("ed") and len(word) > 4 and not word.endswith("eed"):
        return word[:-2] + "able"  # the participle already carries the stem's spelling changes
    if word.endswith(("ce", "ge")):
        return word + "able"
    if word.endswith("e") and not word.endswith("ee"):
        return word[:-1] + "able"
    if word.endswith("y") and len(word) > 2 and word[-2] not in _VOWELS:
        return word[:-1] + "iable"
    if _double_final(word):
        return word + word[-1] + "able"
    return word + "able"


def canonicalise(name: str, data: VocabData | None = None) -> str:
    """The spelling rules of the module doc; ``""`` when nothing word-like is left."""
    if not isinstance(name, str):
        return ""
    d = data or load_vocab_data()
    s = re.sub(r"[^a-z0-9]+", "_", name.strip().lower()).strip("_")
    if not s:
        return ""
    toks: list[str] = []
    for t in s.split("_"):
        if not toks or toks[-1] != t:
            toks.append(t)
    # split suffix: open_able -> openable
    if len(toks) >= 2 and toks[-1] in ("able", "ible"):
        toks = toks[:-2] + [toks[-2] + toks[-1]] if not toks[-2].endswith(("able", "ible")) else toks[:-1]
    # modal phrases: can_be_opened, can_open, able_to_open (optionally with a particle)
    rest: list[str] | None = None
    if len(toks) >= 3 and toks[0] in d.modals and toks[1] == "be":
        rest = toks[2:]
    elif len(toks) >= 2 and toks[0] in d.modals:
        rest = toks[1:]
    elif len(toks) >= 3 and toks[0] == "able" and toks[1] == "to":
        rest = toks[2:]
    if rest is not None and (len(rest) == 1 or (len(rest) == 2 and rest[1] in d.particles)):
        toks = [able_form(rest[0], d)]
    # trailing particle: drive_over, drivable_over -> drivable
    if len(toks) == 2 and toks[1] in d.particles and toks[0] not in d.particles:
        toks = [able_form(toks[0], d)]
    return "_".join(toks)


# ---------------------------------------------------------------- style rules

class StyleViolation(str):
    """Why a name is refused: the text is the message, ``code`` one of :data:`STYLE_CODES`."""

    code: str
    detail: str

    def __new__(cls, code: str, detail: str) -> StyleViolation:
        if code not in STYLE_CODES:
            raise ValueError(f"unknown style code {code!r}")
        obj = super().__new__(cls, f"{code}: {detail}")
        obj.code = code
        obj.detail = detail
        return obj


def _stem(base: str) -> str:
    for suf in ("able", "ible"):
        if base.endswith(suf) and len(base) - len(suf) >= 3:
            return base[: -len(suf)]
    return base


def check_style(name: str, base_positive: Collection[str] = (), *, known: Iterable[str] | None = None,
                min_len: int = 3, max_len: int = 24, max_words: int = 2,
                data: VocabData | None = None) -> StyleViolation | None:
    """The naming rules; ``None`` if ``name`` (already canonical) may become an axis.

    ``base_positive``: the memory names the same proposal set to 1 (a compound that only
    repeats one of them is the prompt's explicit "not handle_graspable when graspable is
    1"). ``known``: the memory's names (default: the base eight and the known extras); any
    compound containing one of them is refused too, as it names a part or manner of an
    affordance the memory already has an axis for.
    """
    d = data or load_vocab_data()
    if not isinstance(name, str) or not _SNAKE_RE.match(name):
        return StyleViolation("not_snake_case", f"{name!r} is not lower-case words joined by single '_'")
    if len(name) < min_len:
        return StyleViolation("too_short", f"{name!r} has {len(name)} characters (minimum {min_len})")
    if len(name) > max_len:
        return StyleViolation("too_long", f"{name!r} has {len(name)} characters (maximum {max_len})")
    toks = name.split("_")
    if toks[0] in d.forbidden_prefixes:
        return StyleViolation("bad_prefix",
                              f"{name!r} starts with '{toks[0]}_': names a state or part, not an affordance")
    bad = [t for t in toks[1:] if t in d.forbidden_words]
    if bad:
        return StyleViolation("bad_word", f"{name!r} contains '{bad[0]}': names a state or part, not an affordance")
    if len(toks) > 1 and toks[-1] in d.forbidden_suffixes:
        return StyleViolation("bad_suffix",
                              f"{name!r} ends in '_{toks[-1]}': says something is there, not what it affords")
    if len(toks) > max_words:
        return StyleViolation("too_many_words",
                              f"{name!r} has {len(toks)} words (at most {max_words}): a descriptor pile")
    known_set = set(BASE_AFFORDANCES) | set(KNOWN_EXTRAS) if known is None else set(known)
    positive = set(base_positive)
    if len(toks) > 1:
        for t in toks:
            if t in known_set or t in positive:
                why = " which this proposal set to 1" if t in positive else " already in the memory"
                return StyleViolation("repeats_base", f"{name!r} repeats the base name '{t}'{why}")
        for base in sorted(positive):
            stem = _stem(base)
            hit = next((t for t in toks if len(stem) >= 3 and t.startswith(stem)), None)
            if hit is not None:
                return StyleViolation("repeats_base",
                                      f"{name!r} repeats '{base}' (as '{hit}') which this proposal set to 1")
    desc = [t for t in toks if t in d.descriptor_words]
    if toks[0] in d.descriptor_prefixes:
        desc.insert(0, toks[0])
    frag = [f for f in d.descriptor_fragments if f in name]
    if desc or frag:
        what = desc[0] if desc else frag[0]
        return StyleViolation("descriptor",
                              f"{name!r} contains the descriptor '{what}': how it looks, not what it affords")
    head = toks[-1]
    if head not in d.adjective_allow and not head.endswith(d.adjective_endings) and name not in known_set:
        return StyleViolation("not_adjective", f"{name!r} does not read as a property word like the base names "
                                               "(-able, -ible, participles)")
    return None


# ---------------------------------------------------------------- the batch memory

@dataclass
class VocabConfig:
    """How the memory merges and accepts names (``[vocab]`` in the peer's TOML)."""

    # cosine in the text tower above which two names merge (CLIP-like towers put unrelated
    # adjectives near 0.8; not tuned here: no pretrained text tower is available)
    synonym_threshold: float = 0.92
    min_support: int = 1              # crops proposing a name in a batch before it joins the memory (paper: 1)
    min_len: int = 3
    max_len: int = 24
    max_words: int = 2                # the paper's prompt: one word, two only if both stay adjective-like
    data_file: str | None = None      # a reviewed copy of synonyms.toml; None = the packaged one

    def __post_init__(self) -> None:
        if not 0.0 < self.synonym_threshold <= 1.0:
            raise ConfigError(f"vocab.synonym_threshold must lie in (0, 1], got {self.synonym_threshold}")
        if self.min_support < 1 or self.max_words < 1 or not 1 <= self.min_len <= self.max_len:
            raise ConfigError("vocab.min_support, max_words ≥ 1 and 1 ≤ min_len ≤ max_len")


@dataclass
class VocabEvent:
    """What happened to one key of one proposal (the store files these as provenance)."""

    kind: str                   # one of EVENT_KINDS
    raw: str                    # the key as the oracle wrote it
    canonical: str              # after canonicalise()
    name: str | None            # the memory name it counts for (None when rejected)
    value: int
    oracle: str
    crop_id: int | None = None
    reason: str | None = None   # StyleViolation text when rejected
    code: str | None = None     # StyleViolation code when rejected
    via: str | None = None      # "table", "embedding" or "alias" for merges
    similarity: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class NameRecord:
    """Provenance of one canonical name: who proposed it, when first, how often, where it went."""

    name: str
    status: str                                   # "base", "pending" (this batch) or "alias"
    proposed_by: list[str] = field(default_factory=list)
    first_seen: dict = field(default_factory=dict)  # {"batch", "crop_id", "oracle", "at"}
    support: int = 0                              # crops that proposed it (any value)
    positive: int = 0                             # crops that proposed it with value 1
    merged_into: str | None = None
    merged_via: str | None = None
    aliases: list[str] = field(default_factory=list)
    antonym: str | None = None
    antonym_source: str | None = None             # "oracle", "table", "base", "default"
    _crops: set = field(default_factory=set, repr=False)

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("_crops")
        return d


class VocabularyMemory:
    """The affordance memory across discovery batches (see the module doc).

    ``text_embed`` (optional) maps texts to embeddings, e.g. a text tower's
    ``Backbone.text_embeddings``; a new name whose embedding lies within
    ``config.synonym_threshold`` (cosine) of a memory name merges into it.
    """

    def __init__(self, base: Sequence[str] = BASE_AFFORDANCES, *, config: VocabConfig | None = None,
                 text_embed: Callable[[list[str]], np.ndarray] | None = None, data: VocabData | None = None):
        self.config = config or VocabConfig()
        self.data = data or load_vocab_data(self.config.data_file)
        self.text_embed = text_embed
        self.batch = 0
        self.records: dict[str, NameRecord] = {}
        self._order: list[str] = []               # every record, in first-seen order
        self._known: list[str] = []               # the base memory, in the order names joined it
        self._emb: dict[str, np.ndarray] = {}
        self._oracle_antonyms: dict[str, str] = {}
        self.rejections: dict[str, int] = {}      # code -> count
        for n in base:
            check_name(n)
            self.records[n] = NameRecord(n, "base", first_seen={"batch": 0, "source": "base"})
            self._order.append(n)
            self._known.append(n)

    # -- queries

    def known_names(self) -> list[str]:
        """The base memory, in the order names joined it: what the next generation prompt lists."""
        return list(self._known)

    def pending_names(self) -> list[str]:
        """Names accepted in the current batch, not yet in the base memory."""
        return [n for n in self._order if self.records[n].status == "pending"]

    def resolve(self, name: str) -> str | None:
        """The memory name a raw or canonical name counts for, if it is known (base, pending or alias)."""
        c = canonicalise(name, self.data)
        rec = self.records.get(c)
        if rec is None:
            target = self.data.synonyms.get(c)
            return target if target in self.records else None
        return rec.merged_into or rec.name

    def antonym(self, name: str) -> tuple[str, str]:
        """(antonym, source): the oracle's if it gave one, else the table, else the base list, else "not <name>"."""
        if name in self._oracle_antonyms:
            return self._oracle_antonyms[name], "oracle"
        if name in self.data.antonyms:
            return self.data.antonyms[name], "table"
        if name in BASE_ANTONYMS:
            return BASE_ANTONYMS[name], "base"
        if name in KNOWN_EXTRAS:
            return KNOWN_EXTRAS[name], "base"
        return "not " + name.replace("_", " "), "default"

    def prompt(self, name: str, template: str = PROMPT_TEMPLATE) -> AffordancePrompt:
        """The two prompts of ``name``'s text axis, with the memory's antonym."""
        check_name(name)
        ant, _ = self.antonym(name)
        return AffordancePrompt(name, template.format(word=name.replace("_", " ")), template.format(word=ant))

    def provenance(self) -> dict[str, dict]:
        return {n: self.records[n].to_dict() for n in self._order}

    # -- updates

    def set_antonym(self, name: str, antonym: str) -> None:
        """An antonym an oracle gave for a name (used for that name's text axis)."""
        ant = " ".join(str(antonym).strip().lower().replace("_", " ").split())
        if not ant or len(ant) > 40:
            return
        target = self.resolve(name) or canonicalise(name, self.data)
        self._oracle_antonyms[target] = ant
        if target in self.records:
            self.records[target].antonym, self.records[target].antonym_source = ant, "oracle"

    def observe(self, proposal_affordances: Mapping[str, int], oracle: str, crop_id: int | None = None,
                antonyms: Mapping[str, str] | None = None) -> list[VocabEvent]:
        """One crop's proposal: canonicalise every key, refuse or merge it, count support."""
        items = [(str(k), int(bool(v))) for k, v in proposal_affordances.items()]
        canon = [(raw, canonicalise(raw, self.data), v) for raw, v in items]
        # the memory names this proposal set to 1 (after spelling and synonyms)
        positive = set()
        for _, c, v in canon:
            target = self._lookup(c)
            if v and target is not None:
                positive.add(target[0])
        events = []
        value_of: dict[str, int] = {}   # memory name -> the crop's value (1 if any key said 1)
        for raw, c, v in canon:
            ev = self._classify(raw, c, v, oracle, crop_id, positive)
            events.append(ev)
            if ev.kind == "rejected":
                self.rejections[ev.code or "?"] = self.rejections.get(ev.code or "?", 0) + 1
                log.debug("rejected %r from %s: %s", raw, oracle, ev.reason)
                continue
            assert ev.name is not None
            if c and c != ev.name:
                self._note_alias(c, ev.name, ev.via or "alias", oracle, crop_id, v)
            value_of[ev.name] = max(value_of.get(ev.name, 0), v)
        for n, v in value_of.items():
            self._count(n, oracle, crop_id, v)
        for k, a in (antonyms or {}).items():
            self.set_antonym(k, a)
        return events

    def end_batch(self) -> list[str]:
        """The batch's accepted names with enough support join the base memory; returns them."""
        added = []
        for n in self.pending_names():
            if self.records[n].support >= self.config.min_support:
                self.records[n].status = "base"
                self._known.append(n)
                added.append(n)
        self.batch += 1
        if added:
            log.info("batch %d: %d name(s) join the memory: %s", self.batch, len(added), ", ".join(added))
        return added

    # -- persistence

    def to_dict(self) -> dict:
        return {"batch": self.batch, "order": list(self._order), "known": list(self._known),
                "records": {n: self.records[n].to_dict() for n in self._order},
                "oracle_antonyms": dict(self._oracle_antonyms), "rejections": dict(self.rejections)}

    @classmethod
    def from_dict(cls, d: Mapping, *, config: VocabConfig | None = None,
                  text_embed: Callable[[list[str]], np.ndarray] | None = None) -> VocabularyMemory:
        mem = cls(base=(), config=config, text_embed=text_embed)
        mem.batch = int(d.get("batch", 0))
        for n in d.get("order", []):
            r = dict(d["records"][n])
            mem.records[n] = NameRecord(**r)
            mem._order.append(n)
        mem._known = [n for n in d.get("known", []) if n in mem.records]
        mem._oracle_antonyms = dict(d.get("oracle_antonyms", {}))
        mem.rejections = dict(d.get("rejections", {}))
        return mem

    # -- internals

    def _lookup(self, c: str) -> tuple[str, str | None] | None:
        """(memory name, via) for a canonical name the memory or the table already knows."""
        rec = self.records.get(c)
        if rec is not None:
            return (rec.merged_into, "alias") if rec.merged_into else (rec.name, None)
        target = self.data.synonyms.get(c)
        if target is not None:
            tr = self.records.get(target)
            if tr is not None and tr.merged_into:
                return tr.merged_into, "table"
            return target, "table"
        return None

    def _classify(self, raw: str, c: str, v: int, oracle: str, crop_id: int | None,
                  positive: set[str]) -> VocabEvent:
        ev = VocabEvent(kind="known", raw=raw, canonical=c, name=None, value=v, oracle=oracle, crop_id=crop_id)
        found = self._lookup(c) if c else None
        if found is not None:
            ev.name, ev.via = found
            ev.kind = "merged" if ev.via else "known"
            if ev.name not in self.records:  # a table target the memory does not have yet
                self._add(ev.name, oracle, crop_id)
                ev.kind = "merged"
            return ev
        cfg = self.config
        why = check_style(c, positive - {c}, known=[n for n in self._order if self.records[n].status != "alias"],
                          min_len=cfg.min_len, max_len=cfg.max_len, max_words=cfg.max_words, data=self.data)
        if why is not None:
            ev.kind, ev.reason, ev.code = "rejected", str(why), why.code
            return ev
        near = self._nearest(c)
        if near is not None:
            ev.kind, ev.name, ev.via, ev.similarity = "merged", near[0], "embedding", near[1]
            return ev
        self._add(c, oracle, crop_id)
        ev.kind, ev.name = "new", c
        return ev

    def _nearest(self, c: str) -> tuple[str, float] | None:
        if self.text_embed is None:
            return None
        names = [n for n in self._order if self.records[n].status != "alias"]
        if not names:
            return None
        missing = [n for n in names + [c] if n not in self._emb]
        if missing:
            z = np.asarray(self.text_embed([m.replace("_", " ") for m in missing]), np.float64)
            if z.ndim != 2 or z.shape[0] != len(missing):
                raise ValueError(f"text_embed returned shape {z.shape} for {len(missing)} texts")
            z = z / np.maximum(np.linalg.norm(z, axis=1, keepdims=True), 1e-12)
            self._emb.update(zip(missing, z, strict=True))
        sims = np.array([float(self._emb[c] @ self._emb[n]) for n in names])
        i = int(np.argmax(sims))
        if sims[i] >= self.config.synonym_threshold:
            return names[i], float(sims[i])
        return None

    def _add(self, name: str, oracle: str, crop_id: int | None) -> NameRecord:
        check_name(name)
        rec = NameRecord(name, "pending", first_seen={"batch": self.batch, "crop_id": crop_id, "oracle": oracle,
                                                      "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
        rec.antonym, rec.antonym_source = self.antonym(name)
        self.records[name] = rec
        self._order.append(name)
        return rec

    def _note_alias(self, alias: str, target: str, via: str, oracle: str, crop_id: int | None, value: int) -> None:
        rec = self.records.get(alias)
        if rec is None:
            if not _SNAKE_RE.match(alias) or len(alias) > 41:
                return
            rec = NameRecord(alias, "alias", merged_into=target, merged_via=via,
                             first_seen={"batch": self.batch, "crop_id": crop_id, "oracle": oracle,
                                         "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())})
            self.records[alias] = rec
            self._order.append(alias)
            if alias not in self.records[target].aliases:
                self.records[target].aliases.append(alias)
        if rec.status == "alias":
            self._count(alias, oracle, crop_id, value)

    def _count(self, name: str, oracle: str, crop_id: int | None, value: int) -> None:
        rec = self.records[name]
        if oracle not in rec.proposed_by:
            rec.proposed_by.append(oracle)
        key = crop_id if crop_id is not None else object()
        if key in rec._crops:
            return
        rec._crops.add(key)
        rec.support += 1
        if value:
            rec.positive += 1
