"""A tiny generated dataset loads, has every split, and resumes after an interruption."""

import collections
import json

import pytest

pytest.importorskip("pybullet")

from a4d_edge.dataset import SPLITS, load_dataset
from a4d_edge.world.__main__ import main as world_main
from a4d_edge.world.generate import PROGRESS_FILE, GenerateConfig, generate, plan_objects

pytestmark = pytest.mark.sim

N_OBJECTS = 8


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """One uninterrupted run through the CLI (2 workers): the reference."""
    out = tmp_path_factory.mktemp("world_full")
    rc = world_main(["world", "generate", "--out", str(out), "--objects", str(N_OBJECTS), "--views", "1",
                     "--workers", "2", "--seed", "3", "--no-progress"])
    assert rc == 0
    return out


def test_dataset_loads_with_all_splits_and_metadata(full_run):
    ds = load_dataset(full_run)
    splits = collections.Counter(r.split for r in ds.records)
    assert set(splits) == set(SPLITS), splits
    meta = ds.meta
    assert meta["synthetic"] is True and meta["seed"] == 3
    assert set(meta["unseen_affordances"]) == {"traversable", "containable"}
    assert set(meta["seen_affordances"]) | set(meta["unseen_affordances"]) == set(meta["affordances"])
    assert not set(meta["seen_classes"]) & set(meta["unseen_classes"])
    bal = meta["label_balance"]["per_affordance"]
    assert all(v["total"] == N_OBJECTS for v in bal.values())
    # the paper's letters: unseen classes only in C/D, unseen affordances only in B/D, calib disjoint from train
    for r in ds.records:
        assert (r.object_class in meta["unseen_classes"]) == (r.split in ("test_C", "test_D"))
        assert (r.affordance in meta["unseen_affordances"]) == (r.split in ("test_B", "test_D"))
    train_ids = {r.object_id for r in ds.split("train")}
    assert train_ids and not train_ids & {r.object_id for r in ds.split("calib", "test_A", "test_B")}
    assert all(r.margin is not None and (r.margin > 0) == (r.label == 1) for r in ds.records)


def test_split_letters_are_the_papers_table_1(full_run):
    """A = seen classes × seen affordances, B = seen × UNSEEN affordances, C = UNSEEN classes × seen,
    D = unseen × unseen (A4D, CoRL 2026 preprint, Table 1), read from what each split holds."""
    meta = json.loads((full_run / "dataset.json").read_text())
    assert meta["split_letters"] == "paper"
    held: dict[str, set] = collections.defaultdict(set)
    for line in (full_run / "labels.jsonl").read_text().splitlines():  # the file as written, not as loaded
        r = json.loads(line)
        held[r["split"]].add((r["object_class"] in meta["seen_classes"], r["affordance"] in meta["seen_affordances"]))
    assert dict(held) == {"train": {(True, True)}, "calib": {(True, True)}, "test_A": {(True, True)},
                          "test_B": {(True, False)}, "test_C": {(False, True)}, "test_D": {(False, False)}}
    from a4d_edge.evaluate import SETTINGS

    assert SETTINGS["test_B"].startswith("B: seen classes × unseen affordances")
    assert SETTINGS["test_C"].startswith("C: unseen classes × seen affordances")


def _rewrite(src, dst, meta_change, swap: bool):
    """A copy of a dataset's two files (images linked) as an older generator would have written them."""
    dst.mkdir()
    (dst / "images").symlink_to(src / "images")
    meta = json.loads((src / "dataset.json").read_text())
    meta_change(meta)
    (dst / "dataset.json").write_text(json.dumps(meta))
    names = {"test_B": "test_C", "test_C": "test_B"} if swap else {}
    lines = []
    for line in (src / "labels.jsonl").read_text().splitlines():
        r = json.loads(line)
        r["split"] = names.get(r["split"], r["split"])
        lines.append(json.dumps(r))
    (dst / "labels.jsonl").write_text("\n".join(lines) + "\n")
    return dst


def test_a_dataset_with_the_old_letters_is_read_with_the_papers(full_run, tmp_path, caplog):
    from a4d_edge.dataset import DatasetError

    new = load_dataset(full_run)
    old = _rewrite(full_run, tmp_path / "old", lambda m: m.pop("split_letters"), swap=True)
    with caplog.at_level("WARNING", logger="a4d_edge.dataset"):
        mapped = load_dataset(old)
    assert "split letters" in caplog.text
    assert [(r.image, r.affordance, r.split) for r in mapped.records] == \
        [(r.image, r.affordance, r.split) for r in new.records]
    # without the marker and without the lists nothing can tell: refused, saying what to add
    bare = _rewrite(full_run, tmp_path / "bare", lambda m: [m.pop(k) for k in
                    ("split_letters", "seen_classes", "unseen_classes", "seen_affordances", "unseen_affordances")],
                    swap=False)
    with pytest.raises(DatasetError, match='"split_letters": "paper"'):
        load_dataset(bare)
    # a marked dataset whose splits contradict its own lists is refused too
    wrong = _rewrite(full_run, tmp_path / "wrong", lambda m: None, swap=True)
    with pytest.raises(DatasetError, match="contradict"):
        load_dataset(wrong)


def test_interrupted_run_resumes_without_duplicates_or_losses(full_run, tmp_path):
    out = tmp_path / "ds"
    config = GenerateConfig(out=out, objects=N_OBJECTS, views=1, workers=1, seed=3, progress_bar=False)
    generate(config, stop_after=3)
    assert len((out / PROGRESS_FILE).read_text().splitlines()) == 3
    # Simulate a kill mid-object: records of an unmarked object, a torn line, a torn marker.
    ghost = json.loads((full_run / "labels.jsonl").read_text().splitlines()[-1])
    with (out / "labels.jsonl").open("a") as f:
        f.write(json.dumps(ghost, sort_keys=True) + "\n" + '{"image": "images/obj0')
    with (out / PROGRESS_FILE).open("a") as f:
        f.write('{"object_id": "obj000')
    meta = generate(config)
    assert meta["complete"] and meta["objects_done"] == N_OBJECTS
    resumed = (out / "labels.jsonl").read_text().splitlines()
    reference = (full_run / "labels.jsonl").read_text().splitlines()
    assert len(resumed) == len(set(resumed)), "duplicate record lines after resume"
    assert sorted(resumed) == sorted(reference), "resumed run differs from the uninterrupted one"
    markers = [json.loads(x)["object_id"] for x in (out / PROGRESS_FILE).read_text().splitlines()]
    assert sorted(markers) == [j.object_id for j in plan_objects(config)]
    for name in ("obj00000_v0.png", f"obj{N_OBJECTS - 1:05d}_v0.png"):
        assert (out / "images" / name).read_bytes() == (full_run / "images" / name).read_bytes()
    load_dataset(out)


def test_resume_refuses_different_settings(full_run):
    with pytest.raises(ValueError, match="different settings"):
        generate(GenerateConfig(out=full_run, objects=N_OBJECTS, views=1, seed=4, progress_bar=False))


def test_lead_cli_has_the_world_commands():
    from a4d_edge.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["world", "label", "--type", "ball", "--affordance", "rollable"])
    assert callable(args.func)
    args = parser.parse_args(["camera", "--source", "0", "--connect", "tcp/127.0.0.1:7447"])
    assert callable(args.func)
