"""A VLM oracle over any OpenAI-compatible ``/chat/completions`` server, standard library only.

Why standard library: the discovery peer may run next to the robot's lean install, and a
POST with a JSON body needs no client package (no ``openai``, no ``requests``).

What a call does: render the versioned template (:mod:`a4d_edge.discovery.prompts`),
attach the crop as a ``data:`` URL, ask for JSON mode, parse ``choices[0].message.content``
as one JSON object and check it. Failures split the way :mod:`.base` wants them:

- transient — timeout, connection error, HTTP 408/429/5xx: retried with bounded
  exponential backoff and jitter (429/503 honour ``Retry-After`` up to
  ``retry_after_max_s``; a longer wait gives up at once), then :class:`VLMUnavailable`.
  An hourly budget that is spent gives :class:`VLMUnavailable` without sending anything.
- unusable reply — not JSON, cut off (``finish_reason == "length"`` or JSON ending early),
  no choices, missing base names or label fields: retried at once up to ``max_retries``,
  then :class:`VLMCannotAnswer` carrying the raw reply (``.raw``) for the store.
- any other HTTP 4xx (bad key, unknown model, too large): :class:`VLMCannotAnswer` at once.

``max_retries`` counts retries after the first attempt, shared by both kinds; every
attempt is one request against the hourly budget.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import email.utils
import http.client
import ipaddress
import json
import logging
import math
import os
import random
import socket
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

from a4d_edge.errors import ConfigError
from a4d_edge.ratelog import RateLimitedLog
from a4d_edge.vocabulary import BASE_AFFORDANCES, antonym_of, check_name

from ..prompts import PromptTemplate, RenderedPrompt, load_template, render
from .base import CONFIDENCES, Crop, Label, OracleCannotAnswer, OracleUnavailable, Proposal, Usage, gate

log = logging.getLogger("a4d_edge.discovery.vlm")

T = TypeVar("T")

DETAIL_FIELDS = ("main_object", "definition", "evidence_for", "evidence_against")
IMAGE_DETAILS = ("auto", "low", "high", "")
_RAW_LIMIT = 20000  # characters of a bad reply kept on the exception (the store records it)


@dataclass
class VLMConfig:
    """How to reach the VLM and how hard to try.

    ``api_key_env`` names the environment variable holding the key (the key itself never
    goes in a config file). A missing or empty variable is accepted only when
    ``base_url`` is a loopback server (localhost, 127.0.0.0/8, ::1) — e.g. a local
    vLLM/llama.cpp/Ollama server; for any other host the oracle refuses to start.
    ``hourly_budget`` / ``hourly_token_budget`` cap requests / tokens (in + out) in any
    sliding hour; 0 means no cap. ``temperature = None`` leaves it out of the request
    (some reasoning models accept only their default).
    """

    base_url: str = "https://api.openai.com/v1"
    model: str = ""
    api_key_env: str = "OPENAI_API_KEY"
    timeout_s: float = 60.0  # per HTTP request in all: connect, send, headers and the whole body
    max_response_bytes: int = 4 << 20  # a reply body larger than this is cut off and unusable (too_large)
    max_tokens_per_request: int = 1_000_000  # usage figures are clamped to 0..this (a server cannot spend budget)
    max_retries: int = 3
    backoff_s: float = 1.0  # first backoff; doubles per retry, jittered, capped by backoff_max_s
    backoff_max_s: float = 30.0
    retry_after_max_s: float = 60.0  # longest Retry-After honoured; longer → unavailable now
    max_concurrency: int = 4
    hourly_budget: int = 600
    hourly_token_budget: int = 0
    temperature: float | None = 0.0
    max_tokens: int = 800
    image_detail: str = "auto"  # "auto" | "low" | "high" | "" (leave out)
    propose_template: str = "propose"  # packaged template name, or a .toml path
    label_template: str = "label"
    price_in_per_mtok: float = 0.0  # cost per million prompt tokens, recorded in Usage.cost
    price_out_per_mtok: float = 0.0

    def __post_init__(self) -> None:
        url = urllib.parse.urlsplit(self.base_url)
        if url.scheme not in ("http", "https") or not url.hostname:
            raise ConfigError(f"vlm.base_url must be an http(s) URL, got {self.base_url!r}")
        checks = [
            ("timeout_s", self.timeout_s > 0),
            ("max_retries", 0 <= self.max_retries <= 20),
            ("backoff_s", self.backoff_s >= 0),
            ("backoff_max_s", self.backoff_max_s >= self.backoff_s),
            ("retry_after_max_s", self.retry_after_max_s >= 0),
            ("max_concurrency", self.max_concurrency >= 1),
            ("hourly_budget", self.hourly_budget >= 0),
            ("hourly_token_budget", self.hourly_token_budget >= 0),
            ("max_tokens", self.max_tokens >= 1),
            ("max_response_bytes", self.max_response_bytes >= 1024),
            ("max_tokens_per_request", self.max_tokens_per_request >= 1),
            ("price_in_per_mtok", self.price_in_per_mtok >= 0),
            ("price_out_per_mtok", self.price_out_per_mtok >= 0),
        ]
        for key, ok in checks:
            if not ok:
                raise ConfigError(f"vlm.{key} is out of range: {getattr(self, key)!r}")
        if self.temperature is not None and not 0 <= self.temperature <= 2:
            raise ConfigError(f"vlm.temperature must be in [0, 2], got {self.temperature!r}")
        if self.image_detail not in IMAGE_DETAILS:
            raise ConfigError(f"vlm.image_detail must be one of {IMAGE_DETAILS}, got {self.image_detail!r}")

    @property
    def is_local(self) -> bool:
        return is_loopback_url(self.base_url)


def is_loopback_url(url: str) -> bool:
    host = urllib.parse.urlsplit(url).hostname or ""
    if host == "localhost" or host.endswith(".localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class VLMUnavailable(OracleUnavailable):
    """Try again later; ``kind`` says why (timeout, connection, http_429, http_5xx, bad_response, budget)."""

    def __init__(self, kind: str, detail: str, retry_after_s: float | None = None):
        super().__init__(f"vlm {kind}: {detail}")
        self.kind = kind
        self.detail = detail
        self.retry_after_s = retry_after_s


class VLMCannotAnswer(OracleCannotAnswer):
    """The VLM gave no usable answer; ``raw`` is its last reply (content or HTTP body)."""

    def __init__(self, kind: str, detail: str, raw: str | None = None, usage: Usage | None = None):
        super().__init__(f"vlm {kind}: {detail}")
        self.kind = kind
        self.detail = detail
        self.raw = raw
        self.usage = usage or Usage()


# ----------------------------------------------------------------------------- internal failures


class _Transient(Exception):
    def __init__(self, kind: str, detail: str, retry_after: float | None = None):
        super().__init__(detail)
        self.kind, self.detail, self.retry_after = kind, detail, retry_after


class _BadReply(Exception):
    def __init__(self, kind: str, detail: str, raw: str | None):
        super().__init__(detail)
        self.kind, self.detail, self.raw = kind, detail, raw
        self.tokens = (0, 0)  # what the unusable reply still cost, when the server said


class _Final(Exception):
    def __init__(self, kind: str, detail: str, raw: str | None):
        super().__init__(detail)
        self.kind, self.detail, self.raw = kind, detail, raw


# ----------------------------------------------------------------------------- reply checks


def as_bit(value: Any) -> int | None:
    """0/1 from a bool, the ints 0/1 or the strings "0"/"1"; None for anything else."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value if value in (0, 1) else None
    if isinstance(value, str) and value.strip() in ("0", "1"):
        return int(value.strip())
    return None


