"""The forwarder without Zenoh: dedup by object identity, the embedding rule only with a validated
threshold, and audit crops on their own budget (runtime/forward.py)."""

import threading

import numpy as np
import pytest

from a4d_edge import schema
from a4d_edge.contract import META_DEDUP_COSINE
from a4d_edge.runtime.forward import (
    HASH_MAX_PIXELS,
    Dedup,
    TokenBucket,
    UncertainForwarder,
    crop_hash,
    graph_dedup_cosine,
    identity_key,
)
from a4d_edge.runtime.status import Stats
from helpers.wait import wait_until

pytestmark = pytest.mark.lean


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def unit(rng: np.random.Generator, d: int = 16) -> np.ndarray:
    v = rng.normal(size=d).astype(np.float32)
    return v / np.linalg.norm(v)


def test_object_ids_decide_alone_even_when_embeddings_are_identical():
    clock = Clock()
    d = Dedup(window_s=10.0, threshold=0.5, clock=clock)  # an embedding rule that would merge everything
    e = np.ones(16, np.float32)
    a, b = identity_key("cam0", "obj-a", None), identity_key("cam0", "obj-b", None)
    assert d.match(e, a, "enc") is None
    d.add(e, a, "enc")
    assert d.match(e * 3, a, "enc") == "object_id"  # the same object again
    assert d.match(e, b, "enc") is None  # another object, the same embedding: kept
    assert d.match(e, identity_key("cam1", "obj-a", None), "enc") is None  # ids are per camera
    clock.t = 10.5
    assert d.match(e, a, "enc") is None  # the window expired


def test_pixel_hash_is_exact_and_bounded():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    other = img.copy()
    other[5, 7, 1] ^= 1  # one bit of one pixel
    assert crop_hash(img) == crop_hash(img.copy()) != crop_hash(other)
    assert crop_hash(img[:, :40]) != crop_hash(img[:, 40:])
    assert crop_hash(img[:30]) != crop_hash(img.reshape(30, 160, 3)[:, :80])  # same bytes count, other shape
    big = rng.integers(0, 256, (2000, 3000, 3), dtype=np.uint8)  # hashed on a grid of ≤ HASH_MAX_PIXELS
    assert len(crop_hash(big)) == 16 and crop_hash(big) == crop_hash(big.copy())
    assert identity_key("c", None, img) == identity_key("c", "", img) == ("px", crop_hash(img).hex())
    assert HASH_MAX_PIXELS < 2000 * 3000
    d = Dedup(10.0, None)
    d.add(None, identity_key("c", None, img))
    assert d.match(None, identity_key("c", None, img)) == "image_hash"
    assert d.match(None, identity_key("c", None, other)) is None


def test_embedding_rule_is_off_without_a_validated_threshold():
    rng = np.random.default_rng(1)
    e = unit(rng)
    near = e + np.float32(1e-3) * unit(rng)  # cosine ≈ 1: a collapsed embedding
    k1, k2 = ("px", "1"), ("px", "2")  # different pixels
    off = Dedup(10.0, None)  # limits.dedup_threshold unset, the graph has no a4d.dedup_cosine
    off.add(e, k1, "enc")
    assert off.match(near, k2, "enc", graph_cosine=None) is None
    assert off.match(near, k2, "enc", graph_cosine=0.99) == "embedding"  # the graph's validated threshold
    assert off.match(-e, k2, "enc", graph_cosine=0.99) is None
    assert off.match(near, k2, "other-encoder", graph_cosine=0.99) is None  # never across encoders
    assert off.match(np.ones(8, np.float32), k2, "enc", graph_cosine=0.5) is None  # another dimension: no crash
    never = Dedup(10.0, 0.0)  # limits.dedup_threshold = 0: no embedding rule, whatever the graph says
    never.add(e, k1, "enc")
    assert never.match(near, k2, "enc", graph_cosine=0.5) is None
    strict = Dedup(10.0, 0.99999999)  # an explicit threshold overrides the graph's
    strict.add(e, k1, "enc")
    assert strict.cosine(0.5) == pytest.approx(0.99999999)
    assert strict.match(near, k2, "enc", graph_cosine=0.5) is None
    assert strict.match(e, k2, "enc", graph_cosine=0.5) == "embedding"


