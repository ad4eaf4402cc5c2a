"""The VLM oracle against a real chat-completions HTTP server on 127.0.0.1 started by the test."""

from __future__ import annotations

import base64
import json
import socket
import string
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import a4d_edge
from a4d_edge.discovery.oracles.base import Crop, OracleCannotAnswer, OracleUnavailable
from a4d_edge.discovery.oracles.vlm import VLMCannotAnswer, VLMConfig, VLMOracle, VLMUnavailable
from a4d_edge.errors import ConfigError
from a4d_edge.vocabulary import BASE_AFFORDANCES
from helpers.chat import ChatServer, Reply, completion

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

KEY_ENV = "A4D_TEST_VLM_KEY"
PROMPTS = Path(a4d_edge.__file__).parent / "prompts"


# ----------------------------------------------------------------------------- the fake server


GOOD_PROPOSAL = {**{n: 0 for n in BASE_AFFORDANCES}, "movable": 1, "traversable": 1}
GOOD_LABEL = {"main_object": "low wooden ramp", "definition": "the robot can drive over it",
              "evidence_for": "shallow slope", "evidence_against": "none", "confidence": "high",
              "evidence": "A shallow ramp a small base can climb.", "label": 1}


@pytest.fixture
def server():
    s = ChatServer()
    yield s
    s.close()


@pytest.fixture
def key(monkeypatch) -> str:
    monkeypatch.setenv(KEY_ENV, "sk-test-0123456789")
    return "sk-test-0123456789"


@pytest.fixture(scope="module")
def crop() -> Crop:
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    ok, buf = cv2.imencode(".jpg", rng.integers(0, 255, (48, 64, 3), dtype=np.uint8))
    assert ok
    return Crop(jpeg=buf.tobytes(), object_id="obj-1", task="drive onto the low platform")


def make(server: ChatServer, **kw) -> VLMOracle:
    base = dict(base_url=server.url, model="test-vlm", api_key_env=KEY_ENV, timeout_s=2.0, max_retries=2,
                backoff_s=0.01, backoff_max_s=0.05)
    base.update(kw)
    return VLMOracle(VLMConfig(**base), known_extras=["traversable"])


def template_file(name: str) -> dict:
    with (PROMPTS / f"{name}.toml").open("rb") as f:
        return tomllib.load(f)


# ----------------------------------------------------------------------------- requests sent


def test_propose_sends_the_stored_template_the_crop_in_json_mode_with_the_key(server, key, crop):
    server.reply(Reply(completion(GOOD_PROPOSAL, tokens=(321, 45))))
    oracle = make(server, temperature=0.2, max_tokens=300, image_detail="low")
    p = oracle.propose(crop, "Drive onto the low platform", known=["squishable", "movable"])

    assert p.affordances == GOOD_PROPOSAL and p.oracle == "vlm:test-vlm" and p.template == "propose@1"
    assert p.usage.tokens_in == 321 and p.usage.tokens_out == 45 and p.usage.attempts == 1
    assert json.loads(p.raw) == GOOD_PROPOSAL
    (req,) = server.requests
    assert req["path"] == "/v1/chat/completions"
    assert req["headers"]["authorization"] == f"Bearer {key}"
    body = req["body"]
    assert body["model"] == "test-vlm" and body["response_format"] == {"type": "json_object"}
    assert body["temperature"] == 0.2 and body["max_tokens"] == 300

    t = template_file("propose")
    values = {"task": "Drive onto the low platform", "required": ", ".join(BASE_AFFORDANCES),
              "known_extras": "traversable, squishable"}  # constructor's extras first; base names never repeated
    system, user = body["messages"]
    assert system == {"role": "system", "content": string.Template(t["system"]).substitute(values)}
    assert user["role"] == "user"
    text, image = user["content"]
    assert text == {"type": "text", "text": string.Template(t["user"]).substitute(values)}
    assert image["type"] == "image_url" and image["image_url"]["detail"] == "low"
    prefix = "data:image/jpeg;base64,"
    assert image["image_url"]["url"].startswith(prefix)
    assert base64.b64decode(image["image_url"]["url"][len(prefix):]) == crop.jpeg


