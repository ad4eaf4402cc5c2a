"""Physics label sanity: the experiments give the labels a robot engineer would expect."""

import math

import pytest

pytest.importorskip("pybullet")

from a4d_edge.world.catalogue import MATERIALS, OBJECT_TYPES, ObjectSpec, build_plan, plan_mass
from a4d_edge.world.labels import (
    LABEL_TESTS,
    LabelResult,
    RobotLimits,
    label_object,
    register_label_test,
    rover_max_slope_rad,
    traverse_run,
)

pytestmark = pytest.mark.sim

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
# traversable: the rover has 4 cm wheels, 3 cm ground clearance, a 20 cm wheelbase
# 26°, 6 cm high: steeper than the 17° a chassis centred on the axles (1.5 cm clearance) high-centred on
CLIMBABLE_RAMP = spec("ramp", "wood", 0.4, slope=0.45, width_ratio=0.9)
STEEP_RAMP = spec("ramp", "wood", 0.4, slope=0.8, width_ratio=0.9)  # 46°: past breakover (33°) and traction (31°)
LOW_STAIRS = spec("stairs", "wood", 0.45, steps=3, step_height=0.02, width_ratio=0.9)  # 2 cm steps, 6 cm top
HIGH_STAIRS = spec("stairs", "wood", 0.45, steps=2, step_height=0.045, width_ratio=0.9)  # each step > wheel radius
LOW_TRAY = spec("tray", "wood", 0.4, depth_ratio=0.8, rim_height=0.018)
LIGHT_HIGH_RIM_TRAY = spec("tray", "plastic", 0.35, depth_ratio=0.8, rim_height=0.045)  # 0.8 kg: shoved, not climbed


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


@pytest.mark.parametrize(("obj", "expected"), [
    (SLAB, 1), (CLIMBABLE_RAMP, 1), (LOW_STAIRS, 1), (LOW_TRAY, 1),
    (STEEP_RAMP, 0), (HIGH_STAIRS, 0), (TALL_BOX, 0), (LIGHT_HIGH_RIM_TRAY, 0), (BALL, 0), (MUG, 0),
], ids=["slab", "climbable_ramp", "low_stairs", "low_tray",
        "steep_ramp", "high_stairs", "tall_box", "light_high_rim_tray", "ball", "mug"])
def test_traversable_follows_the_rovers_limits(obj, expected):
    assert lab(obj, "traversable") == expected


def test_rover_drives_under_a_table_and_that_is_not_driving_over_it():
    run = traverse_run(TABLE, RobotLimits())
    assert run.passed and not run.carried  # it got through, between the legs, under the top
    assert lab(TABLE, "traversable") == 0


def test_low_narrow_object_passes_between_the_wheels_under_the_chassis():
    domino = spec("domino", "wood", 0.12)  # 12 × 6 × 1.5 cm: narrower than the track, lower than the clearance
    run = traverse_run(domino, RobotLimits())
    assert run.passed and not run.carried and run.object_motion_m < 0.01
    assert lab(domino, "traversable") == 1


def test_long_incline_climbed_up_to_the_traction_limit_and_no_further():
    """On a slope longer than the wheelbase all four wheels are on it: tan θ ≤ μ_tyre × μ_plastic (22.8°)."""
    limits = RobotLimits()
    limit = rover_max_slope_rad(limits, MATERIALS["plastic"].friction)
    assert math.degrees(limit) == pytest.approx(math.degrees(math.atan(1.2 * 0.35)), abs=0.01)
    # on grippy stone the chassis floor (3 cm over a 20 cm wheelbase) binds first: breakover 33.4°
    breakover = rover_max_slope_rad(limits, MATERIALS["stone"].friction)
    assert math.degrees(breakover) == pytest.approx(math.degrees(2 * math.atan(0.03 / 0.10)), abs=0.01)
    below = spec("ramp", "plastic", 1.2, slope=limit - math.radians(4), width_ratio=0.5)
    above = spec("ramp", "plastic", 1.2, slope=limit + math.radians(5), width_ratio=0.5)
    assert lab(below, "traversable") == 1
    assert lab(above, "traversable") == 0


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
