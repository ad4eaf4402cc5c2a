"""Affordances out to ROS 2: vision_msgs/msg/Detection2DArray through rmw_zenoh, read by an independent client.

zenoh-ros2-sdk (its own type-hash code, offline on the package's .msg files) subscribes
through a Zenoh router standing in for rmw_zenohd; what it decodes must carry the same
boxes, ids, names and η as the JSON affordance message of the same frame.
"""

import json
import os
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

import zenoh

from a4d_edge import contract, schema
from a4d_edge.runtime import ros, ros_out
from a4d_edge.zenoh_config import ZenohSettings, build_config
from helpers.runtime import Collector, free_port, put_frame, ros_sdk_available, status, write_msg_files

pytestmark = pytest.mark.lean

TOPIC = "/a4d/detections"
# The .msg files of the packages involved (vision_msgs 4.1.1, common_interfaces), as a ROS 2 install has them.
MSGS = {
    "builtin_interfaces/msg/Time.msg": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header.msg": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "geometry_msgs/msg/Point.msg": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/msg/Quaternion.msg": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    "geometry_msgs/msg/Pose.msg": "Point position\nQuaternion orientation\n",
    "geometry_msgs/msg/PoseWithCovariance.msg": "Pose pose\nfloat64[36] covariance\n",
    **{f"{name}.msg": text for name, text in ros.VISION_MSGS.items()},
}
SETTINGS = {"ros": {"enabled": True, "domain": 0,
                    "topics": [{"topic": TOPIC, "type": ros.DETECTIONS, "camera": ""}]}}

SUBSCRIBER = textwrap.dedent('''
    import json, os, sys, time
    port, msg_dir, seconds = int(sys.argv[1]), sys.argv[2], float(sys.argv[3])
    import zenoh_ros2_sdk._cache as cache
    from zenoh_ros2_sdk import message_registry

    def no_network(*a, **k):
        raise RuntimeError("zenoh-ros2-sdk tried to clone a repository")

    cache.clone_to_cache = no_network
    message_registry.clone_to_cache = no_network
    message_registry.get_registry(msg_dir)
    from zenoh_ros2_sdk import ROS2Subscriber

    def on_msg(m):
        print("MSG", json.dumps({
            "stamp": [int(m.header.stamp.sec), int(m.header.stamp.nanosec)], "frame_id": m.header.frame_id,
            "detections": [{"id": d.id, "center": [d.bbox.center.position.x, d.bbox.center.position.y],
                            "size": [d.bbox.size_x, d.bbox.size_y],
                            "results": [[r.hypothesis.class_id, r.hypothesis.score] for r in d.results]}
                           for d in m.detections]}), flush=True)

    sub = ROS2Subscriber(topic="TOPIC", msg_type="TYPE", callback=on_msg, router_ip="127.0.0.1",
                         router_port=port, domain_id=0)
    print("KEY", sub.keyexpr, flush=True)
    time.sleep(seconds)
    sys.stdout.flush()
    os._exit(0)  # the SDK's shared session keeps the interpreter alive at exit
''').replace("TOPIC", TOPIC).replace("TYPE", ros.DETECTIONS)


def _affordance_msg():
    return {"schema": schema.AFFORDANCE, "camera": "front", "seq": 3, "stamp_ns": 1_700_000_000_123_456_789,
            "source": "zenoh", "names": ["graspable", "movable"],
            "crops": [{"box": [10, 20, 50, 80], "object_id": 7, "prob": [0.93, 0.125]},
                      {"box": [0, 0, 4, 2], "object_id": None, "prob": [0.5, 0.0]}]}


def test_detection_array_carries_the_message_and_round_trips_through_cdr():
    msg = _affordance_msg()
    data = ros_out.serialize(msg, "front")
    back = ros.typestore().deserialize_cdr(data, ros.DETECTIONS)
    assert (back.header.stamp.sec, back.header.stamp.nanosec, back.header.frame_id) == (1_700_000_000, 123_456_789,
                                                                                       "front")
    assert [d.id for d in back.detections] == ["7", ""]
    d0 = back.detections[0]
    assert (d0.bbox.center.position.x, d0.bbox.center.position.y, d0.bbox.size_x, d0.bbox.size_y) == (30, 50, 40, 60)
    hyps = [(r.hypothesis.class_id, r.hypothesis.score) for r in d0.results]
    assert hyps == [("graspable", 0.93), ("movable", 0.125)]
    assert d0.results[0].pose.pose.orientation.w == 1.0
    key = ros.topic_key(0, TOPIC, ros.DETECTIONS, ros.type_hash(ros.DETECTIONS))
    assert key.startswith("0/a4d/detections/vision_msgs::msg::dds_::Detection2DArray_/RIHS01_")


@pytest.mark.skipif(not ros_sdk_available(), reason="zenoh-ros2-sdk not installed")
def test_zenoh_ros2_sdk_decodes_what_the_runtime_publishes(tmp_path, start_runtime):
    msg_dir = write_msg_files(tmp_path / "msgs", MSGS)
    script = tmp_path / "sdk_subscriber.py"
    script.write_text(SUBSCRIBER)
    router_port, port = free_port(), free_port()
    router = zenoh.open(build_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{router_port}"],
                                                   multicast_scouting=False)))
    env = dict(os.environ, GIT_TERMINAL_PROMPT="0",
               ZENOH_CONFIG_OVERRIDE='scouting/multicast/enabled=false;listen/endpoints=["tcp/127.0.0.1:0"]')
    sub = None
    try:
        with start_runtime(port, connect_to=router_port, settings=SETTINGS) as (rt, session):
            sub = subprocess.Popen([sys.executable, str(script), str(router_port), str(msg_dir), "12"], env=env,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
            first = sub.stdout.readline()
            assert first.startswith("KEY "), sub.stderr.read()[-3000:]
            # the SDK computed the type hash from the .msg files itself: the same key as ours
            assert first.split()[1] == ros.topic_key(0, TOPIC, ros.DETECTIONS, ros.type_hash(ros.DETECTIONS))
            col = Collector(session, "r1")
            probe = session.declare_publisher(first.split()[1])  # wait until the SDK's subscription is routed
            for _ in range(100):
                if probe.matching_status.matching:
                    break
                time.sleep(0.1)
            key = contract.affordance_key("r1", "cam0")
            for seq in range(6):
                put_frame(session, "r1", "cam0", seq)
                col.wait(lambda n=seq: len(col.of(key)) > n, 5)
            sent = {m["stamp_ns"]: m for m in col.json_of(key)}
            assert len(sent) >= 5, (status(session, "r1"), rt.log()[-2000:])
            assert status(session, "r1")["errors"] == {}
        out, err = sub.communicate(timeout=30)
        got = [json.loads(line[4:]) for line in out.splitlines() if line.startswith("MSG ")]
        assert len(got) >= 5, err[-3000:]
        for g in got:
            m = sent[g["stamp"][0] * 1_000_000_000 + g["stamp"][1]]
            assert g["frame_id"] == "cam0" and len(g["detections"]) == len(m["crops"]) >= 1
            for d, c in zip(g["detections"], m["crops"], strict=True):
                x0, y0, x1, y1 = c["box"]
                assert d["id"] == str(c["object_id"])
                assert d["center"] == [(x0 + x1) / 2, (y0 + y1) / 2] and d["size"] == [x1 - x0, y1 - y0]
                assert [n for n, _ in d["results"]] == m["names"]
                np.testing.assert_array_equal([s for _, s in d["results"]], c["prob"])  # η, bit for bit
    finally:
        if sub is not None and sub.poll() is None:
            sub.kill()
            sub.wait(5)
        router.close()
