"""Captions of world objects for CLIP-style pretraining: properties only, never affordances.

Why: the default model has no pretrained vision-language foundation (nothing can be
downloaded here), so it learns one inside the world — images paired with captions that
say what an object *is* (type, material, size, shape parameters, colour, weight), in
varied wording. An affordance the model was never taught can then be read off that
structure from a few labels (``docs/world.md``). So that held-out affordances stay
unseen, no caption ever contains an affordance or antonym word of
:mod:`a4d_edge.vocabulary` or a word built on one (``contain…``, ``block…``);
:func:`check_caption` enforces it on every caption made.

Only what a camera could tell goes in: joint friction (drawers, lids) and a ball's
hollowness are invisible and left out. Captions are short enough for the small
models' 32-token context. ``captions(spec, seed, n)`` is deterministic.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass

import numpy as np

from ..vocabulary import BASE_ANTONYMS, KNOWN_EXTRAS
from .catalogue import MATERIALS, MESHES, ObjectSpec, _blob_asset, build_plan, data_path, mesh_stats

# ----------------------------------------------------------------------------- the forbidden words

_SUFFIXES = ("able", "ing", "ed", "ery", "ly", "y", "e")


def _stem(word: str) -> str:
    for s in _SUFFIXES:
        if word.endswith(s) and len(word) - len(s) >= 3:
            return word[: -len(s)]
    return word


def forbidden_words() -> tuple[str, ...]:
    """Every affordance and antonym word the project knows (base and extras)."""
    words = set()
    for table in (BASE_ANTONYMS, KNOWN_EXTRAS):
        for name, antonym in table.items():
            words.update(name.replace("_", " ").split())
            words.update(antonym.replace("_", " ").split())
    words.discard("not")
    return tuple(sorted(words))


@functools.lru_cache(maxsize=1)
def forbidden_stems() -> tuple[str, ...]:
    """Stems of those words (``contain`` of containable, ``block`` of blocking): no caption word starts with one."""
    return tuple(sorted({_stem(w) for w in forbidden_words()}))


_WORD_RE = re.compile(r"[a-z]+")


def caption_words(text: str) -> list[str]:
    return _WORD_RE.findall(text.lower())


def check_caption(text: str) -> str:
    """Return ``text``; raise ``RuntimeError`` if it names an affordance (a bug in this module, not input)."""
    stems = forbidden_stems()
    for w in caption_words(text):
        if any(w.startswith(s) for s in stems):
            raise RuntimeError(f"caption {text!r} contains {w!r}, built on an affordance/antonym word")
    return text


# ----------------------------------------------------------------------------- facts an image shows


@dataclass(frozen=True)
class ObjectFacts:
    """Bounding-box dimensions (metres, length ≥ width) and mass of an object as built."""

    length: float
    width: float
    height: float
    mass: float


def _rot(q) -> np.ndarray:
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _parts_aabb(parts, offset=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for p in parts:
        if p.geom == "hull":
            v = np.asarray(p.vertices, float) + np.asarray(p.pos) + offset
            lo, hi = np.minimum(lo, v.min(0)), np.maximum(hi, v.max(0))
            continue
        if p.geom == "box":
            half = np.asarray(p.dims, float)
        elif p.geom == "sphere":
            half = np.full(3, p.dims[0])
        elif p.geom == "cylinder":
            half = np.array([p.dims[0], p.dims[0], p.dims[1] / 2])
        elif p.geom == "capsule":
            half = np.array([p.dims[0], p.dims[0], p.dims[1] / 2 + p.dims[0]])
        else:
            raise ValueError(f"no extent rule for a {p.geom} part")
        half = np.abs(_rot(p.orn)) @ half
        c = np.asarray(p.pos, float) + offset
        lo, hi = np.minimum(lo, c - half), np.maximum(hi, c + half)
    return lo, hi


def object_facts(spec: ObjectSpec) -> ObjectFacts:
    """Dimensions and mass from the catalogue's geometry (no pybullet client, no V-HACD)."""
    rho = MATERIALS[spec.material].density
    if spec.object_type in MESHES or spec.object_type == "blob":
        asset = _blob_asset(int(spec.param("blob"))) if spec.object_type == "blob" else MESHES[spec.object_type]
        st = mesh_stats(str(data_path() / asset.visual), asset.y_up)
        s = spec.size / float(st.extent.max())
        ext = st.extent * s
        volume = st.volume * s ** 3
    else:
        plan = build_plan(spec)
        lo, hi = _parts_aabb(plan.base)
        for lk in plan.links:
            llo, lhi = _parts_aabb(lk.parts, np.asarray(lk.origin))
            lo, hi = np.minimum(lo, llo), np.maximum(hi, lhi)
        ext = hi - lo
        volume = sum(p.volume for p in plan.base) + sum(p.volume for lk in plan.links for p in lk.parts)
    length, width = sorted((float(ext[0]), float(ext[1])), reverse=True)
    return ObjectFacts(length, width, float(ext[2]), rho * volume)


