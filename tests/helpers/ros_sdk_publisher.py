"""Publish sensor_msgs/Image + CompressedImage with zenoh-ros2-sdk, offline (test helper).

    cd tests && python -m helpers.ros_sdk_publisher ROUTER_PORT MSG_DIR N

The SDK looks message definitions up in MSG_DIR; its git download path is replaced by
one that fails loudly, so this proves nothing is fetched from the network. Prints the
key expressions it publishes on, then one line per message.
"""

from __future__ import annotations

import sys
import time
from typing import Any, NoReturn

import cv2
import numpy as np

from .runtime import scene


def main(argv: list[str]) -> int:
    port, msg_dir, n = int(argv[0]), argv[1], int(argv[2])
    import zenoh_ros2_sdk._cache as cache
    from zenoh_ros2_sdk import message_registry

    def no_network(*a: Any, **k: Any) -> NoReturn:
        raise RuntimeError("zenoh-ros2-sdk tried to clone a repository")

    cache.clone_to_cache = no_network
    message_registry.clone_to_cache = no_network
    message_registry.get_registry(msg_dir)
    from zenoh_ros2_sdk import ROS2Publisher

    raw = ROS2Publisher(topic="/camera/image_raw", msg_type="sensor_msgs/msg/Image", router_ip="127.0.0.1",
                        router_port=port, domain_id=0)
    comp = ROS2Publisher(topic="/camera/compressed", msg_type="sensor_msgs/msg/CompressedImage",
                         router_ip="127.0.0.1", router_port=port, domain_id=0)
    print("KEY", raw.keyexpr, flush=True)
    print("KEY", comp.keyexpr, flush=True)
    time.sleep(2.0)  # routes through the router settle
    for i in range(n):
        img = scene(i)
        sec, nsec = divmod(time.time_ns(), 1_000_000_000)
        Header = raw.session_mgr.store.types["std_msgs/msg/Header"]
        Time = raw.session_mgr.store.types["builtin_interfaces/msg/Time"]
        h = Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="cam")
        raw.publish(header=h, height=120, width=160, encoding="rgb8", is_bigendian=0, step=480,
                    data=np.ascontiguousarray(img).reshape(-1))
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        comp.publish(header=h, format="png", data=np.frombuffer(buf.tobytes(), np.uint8))
        print("SENT", i, flush=True)
        time.sleep(0.1)
    time.sleep(0.5)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
