"""MCAP in and out: a rosbag2 recording replayed through the runtime, recorded again, and replayed again.

The input file is written by the test with the ``mcap`` library's ROS 2 writer (CDR from
mcap-ros2-support, not our rosbags code); ``a4d-edge camera`` replays it and ``a4d-edge record``
writes what the runtime answers. Decisions must equal a local run of the same graph on the
same pixels, and replaying the recorded camera channel must give the recorded decisions.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

from mcap.reader import make_reader

from a4d_edge import contract, method, schema
from a4d_edge.errors import UserInputError
from a4d_edge.keys import SigningKey
from a4d_edge.preprocess import prepare
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.world.camera import McapSource
from helpers.runtime import Collector, free_port, make_bundle, scene
from helpers.toy import TOY_GRAPH

pytestmark = pytest.mark.lean

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"
DEPS = f"{SEP}MSG: std_msgs/Header\n{HEADER}{SEP}MSG: builtin_interfaces/Time\n{TIME}"
IMAGE_DEF = ("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
             "uint32 step\nuint8[] data\n" + DEPS)
COMPRESSED_DEF = "std_msgs/Header header\nstring format\nuint8[] data\n" + DEPS
N = 8
T0 = 1_700_000_000_000_000_000


def write_rosbag(path: Path, n: int = N) -> Path:
    """A rosbag2-style MCAP: raw frames, PNG frames and a non-image topic, 100 ms apart."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        raw = w.register_msgdef("sensor_msgs/msg/Image", IMAGE_DEF)
        comp = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_DEF)
        text = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(n):
            t = T0 + i * 100_000_000
            header = {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": "cam"}
            img = scene(i)
            w.write_message("/camera/image_raw", raw, {"header": header, "height": 120, "width": 160,
                                                       "encoding": "bgr8", "is_bigendian": 0, "step": 480,
                                                       "data": img[:, :, ::-1].tobytes()}, log_time=t, publish_time=t)
            ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            w.write_message("/camera/compressed", comp, {"header": header, "format": "png", "data": png.tobytes()},
                            log_time=t + 1, publish_time=t + 1)
            w.write_message("/chatter", text, {"data": f"frame {i}"}, log_time=t + 2, publish_time=t + 2)
        w.finish()
    return path


def test_mcap_source_reads_rosbag2_images_exactly(tmp_path):
    bag = write_rosbag(tmp_path / "in.mcap", 3)
    raw = list(McapSource(bag, "/camera/image_raw").frames())
    assert [f.stamp_ns for f in raw] == [T0, T0 + 100_000_000, T0 + 200_000_000]
    for i, f in enumerate(raw):
        assert (f.encoding, f.width, f.height) == ("rgb8", 160, 120)  # bgr8 in the bag, sent as exact rgb8
        np.testing.assert_array_equal(np.frombuffer(f.payload, np.uint8).reshape(120, 160, 3), scene(i))
    comp = list(McapSource(bag, "/camera/compressed").frames())
    assert [f.encoding for f in comp] == ["png"] * 3 and comp[0].payload[:4] == b"\x89PNG"
    with pytest.raises(UserInputError, match="pass --topic"):
        McapSource(bag)
    with pytest.raises(UserInputError, match="not an image topic"):
        McapSource(bag, "/chatter")
    (tmp_path / "junk.mcap").write_bytes(b"not mcap")
    with pytest.raises(UserInputError, match="not a readable MCAP"):
        McapSource(tmp_path / "junk.mcap")


def _a4d(*argv) -> list[str]:
    return [sys.executable, "-m", "a4d_edge.cli", *(str(a) for a in argv)]


def _read_mcap(path: Path) -> dict[str, list[tuple[str, dict]]]:
    out: dict[str, list[tuple[str, dict]]] = {}
    with open(path, "rb") as f:
        for sc, ch, msg in make_reader(f).iter_messages():
            assert sc.encoding == "jsonschema" and ch.message_encoding == "json"
            json.loads(sc.data)  # a JSON Schema document
            out.setdefault(ch.topic, []).append((sc.name, json.loads(msg.data)))
    return out


def _replay(source: Path, topic: str, port: int) -> subprocess.CompletedProcess:
    return subprocess.run(_a4d("camera", "--source", source, "--topic", topic, "--robot", "r1", "--cam", "cam0",
                               "--connect", f"tcp/127.0.0.1:{port}", "--as-fast-as-possible"),
                          capture_output=True, text=True, timeout=90)


def test_rosbag_replay_record_and_replay_again_give_the_same_decisions(tmp_path, start_runtime):
    bag = write_rosbag(tmp_path / "in.mcap")
    run = tmp_path / "run.mcap"
    port = free_port()
    key = contract.affordance_key("r1", "cam0")
    with start_runtime(port) as (rt, session):
        # the recorder is a Zenoh client of the runtime (it never listens): the runtime relays the camera's frames
        rec = subprocess.Popen(_a4d("record", "--out", run, "--robot", "r1", "--images", "--max-messages", N,
                                    "--duration", 60, "--connect", f"tcp/127.0.0.1:{port}"),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert rec.stdout.readline().startswith("recording"), rec.stderr.read()
            probe = session.declare_publisher(contract.affordance_key("r1", "probe"))
            deadline = time.monotonic() + 10
            while not probe.matching_status.matching and time.monotonic() < deadline:
                time.sleep(0.05)  # the recorder's subscription is routed
            col = Collector(session, "r1")
            # a bundle from a key the runtime does not trust: its refusal is an ack the recorder keeps
            rogue = make_bundle(SigningKey.generate(), 5)
            session.put(contract.bundle_key("rogue", "base"), rogue.pack())
            assert col.wait(lambda: len(col.of(contract.ack_key("r1"))) >= 1, 10)
            cam = _replay(bag, "/camera/image_raw", port)
            assert cam.returncode == 0, cam.stderr[-2000:]
            out, err = rec.communicate(timeout=30)
            assert rec.returncode == 0, err[-2000:]
        finally:
            if rec.poll() is None:
                rec.kill()
                rec.wait(5)
        first = col.json_of(key)
        assert [m["seq"] for m in first] == list(range(N)), (cam.stderr[-2000:], rt.log()[-2000:])
        recorded = _read_mcap(run)
        affs = [m for name, m in recorded[key] if name == schema.AFFORDANCE]
        images = recorded[contract.image_key("r1", "cam0")]
        assert len(affs) == N and len(images) == N and {n for n, _ in images} == {"foxglove.RawImage"}
        assert [m["stamp_ns"] for m in affs] == [T0 + i * 100_000_000 for i in range(N)]  # the bag's stamps
        acks = recorded[contract.ack_key("r1")]
        assert [(name, m["bundle_id"], m["accepted"], m["reason"]) for name, m in acks] == \
            [(schema.ACK, rogue.bundle_id, False, "untrusted_key")]
        # the same decisions as the graph on the same pixels, run here
        eng = InferenceEngine(TOY_GRAPH)
        for i, m in enumerate(affs):
            schema.validate(schema.AFFORDANCE, m)
            out_local = eng.run(prepare(scene(i), eng.info.preprocess)[None], None, m["tau"])
            np.testing.assert_array_equal(np.array(m["crops"][0]["prob"], np.float32), out_local["prob"][0])
            assert m["crops"][0]["state"] == method.state(out_local["prob"], m["tau"])[0].tolist()
        # round trip: the recorded camera channel through the runtime again gives the recorded decisions
        cam = _replay(run, contract.image_key("r1", "cam0"), port)
        assert cam.returncode == 0, cam.stderr[-2000:]
        assert col.wait(lambda: len(col.of(key)) >= 2 * N, 10)
        again = col.json_of(key)[N:]
        assert [m["stamp_ns"] for m in again] == [m["stamp_ns"] for m in affs]
        for a, b in zip(again, affs, strict=True):
            assert [c["state"] for c in a["crops"]] == [c["state"] for c in b["crops"]]
            assert [c["prob"] for c in a["crops"]] == [c["prob"] for c in b["crops"]]


def test_recorded_rate_replay_of_compressed_images(tmp_path, start_runtime):
    bag = write_rosbag(tmp_path / "in.mcap", 4)
    port = free_port()
    with start_runtime(port) as (rt, session):
        col = Collector(session, "r1")
        cam = subprocess.run(_a4d("camera", "--source", bag, "--topic", "/camera/compressed", "--robot", "r1",
                                  "--connect", f"tcp/127.0.0.1:{port}"), capture_output=True, text=True, timeout=60)
        assert cam.returncode == 0, cam.stderr[-2000:]
        key = contract.affordance_key("r1", "cam0")
        assert col.wait(lambda: len(col.of(key)) >= 1, 10), rt.log()[-2000:]
        assert "at the recorded rate" in cam.stderr
