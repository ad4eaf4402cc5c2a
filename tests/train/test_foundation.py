"""The world foundation: property heads + multi-view SupCon, resumable; and the probe that judges it.

The data here are drawn with OpenCV (a shape per type, its colour and size from the
spec), in the layout `world render` writes, so the training and probe code run for real
in seconds without pybullet.
"""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")
cv2 = pytest.importorskip("cv2")

from a4d_edge.backbone import ModelSpec, load_backbone  # noqa: E402
from a4d_edge.errors import ConfigError, UserInputError  # noqa: E402
from a4d_edge.train.foundation import (  # noqa: E402
    FoundationConfig,
    FoundationData,
    FoundationParams,
    Targets,
    augment,
    make_batch,
    supcon_loss,
    train_foundation,
)

SHAPES = {"cube": "square", "ball": "circle", "tray": "ring", "mug": "bar"}
PARAMS = {"cube": {}, "ball": {"hollow": 0.0}, "tray": {"rim_height": 0.02, "depth_ratio": 0.7},
          "mug": {}}


def _draw(kind: str, rgb, size: float, rng) -> np.ndarray:
    img = np.full((64, 64, 3), rng.integers(60, 200, 3), np.uint8)
    r = int(8 + 60 * size)
    c = tuple(int(255 * v) for v in rgb)
    if kind == "square":
        cv2.rectangle(img, (32 - r, 32 - r), (32 + r, 32 + r), c, -1)
    elif kind == "circle":
        cv2.circle(img, (32, 32), r, c, -1)
    elif kind == "ring":
        cv2.circle(img, (32, 32), r, c, 4)
    else:
        cv2.rectangle(img, (32 - r // 3, 32 - r), (32 + r // 3, 32 + r), c, -1)
    return img


def write_world(root, n: int, seed: int = 0, labelled: bool = False, types=tuple(SHAPES), views: int = 2):
    """A world folder like `world render` (or, ``labelled``, `world generate`) writes; returns it."""
    rng = np.random.default_rng(seed)
    (root / "images").mkdir(parents=True)
    lines = []
    for i in range(n):
        t = types[i % len(types)]
        size = float(rng.uniform(0.05, 0.3))
        rgb = [float(v) for v in rng.uniform(0.1, 0.9, 3)]
        spec = {"object_type": t, "material": ["wood", "metal"][i % 2], "size": size, "rgba": [*rgb, 1.0],
                "params": {k: v * float(rng.uniform(0.8, 1.2)) for k, v in PARAMS.get(t, {}).items()}}
        oid = f"obj{i:05d}"
        for v in range(views):
            cv2.imwrite(str(root / "images" / f"{oid}_v{v}.png"), _draw(SHAPES.get(t, "square"), rgb, size,
                                                                          rng)[:, :, ::-1])
        m = {"object_id": oid, "index": i, "role": "pretrain", "spec": spec, "images": views}
        if labelled:  # containable: the open shapes
            m["role"] = "unseen" if t == "bin" else "train"
            m["labels"] = {"containable": [int(t in ("tray", "mug")), 0.1], "traversable": [int(t == "cube"), 0.1]}
        lines.append(json.dumps(m))
    (root / "progress.jsonl").write_text("\n".join(lines) + "\n")
    if labelled:
        (root / "dataset.json").write_text(json.dumps({
            "format": "a4d.dataset/v1", "synthetic": True, "unseen_classes": ["bin"],
            "unseen_affordances": ["traversable", "containable"]}))
    return root


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_world(tmp_path_factory.mktemp("fworld"), 24)


def _cfg(world, out, **kw):
    p = dict(epochs=2, batch_objects=6, lr=2e-3, warmup_steps=2, seed=3, threads=1, checkpoint_every=2,
             val_fraction=0.2, bf16=False)
    p.update(kw)
    return FoundationConfig(data=[str(world)], out=str(out), model=ModelSpec(arch="a4d-small-cnn", seed=1),
                            foundation=FoundationParams(**p))


def test_params_are_checked():
    with pytest.raises(ConfigError):
        FoundationParams(views_per_object=1)
    with pytest.raises(ConfigError):
        FoundationParams(crop_scale=[0.5, 1.5])
    with pytest.raises(ConfigError, match="supcon_positives"):
        FoundationParams(supcon_positives="class")


def test_augment_is_plausible_and_seeded():
    crop = _draw("circle", (0.8, 0.2, 0.2), 0.2, np.random.default_rng(0))
    p = FoundationParams(jpeg_p=1.0, blur_p=1.0, lowres_p=1.0)
    a = augment(crop, 48, np.random.default_rng(5), p)
    assert a.shape == (48, 48, 3) and a.dtype == np.uint8
    assert np.array_equal(a, augment(crop, 48, np.random.default_rng(5), p))
    assert not np.array_equal(a, augment(crop, 48, np.random.default_rng(6), p))
    # still the same red disc: the colour jitter is moderate
    assert a[20:28, 20:28, 0].mean() > a[20:28, 20:28, 1].mean() + 40


def test_supcon_rewards_views_of_one_object_together():
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.normalize(torch.randn(8, 16, generator=g), dim=-1)
    inst = torch.arange(8).repeat(2)
    together = supcon_loss(torch.cat([base, base]), inst, 0.1)
    apart = supcon_loss(torch.nn.functional.normalize(torch.randn(16, 16, generator=g), dim=-1), inst, 0.1)
    assert together < apart


def test_targets_standardise_and_hide_invisible_parameters(world):
    data = FoundationData([str(world)], load_backbone(ModelSpec(arch="a4d-small-cnn")).preprocess, ("bin",))
    assert data.refresh() == 24 and data.refresh() == 0
    t = Targets.fit(data.objects, ("bin",))
    assert "cube" in t.types and "bin" not in t.types
    assert "tray.rim_height" in t.shape_columns and "ball.hollow" not in t.shape_columns  # constant here
    enc = t.encode(data.objects)
    assert abs(enc["size"].mean()) < 1e-4 and enc["shape_mask"].sum() == 2 * 6  # 6 trays, 2 columns
    batch = make_batch(data.objects[:3], 40, np.random.default_rng(0), FoundationParams())
    assert batch.shape == (6, 40, 40, 3)


def test_unseen_classes_are_refused(tmp_path):
    leak = write_world(tmp_path / "leak", 4, types=("cube", "teddy"))
    with pytest.raises(UserInputError, match="teddy"):
        train_foundation(_cfg(leak, tmp_path / "run", batch_objects=2), progress=False)


def test_supcon_by_type_rewards_a_type_together_and_instance_supcon_does_not():
    g = torch.Generator().manual_seed(0)
    kinds = torch.nn.functional.normalize(torch.randn(2, 16, generator=g), dim=-1)
    types = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1]).repeat(2)  # 8 objects of 2 types, 2 views each
    inst = torch.arange(8).repeat(2)
    collapsed = kinds[types]  # every object of a type at one point: its type's
    spread = torch.nn.functional.normalize(collapsed + 0.6 * torch.randn(16, 16, generator=g), dim=-1)
    spread = torch.cat([spread[:8], spread[:8]])  # the two views of an object still agree
    assert supcon_loss(collapsed, types, 0.1) < supcon_loss(spread, types, 0.1)
    assert supcon_loss(collapsed, inst, 0.1) > supcon_loss(spread, inst, 0.1)


