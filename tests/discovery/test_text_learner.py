import json

import numpy as np
import pytest
from learn_helpers import world

from a4d_edge.discovery.learn import TextLearner as TextLearnerOfThePipeline
from a4d_edge.errors import ConfigError, UserInputError
from a4d_edge.learning.data import stratified_sample
from a4d_edge.learning.text_learner import (
    TextLearner,
    TextLearnerConfig,
    format_forgetting,
    measure_forgetting,
    own_tokens,
    parse_variant,
)
from a4d_edge.vocabulary import AffordancePrompt


def _prompts(names):
    return [AffordancePrompt.default(n) for n in names]


def test_the_learn_pipeline_runs_the_shared_text_learner():
    assert TextLearnerOfThePipeline is TextLearner


def test_config_validation_names_the_key():
    with pytest.raises(ConfigError, match=r"learn\.text\.update 'adapter'.*tokens.*full"):
        TextLearnerConfig(update="adapter")
    with pytest.raises(ConfigError, match="text.anchor"):
        TextLearnerConfig(anchor=-1.0)
    with pytest.raises(ConfigError, match="text.anchor"):
        TextLearnerConfig(anchor=float("nan"))
    with pytest.raises(ConfigError, match="text.steps"):
        TextLearnerConfig(steps=0)
    assert TextLearnerConfig().update == "tokens"


def test_parse_variant():
    c = parse_variant("update=full,lr=1e-4,steps=5,anchor=10")
    assert (c.update, c.lr, c.steps, c.anchor) == ("full", 1e-4, 5, 10.0) and isinstance(c.steps, int)
    assert parse_variant("default") == TextLearnerConfig()
    assert parse_variant("temperature=none").temperature is None
    with pytest.raises(UserInputError, match="not key=value"):
        parse_variant("rate=1")
    with pytest.raises(UserInputError, match="not a number"):
        parse_variant("lr=fast")
    with pytest.raises(ConfigError, match="learn.text.update"):
        parse_variant("update=lora")


def test_own_tokens_are_those_no_other_prompt_uses():
    tok = np.array([[49406, 5, 6, 863, 49407, 0],     # prompt 0 (changed, positive)
                    [49406, 7, 863, 49407, 0, 0],      # prompt 1
                    [49406, 8, 9, 49407, 0, 0],        # prompt 0 (changed, negative)
                    [49406, 6, 49407, 0, 0, 0]])       # prompt 1
    assert own_tokens(tok, [0, 2]) == [5, 8, 9]        # 6 and 863 are shared; start, end, padding never count
    assert own_tokens(tok, [1, 3]) == [7]
    assert own_tokens(tok[[0, 0]], [0]) == []


# ---------------------------------------------------------------- with a tiny random model (torch)

@pytest.fixture(scope="module")
def sets(tiny_backbone):
    bb = tiny_backbone()
    s = world(n_obj=80, d=bb.embed_dim, seed=5, views=1)
    return {"traversable": s["new"], "graspable": s["old"], "movable": s["old"]}


def _new(sets, n=16):
    d = sets["traversable"]
    return d.subset(stratified_sample(d.labels, d.object_ids, n, 0))


@pytest.mark.torch
def test_token_update_moves_the_new_axis_and_keeps_every_other_axis_bit_for_bit(tiny_backbone, sets):
    import torch

    bb = tiny_backbone()
    prompts = _prompts(["graspable", "movable", "traversable"])
    before_axes = bb.axes(prompts)
    before = {k: v.clone() for k, v in bb.model.state_dict().items()}
    cfg = TextLearnerConfig(update="tokens", steps=15, lr=3e-2, seed=2)
    fit = TextLearner(bb, prompts, cfg, replay={"graspable": sets["graspable"]}).fit("traversable", _new(sets))
    assert fit.log["update"] == "tokens" and fit.log["trained_tokens"]
    tok = np.asarray(bb.tokenizer([p.positive for p in prompts] + [p.negative for p in prompts]))
    assert not set(fit.log["trained_tokens"]) & set(np.unique(tok[[0, 1, 3, 4]]).tolist())
    # the new axis moved, the others did not move at all
    assert fit.log["changed_prompt_shift"] > 1e-3
    assert not np.allclose(fit.axes.axis_pos[2], before_axes.axis_pos[2], atol=1e-4)
    for i in (0, 1):
        assert np.array_equal(fit.axes.axis_pos[i], before_axes.axis_pos[i])
        assert np.array_equal(fit.axes.axis_neg[i], before_axes.axis_neg[i])
    assert fit.unchanged == ("graspable", "movable") and fit.log["other_prompts_max_shift"] == 0.0
    assert fit.log["loss_end"] < fit.log["loss_start"]
    # only the trained rows of the token table changed; the image encoder is the same
    after = fit.model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"token_embedding.weight"}
    rows = torch.nonzero((before["token_embedding.weight"] != after["token_embedding.weight"]).any(1)).ravel()
    assert set(rows.tolist()) <= set(fit.log["trained_tokens"])
    assert fit.log["encoder_fingerprint"] == bb.encoder_fingerprint()
    assert all(torch.equal(before[k], v) for k, v in bb.model.state_dict().items())  # the input is untouched
    # a word the text tower never saw trained still embeds as before (synonym merging uses the tower too)
    assert np.array_equal(fit.backbone(bb).text_embeddings(["a photo of a chair"]),
                          bb.text_embeddings(["a photo of a chair"]))


