"""TLS with mutual authentication, for real, and the access-control example of docs/runtime.md.

A CA, the runtime's server certificate and the clients' certificates are made with
``cryptography``. The runtime listens only on ``tls/127.0.0.1:<port>`` with ``enable_mtls``:
a camera with a certificate from the CA is served; a client without one, or with one from
another CA, gets nothing and is never counted. The runtime also runs the ``access_control``
block of docs/runtime.md as it is written there: only the discovery peer's identity may
publish on the bundle keys.
"""

import json
import re
import time

import pytest
import zenoh

from a4d_edge.contract import ack_key, affordance_key, alive_key, bundle_key, status_key
from helpers.runtime import (
    BLOCK,
    RuntimeProc,
    free_port,
    make_bundle,
    make_ca,
    make_cert,
    put_frame,
    status,
    tls_session,
    write_config,
)
from helpers.toy import TESTS

pytestmark = pytest.mark.lean
DOC = TESTS.parent / "docs" / "runtime.md"
AFFORDANCES, ACKS = affordance_key("r1", "cam0"), ack_key("r1")


def acl_from_docs() -> str:
    """The ``access_control`` value of the documented example, as JSON (parsed by Zenoh itself)."""
    text = DOC.read_text()
    block = re.search(r"<!-- acl-example:start -->\s*```json5\n(.*?)```\s*<!-- acl-example:end -->", text, re.S)
    assert block, "docs/runtime.md has no access-control example between its markers"
    return str(zenoh.Config.from_json5(block.group(1)).get_json("access_control"))


def _received(items: list, timeout: float, pred) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred(items):
            return True
        time.sleep(0.05)
    return False


def test_mtls_serves_the_authenticated_and_refuses_everyone_else(tmp_path, peer):
    ca = make_ca(tmp_path)
    server = make_cert(tmp_path, ca, "robot.a4d", server=True)
    camera = make_cert(tmp_path, ca, "front-camera.a4d", server=False)
    discovery = make_cert(tmp_path, ca, "discovery.a4d", server=False)
    rogue_ca = make_ca(tmp_path, "rogue CA")
    rogue = make_cert(tmp_path, rogue_ca, "discovery.a4d", server=False)
    port = free_port()
    tls = {"root_ca_certificate": str(ca[0]), "listen_certificate": str(server[0]),
           "listen_private_key": str(server[1]), "enable_mtls": True}
    settings = {"zenoh": {"listen": [f"tls/127.0.0.1:{port}"], "tls": tls,
                          "extra": {"access_control": acl_from_docs()}}}
    rt = RuntimeProc(write_config(tmp_path, port, keys=[peer.pub], settings=settings), tmp_path / "rt.log")
    sessions: list[zenoh.Session] = []
    try:
        cam = tls_session(port, ca[0], camera)
        disc = tls_session(port, ca[0], discovery)
        sessions += [cam, disc]
        rt.wait_alive(cam, "r1", timeout=60)
        rt.wait_alive(disc, "r1", timeout=60)  # the runtime's declarations reached the discovery session too
        msgs: list[dict] = []
        acks: list[dict] = []
        subs = [cam.declare_subscriber(AFFORDANCES, lambda s: msgs.append(json.loads(s.payload.to_bytes()))),
                cam.declare_subscriber(ACKS, lambda s: acks.append(json.loads(s.payload.to_bytes())))]
        def first_answered() -> bool:  # sent again until answered: then the subscriptions reached the runtime
            put_frame(cam, "r1", "cam0", 0, fmt="jpeg", rois=True)
            return _received(msgs, 0.3, lambda m: any(x["seq"] == 0 for x in m))

        assert _received([None], 20, lambda _: first_answered()), rt.log()
        for seq in range(1, 3):
            put_frame(cam, "r1", "cam0", seq, fmt="jpeg", rois=True)
            assert _received(msgs, 10, lambda m, seq=seq: any(x["seq"] == seq for x in m)), rt.log()
        assert all(m["rois"] == "detector" for m in msgs)
        # access control: a validly signed bundle from the camera's identity never reaches the runtime ...
        cam.put(bundle_key("evil", "base"), make_bundle(peer.key, 7).pack(), congestion_control=BLOCK)
        # the status query follows the put on the same session: the runtime answers it after the put arrived
        # (or was denied); v3 accepted below proves v7 was never taken (v3 would then be refused as not newer)
        assert acks == [] and status(cam, "r1")["swaps"]["accepted"] == 0
        # ... the discovery peer's identity may publish one
        disc.put(bundle_key("lab", "base"), make_bundle(peer.key, 3).pack(), congestion_control=BLOCK)
        assert _received(acks, 10, lambda a: any(x["version"] == 3 and x["accepted"] for x in a)), rt.log()
        assert not any(a["version"] == 7 for a in acks)
        before = status(cam, "r1")["cameras"]["cam0"]["frames_received"]
        # clients without a valid certificate: no session, so nothing at all, and nothing counted
        for kw in ({"cert": None, "mtls": False}, {"cert": rogue}):
            bad = tls_session(port, ca[0], **kw)
            sessions.append(bad)
            seen: list[bytes] = []
            sub = bad.declare_subscriber(affordance_key("r1", "*"),
                                         lambda s, seen=seen: seen.append(s.payload.to_bytes()))
            assert list(bad.get(status_key("r1"), timeout=1.0)) == []  # no route: the session never connected
            for seq in range(100, 105):
                put_frame(bad, "r1", "cam0", seq, fmt="jpeg", rois=False)
            good = 200 + len(sessions)
            put_frame(cam, "r1", "cam0", good, fmt="jpeg", rois=False)  # the authenticated camera is still served
            assert _received(msgs, 10, lambda m, good=good: any(x["seq"] == good for x in m)), rt.log()
            assert list(bad.get(status_key("r1"), timeout=1.0)) == []
            assert list(bad.liveliness().get(alive_key("r1"), timeout=1.0)) == []
            assert seen == []
            del sub
        after = status(cam, "r1")["cameras"]["cam0"]["frames_received"]
        assert after == before + 2  # only the authenticated camera's two frames
        del subs
    finally:
        for s in sessions:
            s.close()
        rt.stop()
    log = rt.log()
    assert "Traceback" not in log
