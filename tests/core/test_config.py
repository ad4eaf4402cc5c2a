import pytest
import tomli_w

from a4d_edge.config import load_config
from a4d_edge.errors import ConfigError
from a4d_edge.train.trainer import TrainConfig


def test_toml_with_overrides_and_type_checks(tmp_path):
    f = tmp_path / "train.toml"
    f.write_text(tomli_w.dumps({"dataset": "data/world", "model": {"arch": "a4d-small"},
                                "train": {"epochs": 4, "lr": 0.001}}))
    cfg = load_config(TrainConfig, f, ["train.epochs=7", "model.weights=w.pt", "train.variant=unfrozen"])
    assert cfg.train.epochs == 7 and cfg.train.lr == 0.001 and cfg.model.weights == "w.pt"
    assert cfg.model.arch == "a4d-small" and cfg.train.variant == "unfrozen"
    with pytest.raises(ConfigError, match=r"unknown keys \['epoch'\]"):
        load_config(TrainConfig, f, ["train.epoch=3"])
    with pytest.raises(ConfigError, match="train.epochs: expected an integer"):
        load_config(TrainConfig, f, ["train.epochs=many"])
    with pytest.raises(ConfigError, match="variant"):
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


def test_path_fields_are_relative_to_the_config_file_and_set_paths_to_the_working_directory(tmp_path, monkeypatch):
    """One rule for every config: fields declared with path_field, however deeply nested (a table, a list of
    tables, a list of paths), are resolved against the TOML file's folder; a URL and a --set value are not."""
    from a4d_edge.discovery.config import DiscoveryConfig
    from a4d_edge.runtime.config import RuntimeConfig

    folder = tmp_path / "robot"
    folder.mkdir()
    f = folder / "runtime.toml"
    f.write_text(tomli_w.dumps({"model": "m.onnx", "trusted_keys": ["k.pub", "/abs/k2.pub"], "robot": "r1",
                                "sources": [{"kind": "folder", "camera": "c", "path": "frames"}],
                                "zenoh": {"config_file": "z.json5", "tls": {"root_ca_certificate": "ca.pem"}}}))
    monkeypatch.chdir(tmp_path)
    cfg = load_config(RuntimeConfig, f, ['bundle="b.a4db"'])
    assert cfg.model == str(folder / "m.onnx") and cfg.trusted_keys == [str(folder / "k.pub"), "/abs/k2.pub"]
    assert cfg.sources[0].path == str(folder / "frames") and cfg.robot == "r1"
    assert cfg.zenoh.config_file == str(folder / "z.json5")
    assert cfg.zenoh.tls.root_ca_certificate == str(folder / "ca.pem")
    assert cfg.bundle == "b.a4db" and cfg.state_dir == "state"  # --set and defaults: the working directory

    p = folder / "peer.toml"
    p.write_text(tomli_w.dumps({"store": "postgresql://db/a4d", "key": "peer", "model": {"weights": "w.pt"},
                                "console": {"tls_cert": "c.pem", "tls_key": "k.pem", "bind": "127.0.0.1:0",
                                            "token": "x" * 16}}))
    peer = load_config(DiscoveryConfig, p)
    assert peer.store == "postgresql://db/a4d" and peer.key == str(folder / "peer")
    assert peer.model.weights == str(folder / "w.pt") and peer.console.tls_key == str(folder / "k.pem")
    with pytest.raises(ConfigError, match=r"^trusted_keys\[0\]: expected a string, got 3$"):
        f.write_text(tomli_w.dumps({"trusted_keys": [3]}))
        load_config(RuntimeConfig, f)


def test_training_configs_resolve_their_paths_like_every_config(tmp_path, monkeypatch):
    from a4d_edge.train.pretrain import PretrainConfig

    folder = tmp_path / "runs"
    folder.mkdir()
    f = folder / "train.toml"
    f.write_text(tomli_w.dumps({"dataset": "../data/world", "out": "r1", "model": {"weights": "w.pt"}}))
    monkeypatch.chdir(tmp_path)
    cfg = load_config(TrainConfig, f, ['model.config_file="arch.json"'])
    assert cfg.dataset == str(folder / "../data/world") and cfg.out == str(folder / "r1")
    assert cfg.model.weights == str(folder / "w.pt") and cfg.model.config_file == "arch.json"
    p = folder / "pretrain.toml"
    p.write_text(tomli_w.dumps({"data": ["world:train+calib", "/abs/other"]}))
    assert load_config(PretrainConfig, p).data == [f"{folder / 'world'}:train+calib", "/abs/other"]