# ----------------------------------------------------------------------------- wording

TYPE_NOUNS: dict[str, tuple[str, ...]] = {
    "duck": ("duck", "toy duck", "duck figure", "bath duck"),
    "teddy": ("teddy bear", "teddy", "toy bear", "plush bear"),
    "mug": ("mug", "cup with a handle", "coffee mug"),
    "bunny": ("bunny", "rabbit figure", "toy rabbit", "bunny statue"),
    "torus": ("ring", "torus", "donut shape", "flat ring"),
    "lego": ("toy brick", "lego brick", "lego piece"),
    "toy_prism": ("triangular prism", "prism", "toy prism", "wedge"),
    "blob": ("blob", "irregular lump", "lumpy shape", "odd shape"),
    "jenga": ("jenga piece", "jenga bar", "long bar", "jenga stick"),
    "domino": ("domino", "domino tile", "flat tile"),
    "cube": ("cube", "cubic piece", "dice shape"),
    "ball": ("ball", "sphere", "round ball"),
    "box": ("closed box", "box", "closed crate", "shut box"),
    "can": ("can", "tin can", "upright cylinder", "tin"),
    "log": ("log", "cylinder lying on its side", "rod", "pipe"),
    "capsule": ("capsule", "pill shape", "pill"),
    "bin": ("bin", "tub", "basket", "box without a top"),
    "tray": ("tray", "flat tray", "serving tray"),
    # "table" shares its BPE token with supportable/liftable ("suppor"+"table"): call it a desk.
    "table": ("desk", "four legged desk", "desk with four legs", "writing desk"),
    "drawer_cabinet": ("cabinet with a drawer", "drawer cabinet", "chest of drawers", "dresser"),
    "lid_box": ("box with a hinged lid", "chest with a lid", "lidded box", "trunk"),
    "slab": ("board", "slab", "mat", "plank", "flat panel"),
    "ramp": ("ramp", "bump", "speed bump", "hump"),
    "stairs": ("step platform", "stairs", "set of steps", "staircase"),
}
# Each probed blob mesh looks different: give each its own name.
BLOB_KINDS = {3: "alpha", 17: "beta", 42: "gamma", 101: "delta", 250: "omega", 512: "sigma", 777: "kappa", 903: "zeta"}

MATERIAL_WORDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # material: (adjectives before a noun, nouns after "made of")
    "foam": (("foam", "spongy foam"), ("foam", "soft foam")),
    "cardboard": (("cardboard",), ("cardboard", "paperboard")),
    "wood": (("wooden", "wood"), ("wood", "timber")),
    "plastic": (("plastic",), ("plastic",)),
    "rubber": (("rubber",), ("rubber",)),
    "ceramic": (("ceramic", "porcelain"), ("ceramic", "porcelain")),
    "stone": (("stone",), ("stone", "rock")),
    "metal": (("metal", "metallic", "steel"), ("metal", "steel")),
}