def _ends_open(text: str) -> bool:
    """True when the text stops inside a string or with brackets still open: a cut reply."""
    depth, in_string, escaped = 0, False, False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "{[":
            depth += 1
        elif ch in "}]":
            depth -= 1
    return in_string or depth > 0


def parse_json_object(content: str, finish_reason: str | None = None) -> dict:
    """The reply's one JSON object; a ```json fence around it is tolerated (local servers add it)."""
    if finish_reason == "length":
        raise _BadReply("truncated", "the reply hit max_tokens (finish_reason 'length')", content)
    text = content.strip()
    if text.startswith("```"):
        text = text.strip("`").strip()
        if text[:4].lower() == "json":
            text = text[4:]
        text = text.strip()
    if not text:
        raise _BadReply("empty", "the reply's content is empty", content)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        if text[0] not in "{[":
            raise _BadReply("not_json", "the reply is not JSON", content) from None
        if e.pos >= len(text) or _ends_open(text):
            raise _BadReply("truncated", "the JSON reply ends early", content) from None
        raise _BadReply("malformed_json", f"the JSON reply does not parse: {e.msg} at {e.pos}", content) from None
    if not isinstance(obj, dict):
        raise _BadReply("malformed", f"the reply is JSON but not an object ({type(obj).__name__})", content)
    return obj


