"""Zenoh camera streams on 127.0.0.1 (real subscriber) and the simulator oracle on ROI ids."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("pybullet")
zenoh = pytest.importorskip("zenoh")
cv2 = pytest.importorskip("cv2")

from a4d_edge.contract import image_key, rois_key
from a4d_edge.world.camera import zenoh_config
from a4d_edge.world.labels import LABEL_TESTS, LabelResult, register_label_test
from a4d_edge.world.oracle import SimulatorOracle
from a4d_edge.world.scenes import spec_for_object_id
from a4d_edge.zenoh_config import free_loopback_port as free_port

pytestmark = pytest.mark.sim




def collect(cmd: list[str], port: int, wait_s: float, env: dict) -> tuple[list, list, int]:
    """Run a publisher subprocess listening on ``port``; subscribe to image and rois until it ends."""
    proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.world", *cmd, "--listen", f"tcp/127.0.0.1:{port}",
                             "--robot", "testbot", "--cam", "front"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    images, rois, lock = [], [], threading.Lock()

    def on_image(s):
        att = s.attachment.to_bytes() if s.attachment is not None else b"{}"
        with lock:
            images.append((bytes(s.payload.to_bytes()), str(s.encoding), json.loads(att)))

    def on_rois(s):
        with lock:
            rois.append(json.loads(s.payload.to_bytes()))

    session = None
    try:
        time.sleep(0.3)
        session = zenoh.open(zenoh_config([f"tcp/127.0.0.1:{port}"], []))
        session.declare_subscriber(image_key("testbot", "front"), on_image)
        session.declare_subscriber(rois_key("testbot", "front"), on_rois)
        deadline = time.monotonic() + wait_s
        while proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        if session is not None:
            session.close()
        if proc.poll() is None:
            proc.kill()
        rc = proc.wait(timeout=10)
    assert rc == 0, proc.stderr.read().decode()[-2000:]
    return images, rois, rc


@pytest.fixture(scope="module")
def world_stream(repo_env):
    cmd = ["world", "camera", "--rate", "10", "--duration", "5", "--scene-seconds", "1", "--pool", "2",
           "--seed", "11", "--task", "clear the table"]
    return collect(cmd, free_port(), wait_s=40, env=repo_env)


def test_world_camera_publishes_jpeg_frames_and_rois_inside_the_frame(world_stream):
    images, rois, _ = world_stream
    assert len(images) >= 10 and len(rois) >= 10
    payload, encoding, att = images[-1]
    assert encoding.startswith("image/jpeg") and att["encoding"] == "jpeg"
    frame = cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (att["height"], att["width"], 3) == (480, 640, 3)
    seqs = [a["seq"] for _, _, a in images]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    n_boxes = 0
    for roi in rois:
        assert roi["task"] == "clear the table"
        assert len(roi["boxes"]) == len(roi["object_ids"]) == len(roi["labels"])
        for x0, y0, x1, y1 in roi["boxes"]:
            assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480
            n_boxes += 1
    assert n_boxes > 0
    assert len({tuple(r["object_ids"]) for r in rois}) >= 2, "the scene never changed"
    assert {a["seq"] for _, _, a in images} & {r["seq"] for r in rois}


def test_oracle_labels_an_object_from_a_roi_message(world_stream):
    _, rois, _ = world_stream
    roi = next(r for r in rois if r["object_ids"])
    oid, kind = roi["object_ids"][0], roi["labels"][0]
    assert spec_for_object_id(oid).object_type == kind
    oracle = SimulatorOracle()
    res = oracle.label(oid, "movable")
    assert isinstance(res, LabelResult) and res.label in (0, 1) and (res.margin > 0) == (res.label == 1)
    assert oracle.label(oid, "movable") == res
    with pytest.raises(ValueError, match="known: .*containable"):
        oracle.label(oid, "teleportable")
    # An affordance never asked before: answered as soon as a test for it is registered.
    register_label_test("pocketable", lambda spec, lim: LabelResult(int(spec.size < 0.1), 0.1 - spec.size))
    try:
        assert oracle.label(oid, "pocketable").label == int(spec_for_object_id(oid).size < 0.1)
    finally:
        LABEL_TESTS.pop("pocketable")


def test_source_camera_publishes_an_image_folder(tmp_path, repo_env):
    for i in range(3):
        img = np.full((120, 160, 3), 40 * i, np.uint8)
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    images, rois, _ = collect(["camera", "--source", str(tmp_path), "--rate", "20", "--duration", "3", "--loop"],
                              free_port(), wait_s=20, env=repo_env)
    assert len(images) >= 5 and not rois
    payload, encoding, att = images[0]
    assert encoding.startswith("image/jpeg") and (att["width"], att["height"]) == (160, 120)
    assert cv2.imdecode(np.frombuffer(payload, np.uint8), cv2.IMREAD_COLOR).shape == (120, 160, 3)


def test_streams_stop_cleanly_on_sigterm(tmp_path, repo_env):
    cv2.imwrite(str(tmp_path / "f0.png"), np.zeros((48, 64, 3), np.uint8))
    proc = subprocess.Popen([sys.executable, "-m", "a4d_edge.world", "camera", "--source", str(tmp_path), "--loop",
                             "--rate", "20", "--listen", f"tcp/127.0.0.1:{free_port()}"], env=repo_env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        time.sleep(2.0)
        assert proc.poll() is None, "stream ended on its own without --duration"
        proc.terminate()
        rc = proc.wait(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, proc.stderr.read().decode()[-2000:]
