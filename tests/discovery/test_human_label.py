"""The human oracle with scripted answers, and the real `a4d-edge label` CLI with piped stdin."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from store_writer import crop_for

from a4d_edge.discovery.human import HumanOracle, HumanQuit, run_label
from a4d_edge.discovery.oracles.base import Crop, Oracle, OracleCannotAnswer, OracleChain
from a4d_edge.discovery.store import DiscoveryStore
from a4d_edge.errors import UserInputError


class Answers:
    """A terminal that answers from a list, then reports end of input (as `input` does at EOF)."""

    def __init__(self, *answers: str):
        self.answers = list(answers)
        self.prompts: list[str] = []

    def __call__(self, prompt: str) -> str:
        self.prompts.append(prompt)
        if not self.answers:
            raise EOFError
        return self.answers.pop(0)


def make_store(path: Path, n: int = 5) -> list[int]:
    """n crops scored for 'movable' at probabilities that fix the asking order, plus a vocabulary."""
    probs = [0.9, 0.45, 0.3, 0.58, 0.05, 0.75, 0.52, 0.2][:n]  # distinct |p - 0.5|
    with DiscoveryStore(path) as s:
        ids = []
        for k, p in enumerate(probs):
            jpeg, emb, meta = crop_for(k)
            meta.update(names=["movable", "graspable"], probs=[p, 0.5], uncertain=[True, True])
            ids.append(s.add_crop(jpeg, meta, emb, time.time_ns())[0])
        s.vocab_upsert("movable", "anchored", "base")
        s.vocab_upsert("squishable", "rigid", "proposed")
        s.vocab_upsert("bouncy", None, "rejected")
    order = sorted(range(n), key=lambda i: abs(probs[i] - 0.5))
    return [ids[i] for i in order]


def test_human_oracle_answers(tmp_path):
    jpeg = crop_for(1)[0]
    crop = Crop(jpeg=jpeg, crop_id=7, detector_label="mug", task="tidy")
    out: list[str] = []
    h = HumanOracle(Answers("y", " No ", "maybe", "YES", "s"), out.append, "alice", image_dir=tmp_path)
    assert isinstance(h, Oracle) and h.name == "human:alice"
    lab = h.label(crop, "movable", prob=0.47)
    assert (lab.value, lab.raw_value, lab.confidence, lab.oracle, lab.affordance) == (1, 1, "high", "human:alice",
                                                                                     "movable")
    assert lab.details["robot_prob"] == 0.47 and lab.raw == "y"
    text = "\n".join(out)
    assert "Is this object movable for the robot? (antonym: anchored)" in text and "0.470" in text
    png = tmp_path / "crop7.png"
    assert str(png) in text and cv2.imread(str(png)) is not None and png.read_bytes()[:4] == b"\x89PNG"
    assert h.label(crop, "graspable").value == 0
    assert h.label(crop, "squishable").value == 1  # "maybe" was asked again
    assert "(antonym: not squishable)" in "\n".join(out)
    with pytest.raises(OracleCannotAnswer):
        h.label(crop, "movable")  # s
    with pytest.raises(HumanQuit):
        h.label(crop, "movable")  # EOF
    with pytest.raises(HumanQuit):
        h.label(crop, "movable")  # gone for the rest of the session
    with pytest.raises(OracleCannotAnswer):
        h.propose(crop, None, ["movable"])


def test_quit_and_chain(tmp_path):
    crop = Crop(jpeg=crop_for(2)[0], crop_id=1)
    h = HumanOracle(Answers("q", "y"), lambda s: None, "bob")
    with pytest.raises(HumanQuit):
        h.label(crop, "movable")
    assert h.gone
    # in a chain a person who left is "unavailable" (ask later), not "cannot answer"
    from a4d_edge.discovery.oracles.base import OracleUnavailable

    with pytest.raises(OracleUnavailable):
        OracleChain([h]).label(crop, "movable")


def test_run_label_in_process(tmp_path):
    store = tmp_path / "s.db"
    order = make_store(store)
    out: list[str] = []
    sess = run_label(store, affordances=["movable"], who="carol", out_dir=tmp_path / "png",
                     input_fn=Answers("y", "n", "s", "y"), output_fn=out.append)
    assert (sess.yes, sess.no, sess.skipped, sess.asked, sess.quit) == (2, 1, 1, 5, True)
    with DiscoveryStore(store) as s:
        labels = s.labels("movable")
    assert [(lab.crop_id, lab.value, lab.oracle, lab.who) for lab in labels] == [
        (order[0], 1, "human:carol", "carol"), (order[1], 0, "human:carol", "carol"),
        (order[3], 1, "human:carol", "carol")]
    with pytest.raises(UserInputError, match="unknown affordance"):
        run_label(store, affordances=["flyable"], input_fn=Answers(), output_fn=out.append)
    with pytest.raises(UserInputError, match="rejected"):
        run_label(store, affordances=["bouncy"], input_fn=Answers(), output_fn=out.append)
    with pytest.raises(UserInputError, match="no such"):
        run_label(tmp_path / "nope.db", input_fn=Answers(), output_fn=out.append)
    with pytest.raises(UserInputError):
        run_label(store, who="two words", input_fn=Answers(), output_fn=out.append)


def cli(*args: str, stdin: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "a4d_edge.cli", "label", *args], input=stdin, capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def test_label_cli_writes_answers_to_the_store(tmp_path):
    store = tmp_path / "s.db"
    order = make_store(store)
    pngs = tmp_path / "png"
    r = cli("--store", str(store), "--affordance", "movable", "--who", "dana", "--out-dir", str(pngs),
            stdin="y\nn\ns\ny\n", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("Is this object movable for the robot? (antonym: anchored)") == 5  # the 5th meets EOF
    assert "robot's probability of movable: 0.450" in r.stdout
    assert "labelled 3 (yes 2, no 1), skipped 1" in r.stdout
    with DiscoveryStore(store) as s:
        got = [(lab.crop_id, lab.value, lab.oracle, lab.confidence) for lab in s.labels()]
        assert got == [(order[0], 1, "human:dana", "high"), (order[1], 0, "human:dana", "high"),
                       (order[3], 1, "human:dana", "high")]
        assert [c.id for c in s.crops_to_label("movable")] == [order[2], order[4]]  # skipped, and never asked
    for cid in order:
        img = cv2.imread(str(pngs / f"crop{cid}.png"))
        assert img is not None and img.shape == (24, 24, 3)
        assert str(pngs / f"crop{cid}.png") in r.stdout


def test_label_cli_default_plan_limit_and_quit(tmp_path):
    store = tmp_path / "s.db"
    make_store(store, n=3)
    # default: every accepted/proposed/base entry short of --need labels (movable, squishable; not bouncy)
    r = cli("--store", str(store), "--limit", "4", "--who", "erin", stdin="y\n" * 10, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with DiscoveryStore(store) as s:
        counts = s.label_counts()
    assert counts == {"movable": {0: 0, 1: 3}, "squishable": {0: 0, 1: 1}}
    assert "bouncy" not in r.stdout
    r = cli("--store", str(store), "--affordance", "squishable", stdin="n\nq\ny\n", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with DiscoveryStore(store) as s:
        assert s.label_counts()["squishable"] == {0: 1, 1: 1}
    r = cli("--store", str(store), "--need", "3", stdin="", cwd=tmp_path)  # movable has 3 now; squishable asks, EOF
    assert r.returncode == 0 and "squishable" in r.stdout and "movable for the robot" not in r.stdout


@pytest.mark.parametrize("args,needle", [
    (("--store", "missing.db"), "no such discovery store"),
    (("--store", "s.db", "--affordance", "flyable"), "unknown affordance 'flyable'"),
])
def test_label_cli_bad_input_is_one_line_exit_2(tmp_path, args, needle):
    make_store(tmp_path / "s.db", n=1)
    r = cli(*args, stdin="y\n", cwd=tmp_path)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr
    assert not (tmp_path / "missing.db").exists()


def test_image_dir_png_matches_the_jpeg(tmp_path):
    jpeg = crop_for(3)[0]
    h = HumanOracle(Answers("y"), lambda s: None, "f", image_dir=tmp_path)
    h.label(Crop(jpeg=jpeg, crop_id=3), "movable")
    want = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(cv2.imread(str(tmp_path / "crop3.png")), want)  # PNG is lossless
