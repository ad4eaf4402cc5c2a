"""The console as a server that faces people: real peer, real console, real sockets.

Slow clients are dropped and never take a real request's place; failed logins spend a budget
per client address and overall (429 + Retry-After) while another client still logs in; a
body is limited by the bytes read, chunked included; out-of-range numbers are 400/404; the
cookie is an opaque id; a non-loopback bind without TLS is refused at start.
"""

from __future__ import annotations

import concurrent.futures
import http.client
import json
import re
import socket
import ssl
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlencode

import pytest
import tomli_w
from console_helpers import TOKEN, running_rig, wait

from a4d_edge.discovery.console.config import ConsoleCfg
from a4d_edge.discovery.console.guard import MAX_BODY, LoginGuard, client_key
from a4d_edge.errors import ConfigError
from helpers.runtime import make_ca, make_cert


def _conn(port: int, source: str = "127.0.0.1", tls: ssl.SSLContext | None = None) -> http.client.HTTPConnection:
    if tls is not None:
        return http.client.HTTPSConnection("127.0.0.1", port, timeout=20, source_address=(source, 0), context=tls)
    return http.client.HTTPConnection("127.0.0.1", port, timeout=20, source_address=(source, 0))


def login_attempt(port: int, secret: str, source: str = "127.0.0.1", who: str = "eve",
                  tls: ssl.SSLContext | None = None) -> tuple[int, dict[str, str], str]:
    """GET /login (session + CSRF), POST the form from ``source``: (status, headers, session cookie)."""
    c = _conn(port, source, tls)
    try:
        c.request("GET", "/login")
        r = c.getresponse()
        body = r.read()
        cookie = (r.getheader("set-cookie") or "").split(";")[0]
        csrf = re.search(rb'<meta name="csrf" content="([^"]+)"', body).group(1).decode()
        c.request("POST", "/login", body=urlencode({"who": who, "secret": secret, "csrf": csrf, "next": "/label"}),
                  headers={"Cookie": cookie, "Content-Type": "application/x-www-form-urlencoded"})
        r = c.getresponse()
        r.read()
        new = (r.getheader("set-cookie") or "").split(";")[0]
        return r.status, {k.lower(): v for k, v in r.getheaders()}, new or cookie
    finally:
        c.close()


# ---------------------------------------------------------------- 2. slowloris

def _still_open(s: socket.socket) -> bool:
    """Whether the server still holds the connection (what it sent before closing is read and dropped)."""
    try:
        while s.recv(65536, socket.MSG_DONTWAIT):
            pass
        return False  # end of stream: closed by the server
    except BlockingIOError:
        return True
    except OSError:
        return False


def test_300_half_open_sockets_do_not_keep_20_real_requests_out(tmp_path):
    with running_rig(tmp_path, learn=False, console={"header_timeout_s": 120.0}) as rig:
        ana = rig.client("ana")
        slow = []
        try:
            for _ in range(300):  # more than max_connections (256): each sent half a request head, then stopped
                s = socket.create_connection(("127.0.0.1", rig.console.port))
                s.sendall(b"GET /label HTTP/1.1\r\nHost: x\r\n")
                slow.append(s)
            statuses = [ana.get(p)[0] for p in ("/api/queue?n=4", "/bundles/fleet", "/api/vocabulary",
                                                "/vocabulary", "/label") * 4]
            assert statuses == [200] * 20, statuses
            assert sum(_still_open(s) for s in slow) == 300  # they were all there while the 20 were served
        finally:
            for s in slow:
                s.close()


