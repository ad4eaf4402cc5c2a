import json

import numpy as np
import pytest

from a4d_edge.discovery.vocab import (
    STYLE_CODES,
    VocabConfig,
    VocabularyMemory,
    able_form,
    canonicalise,
    check_style,
    load_vocab_data,
)
from a4d_edge.errors import ConfigError
from a4d_edge.vocabulary import BASE_AFFORDANCES


@pytest.mark.parametrize("raw,want", [
    ("Graspable ", "graspable"),
    ("  MOVABLE", "movable"),
    ("low profile", "low_profile"),
    ("low--profile", "low_profile"),
    ("low__profile_", "low_profile"),
    ("graspable graspable", "graspable"),
    ("open-able", "openable"),
    ("Open able", "openable"),
    ("can be opened", "openable"),
    ("can be open", "openable"),
    ("can open", "openable"),
    ("able to roll", "rollable"),
    ("can be carried", "carriable"),
    ("drivable_over", "drivable"),
    ("drive_over", "drivable"),
    ("Drive over", "drivable"),
    ("climbable-on", "climbable"),
    ("can be driven over", "drivable"),
    ("can sit on", "sittable"),
    ("pick up", "pickable"),
    ("has handle", "has_handle"),          # spelling only: the style rules refuse it
    ("can hold water", "can_hold_water"),  # more than one word after the modal: left alone
    ("!!!", ""),
])
def test_canonicalise(raw, want):
    assert canonicalise(raw) == want


@pytest.mark.parametrize("verb,want", [
    ("open", "openable"), ("opened", "openable"), ("move", "movable"), ("change", "changeable"),
    ("carry", "carriable"), ("play", "playable"), ("sit", "sittable"), ("drop", "droppable"),
    ("dropped", "droppable"), ("roll", "rollable"), ("grasp", "graspable"), ("driven", "drivable"),
    ("stackable", "stackable"),
])
def test_able_form(verb, want):
    assert able_form(verb) == want


@pytest.mark.parametrize("name,code", [
    ("Graspable", "not_snake_case"),
    ("low__profile", "not_snake_case"),
    ("grasp2able", "not_snake_case"),
    ("ab", "too_short"),
    ("extraordinarily_squeezable", "too_long"),
    ("has_handle", "bad_prefix"),
    ("is_red", "bad_prefix"),
    ("with_lid", "bad_prefix"),
    ("can_hold_water", "bad_prefix"),
    ("door_with_handle", "bad_word"),
    ("handle_present", "bad_suffix"),
    ("big_metal_box", "too_many_words"),
    ("red_lid", "descriptor"),
    ("metal", "descriptor"),
    ("small", "descriptor"),
    ("consistent_surface", "descriptor"),
    ("pin_pull", "descriptor"),
    ("graspable_handle", "repeats_base"),
    ("handle_graspable", "repeats_base"),
    ("liftable_easily", "repeats_base"),
    ("handle", "not_adjective"),
    ("trash_can", "not_adjective"),
])
def test_style_rule_refuses_with_its_reason(name, code):
    why = check_style(name, {"graspable"})
    assert why is not None and why.code == code, why
    assert code in STYLE_CODES
    assert why.startswith(code + ": ") and name in why  # the text says which name and why


@pytest.mark.parametrize("name", ["foldable", "sittable", "low_profile", "squeezable", "hollow", "traversable",
                                  "graspable"])
def test_good_names_pass(name):
    assert check_style(name, {"graspable"}) is None


def test_compound_repeating_a_base_set_to_one_is_refused_and_says_so():
    # the stem of a base name the proposal set to 1: refused only then
    assert check_style("grasp_point", set()) is None or check_style("grasp_point", set()).code != "repeats_base"
    why = check_style("grasp_point", {"graspable"})
    assert why is not None and why.code == "repeats_base" and "set to 1" in why.detail
    # the base name itself inside a compound: always refused, the reason says whether it was set to 1
    assert "set to 1" not in check_style("liftable_easily", set()).detail
    assert "set to 1" in check_style("liftable_easily", {"liftable"}).detail


def _emb_table():
    # a stand-in text tower (none with meaningful weights can exist here): names near each other by hand
    rng = np.random.default_rng(0)
    base = {n: rng.normal(size=16) for n in list(BASE_AFFORDANCES) + ["sittable", "foldable", "traversable"]}
    near = {"seatable": base["sittable"] + 0.05 * rng.normal(size=16),
            "bendy": base["foldable"] + 0.05 * rng.normal(size=16)}
    table = {**base, **near}
    calls = []

    def embed(texts):
        calls.append(list(texts))
        return np.stack([table[t.replace(" ", "_")] for t in texts])

    return embed, calls


