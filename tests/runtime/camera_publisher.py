"""A camera + detector in its own process: frames and ROIs at a fixed rate (test helper).

    python camera_publisher.py PORT ROBOT CAM N HZ [FORMATS]

Frames are ``rt_helpers.scene(seq)``; FORMATS is a comma list cycled per frame
(png,jpeg,rgb8). Prints one line per frame published: ``seq fmt``.
"""

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from rt_helpers import client_session, put_frame, wait_for_subscribers  # noqa: E402


def main() -> int:
    port, robot, cam, n, hz = int(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), float(sys.argv[5])
    formats = (sys.argv[6] if len(sys.argv) > 6 else "png").split(",")
    session = client_session(port)
    try:
        wait_for_subscribers(session, [f"a4d/{robot}/camera/{cam}/image", f"a4d/{robot}/camera/{cam}/rois"])
        t0 = time.monotonic()
        for seq in range(n):
            fmt = formats[seq % len(formats)]
            put_frame(session, robot, cam, seq, fmt=fmt, rois=True)
            print(seq, fmt, flush=True)
            delay = t0 + (seq + 1) / hz - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.3)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