def test_graph_threshold_parsing_never_raises():
    assert graph_dedup_cosine({META_DEDUP_COSINE: "0.985"}) == pytest.approx(0.985)
    for bad in ({}, None, {META_DEDUP_COSINE: "nan"}, {META_DEDUP_COSINE: "1.5"}, {META_DEDUP_COSINE: "0"},
                {META_DEDUP_COSINE: "high"}, {META_DEDUP_COSINE: "-0.2"}):
        assert graph_dedup_cosine(bad) is None


def meta(i: int, reason: str, oid: object = None) -> dict:
    return schema.validate(schema.UNCERTAIN, {
        "schema": schema.UNCERTAIN, "reason": reason, "robot": "r1", "camera": "cam0", "seq": i, "stamp_ns": 1,
        "object_id": oid, "detector_label": None, "box": [0, 0, 8, 8], "task": None, "names": ["a"],
        "probs": [0.5], "uncertain": [reason == "uncertain"], "embedding": [1.0, 0.0],
        "bundle": {"id": "b", "version": 1, "kind": "builtin"}, "encoder": "enc", "encoding": "jpeg"})


def crop(i: int) -> np.ndarray:
    return np.full((8, 8, 3), i % 256, np.uint8) + np.arange(8, dtype=np.uint8)[:, None, None] * (i // 256)


def forwarder(published: list, gate: threading.Event | None = None, **kw) -> UncertainForwarder:
    def publish(cam: str, jpeg: bytes, att: bytes) -> None:
        if gate is not None:
            gate.wait(10)
        published.append(att)

    args = dict(rate=0.0, burst=1000, dedup_window_s=10.0, dedup_threshold=None, queue_size=64)
    args.update(kw)
    return UncertainForwarder(publish, Stats(), **args)


def test_audit_draw_share_is_the_configured_fraction_and_seeded():
    fw = forwarder([], audit_fraction=0.2, audit_seed=11)
    n = 5000
    drawn = fw.draw_audits(range(n))
    sd = (n * 0.2 * 0.8) ** 0.5
    assert abs(len(drawn) - 0.2 * n) < 4 * sd  # binomial: fails with probability < 1e-4 for a right share
    assert drawn == forwarder([], audit_fraction=0.2, audit_seed=11).draw_audits(range(n))  # deterministic
    assert drawn != forwarder([], audit_fraction=0.2, audit_seed=12).draw_audits(range(n))
    assert forwarder([], audit_fraction=0.0, audit_seed=11).draw_audits(range(n)) == []


def test_audits_have_their_own_budget_and_identity_dedup():
    published: list = []
    clock = Clock()
    fw = forwarder(published, audit_fraction=1.0, audit_rate=2.0, audit_burst=3, dedup_threshold=0.5, queue_size=256)
    fw.audit_bucket = TokenBucket(2.0, 3, clock=clock)
    fw.bucket = TokenBucket(0.0, 40, clock=clock)
    emb = np.array([1.0, 0.0], np.float32)  # every crop the same embedding
    audit_ok = [fw.offer(crop(i), emb, meta(i, "audit", f"o{i}")) for i in range(10)]
    assert audit_ok == [True] * 3 + [False] * 7  # the burst, then rate-limited
    clock.t = 1.0  # two more tokens
    assert [fw.offer(crop(i), emb, meta(i, "audit", f"o{i}")) for i in range(10, 14)] == [True, True, False, False]
    # audits took nothing from uncertain crops: 40 of them go out, one object each
    assert all(fw.offer(crop(i), emb, meta(i, "uncertain", f"u{i}")) for i in range(40))
    assert not fw.offer(crop(99), emb, meta(99, "uncertain", "u0"))  # the same object again
    clock.t = 100.0
    fw.audit_bucket = TokenBucket(2.0, 3, clock=clock)
    assert not fw.offer(crop(0), emb, meta(0, "audit", "o0"))  # audited recently (audit_window_s)
    assert fw.offer(crop(500), emb, meta(500, "audit", None))  # no id: new pixels, no embedding rule for audits
    assert not fw.offer(crop(500), emb, meta(501, "audit", None))  # the same pixels
    fw.start()
    try:
        wait_until(lambda: len(published) == 3 + 2 + 40 + 1, 10, "every queued crop published")
    finally:
        fw.stop()
    snap = fw.stats.snapshot()["uncertain"]
    assert snap["sent"] == 40 and snap["dropped_by_cause"] == {"duplicate": 1}
    assert snap["duplicate_by"] == {"object_id": 1}
    a = snap["audit"]
    assert a["sent"] == 6 and a["dropped_by_cause"] == {"rate_limited": 9, "duplicate": 2}
    assert a["dropped"] == 11


def test_a_crop_dropped_for_its_budget_is_not_remembered():
    clock = Clock()
    fw = forwarder([], rate=0.0, burst=1)
    fw.bucket = TokenBucket(1.0, 1, clock=clock)
    emb = np.array([1.0, 0.0], np.float32)
    assert fw.offer(crop(1), emb, meta(1, "uncertain", "a"))
    assert not fw.offer(crop(2), emb, meta(2, "uncertain", "b"))  # rate-limited, not sent
    clock.t = 1.0
    assert fw.offer(crop(2), emb, meta(3, "uncertain", "b"))  # so not a duplicate later
    assert fw.stats.snapshot()["uncertain"]["dropped_by_cause"] == {"rate_limited": 1}


def test_audits_never_fill_more_than_half_the_queue():
    published: list = []
    gate = threading.Event()  # the publisher blocks: nothing leaves the queue
    fw = forwarder(published, gate, queue_size=8, audit_fraction=1.0, audit_rate=0.0, audit_burst=100)
    emb = np.array([1.0, 0.0], np.float32)
    fw.start()
    try:
        audits = [fw.offer(crop(i), emb, meta(i, "audit", f"a{i}")) for i in range(20)]
        # the worker may hold one item taken from the queue: audits get 4 slots (+1 in flight)
        assert sum(audits) in (4, 5)
        unc = [fw.offer(crop(100 + i), emb, meta(100 + i, "uncertain", f"u{i}")) for i in range(8)]
        assert sum(unc) >= 4  # room left for uncertain crops
        snap = fw.stats.snapshot()["uncertain"]
        assert snap["audit"]["dropped_by_cause"]["queue_full"] == 20 - sum(audits)
    finally:
        gate.set()
        fw.stop()


def test_config_keys_defaults_and_checks():
    from a4d_edge.config import load_config
    from a4d_edge.errors import ConfigError
    from a4d_edge.runtime.config import RuntimeConfig
    from helpers.toy import TESTS

    lim = load_config(RuntimeConfig, None).limits
    assert lim.dedup_threshold is None and lim.audit_fraction == 0.02 and lim.audit_seed is None
    example = load_config(RuntimeConfig, TESTS.parent / "configs" / "runtime.example.toml").limits
    for k in ("dedup_threshold", "audit_fraction", "audit_rate", "audit_burst", "audit_window_s", "audit_seed"):
        assert getattr(example, k) == getattr(lim, k), k  # the example says the defaults
    assert load_config(RuntimeConfig, None, ["limits.dedup_threshold=0", "limits.audit_seed=3"]).limits.audit_seed == 3
    for bad in ("limits.audit_fraction=1.5", "limits.dedup_threshold=1.2", "limits.audit_rate=-1",
                "limits.audit_burst=-2", "limits.dedup_threshold=-0.1"):
        with pytest.raises(ConfigError):
            load_config(RuntimeConfig, None, [bad])