def check_proposal(obj: Mapping[str, Any], required: Sequence[str], raw: str | None = None
                   ) -> tuple[dict[str, int], dict[str, Any]]:
    """(affordances, dropped): every required name 0/1, extras kept as given if 0/1, others dropped."""
    missing = [n for n in required if n not in obj]
    bad = {n: obj[n] for n in required if n in obj and as_bit(obj[n]) is None}
    if missing or bad:
        parts = ([f"missing base names {missing}"] if missing else []) + ([f"non-0/1 base values {bad}"] if bad else [])
        raise _BadReply("malformed", "; ".join(parts), raw)
    affordances: dict[str, int] = {}
    dropped: dict[str, Any] = {}
    for key, value in [(n, obj[n]) for n in required] + [(k, v) for k, v in obj.items() if k not in required]:
        bit = as_bit(value)
        if bit is None:
            dropped[key] = value
        else:
            affordances[key] = bit
    return affordances, dropped


def check_label(obj: Mapping[str, Any], raw: str | None = None) -> tuple[int, str, str, dict[str, Any]]:
    """(raw_value, confidence, evidence, details); missing label/confidence is malformed, the rest is noted."""
    raw_value = as_bit(obj.get("label"))
    if raw_value is None:
        raise _BadReply("malformed", f"label must be 0 or 1, got {obj.get('label', '<missing>')!r}", raw)
    conf = obj.get("confidence")
    conf = conf.strip().lower() if isinstance(conf, str) else conf
    if conf not in CONFIDENCES:
        raise _BadReply("malformed", f"confidence must be one of {CONFIDENCES}, got "
                        f"{obj.get('confidence', '<missing>')!r}", raw)
    evidence = obj.get("evidence", "")
    evidence = evidence if isinstance(evidence, str) else json.dumps(evidence)
    details: dict[str, Any] = {f: obj[f] for f in DETAIL_FIELDS if f in obj}
    missing = [f for f in (*DETAIL_FIELDS, "evidence") if f not in obj]
    if missing:
        details["missing"] = missing
    return raw_value, str(conf), evidence, details


def image_data_url(jpeg: bytes) -> str:
    if jpeg[:3] == b"\xff\xd8\xff":
        mime = "image/jpeg"
    elif jpeg[:8] == b"\x89PNG\r\n\x1a\n":
        mime = "image/png"
    else:
        raise VLMCannotAnswer("bad_crop", "the crop is neither JPEG nor PNG")
    return f"data:{mime};base64,{base64.b64encode(jpeg).decode('ascii')}"


def parse_retry_after(headers: Mapping[str, str] | Any) -> float | None:
    """Seconds to wait from ``retry-after-ms`` or ``Retry-After`` (seconds or an HTTP date)."""
    if headers is None:
        return None
    ms = headers.get("retry-after-ms")
    if ms:
        try:
            return max(0.0, float(ms) / 1000.0)
        except ValueError:
            pass
    value = headers.get("Retry-After")
    if not value:
        return None
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


# ----------------------------------------------------------------------------- plumbing


