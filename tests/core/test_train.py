import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")

from a4d_edge.backbone import ModelSpec
from a4d_edge.dataset import DatasetError, load_dataset
from a4d_edge.method import l2_normalize
from a4d_edge.train.loss import a4d_loss
from a4d_edge.train.trainer import TrainConfig, TrainParams, prompts_for, train

pytestmark = pytest.mark.torch


def test_loss_matches_the_formula():
    rng = np.random.default_rng(0)
    z = l2_normalize(rng.normal(size=(5, 8)))
    zp, zn = l2_normalize(rng.normal(size=(3, 8))), l2_normalize(rng.normal(size=(3, 8)))
    aff, lab, T = np.array([0, 1, 2, 0, 1]), np.array([1, 0, 1, 0, 1]), 0.07
    got = float(a4d_loss(*(torch.from_numpy(a) for a in (z, zp, zn, aff, lab)), T))
    want = []
    for i in range(5):
        s_a, s_n = z[i] @ zp[aff[i]], z[i] @ zn[aff[i]]
        sp, sm = (s_a, s_n) if lab[i] else (s_n, s_a)
        want.append(-np.log(np.exp(sp / T) / (np.exp(sp / T) + np.exp(sm / T))))
    assert got == pytest.approx(float(np.mean(want)), rel=1e-5)


def _cfg(ds, out, variant, epochs=3):
    return TrainConfig(dataset=str(ds), out=str(out), model=ModelSpec(arch="a4d-tiny", seed=1),
                       train=TrainParams(variant=variant, epochs=epochs, lr=1e-3, batch_size=8, seed=5))


def test_frozen_text_loss_falls_and_accuracy_beats_chance(shapes_dataset, tmp_path):
    rep = train(_cfg(shapes_dataset, tmp_path / "run", "frozen_text"), progress=False)
    losses = [h["loss"] for h in rep["history"]]
    assert losses[-1] < losses[0] * 0.85
    assert rep["history"][-1]["train"] > 0.7
    assert rep["history"][-1]["test_A"] > 0.6
    assert (tmp_path / "run" / "checkpoint_epoch3.pt").is_file() and (tmp_path / "run" / "model.pt").is_file()


@pytest.mark.parametrize("variant", ["frozen_vision", "unfrozen"])
def test_variants_train_the_right_tower(shapes_dataset, tmp_path, variant):
    from a4d_edge.backbone import load_backbone

    rep = train(_cfg(shapes_dataset, tmp_path / variant, variant, epochs=1), progress=False)
    before = load_backbone(ModelSpec(arch="a4d-tiny", seed=1))
    after = load_backbone(ModelSpec(arch="a4d-tiny", weights=rep["weights"]))
    vis_changed = before.encoder_fingerprint() != after.encoder_fingerprint()
    assert vis_changed == (variant == "unfrozen")
    prompts = prompts_for(["rollable"], TrainParams().prompt_template)
    p, q = before.axes(prompts), after.axes(prompts)
    assert not np.allclose(p.axis_pos, q.axis_pos)


def test_training_is_reproducible_and_resumable(shapes_dataset, tmp_path):
    a = train(_cfg(shapes_dataset, tmp_path / "a", "frozen_text", epochs=2), progress=False)
    b = train(_cfg(shapes_dataset, tmp_path / "b", "frozen_text", epochs=1), progress=False)
    b = train(_cfg(shapes_dataset, tmp_path / "b", "frozen_text", epochs=2), progress=False)  # resumes at epoch 1
    assert [h["loss"] for h in a["history"]] == pytest.approx([h["loss"] for h in b["history"]], rel=1e-6)
    assert a["encoder_fingerprint"] == b["encoder_fingerprint"]


@pytest.mark.parametrize("line,msg", [
    ("{not json", "not valid JSON"),
    ('{"image": "images/x.png", "affordance": "movable", "label": 2, "object_class": "c", "split": "train"}', "0 or 1"),
    ('{"image": "images/x.png", "affordance": "movable", "label": 1, "object_class": "c", "split": "val"}', "split"),
    ('{"image": "images/x.png", "label": 1, "object_class": "c", "split": "train"}', "missing field 'affordance'"),
    ('{"image": "../x.png", "affordance": "movable", "label": 1, "object_class": "c", "split": "train"}',
     "relative path"),
])
def test_malformed_dataset_line_names_the_line(shapes_dataset, tmp_path, line, msg):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(shapes_dataset, ds)
    with open(ds / "labels.jsonl", "a") as f:
        f.write(line + "\n")
    with open(ds / "labels.jsonl") as f:
        n = sum(1 for _ in f)
    with pytest.raises(DatasetError, match=rf"labels.jsonl:{n}: .*{msg}"):
        load_dataset(ds)


def test_finished_epochs_needs_the_report_and_counts_checkpoints_numerically(tmp_path):
    from a4d_edge.train import finished_epochs

    assert finished_epochs(tmp_path) is None
    for e in (1, 2, 10):
        (tmp_path / f"checkpoint_epoch{e}.pt").write_bytes(b"")
    assert finished_epochs(tmp_path) is None  # checkpoints without a report: a run still going or killed
    (tmp_path / "train_report.json").write_text("{}")
    assert finished_epochs(tmp_path) == 10