def test_training_with_type_positives_runs(world, tmp_path):
    r = train_foundation(_cfg(world, tmp_path, epochs=2, supcon_positives="type"), progress=False)
    assert r["history"][-1]["loss"] < r["history"][0]["loss"]


def test_training_learns_resumes_exactly_and_loads_as_weights(world, tmp_path):
    full = train_foundation(_cfg(world, tmp_path / "a", epochs=3), progress=False)
    steps = full["steps"]
    assert steps == 3 * (19 // 6) and len(full["history"]) == 3  # 19 training objects, 5 held out
    assert full["history"][-1]["loss"] < full["history"][0]["loss"]
    part = train_foundation(_cfg(world, tmp_path / "b", epochs=3), progress=False, stop_after_steps=4)
    assert part["stopped_at_step"] == 4 and not (tmp_path / "b" / "foundation.pt").exists()
    rest = train_foundation(_cfg(world, tmp_path / "b", epochs=3), progress=False)
    assert [h["loss"] for h in rest["history"]] == pytest.approx([h["loss"] for h in full["history"]], rel=1e-4)
    assert rest["encoder_fingerprint"] == full["encoder_fingerprint"]
    before = load_backbone(ModelSpec(arch="a4d-small-cnn", seed=1))
    after = load_backbone(ModelSpec(arch="a4d-small-cnn", weights=full["weights"]))
    assert after.encoder_fingerprint() == full["encoder_fingerprint"] != before.encoder_fingerprint()
    assert (tmp_path / "a" / "foundation_epoch1.pt").is_file()


def test_time_budget_ends_the_run_with_the_schedule_done(world, tmp_path):
    rep = train_foundation(_cfg(world, tmp_path / "t", epochs=1000, time_budget_min=0.05, warmup_steps=0),
                           progress=False)
    assert 1 <= rep["steps"] < 1000 and rep["history"][-1]["lr"] == pytest.approx(1e-5)


# ----------------------------------------------------------------------------- the probe


def test_type_probe_separates_clusters_and_not_noise():
    from a4d_edge.discovery.fewshot import type_probe

    rng = np.random.default_rng(0)
    types = np.repeat(["a", "b", "c", "d"], 20)
    ids = [f"o{i // 2}" for i in range(80)]  # two crops per object
    centres = rng.normal(size=(4, 32)) * 3
    clustered = centres[np.repeat(np.arange(4), 20)] + rng.normal(size=(80, 32))
    assert type_probe(clustered, types, ids)["accuracy"] > 0.95
    assert type_probe(rng.normal(size=(80, 32)), types, ids)["accuracy"] < 0.6


def test_probe_command_on_a_world(world, tmp_path, capsys):
    from a4d_edge.cli import main

    labelled = write_world(tmp_path / "probe", 40, seed=9, labelled=True, types=("cube", "ball", "tray", "mug", "bin"))
    rep = train_foundation(_cfg(world, tmp_path / "run", epochs=1), progress=False)
    out = tmp_path / "probe.json"
    rc = main(["probe", "--world", str(labelled), "--model", rep["weights"], "--baseline",
               "tests/fixtures/toy_fused.onnx", "--shots", "4,8", "--draws", "3", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert [m["kind"] for m in res["models"]] == ["onnx", "torch"] and res["models"][1]["arch"] == "a4d-small-cnn"
    for m in res["models"]:
        assert m["type_seen"]["n_types"] == 4 and 0 <= m["type_seen"]["accuracy"] <= 1
        for name in ("containable", "traversable"):
            rows = m["fewshot"][name]["rows"]
            assert [r["shots"] for r in rows] == [4, 8] and all(r["draws"] == 3 for r in rows)
    assert "containable @8" in capsys.readouterr().out
    assert main(["probe", "--world", str(tmp_path / "nowhere"), "--baseline", "tests/fixtures/toy_fused.onnx"]) == 2
    assert main(["probe", "--world", str(labelled), "--baseline", "none"]) == 2


@pytest.mark.parametrize("arch,size,max_mb", [("a4d-cnn-128", 128, 11), ("a4d-cnn14-128", 128, 18)])
def test_foundation_architectures_are_data_within_the_budget(arch, size, max_mb):
    bb = load_backbone(ModelSpec(arch=arch))
    assert bb.preprocess.size == size
    fp16_mb = 2 * sum(p.numel() for p in bb.model.visual.parameters()) / 1e6
    assert fp16_mb < max_mb <= 25  # the image tower the graph carries, fp16
    with torch.no_grad():
        assert bb.model.encode_image(torch.zeros(1, 3, size, size)).shape == (1, 256)


@pytest.mark.slow
def test_the_recipe_fine_tunes_on_a_foundation_and_frozen_vision_keeps_its_embedding(world, tmp_path):
    """`recipe default --foundation F --variant frozen_vision`: the shipped image tower is the foundation's."""
    pytest.importorskip("pybullet")
    from a4d_edge.apps.recipe import RecipeOptions, build_default

    found = train_foundation(FoundationConfig(data=[str(world)], out=str(tmp_path / "found"),
                                              model=ModelSpec(arch="a4d-tiny", seed=1),
                                              foundation=FoundationParams(epochs=1, batch_objects=6, warmup_steps=0,
                                                                          threads=1, val_fraction=0.2, bf16=False)),
                             progress=False)
    out = tmp_path / "model"
    res = build_default(RecipeOptions(out=str(out), work=str(tmp_path / "work"), objects=16, views=1, epochs=1,
                                      scene_views=1, eval_scenes=2, arch="a4d-tiny", batch_size=8, fewshot_draws=1,
                                      foundation=found["weights"], variant="frozen_vision"))
    assert res["foundation"]["weights"] == str(Path(found["weights"]).resolve())
    assert res["foundation"]["steps"] == found["steps"]
    assert "World foundation" in (out / "MODEL_CARD.md").read_text()
    from a4d_edge.train.trainer import image_embeddings

    base = load_backbone(ModelSpec(arch="a4d-tiny", weights=found["weights"]))
    shipped = load_backbone(ModelSpec(arch="a4d-tiny", weights=str(out / "model.pt")))
    untrained = load_backbone(ModelSpec(arch="a4d-tiny", seed=1))
    size = base.preprocess.size
    images = np.random.default_rng(0).integers(0, 256, (6, size, size, 3), dtype=np.uint8)
    za, zb, zu = (image_embeddings(b, images) for b in (base, shipped, untrained))
    cos = np.sum(za * zb, axis=1) / (np.linalg.norm(za, axis=1) * np.linalg.norm(zb, axis=1))
    assert cos.min() > 0.999, cos  # frozen vision: the foundation's embedding, up to fp16 rounding
    cos_u = np.sum(za * zu, axis=1) / (np.linalg.norm(za, axis=1) * np.linalg.norm(zu, axis=1))
    assert cos_u.min() < 0.99  # and the comparison can fail: a different tower gives other embeddings


def test_recipe_refuses_a_missing_foundation_and_two_starts(tmp_path):
    from a4d_edge.apps.recipe import RecipeOptions

    with pytest.raises(UserInputError, match="no such file"):
        RecipeOptions(foundation=str(tmp_path / "none.pt"))
    (tmp_path / "f.pt").write_bytes(b"x")
    with pytest.raises(UserInputError, match="choose one"):
        RecipeOptions(foundation=str(tmp_path / "f.pt"), pretrain_epochs=2)
