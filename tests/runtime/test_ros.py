"""ROS 2 interop: sensor_msgs/Image and CompressedImage over rmw_zenoh keys.

An independent publisher, zenoh-ros2-sdk, sends through a Zenoh session in router mode
that stands in for rmw_zenohd; the runtime subscribes as a peer of that router. Without
the SDK, the same check runs against our own CDR publisher (rosbags' serializer).
"""

import os
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")

import zenoh

from a4d_edge import schema
from a4d_edge.contract import affordance_key
from a4d_edge.preprocess import prepare
from a4d_edge.runtime import ros
from a4d_edge.runtime.engine import InferenceEngine
from a4d_edge.zenoh_config import ZenohSettings, build_config
from helpers.runtime import Collector, free_port, ros_sdk_available, run_helper, scene, status, write_msg_files
from helpers.toy import TOY_GRAPH

pytestmark = pytest.mark.lean  # a runtime test: runs wherever the ros extra is installed
MSGS = {
    "builtin_interfaces/msg/Time.msg": "int32 sec\nuint32 nanosec\n",
    "std_msgs/msg/Header.msg": "builtin_interfaces/Time stamp\nstring frame_id\n",
    "sensor_msgs/msg/Image.msg": "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
                                 "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
    "sensor_msgs/msg/CompressedImage.msg": "std_msgs/Header header\nstring format\nuint8[] data\n",
}
ROS_SETTINGS = {
    "output": {"include_embedding": True},
    "ros": {"enabled": True, "domain": 0, "topics": [
        {"topic": "/camera/image_raw", "type": "sensor_msgs/msg/Image"},
        {"topic": "/camera/compressed", "type": "sensor_msgs/msg/CompressedImage", "camera": "compressed"},
    ]},
}


def test_cdr_round_trip_and_keys():
    img = scene(2)
    data = ros.serialize_image(img, stamp_ns=123_000_000_456)
    msg = ros.typestore().deserialize_cdr(data, ros.IMAGE)
    np.testing.assert_array_equal(ros.image_from_msg(msg), img)
    assert ros.topic_key(0, "/camera/image_raw", ros.IMAGE, ros.type_hash(ros.IMAGE)) == \
        "0/camera/image_raw/sensor_msgs::msg::dds_::Image_/" \
        "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
    assert ros.parse_attachment(ros.pack_attachment(7, 99)) == (7, 99) and len(ros.pack_attachment(1, 2)) == 33


def _check_messages(col, engine, n_min):
    msgs = {}
    for cam in ("image_raw", "compressed"):
        got = col.json_of(affordance_key("r1", cam))
        assert len(got) >= n_min, (cam, len(got))
        msgs[cam] = got
        for m in got:
            schema.validate(schema.AFFORDANCE, m)
            assert m["source"] == "ros" and m["rois"] == "frame"
    # both topics carry the same pictures: the raw ones must match a local run exactly
    cfg = engine.info.preprocess
    for m in msgs["image_raw"]:
        emb = np.array(m["crops"][0]["embedding"], np.float32)
        # find which scene it was: the one whose embedding matches (seq is the publisher's own)
        cands = [engine.run(prepare(scene(i), cfg)[None])["embedding"][0] for i in range(25)]
        assert min(np.abs(c - emb).max() for c in cands) < 1e-6


def _router(port):
    return zenoh.open(build_config(ZenohSettings(mode="router", listen=[f"tcp/127.0.0.1:{port}"])))