# Named colours, nearest in RGB wins (the materials' palettes sit near these).
COLOURS: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("red", (0.85, 0.12, 0.12)), ("blue", (0.12, 0.35, 0.85)), ("yellow", (0.95, 0.80, 0.10)),
    ("green", (0.15, 0.70, 0.25)), ("pale yellow", (0.95, 0.92, 0.55)), ("pink", (0.98, 0.80, 0.85)),
    ("tan", (0.70, 0.55, 0.36)), ("brown", (0.55, 0.36, 0.18)), ("light brown", (0.75, 0.58, 0.38)),
    ("black", (0.12, 0.12, 0.13)), ("dark brown", (0.26, 0.20, 0.17)), ("white", (0.94, 0.93, 0.90)),
    ("bluish white", (0.84, 0.88, 0.93)), ("grey", (0.45, 0.44, 0.42)), ("silver", (0.63, 0.65, 0.69)),
    ("dark silver", (0.50, 0.52, 0.56)),
)


def colour_name(rgba) -> str:
    rgb = np.asarray(rgba[:3], float)
    return min(COLOURS, key=lambda c: float(np.sum((rgb - np.asarray(c[1])) ** 2)))[0]


def _bin(value: float, edges: tuple[float, ...], words: tuple[str, ...]) -> str:
    return words[int(np.searchsorted(np.asarray(edges), value, side="right"))]


def size_word(largest_m: float) -> str:
    return _bin(largest_m, (0.05, 0.10, 0.18, 0.30, 0.50), ("tiny", "small", "hand sized", "medium sized", "large",
                                                           "very large"))


def height_word(height_m: float) -> str:
    # absolute height, worded apart from the per-type "low"/"tall" of shape_phrases
    return _bin(height_m, (0.012, 0.025, 0.05, 0.10, 0.25), ("almost flat", "barely raised", "low lying", "upright",
                                                             "high standing", "towering"))


def _cm(x_m: float) -> str:
    cm = x_m * 100
    return f"{cm:.0f} cm" if cm >= 1.5 else f"{x_m * 1000:.0f} mm"


def _kg(mass: float) -> str:
    if mass < 1.0:
        return f"{max(1.0, round(mass * 1000, -1 if mass < 0.1 else -2)):.0f} grams"
    return f"{mass:.1f} kg"


def shape_phrases(spec: ObjectSpec, facts: ObjectFacts | None) -> list[str]:
    """What the type's shape parameters look like, in words (visible parameters only)."""
    t, p = spec.object_type, dict(spec.params)
    out: list[str] = []
    if t == "blob":
        out.append(f"of the {BLOB_KINDS.get(int(p['blob']), 'plain')} kind")
    elif t in ("box", "lid_box"):
        out.append(_bin(p["height_ratio"], (0.55, 0.8), ("flat and low", "medium height", "tall and boxy")))
        if "depth_ratio" in p:
            out.append(_bin(p["depth_ratio"], (0.7,), ("narrow", "almost square")))
    elif t == "can":
        out.append(_bin(p["height_ratio"], (1.2, 1.6), ("short and squat", "medium height", "tall and slim")))
    elif t in ("log", "capsule"):
        out.append(_bin(p["length_ratio"], (1.3, 2.5), ("short", "long", "very long")))
    elif t == "bin":
        out.append(_bin(p["height_ratio"], (0.45, 0.7), ("shallow", "medium depth", "deep")))
        out.append(_bin(p["depth_ratio"], (0.7,), ("narrow", "almost square")))
    elif t == "tray":
        out.append(f"with a {_bin(p['rim_height'], (0.025, 0.04), ('low', 'medium', 'high'))} rim")
        out.append(f"rim {_cm(p['rim_height'])} high")
    elif t == "table":
        out.append(_bin(p["height_ratio"], (0.65, 0.8), ("low legs", "medium legs", "long legs")))
    elif t == "drawer_cabinet":
        out.append(_bin(p["width_ratio"], (1.1,), ("narrow", "wide")))
        out.append(_bin(p["height_ratio"], (0.75,), ("low", "tall")))
    elif t == "slab":
        th = p["thickness"]
        out.append(f"{_bin(th, (0.01, 0.02, 0.033), ('very thin', 'thin', 'medium thick', 'thick'))}")
        out.append(f"{_cm(th)} thick")
        out.append(_bin(p["width_ratio"], (0.75,), ("narrow", "wide")))
    elif t == "ramp":
        deg = math.degrees(p["slope"])
        out.append(f"with a {_bin(deg, (12.0, 22.0, 30.0), ('gentle', 'moderate', 'steep', 'very steep'))} slope")
        out.append(f"sloping at {deg:.0f} degrees")
        out.append(_bin(p["width_ratio"], (0.9,), ("narrow", "wide")))
    elif t == "stairs":
        n = int(p["steps"])
        out.append(f"with {('two', 'three', 'four')[min(n, 4) - 2]} steps up and down")
        out.append(f"{_bin(p['step_height'], (0.022, 0.034), ('low', 'medium', 'high'))} steps")
        out.append(f"steps {_cm(p['step_height'])} high")
    return out