class _Deadline:
    """The whole of one HTTP request within ``timeout_s``: at the deadline its socket is shut down.

    urllib's timeout is per socket operation, so a server dripping a byte every second holds
    a request as long as it likes; this timer ends it (the read then fails and ``fired`` says why).
    """

    def __init__(self, seconds: float):
        self.at = time.monotonic() + seconds
        self.fired = False
        self._timer: threading.Timer | None = None
        self._lock = threading.Lock()
        self._done = False

    def remaining(self) -> float:
        return max(0.001, self.at - time.monotonic())

    def arm(self, sock: Any) -> None:
        def fire() -> None:
            with self._lock:
                if self._done:
                    return
                self.fired = True
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)

        with self._lock:
            if self._done:
                return
            self._timer = threading.Timer(self.remaining(), fire)
            self._timer.daemon = True
            self._timer.start()

    def cancel(self) -> None:
        with self._lock:
            self._done = True
            if self._timer is not None:
                self._timer.cancel()


def _deadline_connection(base: type, deadline: _Deadline) -> Callable[..., Any]:
    class Conn(base):
        def connect(self) -> None:
            super().connect()
            deadline.arm(self.sock)

    return Conn


class _DeadlineHTTPHandler(urllib.request.HTTPHandler):
    def http_open(self, req: Any) -> Any:
        return self.do_open(_deadline_connection(http.client.HTTPConnection, req.a4d_deadline), req)


class _DeadlineHTTPSHandler(urllib.request.HTTPSHandler):
    def https_open(self, req: Any) -> Any:
        kw: dict[str, Any] = {"context": getattr(self, "_context", None)}
        if hasattr(self, "_check_hostname"):  # Python < 3.12
            kw["check_hostname"] = self._check_hostname
        return self.do_open(_deadline_connection(http.client.HTTPSConnection, req.a4d_deadline), req, **kw)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    """A redirect would resend the key elsewhere and turn the POST into a GET: refuse it."""

    def redirect_request(self, req, fp, code, msg, headers, newurl):  # noqa: D401
        return None


class _HourlyBudget:
    """Sliding one-hour windows of requests and tokens; 0 = unlimited."""

    def __init__(self, max_requests: int, max_tokens: int, clock: Callable[[], float]):
        self.max_requests, self.max_tokens, self.clock = max_requests, max_tokens, clock
        self._requests: collections.deque[float] = collections.deque()
        self._tokens: collections.deque[tuple[float, int]] = collections.deque()
        self._token_sum = 0
        self._lock = threading.Lock()

    def _prune(self, now: float) -> None:
        while self._requests and now - self._requests[0] >= 3600.0:
            self._requests.popleft()
        while self._tokens and now - self._tokens[0][0] >= 3600.0:
            self._token_sum -= self._tokens.popleft()[1]

    def reserve(self) -> None:
        """Count one request, or raise VLMUnavailable when a cap is reached."""
        with self._lock:
            now = self.clock()
            self._prune(now)
            if self.max_requests and len(self._requests) >= self.max_requests:
                wait = 3600.0 - (now - self._requests[0])
                raise VLMUnavailable("budget", f"{self.max_requests} requests per hour spent", retry_after_s=wait)
            if self.max_tokens and self._token_sum >= self.max_tokens:
                wait = 3600.0 - (now - self._tokens[0][0])
                raise VLMUnavailable("budget", f"{self.max_tokens} tokens per hour spent", retry_after_s=wait)
            self._requests.append(now)

    def add_tokens(self, n: int) -> None:
        if n <= 0:
            return
        with self._lock:
            self._tokens.append((self.clock(), n))
            self._token_sum += n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            self._prune(self.clock())
            return {"requests_last_hour": len(self._requests), "tokens_last_hour": self._token_sum,
                    "hourly_budget": self.max_requests, "hourly_token_budget": self.max_tokens}


def _percentile(sorted_values: list[float], p: float) -> float:
    if not sorted_values:
        return 0.0
    k = max(0, math.ceil(p * len(sorted_values)) - 1)
    return sorted_values[k]


@dataclass
class _Reply:
    content: str
    tokens_in: int
    tokens_out: int
    finish_reason: str | None


@dataclass
class _Stats:
    requests: int = 0
    answers: int = 0
    retries: int = 0
    tokens_in: int = 0
    tokens_out: int = 0
    cost: float = 0.0
    in_flight: int = 0
    max_in_flight: int = 0
    dropped_extras: int = 0
    usage_clamped: int = 0  # usage figures outside 0..max_tokens_per_request, clamped
    failures: collections.Counter = field(default_factory=collections.Counter)
    outcomes: collections.Counter = field(default_factory=collections.Counter)
    latencies: collections.deque = field(default_factory=lambda: collections.deque(maxlen=2048))


