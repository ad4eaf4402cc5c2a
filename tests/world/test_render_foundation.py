"""`world render`: label-free foundation data — specs per object, no unseen class, deterministic, resumable."""

import pytest

pytest.importorskip("pybullet")

from a4d_edge.errors import UserInputError  # noqa: E402
from a4d_edge.world.folder import read_markers  # noqa: E402
from a4d_edge.world.generate import DEFAULT_UNSEEN_CLASSES  # noqa: E402
from a4d_edge.world.pretrain_world import generate_pretrain_world  # noqa: E402


def _markers(folder):
    """Marker lines by object (workers finish in any order)."""
    return sorted(read_markers(folder), key=lambda d: d["index"])


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("render")
    # 24 objects: more than the 19 seen types, so a leak of any unseen class would show up in the type cycle
    info = generate_pretrain_world(out, objects=24, views=2, scene_views=0, seed=11, workers=2, progress=False)
    assert info["new_objects"] == 24
    return out


def test_unseen_classes_never_rendered_and_specs_kept(rendered):
    lines = _markers(rendered)
    types = {d["spec"]["object_type"] for d in lines}
    assert not types & set(DEFAULT_UNSEEN_CLASSES)
    assert len(types) >= 15  # the seen types, in turn
    for d in lines:
        assert {"object_type", "material", "size", "rgba", "params"} <= set(d["spec"])
        assert d["role"] == "pretrain" and "labels" not in d and d["images"] == 2
    assert len(list((rendered / "images").glob("*.png"))) == 48


def test_render_is_deterministic_and_resumes(rendered, tmp_path):
    assert generate_pretrain_world(rendered, objects=24, views=2, scene_views=0, seed=11, workers=1,
                                   progress=False)["new_objects"] == 0
    # a second folder, one process, and grown in two calls: the same bytes for the same objects
    generate_pretrain_world(tmp_path, objects=3, views=2, scene_views=0, seed=11, workers=1, progress=False)
    again = generate_pretrain_world(tmp_path, objects=5, views=2, scene_views=0, seed=11, workers=1, progress=False)
    assert again["new_objects"] == 2
    for name in ("obj00000_v0.png", "obj00004_v1.png"):
        assert (tmp_path / "images" / name).read_bytes() == (rendered / "images" / name).read_bytes()
    assert _markers(tmp_path) == _markers(rendered)[:5]


def test_render_refuses_other_settings_and_unknown_classes(rendered, tmp_path):
    with pytest.raises(UserInputError):  # the same folder with other excluded classes is another world
        generate_pretrain_world(rendered, objects=24, views=2, scene_views=0, seed=11, workers=1, progress=False,
                                exclude_classes=())
    with pytest.raises(UserInputError):
        generate_pretrain_world(tmp_path, objects=2, views=1, scene_views=0, seed=1, workers=1, progress=False,
                                exclude_classes=("no_such_type",))


def test_render_command_says_bad_input_in_one_line(tmp_path, capsys):
    from a4d_edge.cli import main

    assert main(["world", "render", "--out", str(tmp_path / "w"), "--objects", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--objects" in err[0]
