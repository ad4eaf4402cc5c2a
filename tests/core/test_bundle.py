import io
import json
import os

import numpy as np
import pytest

from a4d_edge import bundle as B
from a4d_edge.keys import SigningKey, TrustedKeys
from a4d_edge.method import AxisSet, CalibrationTables

pytestmark = pytest.mark.lean
FP = "f" * 64


def tiny_bundle(key, version=2, k=2, d=4, **kw):
    rng = np.random.default_rng(version)
    axes = AxisSet.from_text_embeddings([f"aff{i}" for i in range(k)], rng.normal(size=(k, d)), rng.normal(size=(k, d)))
    tables = CalibrationTables.from_knots([(np.array([0.2, 0.8]), np.array([0.1, 0.9]))] * k)
    return B.build(axes, tables, prompts=None, encoder_fingerprint=FP, version=version, key=key, **kw)


@pytest.fixture(scope="module")
def key():
    return SigningKey.generate("test")


@pytest.fixture(scope="module")
def trusted(key):
    return TrustedKeys([key.public])


def test_round_trip_packed_and_directory(tmp_path, key, trusted):
    b = tiny_bundle(key)
    for target in (tmp_path / "b.a4db", tmp_path / "bdir"):
        B.write(b, target)
        got = B.verify(B.read(target), trusted, expect_fingerprint=FP, expect_dim=4, active_version=1)
        assert got.version == 2 and got.names == ["aff0", "aff1"]
        np.testing.assert_array_equal(got.axes.axis_pos, b.axes.axis_pos)
        np.testing.assert_array_equal(got.tables.y, b.tables.y)


def test_every_single_byte_change_is_rejected(key, trusted):
    b = tiny_bundle(key)
    reasons = set()
    for name, data in b.files.items():
        for i in range(len(data)):
            files = dict(b.files)
            mutated = bytearray(data)
            mutated[i] ^= 0x01
            files[name] = bytes(mutated)
            with pytest.raises(B.BundleRejected) as exc:
                B.verify(files, trusted)
            reasons.add((name, exc.value.reason))
    by_file = {}
    for name, reason in reasons:
        by_file.setdefault(name, set()).add(reason)
    assert by_file["axis_pos.npy"] == {"hash_mismatch"}
    assert by_file[B.SIGNATURE] == {"bad_signature"}
    assert by_file[B.MANIFEST] <= {"bad_signature", "untrusted_key"}


def test_each_failure_has_its_own_reason(tmp_path, key, trusted):
    b = tiny_bundle(key, version=3)
    other = SigningKey.generate("attacker")
    cases = {
        "untrusted_key": lambda: B.verify(tiny_bundle(other).files, trusted),
        "fingerprint_mismatch": lambda: B.verify(b.files, trusted, expect_fingerprint="0" * 64),
        "dim_mismatch": lambda: B.verify(b.files, trusted, expect_dim=512),
        "not_newer": lambda: B.verify(b.files, trusted, active_version=3),
        "truncated": lambda: B.verify(b.pack()[:-5], trusted),
        "unsigned": lambda: B.verify({k: v for k, v in b.files.items() if k != B.SIGNATURE}, trusted),
        "malformed": lambda: B.verify(b"garbage bytes that are not a bundle", trusted),
    }
    seen = {}
    for want, call in cases.items():
        with pytest.raises(B.BundleRejected) as exc:
            call()
        assert exc.value.reason == want, (want, str(exc.value))
        seen[want] = str(exc.value)
    assert len(set(seen.values())) == len(cases)


def test_signed_rollback_is_the_only_way_back(key, trusted):
    old = tiny_bundle(key, version=2)
    with pytest.raises(B.BundleRejected, match="not_newer"):
        B.verify(old.files, trusted, active_version=5)
    rb = tiny_bundle(key, version=2, rollback=True)
    assert B.verify(rb.files, trusted, active_version=5).version == 2


def test_nan_arrays_signed_by_a_trusted_key_are_still_rejected(key, trusted):
    b = tiny_bundle(key)
    pos = np.load(io.BytesIO(b.files["axis_pos.npy"]))
    pos[0, 0] = np.nan
    files = dict(b.files)
    files["axis_pos.npy"] = B.npy_bytes(pos)
    manifest = json.loads(files[B.MANIFEST])
    manifest["files"]["axis_pos.npy"] = B.file_entry(files["axis_pos.npy"])
    files.update(B.sign_manifest(manifest, key))
    with pytest.raises(B.BundleRejected) as exc:
        B.verify(files, trusted)
    assert exc.value.reason == "bad_arrays" and "NaN" in str(exc.value)


def test_write_is_atomic_on_failure(tmp_path, key, monkeypatch):
    b = tiny_bundle(key)
    target = tmp_path / "active.a4db"
    B.write(b, target)
    before = target.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        B.write(tiny_bundle(key, version=9), target)
    monkeypatch.undo()
    assert target.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["active.a4db"]


def test_keys_save_load_and_trust_file(tmp_path):
    k = SigningKey.generate("ops")
    priv, pub = k.save(tmp_path / "ops")
    assert oct(priv.stat().st_mode & 0o777) == "0o600"
    assert SigningKey.load(priv).key_id == k.key_id
    assert k.key_id in TrustedKeys.load([pub])
    with pytest.raises(FileExistsError):
        k.save(tmp_path / "ops")
    (tmp_path / "bad.pub").write_text("ed25519 nothex\n")
    with pytest.raises(ValueError, match="bad.pub:1"):
        TrustedKeys.load([tmp_path / "bad.pub"])


def test_demo_keys_are_recognised_by_their_comment(tmp_path):
    from a4d_edge.apps.recipe import DEMO_COMMENT

    demo, real = SigningKey.generate(DEMO_COMMENT), SigningKey.generate("ops key")
    demo.save(tmp_path / "demo")
    real.save(tmp_path / "ops")
    trusted = TrustedKeys.load([tmp_path])
    assert trusted.demo_key_ids() == [demo.key_id]
    assert len(trusted) == 2
