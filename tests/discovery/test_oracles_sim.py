"""The simulator oracle: the same physics labels as the world oracle, proposals from the task table."""

import json
import os
import subprocess
import sys

import pytest

from a4d_edge.discovery.oracles.base import Crop, Oracle, OracleCannotAnswer
from a4d_edge.errors import ConfigError
from a4d_edge.vocabulary import BASE_AFFORDANCES
from a4d_edge.world.tasks import default_task_table, load_task_table, normalise_task, parse_task_table

# sim-<seed>-<scene>-<slot>: seed 0, scene 0 holds a ramp (slot 0) and a ball (slot 1); scene 2 a lid box (slot 0)
RAMP, BALL, LID_BOX = "sim-0-0-0", "sim-0-0-1", "sim-0-2-0"


@pytest.fixture(scope="module")
def world_cache(tmp_path_factory):
    """Keep mesh decompositions in a per-module folder, as tests/world does."""
    old = os.environ.get("A4D_WORLD_CACHE")
    os.environ["A4D_WORLD_CACHE"] = str(tmp_path_factory.mktemp("world_cache"))
    yield
    if old is None:
        os.environ.pop("A4D_WORLD_CACHE", None)
    else:
        os.environ["A4D_WORLD_CACHE"] = old


@pytest.fixture(scope="module")
def sim(world_cache):
    pytest.importorskip("pybullet")
    from a4d_edge.discovery.oracles.simulator import SimulatorOracle

    return SimulatorOracle()


@pytest.fixture(scope="module")
def world(world_cache):
    pytest.importorskip("pybullet")
    from a4d_edge.world.oracle import SimulatorOracle as WorldOracle

    return WorldOracle()


# ----------------------------------------------------------------------------- physics oracle


@pytest.mark.sim
@pytest.mark.parametrize("oid", [RAMP, BALL])
def test_labels_equal_the_world_oracles_physics_labels(sim, world, oid):
    from a4d_edge.world.labels import LABEL_TESTS

    assert isinstance(sim, Oracle) and sim.name == "simulator"
    crop = Crop(jpeg=b"", object_id=oid)
    for affordance in sorted(LABEL_TESTS):
        expected = world.label(oid, affordance)
        got = sim.label(crop, affordance)
        assert (got.value, got.raw_value, got.confidence) == (expected.label, expected.label, "high")
        assert got.evidence == f"physics: {expected.margin}" and got.details["margin"] == expected.margin
        assert got.oracle == "simulator" and got.affordance == affordance


@pytest.mark.sim
def test_the_two_objects_differ_so_the_comparison_means_something(sim):
    ramp = sim.label(Crop(jpeg=b"", object_id=RAMP), "traversable")
    ball = sim.label(Crop(jpeg=b"", object_id=BALL), "traversable")
    assert (ramp.value, ball.value) == (1, 0)


@pytest.mark.sim
def test_unknown_ids_and_affordances_cannot_be_answered(sim):
    for oid in ("obj00012", "sim-0-0-99", None):
        with pytest.raises(OracleCannotAnswer):
            sim.label(Crop(jpeg=b"", object_id=oid), "movable")
    with pytest.raises(OracleCannotAnswer, match="no physics test"):
        sim.label(Crop(jpeg=b"", object_id=RAMP), "squishable")


@pytest.mark.sim
def test_registered_ids_resolve_through_the_world_oracle(world_cache):
    pytest.importorskip("pybullet")
    from a4d_edge.discovery.oracles.simulator import SimulatorOracle
    from a4d_edge.world.oracle import SimulatorOracle as WorldOracle
    from a4d_edge.world.scenes import spec_for_object_id

    w = WorldOracle()
    w.register("obj00012", spec_for_object_id(BALL))
    lab = SimulatorOracle(world=w).label(Crop(jpeg=b"", object_id="obj00012"), "rollable")
    assert lab.value == 1


@pytest.mark.sim
def test_propose_labels_the_base_names_and_the_tasks_needs(sim, world):
    crop = Crop(jpeg=b"", object_id=RAMP, task="drive onto the low platform")
    p = sim.propose(crop, None, known=["squishable"])  # the crop's task is used when none is given
    assert list(p.affordances) == [*BASE_AFFORDANCES, "traversable"]
    assert p.affordances == {a: world.label(RAMP, a).label for a in p.affordances}
    assert p.affordances["traversable"] == 1
    assert p.template == "tasks@1" and json.loads(p.raw)["task_match"] == "exact"

    lid = sim.propose(Crop(jpeg=b"", object_id=LID_BOX), "open the box", [])
    assert list(lid.affordances) == list(BASE_AFFORDANCES)  # openable is already a base name
    assert lid.affordances["openable"] == 1
    assert list(sim.propose(Crop(jpeg=b"", object_id=BALL), None, []).affordances) == list(BASE_AFFORDANCES)


def test_importing_the_discovery_oracles_does_not_import_pybullet():
    code = ("import sys, a4d_edge.discovery.oracles.simulator, a4d_edge.discovery.oracles.vlm; "
            "print('pybullet' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == "False"


# ----------------------------------------------------------------------------- task table


def test_task_table_exact_texts():
    t = default_task_table()
    assert t.ref == "tasks@1" and 8 <= len(t.tasks) <= 15
    assert t.needs("drive onto the low platform") == ["traversable"]
    assert t.needs("  Drive onto the LOW platform! ") == ["traversable"]
    assert t.needs("put the ball in something") == ["containable"]
    assert t.needs("move the cart") == t.needs("push it aside") == ["movable"]
    assert t.needs("stack the blocks") == ["stackable"]
    assert t.match("stack the blocks").how == "exact"


def test_task_table_keyword_rules_and_no_match():
    t = default_task_table()
    m = t.match("please ride up the ramp")
    assert (m.needs, m.how, m.matched) == (("traversable",), "keywords", ("ride",))
    assert t.needs("pick up the lego and stack it") == ["stackable", "graspable", "liftable"]
    assert t.needs("drop it into the bin") == ["containable"]
    assert t.match("dance").how == "none" and t.needs("dance") == []
    assert t.needs(None) == [] and t.needs("") == []
    assert t.needs("handle the duck") == []  # whole words only: "handle" is not "hand me"
    assert set(t.affordances) >= {"traversable", "containable", "movable", "stackable"}


def test_task_table_files_are_checked(tmp_path):
    ok = ('version = 2\n[[task]]\ntext = "Fetch it"\nneeds = ["graspable"]\n'
          '[[rule]]\nwords = ["fetch"]\nneeds = ["liftable"]\n')
    path = tmp_path / "tasks.toml"
    path.write_text(ok)
    t = load_task_table(path)
    assert t.ref == "tasks@2" and t.needs("fetch it") == ["graspable"] and t.needs("fetch the ball") == ["liftable"]
    for broken in (ok.replace("version = 2", "version = 0"),
                   ok.replace('needs = ["graspable"]', 'needs = ["Has Handle"]'),
                   ok + '[[task]]\ntext = "fetch  it."\nneeds = ["movable"]\n',
                   ok.replace('words = ["fetch"]', "words = []"),
                   ok + "colour = 1\n"):
        with pytest.raises(ConfigError):
            parse_task_table(broken)
    with pytest.raises(ConfigError, match="does not exist"):
        load_task_table(tmp_path / "absent.toml")
    assert normalise_task("Put  the ball, in-something!") == "put the ball in something"
