"""Physics label sanity: the experiments give the labels a robot engineer would expect."""

import pytest

pytest.importorskip("pybullet")

from a4d_edge.world.catalogue import ObjectSpec, OBJECT_TYPES, build_plan, plan_mass  # noqa: E402
from a4d_edge.world.labels import (LABEL_TESTS, LabelResult, RobotLimits, label_object,  # noqa: E402
                                   register_label_test)

RGBA = (0.5, 0.5, 0.5, 1.0)


def spec(kind, material, size, **params):
    return ObjectSpec(kind, material, size, RGBA, tuple(sorted((k, float(v)) for k, v in params.items())))


BALL = spec("ball", "rubber", 0.08, hollow=0)
CUBE = spec("cube", "wood", 0.08)
TRAY = spec("tray", "plastic", 0.35, depth_ratio=0.8, rim_height=0.04)
MUG = spec("mug", "ceramic", 0.11)
HEAVY_TORUS = spec("torus", "metal", 0.40)
TABLE = spec("table", "wood", 0.7, depth_ratio=0.7, height_ratio=0.7)
SLAB = spec("slab", "wood", 0.5, width_ratio=0.8, thickness=0.01)
TALL_BOX = spec("box", "wood", 0.3, depth_ratio=1.0, height_ratio=1.0)
FREE_DRAWER = spec("drawer_cabinet", "wood", 0.35, width_ratio=1.2, height_ratio=0.8, drawer_friction=0.5)
STUCK_DRAWER = spec("drawer_cabinet", "wood", 0.35, width_ratio=1.2, height_ratio=0.8, drawer_friction=50.0)


def lab(s, name):
    res = label_object(s, name)
    assert isinstance(res, LabelResult)
    assert (res.margin > 0) == (res.label == 1), f"margin sign disagrees with label: {res}"
    return res.label


def test_ball_rolls_and_cannot_be_stacked_on():
    assert lab(BALL, "rollable") == 1
    assert lab(BALL, "stackable") == 0
    assert lab(BALL, "supportable") == 0


def test_cube_neither_rolls_nor_contains_but_stacks():
    assert lab(CUBE, "rollable") == 0
    assert lab(CUBE, "containable") == 0
    assert lab(CUBE, "stackable") == 1


@pytest.mark.parametrize("container", [TRAY, MUG], ids=["tray", "mug"])
def test_tray_and_mug_contain(container):
    assert lab(container, "containable") == 1


def test_heavy_metal_torus_is_neither_movable_nor_liftable():
    assert plan_mass(HEAVY_TORUS, build_plan(HEAVY_TORUS)) > RobotLimits().max_payload_kg
    assert lab(HEAVY_TORUS, "movable") == 0
    assert lab(HEAVY_TORUS, "liftable") == 0
    light = spec("torus", "foam", 0.15)
    assert lab(light, "movable") == 1
    assert lab(light, "liftable") == 1


def test_table_supports_and_does_not_move():
    assert lab(TABLE, "supportable") == 1
    assert lab(TABLE, "movable") == 0
    assert lab(TABLE, "graspable") == 0


def test_thin_slab_is_traversable_a_tall_box_is_not():
    assert lab(SLAB, "traversable") == 1
    assert lab(TALL_BOX, "traversable") == 0


def test_drawer_cabinet_opens_when_its_drawer_is_free():
    assert lab(FREE_DRAWER, "openable") == 1
    assert lab(STUCK_DRAWER, "openable") == 0
    assert lab(CUBE, "openable") == 0


def test_small_light_block_is_graspable_a_wide_one_is_not():
    assert lab(spec("cube", "wood", 0.05), "graspable") == 1
    assert lab(spec("cube", "wood", 0.12), "graspable") == 0


def test_mass_comes_from_density_and_volume():
    wood, metal = spec("cube", "wood", 0.1), spec("cube", "metal", 0.1)
    assert plan_mass(wood, build_plan(wood)) == pytest.approx(0.65, rel=1e-6)
    assert plan_mass(metal, build_plan(metal)) == pytest.approx(7.8, rel=1e-6)


def test_registry_covers_the_vocabulary_and_accepts_new_affordances():
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    assert set(BASE_AFFORDANCES) | {"traversable"} <= set(LABEL_TESTS)
    assert len(OBJECT_TYPES) >= 20
    with pytest.raises(ValueError, match="known: .*graspable"):
        label_object(CUBE, "flyable")
    register_label_test("heavy_enough_to_anchor", lambda s, lim: LabelResult(1, 1.0))
    try:
        assert label_object(CUBE, "heavy_enough_to_anchor").label == 1
        with pytest.raises(ValueError, match="already exists"):
            register_label_test("heavy_enough_to_anchor", lambda s, lim: LabelResult(0, -1.0))
    finally:
        LABEL_TESTS.pop("heavy_enough_to_anchor")
