"""CLIP-style pretraining on world captions, and the shippable (folded, fp16) checkpoint."""


import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec, load_backbone  # noqa: E402
from a4d_edge.errors import ConfigError, UserInputError  # noqa: E402
from a4d_edge.train.caption_loss import caption_targets, contrastive_loss  # noqa: E402
from a4d_edge.train.pretrain import PretrainConfig, PretrainParams, parse_source, pretrain  # noqa: E402
from a4d_edge.world.folder import read_markers  # noqa: E402


def test_contrastive_loss_is_symmetric_infonce():
    rng = np.random.default_rng(0)
    a = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(5, 8))).float(), dim=-1)
    b = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(5, 8))).float(), dim=-1)
    s = 10.0
    got = float(contrastive_loss(a, b, s))
    logits = s * (a @ b.T).numpy()

    def ce(m):
        m = m - m.max(1, keepdims=True)
        return float(np.mean(-np.diag(m) + np.log(np.exp(m).sum(1))))

    assert got == pytest.approx((ce(logits) + ce(logits.T)) / 2, rel=1e-5)


def test_identical_captions_are_positives_not_negatives():
    t = caption_targets(["a cube", "a ball", "a cube"])
    assert torch.equal(t, torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 1.0]]))
    g = torch.Generator().manual_seed(0)
    a = torch.nn.functional.normalize(torch.randn(3, 6, generator=g), dim=-1)
    b = torch.nn.functional.normalize(torch.randn(3, 6, generator=g), dim=-1)
    swapped = b[[2, 1, 0]]  # captions 0 and 2 are the same text: which one an image meets must not matter
    assert float(contrastive_loss(a, b, 10.0, t)) == pytest.approx(float(contrastive_loss(a, swapped, 10.0, t)))
    assert float(contrastive_loss(a, b, 10.0)) != pytest.approx(float(contrastive_loss(a, swapped, 10.0)))


def test_one_property_captions_match_every_image_with_that_value():
    """Two mugs and a bin, captions "a mug" and "something ceramic": uniform targets over the matches."""
    z = torch.nn.functional.normalize(torch.randn(3, 4, generator=torch.Generator().manual_seed(1)), dim=-1)
    t = torch.nn.functional.normalize(torch.randn(2, 4, generator=torch.Generator().manual_seed(2)), dim=-1)
    pos = torch.tensor([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]])  # images × captions
    logits = 5.0 * z @ t.T
    rows = -(torch.log_softmax(logits, 1) * pos / pos.sum(1, keepdim=True)).sum(1).mean()
    cols = -(torch.log_softmax(logits.T, 1) * pos.T / pos.T.sum(1, keepdim=True)).sum(1).mean()
    assert float(contrastive_loss(z, t, 5.0, pos)) == pytest.approx(float((rows + cols) / 2), rel=1e-6)


def test_sources_and_params_are_checked():
    assert parse_source("some/dir")[1][0] == "train"
    assert parse_source("some/dir:train+calib")[1] == ("train", "calib")
    with pytest.raises(UserInputError):
        parse_source("some/dir:train+nope")
    with pytest.raises(ConfigError):
        PretrainParams(batch_size=1)


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    pytest.importorskip("pybullet")
    from a4d_edge.world.pretrain_world import generate_pretrain_world

    out = tmp_path_factory.mktemp("pre_world")
    info = generate_pretrain_world(out, objects=10, views=2, scene_views=0, seed=5, workers=1, progress=False)
    assert info["new_objects"] == 10
    return out


def test_pretrain_world_has_specs_and_images_and_resumes(tiny_world):
    from a4d_edge.world.pretrain_world import generate_pretrain_world

    lines = read_markers(tiny_world)
    assert len(lines) == 10 and all(d["role"] == "pretrain" and "labels" not in d for d in lines)
    assert len(list((tiny_world / "images").glob("*.png"))) == 20
    again = generate_pretrain_world(tiny_world, objects=10, views=2, scene_views=0, seed=5, workers=1, progress=False)
    assert again["new_objects"] == 0
    with pytest.raises(UserInputError):
        generate_pretrain_world(tiny_world, objects=10, views=1, scene_views=0, seed=5, workers=1, progress=False)


def _cfg(world, out, epochs):
    return PretrainConfig(data=[str(world)], out=str(out), model=ModelSpec(arch="a4d-tiny", seed=1),
                          pretrain=PretrainParams(epochs=epochs, batch_size=5, lr=2e-3, warmup_steps=2, seed=3,
                                                  threads=1))