def test_propose_without_a_task_uses_the_templates_default_task(server, key):
    cv2 = pytest.importorskip("cv2")
    jpeg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    server.reply(Reply(completion(GOOD_PROPOSAL)))
    make(server).propose(Crop(jpeg=jpeg), None, known=[])
    t = template_file("propose")
    sent = server.requests[0]["body"]["messages"][1]["content"][0]["text"]
    assert sent == string.Template(t["user"]).substitute(task=t["defaults"]["task"],
                                                         required=", ".join(BASE_AFFORDANCES),
                                                         known_extras="traversable")


def test_label_sends_the_label_template_and_applies_the_confidence_gate(server, key, crop):
    server.reply(Reply(completion({**GOOD_LABEL, "confidence": "low", "label": 1})),
                 Reply(completion({**GOOD_LABEL, "confidence": "Medium", "label": "1"})))
    oracle = make(server)
    low = oracle.label(crop, "movable")
    assert (low.value, low.raw_value, low.confidence) == (0, 1, "low")
    assert low.template == "label@1" and low.evidence == GOOD_LABEL["evidence"]
    assert low.details == {k: GOOD_LABEL[k] for k in ("main_object", "definition", "evidence_for",
                                                      "evidence_against")}
    medium = oracle.label(crop, "movable")
    assert (medium.value, medium.raw_value, medium.confidence) == (1, 1, "medium")

    t = template_file("label")
    values = {"affordance": "movable", "antonym": "anchored", "definition": t["definitions"]["movable"]}
    body = server.requests[0]["body"]
    assert body["response_format"] == {"type": "json_object"}
    assert body["messages"][0]["content"] == string.Template(t["system"]).substitute(values)
    assert body["messages"][1]["content"][0]["text"] == string.Template(t["user"]).substitute(values)
    assert "drive onto" not in json.dumps(body["messages"])  # labelling never sees the task


def test_label_of_a_new_name_uses_the_default_definition_and_a_plain_antonym(server, key, crop):
    server.reply(Reply(completion(GOOD_LABEL)))
    make(server).label(crop, "squishable")
    t = template_file("label")
    values = {"affordance": "squishable", "antonym": "not squishable", "definition": t["defaults"]["definition"]}
    assert server.requests[0]["body"]["messages"][1]["content"][0]["text"] == \
        string.Template(t["user"]).substitute(values)


def test_a_local_server_without_a_key_gets_no_authorization_header(server, monkeypatch, crop):
    monkeypatch.delenv(KEY_ENV, raising=False)
    server.reply(Reply(completion(GOOD_PROPOSAL)))
    make(server).propose(crop, None, [])
    assert "authorization" not in server.requests[0]["headers"]


def test_a_remote_server_without_a_key_is_refused_before_any_request(monkeypatch):
    monkeypatch.delenv(KEY_ENV, raising=False)
    with pytest.raises(ConfigError, match=KEY_ENV):
        VLMOracle(VLMConfig(base_url="https://vlm.example.invalid/v1", model="m", api_key_env=KEY_ENV))


def test_config_is_checked():
    with pytest.raises(ConfigError, match="model"):
        VLMOracle(VLMConfig(base_url="http://127.0.0.1:9/v1"))
    with pytest.raises(ConfigError, match="image_detail"):
        VLMConfig(image_detail="ultra")
    with pytest.raises(ConfigError, match="base_url"):
        VLMConfig(base_url="ftp://127.0.0.1/v1")


# ----------------------------------------------------------------------------- unusable replies