def test_slow_heads_and_bodies_are_dropped_after_their_timeouts(tmp_path):
    from a4d_edge.discovery.console import server

    with running_rig(tmp_path, learn=False, console={"header_timeout_s": 1.0, "body_timeout_s": 1.0}) as rig:
        ana = rig.client("ana")
        before = dict(server.SLOW_CLOSED)
        heads, bodies = [], []
        try:
            for _ in range(50):
                s = socket.create_connection(("127.0.0.1", rig.console.port))
                s.sendall(b"GET /label HTTP/1.1\r\nHost: x\r\n")
                heads.append(s)
            for _ in range(10):  # a whole head, then 10 of the 1000 body bytes it announced
                s = socket.create_connection(("127.0.0.1", rig.console.port))
                s.sendall(b"POST /api/label HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                          b"Content-Length: 1000\r\n\r\n{\"crop_id\"")
                bodies.append(s)
            wait(lambda: not any(_still_open(s) for s in heads + bodies), 30, "the server to drop the slow sockets")
            assert server.SLOW_CLOSED["header"] - before["header"] >= 50
            assert server.SLOW_CLOSED["body"] - before["body"] >= 10
            assert ana.get("/api/vocabulary")[0] == 200
        finally:
            for s in heads + bodies:
                s.close()


# ---------------------------------------------------------------- 3. login failure budget

def test_parallel_wrong_guesses_get_429_and_the_right_secret_still_works_elsewhere(tmp_path):
    with running_rig(tmp_path, learn=False, console={"login_free_failures": 3, "login_failures_per_minute": 30}) as rig:
        port = rig.console.port
        with concurrent.futures.ThreadPoolExecutor(50) as pool:
            got = list(pool.map(lambda i: login_attempt(port, f"wrong-guess-{i:04d}"), range(100)))
        codes = [g[0] for g in got]
        limited = [g for g in got if g[0] == 429]
        print(f"100 parallel wrong guesses from 127.0.0.1: {codes.count(401)} checked (401), {len(limited)} 429")
        assert set(codes) <= {401, 429} and len(limited) >= 50 and codes.count(401) >= 4, codes
        assert all(int(h["retry-after"]) >= 1 for _, h, _ in limited)
        # the flooded address is held even with the right secret (not checked while it waits) …
        status, headers, _ = login_attempt(port, TOKEN)
        assert status == 429 and int(headers["retry-after"]) >= 1
        # … while another client (another loopback address) logs in with it
        status, headers, cookie = login_attempt(port, TOKEN, source="127.0.0.2", who="ana")
        assert status == 303 and cookie
        m = rig.client(None)
        m.jar.set_cookie(_cookie(cookie))
        assert m.get("/api/vocabulary")[0] == 200
        metrics = m.json("/api/metrics")[1]["guard"]["login"]
        assert metrics["failed"] == codes.count(401) and metrics["refused_429"] >= len(limited)


def _cookie(header: str):
    import http.cookiejar

    name, _, value = header.partition("=")
    return http.cookiejar.Cookie(0, name, value, None, False, "127.0.0.1", False, False, "/", True, False, None,
                                 False, None, None, {})


def test_a_success_resets_the_budget_and_the_overall_budget_holds_failing_clients(tmp_path):
    with running_rig(tmp_path, learn=False, console={"login_free_failures": 2, "login_failures_per_minute": 6}) as rig:
        port = rig.console.port
        assert [login_attempt(port, "nope-nope-nope", source="127.0.0.3")[0] for _ in range(2)] == [401, 401]
        assert login_attempt(port, TOKEN, source="127.0.0.3")[0] == 303  # success: the record is gone
        assert [login_attempt(port, "nope-nope-nope", source="127.0.0.3")[0] for _ in range(2)] == [401, 401]
        # 4 failures so far overall; two more from other addresses spend the overall budget (6 per minute)
        assert login_attempt(port, "nope-nope-nope", source="127.0.0.4")[0] == 401
        assert login_attempt(port, "nope-nope-nope", source="127.0.0.5")[0] == 401
        status, headers, _ = login_attempt(port, "nope-nope-nope", source="127.0.0.4")
        assert status == 429 and int(headers["retry-after"]) >= 1  # a failing client waits for the window
        # a client that never failed is still checked: the team is not locked out by someone else's flood
        assert login_attempt(port, TOKEN, source="127.0.0.6", who="ana")[0] == 303


def test_login_guard_backs_off_exponentially_and_keys_ipv6_by_64():
    g = LoginGuard(free=2, backoff_max_s=8, per_minute=1000)
    waits = [g.failed("a", now=0.0) for _ in range(7)]
    assert waits == [0, 0, 1, 2, 4, 8, 8]
    assert g.retry_after("a", now=0.0) == 8 and g.retry_after("b", now=0.0) == 0
    g.succeeded("a")
    assert g.retry_after("a", now=0.0) == 0
    assert client_key("2001:db8::1") == client_key("2001:db8::ffff") == "2001:db8::/64"
    assert client_key("::ffff:10.0.0.1") == "10.0.0.1" and client_key("10.0.0.1") == "10.0.0.1"


# ---------------------------------------------------------------- 5. body limits on bytes read

def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024
    return 0.0


def test_a_chunked_150_mb_body_is_refused_with_413_within_64_kib_read(tmp_path):
    with running_rig(tmp_path, learn=False) as rig:
        ana = rig.client("ana")
        cookie = "; ".join(f"{c.name}={c.value}" for c in ana.jar)
        rss0 = _rss_mb()
        s = socket.create_connection(("127.0.0.1", rig.console.port), timeout=20)
        s.sendall(b"POST /api/label HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  + f"Cookie: {cookie}\r\nX-CSRF-Token: {ana.csrf}\r\n".encode()
                  + b"Transfer-Encoding: chunked\r\n\r\n")
        chunk = b"%x\r\n" % 8192 + b"[" * 8192 + b"\r\n"
        sent = 0
        s.settimeout(0.0)
        reply = b""
        try:
            while sent < 150 << 20 and b"\r\n\r\n" not in reply:
                try:
                    s.sendall(chunk)
                    sent += 8192
                except (BlockingIOError, BrokenPipeError, ConnectionResetError):
                    pass
                try:
                    reply += s.recv(65536)
                except BlockingIOError:
                    pass
                except (ConnectionResetError, OSError):
                    break
            s.settimeout(10)
            while b"\r\n\r\n" not in reply:
                more = s.recv(65536)
                if not more:
                    break
                reply += more
        finally:
            s.close()
        assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
        guard = ana.json("/api/metrics")[1]["guard"]
        read = guard["body_max_read_at_refusal"]
        print(f"chunked body: refused with 413 after the app read {read} bytes; the client had sent "
              f"{sent / 2**20:.1f} MB; this process's RSS {rss0:.0f} -> {_rss_mb():.0f} MB")
        assert MAX_BODY < read <= 64 << 10 and sent < 150 << 20
        # a declared Content-Length over the limit is refused before a byte is read
        status, _, _ = ana.request("POST", "/api/label", data=b"x" * 70_000,
                                   headers={"Content-Type": "application/json", "X-CSRF-Token": ana.csrf})
        assert status == 413


# ---------------------------------------------------------------- 6. out-of-range numbers

def test_out_of_range_numbers_are_400_or_404_never_500(tmp_path):
    with running_rig(tmp_path, learn=False) as rig:
        ana = rig.client("ana")
        crop = next(iter(rig.crop_ids.values()))
        assert ana.get("/crop/99999999999999999999999999.jpg")[0] == 404
        assert ana.get(f"/crop/{2 ** 63}.jpg")[0] == 404
        assert ana.get("/api/queue?n=" + "9" * 40)[0] == 200  # clamped to the queue's bound

        def post(raw: str) -> int:
            return ana.request("POST", "/api/label", data=raw.encode(),
                               headers={"Content-Type": "application/json", "X-CSRF-Token": ana.csrf,
                                        "Accept": "application/json"})[0]

        assert post(json.dumps({"crop_id": 10 ** 30, "affordance": "traversable", "value": "y"})) == 400
        assert post('{"crop_id": 1e400, "affordance": "traversable", "value": "y"}') == 400
        assert post(json.dumps({"crop_id": crop, "affordance": "traversable", "value": "y"})[:-1]
                    + ', "think_ms": ' + "1" + "0" * 400 + "}") == 400
        assert post(json.dumps({"crop_id": crop, "affordance": "traversable", "value": "y",
                                "think_ms": 900})) == 200  # the same request in range is stored
        status, body = ana.post_json("/api/undo", {"label_id": 10 ** 30})
        assert status == 400 and body["error"] == "bad_request"
        assert rig.peer.store.labels(crop_id=crop)[0].who == "ana"


# ---------------------------------------------------------------- 10. sessions and binds

def test_the_session_cookie_is_opaque_and_rotates_at_login(tmp_path):
    with running_rig(tmp_path, learn=False) as rig:
        port = rig.console.port
        c = _conn(port)
        c.request("GET", "/login")
        r = c.getresponse()
        r.read()
        anon = r.getheader("set-cookie").split(";")[0]
        c.close()
        status, _, logged = login_attempt(port, TOKEN, who="ana")
        assert status == 303 and logged != anon
        value = logged.partition("=")[2]
        assert re.fullmatch(r"[A-Za-z0-9_-]{43}", value)  # 32 random bytes, nothing else
        assert b"ana" not in value.encode() and "." not in value
        m = rig.client(None)
        m.jar.set_cookie(_cookie(logged))
        assert m.get("/api/vocabulary")[0] == 200
        m.jar.set_cookie(_cookie(logged[:-4] + "AAAA"))
        assert m.get("/api/vocabulary")[0] == 401  # a guessed or altered id is nobody


def _peer_toml(tmp: Path, port: int, **console) -> Path:
    from console_helpers import make_base_bundle

    from a4d_edge import bundle as B
    from a4d_edge.keys import SigningKey

    key = SigningKey.generate("bind test")
    key.save(tmp / "peer")
    make_base_bundle(key, tmp / "base.a4db")
    B.read(tmp / "base.a4db")
    toml = tmp / "peer.toml"
    toml.write_text(tomli_w.dumps({
        "peer": "lab", "store": "store.sqlite", "key": "peer", "base_bundle": "base.a4db",
        "trusted_keys": ["peer.pub"], "oracles": ["simulator"],
        "labeling": {"propose": False, "label_uncertain": False},
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False},
        "console": {"token": TOKEN, **console}}))
    return toml