def test_pretraining_learns_is_reproducible_and_resumes(tiny_world, tmp_path):
    a = pretrain(_cfg(tiny_world, tmp_path / "a", 4), progress=False)
    losses = [h["image_text"] for h in a["history"]]
    assert losses[-1] < losses[0]
    b = pretrain(_cfg(tiny_world, tmp_path / "b", 4), progress=False, stop_after=2)  # interrupted
    assert b["stopped_at_epoch"] == 2 and not (tmp_path / "b" / "pretrained.pt").exists()
    b = pretrain(_cfg(tiny_world, tmp_path / "b", 4), progress=False)  # resumes at epoch 2
    assert [h["loss"] for h in a["history"]] == pytest.approx([h["loss"] for h in b["history"]], rel=1e-5)
    assert a["encoder_fingerprint"] == b["encoder_fingerprint"]
    before = load_backbone(ModelSpec(arch="a4d-tiny", seed=1))
    after = load_backbone(ModelSpec(arch="a4d-tiny", weights=a["weights"]))
    assert before.encoder_fingerprint() != after.encoder_fingerprint()  # both towers train
    assert not np.allclose(before.text_embeddings(["a cube"]), after.text_embeddings(["a cube"]))


def _cnn_with_batchnorm_statistics(seed=3):
    bb = load_backbone(ModelSpec(arch="a4d-small-cnn", seed=seed))
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in bb.model.visual.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) * 2 + 0.2)
                m.weight.copy_(torch.rand(m.num_features, generator=g) * 3 - 1.5)
                m.bias.copy_(torch.rand(m.num_features, generator=g) - 0.5)
    return bb


def test_folding_batchnorm_keeps_the_eval_function_and_makes_folded_weights_fp16_exact():
    from a4d_edge.train.ship import fold_batchnorm_scale

    bb = _cnn_with_batchnorm_statistics()
    x = torch.randn(3, 3, 96, 96, generator=torch.Generator().manual_seed(0))
    bb.model.eval()
    with torch.no_grad():
        before = bb.model.encode_image(x)
        assert fold_batchnorm_scale(bb.model.visual) > 10
        after = bb.model.encode_image(x)
    assert torch.allclose(before, after, atol=1e-5, rtol=1e-4)
    for m in bb.model.visual.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            assert torch.all(m.weight == 1) and torch.all(torch.sqrt(m.running_var + m.eps) == 1)


def test_shippable_checkpoint_is_fp16_and_loads_with_the_same_fingerprint(tmp_path):
    from a4d_edge.train.ship import save_fp16, shippable_checkpoint

    bb = _cnn_with_batchnorm_statistics()
    src = tmp_path / "trained.pt"
    torch.save(bb.model.state_dict(), src)
    dst = tmp_path / "shippable.pt"
    info = shippable_checkpoint(src, dst, "a4d-small-cnn", fold_bn=True)
    assert info["batchnorm_folded"] > 10
    rounded = load_backbone(ModelSpec(arch="a4d-small-cnn", weights=str(dst)))
    shipped = save_fp16(torch.load(dst, weights_only=True), tmp_path / "model.pt")
    sd = torch.load(shipped, weights_only=True)
    floats = {k: v for k, v in sd.items() if v.is_floating_point()}
    assert all(v.dtype == torch.float16 for k, v in floats.items() if not k.endswith("running_var"))
    # a folded BatchNorm's var' stays float32 so that √(var' + ε) is exactly 1 for the exporter's fold
    assert all(torch.all(torch.sqrt(v.float() + 1e-5) == 1) for k, v in floats.items() if k.endswith("running_var"))
    loaded = load_backbone(ModelSpec(arch="a4d-small-cnn", weights=str(shipped)))
    assert loaded.encoder_fingerprint() == rounded.encoder_fingerprint()
    np.testing.assert_array_equal(loaded.text_embeddings(["a red cube"]), rounded.text_embeddings(["a red cube"]))
    assert shipped.stat().st_size < 0.55 * src.stat().st_size


def test_frozen_vision_training_leaves_batchnorm_statistics_alone(shapes_dataset, tmp_path):
    """Trainer: a frozen CNN tower stays in eval mode, so its fingerprint (BN buffers included) is kept."""
    from a4d_edge.train.trainer import TrainConfig, TrainParams, train

    bb = _cnn_with_batchnorm_statistics()
    w = tmp_path / "cnn.pt"
    torch.save(bb.model.state_dict(), w)
    rep = train(TrainConfig(dataset=str(shapes_dataset), out=str(tmp_path / "run"),
                            model=ModelSpec(arch="a4d-small-cnn", weights=str(w)),
                            train=TrainParams(variant="frozen_vision", epochs=1, lr=1e-3, batch_size=8,
                                              max_steps_per_epoch=2, threads=1)), progress=False)
    assert rep["encoder_fingerprint"] == bb.encoder_fingerprint()