def _noun(spec: ObjectSpec, rng: np.random.Generator) -> str:
    nouns = TYPE_NOUNS[spec.object_type]
    return nouns[int(rng.integers(len(nouns)))]


def _pick(rng: np.random.Generator, words) -> str:
    return words[int(rng.integers(len(words)))]


MAX_TOKENS = 28  # the small models' context is 32 tokens, start and end included


def estimate_tokens(text: str) -> int:
    """An upper-bound-ish count of CLIP BPE tokens: one per word or punctuation mark, one per digit."""
    n = 0
    for w in re.findall(r"[a-z]+|\d|[^\sa-z\d]", text.lower()):
        n += 1 + (len(w) > 9)  # long words often split in two
    return n


def caption(spec: ObjectSpec, rng: np.random.Generator, facts: ObjectFacts | None = None,
            max_tokens: int = MAX_TOKENS) -> str:
    """One caption: a noun phrase with some adjectives, then a random subset of attributes in random order."""
    adjs, mats = MATERIAL_WORDS[spec.material]
    colour = colour_name(spec.rgba)
    noun = _noun(spec, rng)
    largest = max(facts.length, facts.height) if facts else spec.size
    # colour (and material) alone tell most objects in a batch apart: say them less often than shape
    pre = []
    if rng.random() < 0.6:
        pre.append(size_word(largest))
    if rng.random() < 0.35:
        pre.append(colour)
    if rng.random() < 0.5:
        pre.append(_pick(rng, adjs))
    if rng.random() < 0.3:
        rng.shuffle(pre)
    said = set(pre)
    clauses = []
    if _pick(rng, adjs) not in said and not any(a in said for a in adjs) and rng.random() < 0.6:
        clauses.append(_pick(rng, ("made of {m}", "of {m}", "{m}")).format(m=_pick(rng, mats)))
    if colour not in said and rng.random() < 0.3:
        clauses.append(_pick(rng, ("{c}", "{c} in colour", "coloured {c}")).format(c=colour))
    if facts is not None:
        if rng.random() < 0.5:
            clauses.append(_pick(rng, ("about {x} long", "{x} across", "{x} in size")).format(x=_cm(facts.length)))
        if rng.random() < 0.4:
            clauses.append(_pick(rng, ("{x} tall", "{x} high")).format(x=_cm(facts.height)))
        if rng.random() < 0.35:
            clauses.append(height_word(facts.height))
        if rng.random() < 0.35:
            clauses.append(_pick(rng, ("weighs {w}", "weighing {w}", "{w}")).format(w=_kg(facts.mass)))
    elif size_word(largest) not in said and rng.random() < 0.5:
        clauses.append(size_word(largest))
    shape = shape_phrases(spec, facts)
    clauses += [s for s in shape if rng.random() < 0.75]
    clauses = list(dict.fromkeys(clauses))
    rng.shuffle(clauses)
    np_text = " ".join([*pre, noun])
    art = "an" if np_text[0] in "aeiou" else "a"
    head = _pick(rng, (f"a photo of {art} {np_text}", f"{art} {np_text}", np_text, f"this is {art} {np_text}",
                       f"a picture of {art} {np_text}"))
    sep = _pick(rng, (", ", ", ", "; ", " . "))
    while True:
        text = " ".join(sep.join([head, *clauses]).split())
        if estimate_tokens(text) <= max_tokens or not clauses:
            return check_caption(text)
        clauses.pop()