BASE_ONLY = {n: 1 for n in BASE_AFFORDANCES}
BAD_REPLIES = {
    "malformed_json": (Reply(completion('{"graspable": 1,, "movable": 0}')), "malformed_json"),
    "truncated_length": (Reply(completion('{"graspable": 1, "movable": 0', finish="length")), "truncated"),
    "cut_json": (Reply(completion('{"graspable": 1, "movable": 0, "stack')), "truncated"),
    "not_json_text": (Reply(completion("The object looks graspable and movable.")), "not_json"),
    "missing_base_names": (Reply(completion({"graspable": 1, "movable": 1})), "malformed"),
    "non_bit_base_value": (Reply(completion({**BASE_ONLY, "liftable": 0.7})), "malformed"),
    "json_array": (Reply(completion("[1, 0]")), "malformed"),
    "empty_choices": (Reply({"choices": [], "usage": {"prompt_tokens": 5, "completion_tokens": 0}}), "empty"),
}


@pytest.mark.parametrize("case", sorted(BAD_REPLIES))
def test_an_unusable_reply_is_retried_and_then_reported_with_its_raw_text(server, key, crop, case):
    bad, kind = BAD_REPLIES[case]
    server.reply(bad, Reply(completion(GOOD_PROPOSAL)))
    oracle = make(server, max_retries=2)
    p = oracle.propose(crop, None, [])
    assert p.affordances == GOOD_PROPOSAL and p.usage.attempts == 2
    assert oracle.stats()["failures"] == {kind: 1} and oracle.stats()["retries"] == 1

    server.reply(bad, bad, bad)
    with pytest.raises(VLMCannotAnswer) as info:
        oracle.propose(crop, None, [])
    assert isinstance(info.value, OracleCannotAnswer) and info.value.kind == kind
    assert len(server.requests) == 2 + 3
    body = bad.body
    expected_raw = (body["choices"][0]["message"]["content"] if isinstance(body, dict) and body["choices"]
                    else body if isinstance(body, str) else json.dumps(body))
    assert info.value.raw == expected_raw
    tokens_in = body.get("usage", {}).get("prompt_tokens", 0) if isinstance(body, dict) else 0
    assert info.value.usage.attempts == 3 and info.value.usage.tokens_in == 3 * tokens_in


def test_extras_are_kept_as_given_and_non_bit_values_dropped(server, key, crop):
    reply = {**{n: True for n in BASE_AFFORDANCES}, "graspable": "0", "Traversable": 1, "squishy": "maybe",
             "bouncy": False, "wobble_score": 3}
    server.reply(Reply(completion(reply)))
    oracle = make(server)
    p = oracle.propose(crop, None, [])
    assert p.affordances == {**{n: 1 for n in BASE_AFFORDANCES}, "graspable": 0, "Traversable": 1, "bouncy": 0}
    assert oracle.stats()["dropped_extras"] == 2 and json.loads(p.raw)["squishy"] == "maybe"


def test_missing_label_details_are_noted_but_missing_label_or_confidence_is_malformed(server, key, crop):
    server.reply(Reply(completion({"confidence": "high", "label": 0})))
    lab = make(server).label(crop, "rollable")
    assert (lab.value, lab.evidence) == (0, "")
    assert lab.details["missing"] == ["main_object", "definition", "evidence_for", "evidence_against", "evidence"]

    for broken in ({k: v for k, v in GOOD_LABEL.items() if k != "label"},
                   {k: v for k, v in GOOD_LABEL.items() if k != "confidence"},
                   {**GOOD_LABEL, "confidence": "certain"},
                   {**GOOD_LABEL, "label": 2}):
        server.reply(Reply(completion(broken)))
        with pytest.raises(VLMCannotAnswer) as info:
            make(server, max_retries=0).label(crop, "rollable")
        assert info.value.kind == "malformed" and json.loads(info.value.raw) == broken


# ----------------------------------------------------------------------------- transient failures


