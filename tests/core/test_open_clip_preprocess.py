"""open_clip's pixels without Pillow: the resize, the geometry, and the decisions they lead to.

An open_clip checkpoint was trained on torchvision-on-PIL preprocessing (antialiased
bicubic). OpenCV's bicubic aliases on downscaled frames, which moved embeddings enough
to flip decisions (docs/design.md §2). These tests pin ``pil_bicubic`` to Pillow and the
whole project path (preprocessing + fused graph, also the runtime's intake) to
open_clip's own transform + ``encode_image`` on noisy 640×480 frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from a4d_edge import pilresize
from a4d_edge.preprocess import PreprocessCfg, prepare

PIL = pytest.importorskip("PIL.Image")


def _two_pass_pillow(img: np.ndarray, width: int, height: int, name: str) -> np.ndarray:
    """Upstream Pillow's two-pass order (horizontal, then vertical), made explicit with two calls.

    The Pillow 13.0.0 build installed here runs the vertical pass first for some size
    pairs (not upstream's ``ImagingResample``); two one-axis calls fix the order.
    """
    f = {"bicubic": PIL.Resampling.BICUBIC, "bilinear": PIL.Resampling.BILINEAR}[name]
    im = PIL.fromarray(img)
    h = img.shape[0]
    return np.asarray(im.resize((width, h), f).resize((width, height), f))


def test_resize_is_pillows_bit_for_bit():
    rng = np.random.default_rng(0)
    sizes = [(480, 640, 224, 298), (1, 50, 224, 224), (50, 1, 7, 3), (224, 224, 224, 224), (31, 17, 11, 29),
             (9, 7, 1, 1), (300, 120, 224, 90)]
    sizes += [tuple(int(v) for v in rng.integers(1, 500, 4)) for _ in range(40)]
    for h, w, oh, ow in sizes:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        for name in pilresize.FILTERS:
            got = pilresize.resize(img, ow, oh, name)
            assert np.array_equal(got, _two_pass_pillow(img, ow, oh, name)), (name, (h, w), (oh, ow))


def test_a_kept_window_is_the_same_pixels_as_the_whole_resize():
    img = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    whole = pilresize.resize(img, 298, 224)
    assert np.array_equal(pilresize.resize(img, 298, 224, keep_cols=(37, 261), keep_rows=(5, 200)),
                          whole[5:200, 37:261])
    # and it is what this machine's Pillow gives for a camera frame in one call, too
    assert np.array_equal(whole, np.asarray(PIL.fromarray(img).resize((298, 224), PIL.Resampling.BICUBIC)))


@pytest.mark.parametrize("mode", ["shortest", "squash", "longest"])
def test_prepare_has_open_clips_geometry(mode):
    """Same output as open_clip's eval transform (before ToTensor) for camera-like frames."""
    open_clip = pytest.importorskip("open_clip")
    t = open_clip.image_transform(224, is_train=False, resize_mode=mode, interpolation="bicubic", fill_color=9)
    geometry = t.transforms[:-3]  # drop MaybeConvertMode, MaybeToTensor, Normalize
    cfg = PreprocessCfg(size=224, interpolation="pil_bicubic", resize_mode=mode, fill_color=9)
    rng = np.random.default_rng(2)
    for h, w in [(480, 640), (640, 480), (720, 1280), (224, 224), (225, 301), (1000, 333)]:
        img = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        ref = PIL.fromarray(img)
        for g in geometry:
            ref = g(ref)
        ours = prepare(img, cfg)
        ref_a = np.asarray(ref.convert("RGB"))
        assert ours.shape == ref_a.shape == (224, 224, 3)
        # pixel-exact where both Pillow orders agree; this machine's Pillow may run the
        # vertical pass first for other pairs (see _two_pass_pillow), never more than rounding apart
        assert np.abs(ours.astype(int) - ref_a).mean() < 0.5, (mode, h, w)
        if (h, w) in ((480, 640), (640, 480), (224, 224)):
            assert np.array_equal(ours, ref_a), (mode, h, w)


def test_open_clip_checkpoints_default_to_open_clips_resize_and_project_models_keep_theirs():
    pytest.importorskip("open_clip")
    from a4d_edge.backbone import ModelSpec, load_backbone

    assert load_backbone(ModelSpec(arch="ViT-B-32")).preprocess.interpolation == "pil_bicubic"
    assert load_backbone(ModelSpec(arch="a4d-tiny")).preprocess.interpolation == "bicubic"
    forced = ModelSpec(arch="ViT-B-32", preprocess={"interpolation": "bicubic"})
    assert load_backbone(forced).preprocess.interpolation == "bicubic"


def noisy_frames(n: int, seed: int = 0) -> list[np.ndarray]:
    """640×480 RGB frames: smooth shapes on a gradient plus sensor-like noise (what aliases)."""
    import cv2

    rng = np.random.default_rng(seed)
    out = []
    yy, xx = np.mgrid[0:480, 0:640]
    for _ in range(n):
        base = np.stack([(xx * rng.uniform(0.1, 0.4) + yy * rng.uniform(0.1, 0.4) + rng.uniform(0, 80)) % 256
                         for _ in range(3)], -1).astype(np.float32)
        img = base.astype(np.uint8)
        for _ in range(int(rng.integers(2, 6))):
            c = (int(rng.integers(80, 560)), int(rng.integers(80, 400)))
            cv2.circle(img, c, int(rng.integers(20, 120)), [int(v) for v in rng.integers(0, 256, 3)], -1)
        noisy = img.astype(np.float32) + rng.normal(0, 18, img.shape)
        out.append(np.clip(noisy, 0, 255).astype(np.uint8))
    return out


@pytest.mark.slow
@pytest.mark.torch
def test_project_path_matches_open_clip_encode_image_on_noisy_frames():
    """Project preprocessing + fused graph (and the runtime's intake) against open_clip's own
    transform + ``encode_image``, on 640×480 frames downscaled to 224 px: no decision flips,
    embedding cosine ≥ 0.9995. OpenCV's bicubic on the same frames is far off (what the fix fixes)."""
    torch = pytest.importorskip("torch")
    open_clip = pytest.importorskip("open_clip")
    import cv2

    from a4d_edge import method as m
    from a4d_edge.backbone import ModelSpec, load_backbone
    from a4d_edge.export.encoder import export_encoder
    from a4d_edge.export.graph import build_fused
    from a4d_edge.runtime.engine import Head, InferenceEngine
    from a4d_edge.runtime.intake import frame_from_sample
    from a4d_edge.train.trainer import prompts_for
    from a4d_edge.vocabulary import BASE_AFFORDANCES

    torch.set_num_threads(2)
    bb = load_backbone(ModelSpec(arch="ViT-B-32", quick_gelu=True, seed=3))  # the A4D checkpoint's architecture
    assert bb.preprocess.interpolation == "pil_bicubic"
    axes = bb.axes(prompts_for(BASE_AFFORDANCES, "a photo of an object that is {word}"))
    tables = m.CalibrationTables.identity(axes.k)
    graph = build_fused(export_encoder(bb.model, bb.preprocess.size), bb.preprocess, axes, tables,
                        fingerprint=bb.encoder_fingerprint())
    eng = InferenceEngine(graph.SerializeToString(), threads=2)
    assert eng.info.preprocess.interpolation == "pil_bicubic"  # recorded in the graph's metadata
    head = Head(axes, tables)

    frames = noisy_frames(12)
    pp = open_clip.get_model_preprocess_cfg(bb.model)  # the model's own eval transform, as open_clip builds it
    transform = open_clip.image_transform(pp["size"], is_train=False, mean=pp["mean"], std=pp["std"],
                                          resize_mode=pp.get("resize_mode"), interpolation=pp.get("interpolation"),
                                          fill_color=pp.get("fill_color", 0))
    with torch.no_grad():
        ref_z = bb.model.encode_image(torch.stack([transform(PIL.fromarray(f)) for f in frames])).float().numpy()
    ref = m.predict(ref_z, axes, tables, 0.1)

    def cosines(z: np.ndarray) -> np.ndarray:
        return np.sum(m.l2_normalize(z) * ref.embedding, axis=1)

    # 1. preprocessing + fused graph
    out = eng.run(np.stack([prepare(f, eng.info.preprocess) for f in frames]), head, 0.1)
    assert cosines(out["embedding"]).min() >= 0.9995
    assert int(np.sum(out["label"] != ref.label)) == 0

    # 2. the runtime's path: PNG bytes → intake decode → prepare(whole frame as the crop box) → engine
    crops = []
    for f in frames:
        ok, png = cv2.imencode(".png", cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
        assert ok
        frame = frame_from_sample("cam0", png.tobytes(), "image/png", None, 10_000_000)
        crops.append(prepare(frame.image, eng.info.preprocess, [0, 0, 640, 480]))
    rt = eng.run(np.stack(crops), head, 0.1)
    assert cosines(rt["embedding"]).min() >= 0.9995
    assert int(np.sum(rt["label"] != ref.label)) == 0

    # the test can fail: an OpenCV-bicubic pipeline (not open_clip's resize) on the same frames
    old = PreprocessCfg(**{**eng.info.preprocess.to_dict(), "interpolation": "bicubic"})
    before = eng.run(np.stack([prepare(f, old) for f in frames]), head, 0.1)
    assert cosines(before["embedding"]).min() < 0.9995
    print(f"cosine min: graph {cosines(out['embedding']).min():.6f}, runtime {cosines(rt['embedding']).min():.6f}, "
          f"OpenCV bicubic {cosines(before['embedding']).min():.6f} "
          f"({int(np.sum(before['label'] != ref.label))} flips of {ref.label.size})")