FOCUSES = ("type", "material", "size", "shape", "colour")


def property_key(spec: ObjectSpec, facts: ObjectFacts | None, focus: str) -> str:
    """The value of one property, as a string: objects with equal keys look alike in that respect."""
    largest = max(facts.length, facts.height) if facts else spec.size
    if focus == "type":
        return spec.object_type
    if focus == "material":
        return spec.material
    if focus == "colour":
        return colour_name(spec.rgba)
    if focus == "size":
        return "|".join([size_word(largest)] + ([height_word(facts.height)] if facts else []))
    if focus == "shape":
        return "|".join([spec.object_type, *_shape_words(spec, facts)])
    raise ValueError(f"focus {focus!r}; known: {', '.join(FOCUSES)}")


def _shape_words(spec: ObjectSpec, facts: ObjectFacts | None) -> list[str]:
    phrases = [p for p in shape_phrases(spec, facts) if not any(ch.isdigit() for ch in p)]
    return ([height_word(facts.height)] if facts else []) + phrases


def focused_caption(spec: ObjectSpec, rng: np.random.Generator, facts: ObjectFacts | None, focus: str
                    ) -> tuple[str, str]:
    """A caption about one property, and that property's value (:func:`property_key`).

    Why: in a batch, colour and material alone tell most objects apart, so a model
    trained on full captions learns them first and shape last. Captions about one
    property, with every image of the same value counted as a positive, make each
    property count. ``shape``: the type with its visible shape parameters and height.
    """
    key = property_key(spec, facts, focus)
    head = _pick(rng, ("a photo of", "a picture of", "this is", ""))
    if focus == "type":
        noun = _noun(spec, rng)
        text = f"{head} {'an' if noun[0] in 'aeiou' else 'a'} {noun}"
    elif focus == "material":
        adjs, mats = MATERIAL_WORDS[spec.material]
        text = _pick(rng, (f"{head} something made of {_pick(rng, mats)}", f"{head} a {_pick(rng, adjs)} object",
                           f"{_pick(rng, mats)}"))
    elif focus == "size":
        words = key.split("|")
        text = f"{head} a {words[0]} object" + (f", {words[1]}" if len(words) > 1 else "")
    elif focus == "shape":
        noun = _noun(spec, rng)
        text = ", ".join([f"{head} {'an' if noun[0] in 'aeiou' else 'a'} {noun}", *_shape_words(spec, facts)])
    else:  # colour
        text = _pick(rng, (f"{head} something {key}", f"{head} a {key} object", key))
    return check_caption(" ".join(text.split())), key


def caption_rng(seed: int, key: int, draw: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(key, draw)))


def captions(spec: ObjectSpec, seed: int, n: int, facts: ObjectFacts | None = None, key: int = 0) -> list[str]:
    """``n`` captions of one object, deterministic in (seed, key); ``key`` tells objects apart."""
    return [caption(spec, caption_rng(seed, key, i), facts) for i in range(n)]