def test_a_non_loopback_bind_without_tls_is_refused_with_one_line_and_exit_2(tmp_path):
    from a4d_edge.zenoh_config import free_loopback_port

    toml = _peer_toml(tmp_path, free_loopback_port())
    r = subprocess.run([sys.executable, "-m", "a4d_edge.cli", "discover", "-c", str(toml), "--console", "0.0.0.0:0"],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1, r.stderr
    assert "not loopback and no TLS" in lines[0] and "console.tls_cert" in lines[0]
    # explicitly behind a TLS proxy, or with the console's own certificate, the same bind passes the check
    assert ConsoleCfg(bind="0.0.0.0:0", token=TOKEN, secure_cookie=True).enabled
    assert ConsoleCfg(bind="0.0.0.0:0", token=TOKEN, tls_cert="c.pem", tls_key="k.pem").tls
    for bind in ("[::]:0", "192.168.1.20:8080"):
        with pytest.raises(ConfigError, match="not loopback"):
            ConsoleCfg(bind=bind, token=TOKEN)
    with pytest.raises(ConfigError, match="both"):
        ConsoleCfg(bind="127.0.0.1:0", token=TOKEN, tls_cert="c.pem")


def test_the_console_serves_https_itself_with_a_secure_cookie(tmp_path):
    ca = make_ca(tmp_path)
    cert, key = make_cert(tmp_path, ca, "console.a4d", server=True)
    with running_rig(tmp_path, learn=False, console={"tls_cert": str(cert), "tls_key": str(key)}) as rig:
        assert rig.url.startswith("https://")
        ctx = ssl.create_default_context(cafile=str(ca[0]))
        status, headers, cookie = login_attempt(rig.console.port, TOKEN, who="ana", tls=ctx)
        assert status == 303 and "secure" in headers["set-cookie"].lower()
        with pytest.raises(ssl.SSLError):  # a client that does not trust the CA gets no session
            login_attempt(rig.console.port, TOKEN, tls=ssl.create_default_context())


# ---------------------------------------------------------------- 7. the Live page trusts no size

def _affordance(seq: int, size: list[int], box: list[int]) -> bytes:
    from a4d_edge import schema

    return json.dumps({"schema": schema.AFFORDANCE, "robot": "r1", "camera": "cam0", "seq": seq,
                       "stamp_ns": time.time_ns(), "source": "zenoh",
                       "bundle": {"id": "b", "version": 1, "kind": "axis"}, "encoder": "e", "names": ["movable"],
                       "tau": 0.1, "task": None, "rois": "detector", "image_size": size,
                       "crops": [{"box": box, "object_id": None, "prob": [0.5], "label": [False],
                                  "uncertain": [True], "state": ["uncertain"]}],
                       "timings_ms": {k: 1.0 for k in ("decode", "roi_wait", "preprocess", "inference", "total")}}
                      ).encode()


def test_the_live_page_draws_declared_sizes_without_allocating_them(tmp_path):
    import cv2
    import numpy as np
    from console_helpers import robot_session

    from a4d_edge import contract

    with running_rig(tmp_path, learn=False) as rig:
        ana = rig.client("ana")
        monitor = rig.console.app.live
        robot = robot_session(rig.port)
        try:
            assert ana.get("/live")[0] == 200
            wait(lambda: monitor.active, 10, "the live subscriptions")
            key = contract.affordance_key("r1", "cam0")
            cases = (([20000, 20000], [0, 0, 20000, 20000], True), ([65535, 65535], [10, 10, 65535, 65535], True),
                     ([1, 65535], [0, 0, 1, 65535], True),
                     ([1, 1000000], [0, 0, 1, 2], False),  # a side beyond 65,535: not a valid message
                     ([640, 480], [0, 0, 2 ** 40, 10], False))  # a box beyond it: the same
            for seq, (size, box, ok) in enumerate(cases, 1):
                rss0 = _rss_mb()
                payload = _affordance(seq, size, box)

                def arrived(p: bytes = payload) -> bool:  # put again until the console's subscriber has it
                    got = monitor._aff.get(("r1", "cam0"))
                    if got is not None and got.payload == p:
                        return True
                    robot.put(key, p)
                    return False

                wait(arrived, 10, f"the message {size} at the console")
                status, _, body = ana.get("/live/r1/cam0.jpg")
                if ok:
                    assert status == 200
                    img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
                    assert img.shape[1] <= 960 and img.shape[0] <= 1440, (size, img.shape)
                else:
                    assert status in (200, 404)  # the last good message's frame, or none: never 500
                print(f"live {size} box {box}: HTTP {status}, RSS {rss0:.0f} -> {_rss_mb():.0f} MB")
                assert _rss_mb() - rss0 < 100  # a 20000² canvas is 1200 MB
        finally:
            robot.close()
