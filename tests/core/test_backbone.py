"""Backbone loading through the real path: random weights saved to disk, loaded back."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec, load_backbone, save_random_weights, uses_quick_gelu

pytestmark = pytest.mark.torch


@pytest.mark.parametrize("layout", ["state_dict", "a4d"])
def test_tiny_weights_round_trip(tmp_path, layout):
    path = save_random_weights("a4d-tiny", tmp_path / "w.pt", seed=3, layout=layout)
    a = load_backbone(ModelSpec(arch="a4d-tiny", seed=3))
    b = load_backbone(ModelSpec(arch="a4d-tiny", weights=str(path), seed=99))
    assert a.encoder_fingerprint() == b.encoder_fingerprint()
    c = load_backbone(ModelSpec(arch="a4d-tiny", seed=99))
    assert c.encoder_fingerprint() != a.encoder_fingerprint()


@pytest.mark.slow
def test_vit_b32_a4d_checkpoint_loads_with_quickgelu(tmp_path):
    path = save_random_weights("ViT-B-32", tmp_path / "a4d.pt", layout="a4d", quick_gelu=True)
    bb = load_backbone(ModelSpec(arch="ViT-B-32", weights=str(path), quick_gelu=True))
    assert uses_quick_gelu(bb.model)
    assert bb.preprocess.size == 224 and bb.embed_dim == 512
    plain = load_backbone(ModelSpec(arch="ViT-B-32", weights=str(path), quick_gelu=False))
    assert not uses_quick_gelu(plain.model)
    # same weights, different activation: different embeddings (why the config must say which)
    x = torch.zeros(1, 3, 224, 224).uniform_(-1, 1, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert not torch.allclose(bb.model.encode_image(x), plain.model.encode_image(x), atol=1e-4)


@pytest.mark.slow
def test_mobileclip2_s0_loads_from_file(tmp_path):
    path = save_random_weights("MobileCLIP2-S0", tmp_path / "mc.pt")
    bb = load_backbone(ModelSpec(arch="MobileCLIP2-S0", weights=str(path)))
    assert bb.preprocess.size == 256 and bb.embed_dim == 512
    axes = bb.axes(__import__("a4d_edge.vocabulary", fromlist=["x"]).Vocabulary.from_names(["movable"]).prompts)
    assert axes.dim == 512 and np.isfinite(axes.axis_pos).all()


def test_hub_name_fails_clearly_without_network():
    with pytest.raises(ValueError, match="hub name .* not in the local cache"):
        load_backbone(ModelSpec(arch="a4d-tiny", weights="laion2b_s34b_b79k"))


def test_missing_file_and_wrong_architecture(tmp_path):
    with pytest.raises(FileNotFoundError):
        load_backbone(ModelSpec(arch="a4d-tiny", weights=str(tmp_path / "nope.pt")))
    path = save_random_weights("a4d-tiny", tmp_path / "tiny.pt")
    with pytest.raises(ValueError, match="does not fit a4d-small"):
        load_backbone(ModelSpec(arch="a4d-small", weights=str(path)))
    with pytest.raises(ValueError, match="unknown architecture"):
        load_backbone(ModelSpec(arch="NoSuchNet"))