def test_memory_merges_by_table_rejects_with_reasons_and_counts_support():
    mem = VocabularyMemory()
    ev = mem.observe({"graspable": 1, "movable": 1, "Drivable-Over": 1, "graspable_handle": 1,
                      "has_wheels": 1, "sittable": 1}, "vlm:test", crop_id=1)
    kinds = {e.raw: (e.kind, e.name, e.via, e.code) for e in ev}
    assert kinds["graspable"] == ("known", "graspable", None, None)
    assert kinds["Drivable-Over"] == ("merged", "traversable", "table", None)
    assert kinds["graspable_handle"][0] == "rejected" and kinds["graspable_handle"][3] == "repeats_base"
    assert kinds["has_wheels"][3] == "bad_prefix"
    assert kinds["sittable"][:2] == ("new", "sittable")
    rejected = next(e for e in ev if e.raw == "graspable_handle")
    assert "set to 1" in rejected.reason
    # a second crop: pushable merges into movable; the same crop again does not count twice
    mem.observe({"pushable": 1, "sittable": 1}, "simulator", crop_id=2)
    mem.observe({"sittable": 1}, "simulator", crop_id=2)
    prov = mem.provenance()
    assert prov["sittable"]["support"] == 2 and prov["sittable"]["positive"] == 2
    assert sorted(prov["sittable"]["proposed_by"]) == ["simulator", "vlm:test"]
    assert prov["sittable"]["first_seen"]["crop_id"] == 1 and prov["sittable"]["first_seen"]["batch"] == 0
    assert prov["pushable"]["merged_into"] == "movable" and prov["pushable"]["merged_via"] == "table"
    assert "pushable" in prov["movable"]["aliases"]
    assert prov["drivable"]["merged_into"] == "traversable"
    assert mem.rejections == {"repeats_base": 1, "bad_prefix": 1}
    assert mem.resolve("can be driven over") == "traversable"


def test_batch_proposals_become_the_base_memory():
    mem = VocabularyMemory(config=VocabConfig(min_support=2))
    assert mem.known_names() == list(BASE_AFFORDANCES)
    mem.observe({"foldable": 1, "sittable": 1}, "vlm:a", crop_id=1)
    mem.observe({"sittable": 1}, "vlm:a", crop_id=2)
    assert mem.pending_names() == ["foldable", "sittable"]
    added = mem.end_batch()
    assert added == ["sittable"]                       # foldable has support 1 < 2: waits
    assert mem.known_names() == list(BASE_AFFORDANCES) + ["sittable"]
    assert mem.pending_names() == ["foldable"]
    mem.observe({"foldable": 1}, "vlm:a", crop_id=3)
    assert mem.end_batch() == ["foldable"]
    assert mem.known_names()[-2:] == ["sittable", "foldable"]
    assert mem.batch == 2
    # the memory survives a restart through JSON
    again = VocabularyMemory.from_dict(json.loads(json.dumps(mem.to_dict())))
    assert again.known_names() == mem.known_names()
    assert again.provenance()["foldable"]["support"] == 2


def test_merge_by_embedding_similarity():
    embed, calls = _emb_table()
    mem = VocabularyMemory(config=VocabConfig(synonym_threshold=0.95), text_embed=embed)
    mem.observe({"sittable": 1}, "vlm:a", crop_id=1)
    ev = mem.observe({"seatable": 1, "foldable": 1}, "vlm:a", crop_id=2)
    seat = next(e for e in ev if e.raw == "seatable")
    assert seat.kind == "merged" and seat.name == "sittable" and seat.via == "embedding"
    assert seat.similarity >= 0.95
    assert next(e for e in ev if e.raw == "foldable").kind == "new"  # far from everything known
    assert mem.provenance()["seatable"]["merged_into"] == "sittable"
    n_calls = len(calls)
    mem.observe({"seatable": 1}, "vlm:a", crop_id=3)  # now a known alias: no new embedding call
    assert len(calls) == n_calls
    # without an embedding function the same name is simply new
    plain = VocabularyMemory()
    plain.observe({"sittable": 1}, "vlm:a", crop_id=1)
    assert plain.observe({"seatable": 1}, "vlm:a", crop_id=2)[0].kind == "new"


def test_antonyms_oracle_then_table_then_base_then_default():
    mem = VocabularyMemory()
    mem.observe({"foldable": 1, "sittable": 1, "wiggly": 1}, "vlm:a", crop_id=1, antonyms={"foldable": "Stiff"})
    assert mem.antonym("foldable") == ("stiff", "oracle")
    assert mem.antonym("sittable") == ("unstable", "table")
    assert mem.antonym("graspable") == ("slippery", "base")
    assert mem.antonym("wiggly") == ("not wiggly", "default")
    p = mem.prompt("foldable")
    assert p.positive.endswith("foldable") and p.negative.endswith("stiff")


def test_data_file_is_checked(tmp_path):
    data = load_vocab_data()
    assert data.synonyms["drivable"] == "traversable" and data.synonyms["holdable"] == "graspable"
    bad = tmp_path / "syn.toml"
    bad.write_text('[synonyms]\n"Drive Over" = "traversable"\n')
    with pytest.raises(ConfigError, match="canonical"):
        load_vocab_data(bad)
    chain = tmp_path / "chain.toml"
    chain.write_text('[synonyms]\npushable = "slidable"\nslidable = "movable"\n')
    with pytest.raises(ConfigError, match="chains"):
        load_vocab_data(chain)
    with pytest.raises(ConfigError, match="does not exist"):
        load_vocab_data(tmp_path / "missing.toml")
