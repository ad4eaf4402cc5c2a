"""The one reader of world folders: the lines every reader skips, roles, crops, and a folder that is no world."""

import json

import pytest

from a4d_edge.world.folder import (
    PROGRESS_FILE,
    crop_files,
    is_world,
    parse_markers,
    read_markers,
    world_objects,
)


def _marker(i: int, role: str, labels: dict | None = None) -> dict:
    m = {"object_id": f"obj{i:05d}", "index": i, "role": role,
         "spec": {"object_type": ["mug", "cube"][i % 2], "material": "wood", "size": 0.1, "rgba": [1, 1, 1, 1],
                  "params": {}}}
    if labels is not None:
        m["labels"] = labels
    return m


def _world(root, lines: list[str], crops: dict[str, int]):
    (root / "images").mkdir(parents=True)
    for oid, n in crops.items():
        for v in range(n):
            (root / "images" / f"{oid}_v{v}.png").write_bytes(b"png")
    (root / PROGRESS_FILE).write_text("".join(lines))
    return root


def test_torn_foreign_and_repeated_lines_are_skipped_the_same_way_for_every_reader():
    good = [json.dumps(_marker(i, "train")) + "\n" for i in range(3)]
    text = good[0] + "not json\n" + good[1] + '["a list"]\n' + good[0] + good[2][:-9]  # last line torn
    markers, kept = parse_markers(text)
    assert [m["object_id"] for m in markers] == ["obj00000", "obj00001"]  # the repeat counts once, first wins
    assert kept == good[0] + good[1] + good[0]  # what a writer keeps when it resumes
    assert parse_markers(kept)[0] == markers


def test_objects_carry_their_role_spec_labels_and_crops(tmp_path):
    lines = [json.dumps(_marker(0, "train", {"movable": [1, 0.2]})) + "\n",
             json.dumps(_marker(1, "calib", {"movable": [0, 0.1]})) + "\n",
             json.dumps(_marker(2, "train", {"movable": [0, 0.3]})) + "\n"]
    root = _world(tmp_path / "w", lines, {"obj00000": 2, "obj00001": 1})  # obj00002: no crops yet
    assert is_world(root) and not is_world(tmp_path)
    assert crop_files(root)["obj00000"] == ["images/obj00000_v0.png", "images/obj00000_v1.png"]
    objs = world_objects(root)
    assert [o.object_id for o in objs] == ["obj00000", "obj00001", "obj00002"]
    first = objs[0]
    assert (first.index, first.role, first.object_type, first.label("movable")) == (0, "train", "mug", 1)
    assert first.image_paths() == [root / "images/obj00000_v0.png", root / "images/obj00000_v1.png"]
    assert objs[2].images == ()
    assert [o.object_id for o in world_objects(root, roles=("calib",))] == ["obj00001"]
    assert read_markers(root)[1]["labels"] == {"movable": [0, 0.1]}


def test_an_object_marked_while_reading_appears_once_its_line_is_whole(tmp_path):
    line = json.dumps(_marker(0, "pretrain")) + "\n"
    root = _world(tmp_path / "w", [line[:20]], {"obj00000": 1})
    assert world_objects(root) == []
    (root / PROGRESS_FILE).write_text(line)
    assert [o.object_id for o in world_objects(root)] == ["obj00000"]


def test_a_folder_without_markers_is_no_world(tmp_path):
    assert read_markers(tmp_path) == []
    with pytest.raises(FileNotFoundError, match=PROGRESS_FILE):
        world_objects(tmp_path)
