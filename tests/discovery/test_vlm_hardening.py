"""The VLM client against a hostile server: a deadline per request, a size cap, honest usage.

Real HTTP on 127.0.0.1: a socket server that drips its reply, the chat-completions test
server answering 40 MB or negative / 10**30 usage, and the real peer storing what it got.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import pytest
import test_peer
from test_peer import NEW, _jpeg, _meta, _vlm_config, objects_around

from a4d_edge import contract
from a4d_edge.discovery.oracles.base import Crop
from a4d_edge.discovery.oracles.vlm import VLMCannotAnswer, VLMConfig, VLMOracle, VLMUnavailable
from a4d_edge.discovery.peer import DiscoveryPeer
from helpers.chat import ChatServer, Reply, completion

KEY_ENV = "A4D_TEST_VLM_KEY"
LABEL = {"main_object": "a slab", "definition": "-", "evidence_for": "flat", "evidence_against": "none",
         "confidence": "high", "evidence": "flat and low", "label": 1}
setup = pytest.fixture(test_peer.setup.__wrapped__, name="setup")


@pytest.fixture
def crop() -> Crop:
    return Crop(jpeg=_jpeg(3), object_id="obj-1", task="drive onto the low platform")


def _oracle(url: str, monkeypatch, **kw) -> VLMOracle:
    monkeypatch.setenv(KEY_ENV, "sk-test-0123456789")
    base = dict(base_url=url, model="test-vlm", api_key_env=KEY_ENV, timeout_s=2.0, max_retries=0,
                backoff_s=0.01, backoff_max_s=0.05)
    base.update(kw)
    return VLMOracle(VLMConfig(**base))


class DripServer:
    """Accepts, reads the request, then sends ``head`` and ``drips`` chunks of 10 bytes, one every ``every_s``."""

    def __init__(self, head: bytes, drips: int = 200, every_s: float = 0.3):
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.head, self.drips, self.every_s = head, drips, every_s
        self.sent: list[int] = []  # drips sent per connection before the client hung up
        self._stop = threading.Event()
        threading.Thread(target=self._serve, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.sock.getsockname()[1]}/v1"

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._drip, args=(conn,), daemon=True).start()

    def _drip(self, conn: socket.socket) -> None:
        n = 0
        try:
            conn.recv(1 << 20)
            conn.sendall(self.head)
            for n in range(1, self.drips + 1):  # noqa: B007 - n is what was sent when the client left
                if self._stop.wait(self.every_s):
                    break
                conn.sendall(b"x" * 10)
        except OSError:
            pass
        finally:
            self.sent.append(n)
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self.sock.close()


@pytest.mark.parametrize("where", ["body", "headers"])
def test_a_dripping_server_is_cut_off_at_timeout_s_in_all(monkeypatch, crop, where):
    """10 bytes every 0.3 s for 60 s: each socket read succeeds, the request as a whole must not outlive timeout_s."""
    head = (b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: 2000\r\n\r\n" if where == "body"
            else b"HTTP/1.1 200 OK\r\nX-Drip: ")  # the drips then land inside a header line that never ends
    server = DripServer(head)
    try:
        oracle = _oracle(server.url, monkeypatch, timeout_s=1.5)
        t0 = time.monotonic()
        with pytest.raises(VLMUnavailable) as e:
            oracle.label(crop, "traversable")
        took = time.monotonic() - t0
        assert e.value.kind == "timeout", e.value
        test_peer._wait(lambda: server.sent, 10, "the server to see the client hang up")
        print(f"drip in the {where}: cut off after {took:.2f} s (timeout_s 1.5), {server.sent[0]} of 200 drips sent")
        assert server.sent[0] < 200  # the 60 s reply was never read to its end
        assert oracle.stats()["requests"] == 1 and oracle.stats()["failures"]["timeout"] == 1
    finally:
        server.close()


def test_a_40_mb_reply_is_not_read_whole(monkeypatch, crop):
    server = ChatServer()
    try:
        server.default = Reply(b'{"choices": [], "pad": "' + b"a" * (40 << 20) + b'"}')
        oracle = _oracle(server.url, monkeypatch, max_response_bytes=1 << 20, timeout_s=10.0)
        with pytest.raises(VLMCannotAnswer) as e:
            oracle.label(crop, "traversable")
        assert e.value.kind == "too_large"
        assert oracle.stats()["requests"] == 1 and oracle.stats()["failures"]["too_large"] == 1
    finally:
        server.close()


@pytest.mark.parametrize(("tokens", "expect"), [((-5_000_000, -4_994_400), (0, 0)),
                                                 ((10 ** 30, 7), (1_000_000, 7)), ((12, True), (12, 0))])
def test_usage_is_clamped_and_every_call_counted(monkeypatch, crop, tokens, expect):
    server = ChatServer()
    try:
        server.default = Reply(completion(LABEL, tokens=tokens))
        oracle = _oracle(server.url, monkeypatch, hourly_token_budget=100)
        lab = oracle.label(crop, "traversable")
        assert (lab.usage.tokens_in, lab.usage.tokens_out) == expect
        st = oracle.stats()
        assert (st["tokens_in"], st["tokens_out"]) == expect and st["requests"] == 1 and st["answers"] == 1
        assert st["usage_clamped"] == sum(1 for t in tokens if not isinstance(t, bool) and not 0 <= t <= 1_000_000)
        assert st["budget"]["tokens_last_hour"] == sum(expect)  # negative usage cannot refill the budget
    finally:
        server.close()


def test_the_peer_stores_labels_whose_usage_said_10_to_the_30(setup, monkeypatch):
    """Before: the store write overflowed, the call went uncounted and the crop never got its labels."""
    server = ChatServer()

    def route(body: dict) -> Reply:
        text = body["messages"][1]["content"][0]["text"]
        if text.startswith("Task:"):
            from a4d_edge.vocabulary import BASE_AFFORDANCES

            return Reply(completion({**{n: 0 for n in BASE_AFFORDANCES}, "traversable": 1}, tokens=(10 ** 30, -3)))
        return Reply(completion(LABEL, tokens=(10 ** 30, 10 ** 30)))

    server.route = route
    cfg = _vlm_config(setup, monkeypatch, server, timeout_s=5.0, max_retries=0)
    peer = DiscoveryPeer(cfg)
    try:
        z = objects_around(NEW, 1, seed=8)[0]
        cid, _ = peer.ingest(contract.uncertain_key("r1", "cam0"), _jpeg(1), json.dumps(_meta(1, z, "o1")).encode(),
                             time.time_ns())
        labels = peer.discover(cid)
        assert labels and peer.store.proposals(crop_id=cid)
        stored = peer.store.labels(crop_id=cid)
        assert stored and all(s.usage.tokens_in == 1_000_000 and s.usage.tokens_out == 1_000_000 for s in stored)
        assert np.isfinite(peer.oracle.stats()["cost"])
    finally:
        peer.store.close()
        server.close()