def test_a_timeout_is_retried_then_unavailable(server, key, crop):
    slow = Reply(completion(GOOD_PROPOSAL), delay=1.0)
    server.reply(slow, Reply(completion(GOOD_PROPOSAL)))
    oracle = make(server, timeout_s=0.3, max_retries=1)
    p = oracle.propose(crop, None, [])
    assert p.usage.attempts == 2 and oracle.stats()["failures"] == {"timeout": 1}

    server.reply(slow, slow)
    with pytest.raises(VLMUnavailable) as info:
        oracle.propose(crop, None, [])
    assert isinstance(info.value, OracleUnavailable) and info.value.kind == "timeout"
    assert oracle.stats()["failures"] == {"timeout": 3}


def test_http_429_honours_retry_after_then_succeeds(server, key, crop):
    server.reply(Reply({"error": {"message": "slow down"}}, status=429, headers={"Retry-After": "0.3"}),
                 Reply(completion(GOOD_PROPOSAL)))
    oracle = make(server)
    p = oracle.propose(crop, None, [])
    assert p.usage.attempts == 2 and oracle.stats()["failures"] == {"http_429": 1}
    first, second = server.requests
    assert second["t"] - first["t"] >= 0.3  # waited as told (a lower bound, not a speed check)


def test_http_429_asking_for_a_long_wait_gives_up_at_once(server, key, crop):
    server.reply(Reply({"error": "quota"}, status=429, headers={"Retry-After": "3600"}))
    with pytest.raises(VLMUnavailable) as info:
        make(server, retry_after_max_s=5).propose(crop, None, [])
    assert info.value.kind == "http_429" and info.value.retry_after_s == 3600
    assert len(server.requests) == 1


def test_http_500_is_retried_and_persistent_500_is_unavailable(server, key, crop, caplog):
    err = Reply({"error": "internal"}, status=500)
    server.reply(err, Reply(completion(GOOD_PROPOSAL)))
    oracle = make(server, max_retries=2)
    assert oracle.propose(crop, None, []).usage.attempts == 2

    server.reply(err, err, err)
    with pytest.raises(VLMUnavailable) as info:
        oracle.propose(crop, None, [])
    assert info.value.kind == "http_5xx"
    assert len(server.requests) == 2 + 3
    assert oracle.stats()["failures"] == {"http_5xx": 4}
    warnings = [r for r in caplog.records if r.name == "a4d_edge.discovery.vlm" and "HTTP 500" in r.getMessage()]
    assert len(warnings) == 1  # one warning per kind per minute, however many failures


def test_a_body_that_is_not_a_completion_is_the_servers_fault_retried_then_unavailable(server, key, crop):
    bad = Reply("<html>bad gateway page</html>")  # HTTP 200 from a proxy: not the model's answer
    server.reply(bad, Reply(completion(GOOD_PROPOSAL)))
    oracle = make(server, max_retries=2)
    assert oracle.propose(crop, None, []).usage.attempts == 2
    server.reply(bad, Reply("[1, 2]"), bad)
    with pytest.raises(VLMUnavailable) as info:  # the peer keeps the crop and asks again later
        oracle.propose(crop, None, [])
    assert info.value.kind == "bad_response" and len(server.requests) == 2 + 3
    assert oracle.stats()["failures"] == {"bad_response": 4}


def test_other_4xx_cannot_answer_at_once(server, key, crop):
    server.reply(Reply({"error": {"message": "invalid api key"}}, status=401))
    with pytest.raises(VLMCannotAnswer) as info:
        make(server).propose(crop, None, [])
    assert info.value.kind == "http_4xx" and "invalid api key" in info.value.raw
    assert len(server.requests) == 1


def test_connection_refused_is_unavailable():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    oracle = VLMOracle(VLMConfig(base_url=f"http://127.0.0.1:{port}/v1", model="m", api_key_env=KEY_ENV,
                                 max_retries=1, backoff_s=0.01, backoff_max_s=0.02))
    with pytest.raises(VLMUnavailable) as info:
        oracle.propose(Crop(jpeg=b"\xff\xd8\xff\xe0fake"), None, [])
    assert info.value.kind == "connection" and oracle.stats()["requests"] == 2


