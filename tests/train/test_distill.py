"""Fine-tuning that keeps the starting image tower's embedding: ``train.distill_weight`` and
``train.vision_lr_scale`` (a4d_edge/train/trainer.py)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec, load_backbone, save_random_weights  # noqa: E402
from a4d_edge.errors import UserInputError  # noqa: E402
from a4d_edge.train.trainer import ImageCache, TrainConfig, TrainParams, image_embeddings, train  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """Starting weights on disk: what ``model.weights`` names and the distillation keeps."""
    return str(save_random_weights("a4d-tiny", tmp_path_factory.mktemp("start") / "start.pt", seed=1))


def _cfg(ds, out, weights, epochs=2, **kw):
    p = dict(variant="frozen_text", epochs=epochs, lr=3e-3, batch_size=8, seed=5)
    p.update(kw)
    return TrainConfig(dataset=str(ds), out=str(out), model=ModelSpec(arch="a4d-tiny", seed=1, weights=weights),
                       train=TrainParams(**p))


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)


def _cos_to_start(ds_path, start, weights) -> np.ndarray:
    """Cosine between each dataset crop's embedding from ``weights`` and from the starting tower."""
    from a4d_edge.dataset import load_dataset

    ds = load_dataset(ds_path)
    a, b = load_backbone(ModelSpec(arch="a4d-tiny", weights=start)), load_backbone(ModelSpec(arch="a4d-tiny",
                                                                                            weights=weights))
    first = {r.image: r for r in ds.records}
    crops = ImageCache(ds, a.preprocess).batch([first[im] for im in sorted(first)])
    za, zb = image_embeddings(a, crops), image_embeddings(b, crops)
    return np.sum(za * zb, axis=1) / (np.linalg.norm(za, axis=1) * np.linalg.norm(zb, axis=1))


def test_zero_weight_is_the_plain_run_and_a_weight_changes_it(shapes_dataset, start, tmp_path):
    plain = train(_cfg(shapes_dataset, tmp_path / "plain", start, epochs=1), progress=False)
    zero = train(_cfg(shapes_dataset, tmp_path / "zero", start, epochs=1, distill_weight=0.0, vision_lr_scale=1.0),
                 progress=False)
    kept = train(_cfg(shapes_dataset, tmp_path / "kept", start, epochs=1, distill_weight=1.0), progress=False)
    a, b, c = (_state(r["weights"]) for r in (plain, zero, kept))
    assert all(torch.equal(a[k], b[k]) for k in a)  # bit for bit
    assert [h["loss"] for h in plain["history"]] == [h["loss"] for h in zero["history"]]
    assert "distill" not in plain["history"][0] and "distill" in kept["history"][0]
    assert not all(torch.equal(a[k], c[k]) for k in a)  # the comparison above can fail


def test_a_large_distill_weight_keeps_the_embedding(shapes_dataset, start, tmp_path):
    free = train(_cfg(shapes_dataset, tmp_path / "free", start), progress=False)
    kept = train(_cfg(shapes_dataset, tmp_path / "kept", start, distill_weight=50.0), progress=False)
    cos_free = _cos_to_start(shapes_dataset, start, free["weights"])
    cos_kept = _cos_to_start(shapes_dataset, start, kept["weights"])
    assert cos_kept.mean() > cos_free.mean() + 0.02, (cos_kept.mean(), cos_free.mean())
    assert cos_kept.mean() > 0.95
    assert kept["history"][-1]["distill"] < 0.2  # 1 − cos, recorded per epoch (in train mode: batch statistics)
    assert kept["train"]["distill_weight"] == 50.0


def test_vision_lr_scale_slows_the_image_tower_only(shapes_dataset, start, tmp_path):
    slow = train(_cfg(shapes_dataset, tmp_path / "slow", start, epochs=1, variant="unfrozen", vision_lr_scale=1e-6),
                 progress=False)
    cos = _cos_to_start(shapes_dataset, start, slow["weights"])
    assert cos.min() > 0.9999, cos.min()  # lr × 1e-6: the image tower barely moves
    before, after = _state(start), _state(slow["weights"])
    text = [k for k in before if not k.startswith("visual.") and before[k].is_floating_point()
            and k in after and before[k].shape == after[k].shape]
    assert any(not torch.allclose(before[k], after[k]) for k in text)  # the text tower still learns at lr


def test_config_errors_name_the_key(shapes_dataset, tmp_path):
    with pytest.raises(ValueError, match="train.distill_weight.*frozen_vision"):
        TrainParams(variant="frozen_vision", distill_weight=1.0)
    with pytest.raises(ValueError, match="train.distill_weight"):
        TrainParams(distill_weight=-1.0)
    with pytest.raises(ValueError, match="train.vision_lr_scale"):
        TrainParams(vision_lr_scale=0.0)
    with pytest.raises(ValueError, match="train.vision_lr_scale.*frozen_vision"):
        TrainParams(variant="frozen_vision", vision_lr_scale=0.1)
    with pytest.raises(UserInputError, match=r"train.distill_weight.*model.weights"):
        train(_cfg(shapes_dataset, tmp_path / "none", None, distill_weight=1.0), progress=False)
    assert not (tmp_path / "none").exists()  # refused before any work


def test_the_cli_and_the_recipe_refuse_distillation_without_a_start(shapes_dataset, tmp_path, capsys):
    from a4d_edge.apps.recipe import RecipeOptions
    from a4d_edge.cli import main

    rc = main(["train", "--dataset", str(shapes_dataset), "--out", str(tmp_path / "run"), "--set",
               "model.arch=a4d-tiny", "--set", "train.variant=frozen_vision", "--set", "train.distill_weight=1"])
    assert rc == 2 and "train.distill_weight" in capsys.readouterr().err
    with pytest.raises(UserInputError, match="--distill-weight.*--foundation"):
        RecipeOptions(distill_weight=1.0)
    with pytest.raises(UserInputError, match="frozen_vision"):
        RecipeOptions(vision_lr_scale=0.1, variant="frozen_vision")


def test_the_recipe_hands_both_keys_to_train(start, tmp_path, capsys):
    import json

    from a4d_edge.apps.recipe import RecipeOptions, train_config
    from a4d_edge.cli import main
    from a4d_edge.config import write_config

    opts = RecipeOptions(arch="a4d-tiny", foundation=start, distill_weight=2.0, vision_lr_scale=0.3)
    toml = write_config(train_config(opts, tmp_path / "data", tmp_path / "run", start), tmp_path / "train.toml")
    capsys.readouterr()
    assert main(["train", "--config", str(toml), "--print-config"]) == 0
    t = json.loads(capsys.readouterr().out)["train"]
    assert (t["distill_weight"], t["vision_lr_scale"]) == (2.0, 0.3)
