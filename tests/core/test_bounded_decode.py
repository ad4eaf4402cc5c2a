"""The one bounded decode (a4d_edge/bounded_decode.py) every image from outside goes through.

A JPEG bomb — a few hundred bytes whose frame header declares 20000×20000 — is refused from
its header without a pixel decoded; the runtime's intake and the discovery peer's use this
very function (not a copy), and it imports nothing of the workstation stack.
"""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from a4d_edge import bounded_decode as bd
from a4d_edge.errors import InputRejected
from a4d_edge.preprocess import read_header
from a4d_edge.reliability.inputs import jpeg_declaring
from a4d_edge.runtime import intake


def _jpeg(w: int = 48, h: int = 40, seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


@pytest.fixture
def no_decode(monkeypatch):
    """Any pixel decode fails the test: a refusal must come from the header alone."""
    def refuse(*a, **k):
        raise AssertionError("cv2.imdecode was called")
    monkeypatch.setattr(cv2, "imdecode", refuse)


@pytest.mark.parametrize(("w", "h", "kind"), [(20000, 20000, "too_many_pixels"), (65500, 65500, "too_many_pixels"),
                                              (30000, 30000, "too_many_pixels"), (8000, 16, "bad_aspect_ratio")])
def test_a_jpeg_bomb_is_refused_from_its_header(no_decode, w, h, kind):
    bomb = jpeg_declaring(w, h)
    assert len(bomb) < 1000 and (read_header(bomb).width, read_header(bomb).height) == (w, h)
    with pytest.raises(InputRejected) as e:
        bd.decode_bounded(bomb, "jpeg")
    assert e.value.kind == kind
    assert kind in bd.SIZE_KINDS


def test_side_limit_and_payload_limit_before_any_decode(no_decode):
    lim = bd.ImageLimits(max_side=1000, max_payload_bytes=10_000)
    with pytest.raises(InputRejected, match="side_too_long") as e:
        bd.decode_bounded(jpeg_declaring(1001, 200), "jpeg", lim)
    assert e.value.kind == "side_too_long"
    with pytest.raises(InputRejected) as e:
        bd.decode_bounded(b"\xff\xd8\xff" + bytes(10_000), "jpeg", lim)
    assert e.value.kind == "payload_too_large"


def test_the_declared_format_is_enforced(no_decode):
    png = cv2.imencode(".png", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    for data, enc in ((png, "jpeg"), (_jpeg(), "png"), (b"BM" + bytes(100), "jpeg"), (_jpeg(), "webp")):
        with pytest.raises(InputRejected) as e:
            bd.decode_bounded(data, enc)
        assert e.value.kind == "unknown_encoding", (enc, e.value)


def test_good_images_decode_and_bad_ones_are_named():
    img, scale, header = bd.decode_bounded(_jpeg(48, 40), "jpeg")
    assert img.shape == (40, 48, 3) and img.dtype == np.uint8 and scale == 1 and header.width == 48
    img, scale, _ = bd.decode_bounded(_jpeg(64, 64), "jpeg", choose_scale=lambda w, h: 2)
    assert img.shape == (32, 32, 3) and scale == 2
    img, scale, _ = bd.decode_bounded(_jpeg(64, 64), "jpeg", choose_scale=lambda w, h: bd.NOT_DECODED)
    assert img.size == 0 and scale == bd.NOT_DECODED
    truncated = _jpeg(64, 64)[:-300]
    with pytest.raises(InputRejected) as e:
        bd.decode_bounded(truncated, "jpeg")
    assert e.value.kind == "bad_image"


def test_a_decoder_warning_refuses_the_jpeg():
    import contextlib

    @contextlib.contextmanager
    def warned(source):
        yield ["Corrupt JPEG data: 12 extraneous bytes before marker 0xd9"]

    with pytest.raises(InputRejected, match="libjpeg warned") as e:
        bd.decode_bounded(_jpeg(), "jpeg", capture=warned)
    assert e.value.kind == "bad_image"


def test_the_runtime_intake_and_the_peer_share_this_decode(monkeypatch):
    assert intake.FrameLimits is bd.ImageLimits and intake.check_size is bd.check_size
    calls: list[str] = []
    real = bd.decode_bounded

    def counted(data, encoding, *a, **k):
        calls.append(encoding)
        return real(data, encoding, *a, **k)

    monkeypatch.setattr(bd, "decode_bounded", counted)
    monkeypatch.setattr(intake, "decode_bounded", counted)
    frame = intake.frame_from_sample("cam0", _jpeg(), "image/jpeg", None, intake.FrameLimits())
    assert frame.image.shape == (40, 48, 3) and calls == ["jpeg"]
    from a4d_edge.discovery.config import DiscoveryConfig
    from a4d_edge.discovery.peer import DiscoveryPeer

    peer = DiscoveryPeer.__new__(DiscoveryPeer)  # only the crop check, no store or session
    peer.cfg = DiscoveryConfig()
    peer._check_crop_image(_jpeg())
    assert calls == ["jpeg", "jpeg"]
    with pytest.raises(InputRejected) as e:
        peer._check_crop_image(jpeg_declaring(20000, 20000))
    assert e.value.kind == "too_large"


def test_importable_without_the_workstation_stack():
    code = ("import sys, a4d_edge.bounded_decode; "
            "bad = [m for m in ('torch', 'sklearn', 'pybullet', 'open_clip') if m in sys.modules]; "
            "assert not bad, bad; print('ok')")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr
