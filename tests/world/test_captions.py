"""World captions say what objects are, never what they afford (held-out affordances stay unseen)."""

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")  # pybullet_data meshes and blob probes

from a4d_edge.vocabulary import BASE_ANTONYMS, KNOWN_EXTRAS  # noqa: E402
from a4d_edge.world.captions import (  # noqa: E402
    MATERIAL_WORDS,
    TYPE_NOUNS,
    caption_words,
    captions,
    check_caption,
    forbidden_words,
    object_facts,
)
from a4d_edge.world.catalogue import ObjectSpec, sample_spec, type_names  # noqa: E402


@pytest.fixture(scope="module")
def corpus():
    """20 objects of every type, 15 captions each: (spec, facts, captions)."""
    rng = np.random.default_rng(123)
    out = []
    for t in type_names():
        for k in range(20):
            spec = sample_spec(t, rng)
            facts = object_facts(spec)
            out.append((spec, facts, captions(spec, seed=5, n=15, facts=facts, key=k)))
    return out


def test_forbidden_words_cover_every_affordance_and_antonym():
    words = set(forbidden_words())
    for table in (BASE_ANTONYMS, KNOWN_EXTRAS):
        for name, antonym in table.items():
            assert name in words and antonym in words
    assert {"containable", "solid", "traversable", "blocking", "heavy"} <= words


def test_no_caption_contains_an_affordance_or_antonym_word_or_stem(corpus):
    stems = {"grasp", "mov", "stack", "support", "lift", "roll", "open", "contain", "travers",
             "slipp", "anchor", "wobb", "fragil", "heav", "fix", "seal", "solid", "block"}
    words = set(forbidden_words())
    for _, _, caps in corpus:
        for c in caps:
            for w in caption_words(c):
                assert w not in words, c
                assert not any(w.startswith(s) for s in stems), c


def test_no_caption_shares_a_bpe_token_with_an_affordance_or_antonym():
    """The text tower learns per token: a shared BPE piece ('table' in 'suppor|table') would teach it."""
    pytest.importorskip("open_clip")
    from open_clip.tokenizer import SimpleTokenizer

    tok = SimpleTokenizer()
    banned = {i for w in forbidden_words() for i in tok.encode(w)}
    rng = np.random.default_rng(7)
    for t in type_names():
        for k in range(8):
            spec = sample_spec(t, rng)
            for c in captions(spec, seed=1, n=10, facts=object_facts(spec), key=k):
                ids = tok.encode(c)
                hit = [tok.decoder[i] for i in ids if i in banned]
                assert not hit, (c, hit)
                assert len(ids) <= 30, c  # 32-token context with start and end tokens


def test_check_caption_refuses_affordance_words():
    for bad in ("a containable bin", "a solid ball", "a traversable ramp", "a heavy cube", "a blocking wall",
                "it contains marbles", "rolling log"):
        with pytest.raises(RuntimeError):
            check_caption(bad)
    assert check_caption("a small red plastic cube") == "a small red plastic cube"


def test_captions_are_deterministic_varied_and_name_type_and_material(corpus):
    spec, facts, caps = corpus[0]
    assert captions(spec, seed=5, n=15, facts=facts, key=0) == caps
    assert captions(spec, seed=6, n=15, facts=facts, key=0) != caps
    for spec, _facts, caps in corpus:
        assert len(set(caps)) >= 8, caps  # several templates, synonyms, orders
        nouns = TYPE_NOUNS[spec.object_type]
        assert all(any(n in c for n in nouns) for c in caps), caps
        adjs, mats = MATERIAL_WORDS[spec.material]
        named = sum(any(w in c for w in (*adjs, *mats)) for c in caps)
        assert named >= len(caps) // 3, caps


def test_facts_follow_the_geometry():
    cube = ObjectSpec("cube", "wood", 0.1, (0.5, 0.3, 0.2, 1.0))
    f = object_facts(cube)
    assert f.height == pytest.approx(0.1) and f.length == pytest.approx(0.1)
    assert f.mass == pytest.approx(650 * 0.001)
    slab = ObjectSpec("slab", "stone", 0.5, (0.4, 0.4, 0.4, 1.0), (("thickness", 0.01), ("width_ratio", 0.6)))
    f = object_facts(slab)
    assert f.height == pytest.approx(0.01) and f.length == pytest.approx(0.5) and f.width == pytest.approx(0.3)
    ramp = ObjectSpec("ramp", "wood", 0.4, (0.5, 0.3, 0.2, 1.0), (("slope", 0.3), ("width_ratio", 1.0)))
    assert object_facts(ramp).height == pytest.approx(0.4 * 0.3 * math.tan(0.3))
    log = ObjectSpec("log", "wood", 0.1, (0.5, 0.3, 0.2, 1.0), (("length_ratio", 3.0),))
    f = object_facts(log)  # lying on its side: diameter is the height
    assert f.height == pytest.approx(0.1) and f.length == pytest.approx(0.3)