def _run_with_publisher(start_runtime, publish, settings=ROS_SETTINGS, on_session=None):
    router_port, port = free_port(), free_port()
    router = _router(router_port)
    raw, compressed = affordance_key("r1", "image_raw"), affordance_key("r1", "compressed")
    try:
        with start_runtime(port, cameras=(), connect_to=router_port, settings=settings) as (rt, s):
            col = Collector(s, "r1")
            if on_session is not None:
                on_session(s)
            publish(router_port)
            ok = col.wait(lambda: len(col.of(compressed)) >= 5 and len(col.of(raw)) >= 5, 10)
            assert ok, (len(col.of(compressed)), len(col.of(raw)), status(s, "r1"), rt.log()[-2000:])
            st = status(s, "r1")
            assert st["errors"] == {}, st
            _check_messages(col, InferenceEngine(TOY_GRAPH), 5)
            return rt.log()
    finally:
        router.close()


@pytest.mark.skipif(not ros_sdk_available(), reason="zenoh-ros2-sdk not installed")
def test_runtime_serves_zenoh_ros2_sdk_publisher(tmp_path, start_runtime):
    msg_dir = write_msg_files(tmp_path / "msgs", MSGS)

    def publish(router_port):
        # like an rmw_zenoh node: listen on loopback (its peers connect by greater zid), no multicast
        env = dict(os.environ, GIT_TERMINAL_PROMPT="0",
                   ZENOH_CONFIG_OVERRIDE='scouting/multicast/enabled=false;listen/endpoints=["tcp/127.0.0.1:0"]')
        r = run_helper("ros_sdk_publisher", router_port, msg_dir, 25, capture_output=True, timeout=60, env=env)
        assert r.returncode == 0, r.stderr[-3000:]
        keys = [line.split()[1] for line in r.stdout.splitlines() if line.startswith("KEY")]
        assert keys[0] == ros.topic_key(0, "/camera/image_raw", ros.IMAGE, ros.type_hash(ros.IMAGE))
        assert keys[1] == ros.topic_key(0, "/camera/compressed", ros.COMPRESSED, ros.type_hash(ros.COMPRESSED))

    log = _run_with_publisher(start_runtime, publish)
    assert "ROS 2: /camera/image_raw" in log


def test_runtime_serves_own_cdr_publisher(start_runtime):
    """Fallback independent of the SDK: rosbags' serializer + rmw_zenoh's attachment.

    The runtime also publishes its results as Detection2DArray; their header carries the input
    image's own frame id (``cam_optical``), not the camera's name.
    """
    out_topic = "/a4d/detections"
    settings = {**ROS_SETTINGS, "ros": {**ROS_SETTINGS["ros"], "topics": [
        *ROS_SETTINGS["ros"]["topics"], {"topic": out_topic, "type": ros.DETECTIONS, "camera": "image_raw"}]}}
    detections: list[bytes] = []
    subs = []

    def listen(session):
        key = ros.topic_key(0, out_topic, ros.DETECTIONS, ros.type_hash(ros.DETECTIONS))
        subs.append(session.declare_subscriber(key, lambda smp: detections.append(smp.payload.to_bytes())))

    def publish(router_port):
        pub = zenoh.open(build_config(ZenohSettings(connect=[f"tcp/127.0.0.1:{router_port}"],
                                                    listen=[f"tcp/127.0.0.1:{free_port()}"])))
        try:
            time.sleep(1.0)
            for i in range(20):
                now = time.time_ns()
                for topic, typ, comp in (("/camera/image_raw", ros.IMAGE, None),
                                         ("/camera/compressed", ros.COMPRESSED, "png")):
                    pub.put(ros.topic_key(0, topic, typ, ros.type_hash(typ)),
                            ros.serialize_image(scene(i), stamp_ns=now, compressed=comp, frame_id="cam_optical"),
                            encoding=zenoh.Encoding("application/cdr"), attachment=ros.pack_attachment(i, now))
                time.sleep(0.1)
            time.sleep(0.3)
        finally:
            pub.close()

    _run_with_publisher(start_runtime, publish, settings, listen)
    assert len(detections) >= 5
    for data in detections:
        msg = ros.typestore().deserialize_cdr(data, ros.DETECTIONS)
        assert msg.header.frame_id == "cam_optical" and len(msg.detections) == 1
