import pytest
import tomli_w

from a4d_edge.config import load_config
from a4d_edge.train.trainer import TrainConfig


def test_toml_with_overrides_and_type_checks(tmp_path):
    f = tmp_path / "train.toml"
    f.write_text(tomli_w.dumps({"dataset": "data/world", "model": {"arch": "a4d-small"},
                                "train": {"epochs": 4, "lr": 0.001}}))
    cfg = load_config(TrainConfig, f, ["train.epochs=7", "model.weights=w.pt", "train.variant=unfrozen"])
    assert cfg.train.epochs == 7 and cfg.train.lr == 0.001 and cfg.model.weights == "w.pt"
    assert cfg.model.arch == "a4d-small" and cfg.train.variant == "unfrozen"
    with pytest.raises(ValueError, match=r"unknown keys \['epoch'\]"):
        load_config(TrainConfig, f, ["train.epoch=3"])
    with pytest.raises(ValueError, match="train.epochs: expected an integer"):
        load_config(TrainConfig, f, ["train.epochs=many"])
    with pytest.raises(ValueError, match="variant"):
        load_config(TrainConfig, f, ["train.variant=sideways"])
    with pytest.raises(FileNotFoundError):
        load_config(TrainConfig, tmp_path / "missing.toml")


def test_a_partial_nested_table_keeps_the_fields_own_default():
    """`--set model.weights=…` must not reset `model.arch` to the class default (ViT-B-32)."""
    from a4d_edge.train.foundation import FoundationConfig

    default = FoundationConfig().model.arch
    assert default != "ViT-B-32"  # otherwise this test shows nothing
    cfg = load_config(FoundationConfig, None, ["model.weights=w.pt"])
    assert cfg.model.arch == default and cfg.model.weights == "w.pt"
    assert load_config(FoundationConfig, None, ["model.arch=a4d-cnn-128"]).model.arch == "a4d-cnn-128"
