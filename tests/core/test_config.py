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
