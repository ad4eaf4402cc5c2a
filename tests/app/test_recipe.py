"""The default-model recipe end to end at toy size (the real run is `a4d-edge recipe default`),
its command line, and the shipped model's promises (checkpoint ≡ graph, base vocabulary)."""

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = ROOT / "models" / "default"


def _parse(*argv):
    from a4d_edge.cli import build_parser

    return build_parser().parse_args(["recipe", "default", *argv])


def test_recipe_flags_have_their_types_and_booleans_are_switches():
    a = _parse("--epochs", "3", "--lr", "0.5", "--no-fold-batchnorm", "--arch", "a4d-tiny")
    assert a.epochs == 3 and isinstance(a.epochs, int) and a.lr == 0.5 and a.fold_batchnorm is False
    assert _parse().fold_batchnorm is True and _parse("--fold-batchnorm").fold_batchnorm is True
    with pytest.raises(SystemExit):  # a switch takes no value: "--fold-batchnorm False" must not read as true
        _parse("--fold-batchnorm", "False")
    with pytest.raises(SystemExit):
        _parse("--epochs", "2.5")


def test_model_card_template_is_data_with_every_field_filled():
    from a4d_edge.apps.recipe import load_template

    t = load_template()
    fields = {m.group("named") or m.group("braced") for m in t.pattern.finditer(t.template)} - {None}
    assert {"settings_table", "fewshot_table", "command", "bundle_names"} <= fields


@pytest.mark.slow
def test_recipe_builds_a_verified_model_with_a_card(tmp_path):
    pytest.importorskip("torch")
    pytest.importorskip("pybullet")
    from a4d_edge import bundle as B
    from a4d_edge.apps.recipe import RecipeOptions, build_default
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.runtime.engine import InferenceEngine
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    out = tmp_path / "model"
    res = build_default(RecipeOptions(out=str(out), work=str(tmp_path / "work"), objects=24, views=1, epochs=1,
                                      scene_views=1, eval_scenes=2, arch="a4d-tiny", batch_size=8,
                                      pretrain_objects=8, pretrain_views=1, pretrain_scene_views=1,
                                      pretrain_epochs=1, pretrain_batch_size=8, fewshot_draws=1))
    for f in ("model.onnx", "bundle.a4db", "demo_key.pub", "demo_key.DEMO-ONLY.pem", "MODEL_CARD.md",
              "reliability.png", "export_report.json", "recipe_report.json", "model.pt", "a4d-tiny.json"):
        assert (out / f).is_file(), f
    assert res["export"]["parity"]["fp32"]["decision_flips"] == 0
    eng = InferenceEngine(out / "model.onnx")
    assert eng.info.fingerprint == json.loads((out / "export_report.json").read_text())["encoder_fingerprint"]
    b = B.verify(B.read(out / "bundle.a4db"), TrustedKeys.load([out / "demo_key.pub"]))
    assert list(b.names) == list(BASE_AFFORDANCES) and "traversable" not in b.names
    bb = load_backbone(ModelSpec(arch="a4d-tiny", weights=str(out / "model.pt")))
    assert bb.encoder_fingerprint() == eng.info.fingerprint
    card = (out / "MODEL_CARD.md").read_text()
    assert "Synthetic" in card and "a4d-edge recipe default" in card
    assert "seen classes × seen affordances" in card and "unseen classes × unseen affordances" in card
    assert "$" not in card.replace("$ ", "")  # every template field filled
    assert "test_A" in res["trained"] and res["pretrain"]["objects"] > 0
    assert {c["affordance"] for c in res["fewshot"]["curves"]} == {"containable", "traversable"}


def _shipped_arch() -> str:
    return json.loads((DEFAULT / "recipe_report.json").read_text())["options"]["arch"]


@pytest.mark.skipif(not (DEFAULT / "model.pt").is_file(), reason="models/default has no checkpoint")
def test_shipped_checkpoint_is_the_graphs_encoder_and_the_bundles_text_tower():
    """What discovery's `text` learner loads must be what the robot runs and what the bundle was made from."""
    pytest.importorskip("torch")
    from a4d_edge import bundle as B
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.method import l2_normalize
    from a4d_edge.runtime.engine import InferenceEngine
    from a4d_edge.train.trainer import image_embeddings

    eng = InferenceEngine(DEFAULT / "model.onnx", threads=1)
    bb = load_backbone(ModelSpec(arch=_shipped_arch(), weights=str(DEFAULT / "model.pt")))
    assert bb.encoder_fingerprint() == eng.info.fingerprint
    x = np.random.default_rng(0).integers(0, 256, (4, eng.size, eng.size, 3), dtype=np.uint8)
    np.testing.assert_allclose(l2_normalize(image_embeddings(bb, x)), eng.run(x)["embedding"], atol=1e-5)
    b = B.verify(B.read(DEFAULT / "bundle.a4db"), TrustedKeys.load([DEFAULT / "demo_key.pub"]))
    axes = bb.axes(b.prompts)
    np.testing.assert_allclose(axes.axis_pos, b.axes.axis_pos, atol=1e-5)
    np.testing.assert_allclose(axes.axis_neg, b.axes.axis_neg, atol=1e-5)


@pytest.mark.skipif(not (DEFAULT / "model.pt").is_file(), reason="models/default ships no model.pt")
def test_shipped_base_bundle_is_the_base_vocabulary():
    """The demo teaches traversable through discovery: the shipped base bundle must not have it."""
    from a4d_edge import bundle as B
    from a4d_edge.keys import TrustedKeys
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    b = B.verify(B.read(DEFAULT / "bundle.a4db"), TrustedKeys.load([DEFAULT / "demo_key.pub"]))
    assert list(b.names) == list(BASE_AFFORDANCES)


def test_the_recipe_hands_train_a_config_file_with_its_options(tmp_path, capsys):
    """The recipe writes train.toml from its options (no --set strings); `train --config` reads back every one."""
    pytest.importorskip("torch")
    from a4d_edge.apps.recipe import RecipeOptions, pretrain_config, train_config
    from a4d_edge.cli import main
    from a4d_edge.config import load_config, write_config
    from a4d_edge.train.pretrain import PretrainConfig

    opts = RecipeOptions(arch="a4d-tiny", seed=3, variant="frozen_vision", epochs=4, lr=0.02, batch_size=8,
                         caption_weight=0.5, bf16=True, pretrain_epochs=2, pretrain_lr=0.01)
    toml = write_config(train_config(opts, tmp_path / "data", tmp_path / "run", "w.pt"), tmp_path / "train.toml")
    capsys.readouterr()
    assert main(["train", "--config", str(toml), "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert cfg["dataset"] == str(tmp_path / "data") and cfg["out"] == str(tmp_path / "run")
    assert cfg["model"]["arch"] == "a4d-tiny" and cfg["model"]["seed"] == 3
    assert cfg["model"]["weights"] == str(Path("w.pt").resolve())
    t = cfg["train"]
    assert (t["variant"], t["epochs"], t["lr"], t["batch_size"], t["seed"], t["caption_weight"], t["bf16"]) == (
        "frozen_vision", 4, 0.02, 8, 3, 0.5, True)
    pre = pretrain_config(opts, [f"{tmp_path / 'data'}:train+calib"], tmp_path / "pre")
    back = load_config(PretrainConfig, write_config(pre, tmp_path / "pretrain.toml"))
    assert back == pre and back.pretrain.epochs == 2 and back.data == [f"{tmp_path / 'data'}:train+calib"]
