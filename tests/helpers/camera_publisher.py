"""A camera + detector in its own process: frames and ROIs at a fixed rate (test helper).

    cd tests && python -m helpers.camera_publisher PORT ROBOT CAM N HZ [FORMATS]

Frames are :func:`helpers.runtime.scene` of the seq; FORMATS is a comma list cycled per
frame (png,jpeg,rgb8). Prints one line per frame published: ``seq fmt``.
"""

from __future__ import annotations

import sys
import time

from a4d_edge import contract

from .runtime import client_session, put_frame, wait_for_subscribers


def main(argv: list[str]) -> int:
    port, robot, cam, n, hz = int(argv[0]), argv[1], argv[2], int(argv[3]), float(argv[4])
    formats = (argv[5] if len(argv) > 5 else "png").split(",")
    session = client_session(port)
    try:
        wait_for_subscribers(session, [contract.image_key(robot, cam), contract.rois_key(robot, cam)])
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
    sys.exit(main(sys.argv[1:]))