@pytest.mark.torch
def test_anchor_keeps_the_other_prompts_near_where_they_were(tiny_backbone, sets):
    bb = tiny_backbone()
    prompts = _prompts(["graspable", "movable", "traversable"])
    before = bb.axes(prompts)
    replay = {"graspable": sets["graspable"], "movable": sets["movable"]}

    def fit(anchor):
        cfg = TextLearnerConfig(update="full", steps=15, lr=3e-4, anchor=anchor, seed=1)
        return TextLearner(bb, prompts, cfg, replay=replay).fit("traversable", _new(sets))

    free, anchored = fit(0.0), fit(100.0)
    assert free.log["update"] == anchored.log["update"] == "full"
    # ‖e − e⁰‖ of unit embeddings, 0.1 is cos ≥ 0.995 (Adam's step size, not the weight, bounds how close:
    # on this tiny tower anchor 1000 holds them no closer than 100)
    tol = 0.1
    assert free.log["other_prompts_max_shift"] > tol   # without the anchor the shared tower drags them along
    assert anchored.log["other_prompts_max_shift"] < tol
    assert anchored.log["changed_prompt_shift"] > 2 * anchored.log["other_prompts_max_shift"]
    assert not np.allclose(anchored.axes.axis_pos[2], before.axis_pos[2], atol=1e-3)
    assert anchored.unchanged == ()  # close is not equal: their tables are refit
    assert anchored.log["encoder_fingerprint"] == bb.encoder_fingerprint()


@pytest.mark.torch
def test_prompts_without_a_token_of_their_own_fall_back_to_the_full_update(tiny_backbone, sets):
    bb = tiny_backbone()
    base = AffordancePrompt.default("graspable")
    twin = AffordancePrompt("traversable", base.positive, base.negative)  # every token is graspable's
    cfg = TextLearnerConfig(update="tokens", steps=2, lr=1e-3, anchor=5.0)
    fit = TextLearner(bb, [*_prompts(["graspable"]), twin], cfg).fit("traversable", _new(sets))
    assert fit.log["update"] == "full" and "no token of their own" in fit.log["fallback"]
    assert fit.log["encoder_fingerprint"] == bb.encoder_fingerprint()


@pytest.mark.torch
def test_measure_forgetting_reports_every_variant_against_the_same_objects(tiny_backbone, sets):
    bb = tiny_backbone()
    variants = {"tokens": TextLearnerConfig(update="tokens", steps=3, lr=1e-2),
                "full": TextLearnerConfig(update="full", steps=3, lr=1e-3)}
    res = measure_forgetting(sets, bb, _prompts(["graspable", "movable"]), AffordancePrompt.default("traversable"),
                             variants, shots=(8,), draws=2, labelled_objects=20)
    json.dumps(res)
    rows = {r["variant"]: r for r in res["rows"]}
    assert set(rows) == {"tokens", "full", "prototype (reference)", "zero-shot (untrained prompt)"}
    assert rows["tokens"]["new_ba"]["n"] == rows["full"]["new_ba"]["n"] == len(res["runs"]) > 0
    assert rows["tokens"]["worst_drop"]["mean"] == 0.0 and rows["tokens"]["other_prompts_max_shift"] == 0.0
    assert set(rows["full"]["mean_drop_by_axis"]) == {"graspable", "movable"}
    for run in res["runs"]:
        assert run["labelled_objects"] == 20 and run["test_objects"] == 80 - 20  # never-labelled objects only
    table = format_forgetting(res)
    assert "| tokens | 8 |" in table and "60 never-labelled objects" in table
    with pytest.raises(UserInputError, match="among the base prompts"):
        measure_forgetting(sets, bb, _prompts(["graspable", "traversable"]), AffordancePrompt.default("traversable"),
                           variants, shots=(8,), draws=1)


@pytest.mark.torch
def test_startup_warnings_say_what_the_text_learner_would_break(tiny_backbone):
    from a4d_edge.learning.calibration import replace_axis
    from a4d_edge.learning.text_learner import startup_warnings
    from a4d_edge.method import AxisSet

    bb = tiny_backbone()
    prompts = _prompts(["graspable", "movable"])
    axes = bb.axes(prompts)
    assert startup_warnings(TextLearnerConfig(), bb, axes, prompts) == []
    assert startup_warnings(TextLearnerConfig(update="full", anchor=100.0), bb, axes, prompts) == []
    [w] = startup_warnings(TextLearnerConfig(update="full"), bb, axes, prompts)
    assert "not recommended" in w and "update = 'tokens'" in w
    rng = np.random.default_rng(0)
    proto = AxisSet(("movable",), rng.normal(size=(1, bb.embed_dim)), rng.normal(size=(1, bb.embed_dim)))
    [w] = startup_warnings(TextLearnerConfig(), bb, replace_axis(axes, proto), prompts)
    assert "['movable']" in w and "prototype" in w