# ----------------------------------------------------------------------------- budget, concurrency, stats


def test_a_spent_request_budget_is_unavailable_without_sending(server, key, crop):
    server.default = Reply(completion(GOOD_PROPOSAL))
    oracle = make(server, hourly_budget=2)
    oracle.propose(crop, None, [])
    oracle.propose(crop, None, [])
    with pytest.raises(VLMUnavailable) as info:
        oracle.propose(crop, None, [])
    assert info.value.kind == "budget" and info.value.retry_after_s > 3500
    assert len(server.requests) == 2


def test_a_spent_token_budget_is_unavailable_without_sending(server, key, crop):
    server.default = Reply(completion(GOOD_PROPOSAL, tokens=(90, 20)))
    oracle = make(server, hourly_budget=0, hourly_token_budget=100)
    oracle.propose(crop, None, [])
    with pytest.raises(VLMUnavailable, match="tokens per hour"):
        oracle.propose(crop, None, [])
    assert len(server.requests) == 1
    assert oracle.stats()["budget"]["tokens_last_hour"] == 110


def test_no_more_than_max_concurrency_requests_are_in_flight(server, key, crop):
    server.default = Reply(completion(GOOD_PROPOSAL), delay=0.15)
    oracle = make(server, max_concurrency=2)
    results, errors = [], []

    def ask():
        try:
            results.append(oracle.propose(crop, None, []))
        except Exception as e:  # collected and shown by the assertion below
            errors.append(e)

    threads = [threading.Thread(target=ask) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors and len(results) == 6
    assert server.max_in_flight <= 2 and oracle.stats()["max_in_flight"] <= 2
    assert len(server.requests) == 6


def test_stats_account_requests_tokens_and_latency(server, key, crop):
    server.reply(Reply({"error": "x"}, status=503), Reply(completion(GOOD_PROPOSAL, tokens=(100, 10))),
                 Reply(completion(GOOD_LABEL, tokens=(50, 5))))
    oracle = make(server, price_in_per_mtok=2.0, price_out_per_mtok=8.0)
    p = oracle.propose(crop, None, [])
    lab = oracle.label(crop, "traversable")
    s = oracle.stats()
    assert s["requests"] == 3 and s["answers"] == 2 and s["retries"] == 1
    assert s["failures"] == {"http_5xx": 1} and s["outcomes"] == {"ok": 2}
    assert (s["tokens_in"], s["tokens_out"]) == (150, 15)
    assert s["cost"] == pytest.approx((150 * 2.0 + 15 * 8.0) / 1e6)
    assert p.usage.cost == pytest.approx((100 * 2.0 + 10 * 8.0) / 1e6) and lab.usage.attempts == 1
    assert 0 < s["latency_p50_s"] <= s["latency_p95_s"]
    assert s["budget"]["requests_last_hour"] == 3 and s["in_flight"] == 0


def test_retry_after_forms_and_close_stops_a_backoff(server, key, crop):
    from email.utils import formatdate

    from a4d_edge.discovery.oracles.vlm import parse_retry_after

    assert parse_retry_after({"Retry-After": "2"}) == 2.0
    assert parse_retry_after({"retry-after-ms": "250", "Retry-After": "9"}) == 0.25
    assert 25 < parse_retry_after({"Retry-After": formatdate(time.time() + 30, usegmt=True)}) <= 30
    assert parse_retry_after({"Retry-After": "soon"}) is None and parse_retry_after({}) is None

    server.reply(Reply({"error": "busy"}, status=503, headers={"Retry-After": "30"}))
    oracle = make(server, retry_after_max_s=60)
    oracle.close()  # a closed oracle does not sit out the 30 s
    with pytest.raises(VLMUnavailable) as info:
        oracle.propose(crop, None, [])
    assert info.value.kind == "closed" and len(server.requests) == 1