# ----------------------------------------------------------------------------- the oracle


class VLMOracle:
    """``propose``/``label`` through a chat-completions server; safe to call from several threads."""

    def __init__(self, cfg: VLMConfig, known_extras: Sequence[str] = (), *,
                 antonyms: Mapping[str, str] | None = None, definitions: Mapping[str, str] | None = None,
                 propose_template: PromptTemplate | None = None, label_template: PromptTemplate | None = None,
                 clock: Callable[[], float] = time.monotonic):
        if not cfg.model:
            raise ConfigError("vlm.model is empty: name the model the server serves (e.g. --set vlm.model=...)")
        self.cfg = cfg
        self.name = f"vlm:{cfg.model}"
        self.known_extras = [check_name(n) for n in known_extras if n not in BASE_AFFORDANCES]
        self.propose_template = propose_template or load_template(cfg.propose_template)
        self.label_template = label_template or load_template(cfg.label_template)
        self._antonyms = dict(antonyms or {})
        self._definitions = {**self.label_template.tables.get("definitions", {}), **(definitions or {})}
        self._url = cfg.base_url.rstrip("/") + "/chat/completions"
        self._headers = {"Content-Type": "application/json", "Accept": "application/json",
                         "User-Agent": "a4d-edge-discovery"}
        key = os.environ.get(cfg.api_key_env, "") if cfg.api_key_env else ""
        if key:
            self._headers["Authorization"] = f"Bearer {key}"
            if urllib.parse.urlsplit(cfg.base_url).scheme == "http" and not cfg.is_local:
                log.warning("the API key would be sent in clear text to %s (http, not https)", cfg.base_url)
        elif not cfg.is_local:
            where = (f"environment variable {cfg.api_key_env} is not set" if cfg.api_key_env
                     else "vlm.api_key_env is empty")
            raise ConfigError(f"{where}: a key is required for {cfg.base_url} "
                              "(only a loopback server may go without one)")
        else:
            log.info("no API key (%s unset): sending no Authorization header to the local server %s",
                     cfg.api_key_env or "api_key_env empty", cfg.base_url)
        handlers: list[urllib.request.BaseHandler] = [_NoRedirect(), _DeadlineHTTPHandler(), _DeadlineHTTPSHandler()]
        if cfg.is_local:
            handlers.append(urllib.request.ProxyHandler({}))  # never send loopback traffic through a proxy
        self._opener = urllib.request.build_opener(*handlers)
        self._slots = threading.BoundedSemaphore(cfg.max_concurrency)
        self.concurrency = cfg.max_concurrency  # requests it serves at once: the peer runs as many labellers
        self._budget = _HourlyBudget(cfg.hourly_budget, cfg.hourly_token_budget, clock)
        self._stats = _Stats()
        self._lock = threading.Lock()
        self._log = RateLimitedLog(log)
        self._closing = threading.Event()
        self._rng = random.Random()

    # ------------------------------------------------------------------ public

    def propose(self, crop: Crop, task: str | None, known: Sequence[str] = ()) -> Proposal:
        """Ask for every base name plus known and new extras, each 0/1, for this crop and task."""
        context = (task if task is not None else crop.task) or ""
        prompt = render(self.propose_template, task=context.strip() or None, required=list(BASE_AFFORDANCES),
                        known_extras=self._extras(known))

        def check(obj: dict, raw: str) -> tuple[dict[str, int], dict[str, Any]]:
            return check_proposal(obj, BASE_AFFORDANCES, raw)

        (affordances, dropped), raw, usage = self._ask(prompt, crop, check)
        if dropped:
            with self._lock:
                self._stats.dropped_extras += len(dropped)
            log.debug("%s: dropped extra keys without a 0/1 value: %s", self.name, dropped)
        return Proposal(affordances=affordances, oracle=self.name, raw=raw, usage=usage, template=prompt.ref)

    def label(self, crop: Crop, affordance: str) -> Label:
        """Ask for one affordance's reasoned label; the confidence gate turns low into 0."""
        try:
            check_name(affordance)
        except ValueError as e:
            raise VLMCannotAnswer("bad_name", str(e)) from None
        prompt = render(self.label_template, affordance=affordance,
                        antonym=self._antonyms.get(affordance) or antonym_of(affordance),
                        definition=self._definitions.get(affordance))

        def check(obj: dict, raw: str) -> tuple[int, str, str, dict[str, Any]]:
            return check_label(obj, raw)

        (raw_value, confidence, evidence, details), raw, usage = self._ask(prompt, crop, check)
        return Label(affordance=affordance, value=gate(raw_value, confidence), confidence=confidence,
                     oracle=self.name, evidence=evidence, raw_value=raw_value, details=details, raw=raw,
                     usage=usage, template=prompt.ref)

    def stats(self) -> dict[str, Any]:
        """Counters since start: requests, retries, failures by kind, tokens, latency p50/p95, budget."""
        with self._lock:
            s = self._stats
            lat = sorted(s.latencies)
            out = {"oracle": self.name, "requests": s.requests, "answers": s.answers, "retries": s.retries,
                   "failures": dict(s.failures), "outcomes": dict(s.outcomes), "tokens_in": s.tokens_in,
                   "tokens_out": s.tokens_out, "cost": s.cost, "dropped_extras": s.dropped_extras,
                   "usage_clamped": s.usage_clamped,
                   "latency_p50_s": _percentile(lat, 0.50), "latency_p95_s": _percentile(lat, 0.95),
                   "in_flight": s.in_flight, "max_in_flight": s.max_in_flight}
        out["budget"] = self._budget.snapshot()
        return out

    def close(self) -> None:
        """Stop waiting in backoffs: pending calls fail fast with VLMUnavailable."""
        self._closing.set()

    # ------------------------------------------------------------------ internals

    def _extras(self, known: Sequence[str]) -> list[str]:
        out: list[str] = []
        for n in (*self.known_extras, *known):
            if n not in BASE_AFFORDANCES and n not in out:
                out.append(n)
        return out

    def _payload(self, prompt: RenderedPrompt, image_url: str) -> bytes:
        image: dict[str, Any] = {"url": image_url}
        if self.cfg.image_detail:
            image["detail"] = self.cfg.image_detail
        body: dict[str, Any] = {
            "model": self.cfg.model,
            "messages": [
                {"role": "system", "content": prompt.system},
                {"role": "user", "content": [{"type": "text", "text": prompt.user},
                                             {"type": "image_url", "image_url": image}]},
            ],
            "response_format": {"type": "json_object"},
            "max_tokens": self.cfg.max_tokens,
        }
        if self.cfg.temperature is not None:
            body["temperature"] = self.cfg.temperature
        return json.dumps(body).encode("utf-8")

    def _fail(self, kind: str, msg: str) -> None:
        with self._lock:
            self._stats.failures[kind] += 1
        self._log.warn(kind, f"{self.name}: {msg}")

    def _outcome(self, what: str) -> None:
        with self._lock:
            self._stats.outcomes[what] += 1

    def _backoff(self, retry: int) -> float:
        base = min(self.cfg.backoff_max_s, self.cfg.backoff_s * (2 ** retry))
        return base * self._rng.uniform(0.5, 1.0)

    def _ask(self, prompt: RenderedPrompt, crop: Crop, check: Callable[[dict, str], T]) -> tuple[T, str, Usage]:
        """One answer: attempts with retries; returns (checked value, raw content, usage)."""
        if not crop.jpeg:
            raise VLMCannotAnswer("bad_crop", "the crop has no image bytes")
        body = self._payload(prompt, image_data_url(crop.jpeg))
        start = time.monotonic()
        tokens_in = tokens_out = attempts = 0
        last_bad: _BadReply | None = None
        last_transient: _Transient | None = None

        def usage() -> Usage:
            cost = (tokens_in * self.cfg.price_in_per_mtok + tokens_out * self.cfg.price_out_per_mtok) / 1e6
            return Usage(latency_s=time.monotonic() - start, tokens_in=tokens_in, tokens_out=tokens_out,
                         cost=cost, attempts=attempts)

        for attempt in range(self.cfg.max_retries + 1):
            if attempt:
                with self._lock:
                    self._stats.retries += 1
                if last_transient is not None:
                    delay = (last_transient.retry_after if last_transient.retry_after is not None
                             else self._backoff(attempt - 1))
                    if self._closing.wait(delay):
                        self._outcome("unavailable")
                        raise VLMUnavailable("closed", "the oracle was closed while backing off")
            try:
                self._budget.reserve()
            except VLMUnavailable as e:
                self._fail("budget", str(e))
                self._outcome("unavailable")
                raise
            attempts += 1
            last_bad = last_transient = None
            try:
                reply = self._exchange(body)
                tokens_in += reply.tokens_in
                tokens_out += reply.tokens_out
                obj = parse_json_object(reply.content, reply.finish_reason)
                value = check(obj, reply.content)
            except _Transient as e:
                self._fail(e.kind, e.detail)
                if e.retry_after is not None and e.retry_after > self.cfg.retry_after_max_s:
                    self._outcome("unavailable")
                    raise VLMUnavailable(e.kind, f"{e.detail}; server asks to wait {e.retry_after:.0f} s",
                                         retry_after_s=e.retry_after) from None
                last_transient = e
                continue
            except _BadReply as e:
                tokens_in += e.tokens[0]
                tokens_out += e.tokens[1]
                self._fail(e.kind, e.detail)
                last_bad = e
                continue
            except _Final as e:
                self._fail(e.kind, e.detail)
                self._outcome("cannot_answer")
                raise VLMCannotAnswer(e.kind, e.detail, e.raw, usage()) from None
            with self._lock:
                self._stats.answers += 1
            self._outcome("ok")
            return value, reply.content, usage()
        if last_transient is not None:
            self._outcome("unavailable")
            raise VLMUnavailable(last_transient.kind, f"{last_transient.detail} (after {attempts} attempts)",
                                 retry_after_s=last_transient.retry_after)
        self._outcome("cannot_answer")
        # every pass of the loop returns, raises or sets last_transient / last_bad
        kind, detail = (last_bad.kind, last_bad.detail) if last_bad else ("malformed", "no usable reply")
        raw = last_bad.raw[:_RAW_LIMIT] if last_bad is not None and last_bad.raw is not None else None
        raise VLMCannotAnswer(kind, f"{detail} (after {attempts} attempts)", raw, usage())

    def _exchange(self, body: bytes) -> _Reply:
        """One HTTP request under the concurrency limit; classifies every failure."""
        req = urllib.request.Request(self._url, data=body, headers=self._headers, method="POST")
        deadline = _Deadline(self.cfg.timeout_s)  # counted from here, not per socket read
        req.a4d_deadline = deadline  # type: ignore[attr-defined]
        cap = self.cfg.max_response_bytes
        with self._slots:
            with self._lock:
                self._stats.requests += 1
                self._stats.in_flight += 1
                self._stats.max_in_flight = max(self._stats.max_in_flight, self._stats.in_flight)
            t0 = time.monotonic()
            timed_out = _Transient("timeout", f"no complete answer within {self.cfg.timeout_s} s")
            try:
                with self._opener.open(req, timeout=deadline.remaining()) as resp:
                    data = resp.read(cap + 1)
                if deadline.fired:
                    raise timed_out
            except urllib.error.HTTPError as e:
                self._record_latency(time.monotonic() - t0)
                self._http_error(e)
            except TimeoutError:
                raise timed_out from None
            except urllib.error.URLError as e:
                if isinstance(e.reason, TimeoutError) or deadline.fired:
                    raise timed_out from None
                raise _Transient("connection", f"cannot reach {self._url}: {e.reason}") from None
            except (http.client.HTTPException, OSError) as e:
                if deadline.fired:
                    raise timed_out from None
                raise _Transient("connection", f"connection to {self._url} failed: {e!r}") from None
            except (ValueError, AttributeError):  # an SSL socket shut down under a read (the deadline)
                if deadline.fired:
                    raise timed_out from None
                raise
            finally:
                deadline.cancel()
                with self._lock:
                    self._stats.in_flight -= 1
        if len(data) > cap:
            self._record_latency(time.monotonic() - t0)
            raise _BadReply("too_large", f"the reply is over vlm.max_response_bytes ({cap} bytes); not read further",
                            None)
        self._record_latency(time.monotonic() - t0)
        return self._completion(data)

    def _record_latency(self, seconds: float) -> None:
        with self._lock:
            self._stats.latencies.append(seconds)

    def _http_error(self, e: urllib.error.HTTPError) -> None:
        try:
            text = e.read(_RAW_LIMIT).decode("utf-8", "replace")
        except (OSError, http.client.HTTPException):
            text = ""
        finally:
            e.close()
        code = e.code
        if code == 429:
            raise _Transient("http_429", "rate limited (HTTP 429)", parse_retry_after(e.headers))
        if code >= 500 or code == 408:
            kind = "http_5xx" if code >= 500 else "http_408"
            raise _Transient(kind, f"server error HTTP {code}", parse_retry_after(e.headers))
        raise _Final("http_4xx" if 400 <= code < 500 else "http_other", f"HTTP {code}: {text[:300]}", text)

    def _completion(self, data: bytes) -> _Reply:
        text = data.decode("utf-8", "replace")
        # A 200 whose body is not a chat-completions object is the server's (or a proxy's) fault,
        # not the model's answer: transient, so the peer backs off and asks again later.
        try:
            doc = json.loads(text)
        except json.JSONDecodeError:
            raise _Transient("bad_response", f"the server's response body is not JSON: {text[:80]!r}") from None
        if not isinstance(doc, dict):
            raise _Transient("bad_response", "the server's response is not a JSON object")
        raw_usage = doc.get("usage")
        usage: dict[str, Any] = raw_usage if isinstance(raw_usage, dict) else {}
        tin, tout = self._tokens(usage.get("prompt_tokens", 0)), self._tokens(usage.get("completion_tokens", 0))
        with self._lock:
            self._stats.tokens_in += tin
            self._stats.tokens_out += tout
            self._stats.cost += (tin * self.cfg.price_in_per_mtok + tout * self.cfg.price_out_per_mtok) / 1e6
        self._budget.add_tokens(tin + tout)
        try:
            return self._message(doc, text, tin, tout)
        except _BadReply as e:
            e.tokens = (tin, tout)
            raise

    def _tokens(self, v: Any) -> int:
        """A usage figure from the server, clamped to 0..max_tokens_per_request (counted when clamped).

        The server's word is not trusted: negative figures would refill the hourly token budget,
        and 10**30 would overflow the store's 64-bit column and leave the call uncounted.
        """
        if isinstance(v, bool) or not isinstance(v, int):
            return 0
        top = self.cfg.max_tokens_per_request
        if 0 <= v <= top:
            return v
        with self._lock:
            self._stats.usage_clamped += 1
        return 0 if v < 0 else top

    def _message(self, doc: dict[str, Any], text: str, tin: int, tout: int) -> _Reply:
        choices = doc.get("choices")
        if not isinstance(choices, list) or not choices or not isinstance(choices[0], dict):
            raise _BadReply("empty", "the response has no choices", text[:_RAW_LIMIT])
        choice = choices[0]
        raw_message = choice.get("message")
        message: dict[str, Any] = raw_message if isinstance(raw_message, dict) else {}
        content = message.get("content")
        if isinstance(content, list):  # some servers return content parts
            content = "".join(p.get("text", "") for p in content if isinstance(p, dict))
        if not isinstance(content, str) or not content.strip():
            refusal = message.get("refusal")
            if isinstance(refusal, str) and refusal:
                raise _BadReply("refused", f"the model refused: {refusal[:200]}", refusal)
            if choice.get("finish_reason") == "length":
                raise _BadReply("truncated", "the reply hit max_tokens before any content", text[:_RAW_LIMIT])
            raise _BadReply("empty", "the reply has no content", text[:_RAW_LIMIT])
        finish = choice.get("finish_reason")
        return _Reply(content=content, tokens_in=tin, tokens_out=tout,
                      finish_reason=finish if isinstance(finish, str) else None)
