"""The ViT's last block on the class token alone: the same features as the torch tower, less work."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from a4d_edge.backbone import ModelSpec, load_backbone
from a4d_edge.export import cls_only
from a4d_edge.export.encoder import export_encoder
from a4d_edge.export.flops import graph_flops

pytestmark = pytest.mark.torch


def features(model, x):
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return s.run(None, {"pixels": x})[0]


def test_cls_only_graph_equals_the_torch_tower_with_fewer_flops():
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=5))
    size = bb.preprocess.size
    x = np.random.default_rng(0).normal(size=(3, 3, size, size)).astype(np.float32)
    with torch.no_grad():
        ref = bb.model.visual.eval()(torch.from_numpy(x)).numpy()
    assert cls_only.eligible(bb.model.visual)
    full, cut = export_encoder(bb.model, size, cls_only=False), export_encoder(bb.model, size)
    assert np.abs(features(full, x) - ref).max() < 1e-5
    assert np.abs(features(cut, x) - ref).max() < 1e-5
    f_full = graph_flops(full, {"pixels": x[:1]})["gflops"]
    f_cut = graph_flops(cut, {"pixels": x[:1]})["gflops"]
    # 17 tokens, 2 blocks: the last block's MLP, output projection and queries for 1 token, not 17
    assert f_cut < 0.8 * f_full


def test_towers_that_need_every_token_are_left_alone():
    bb = load_backbone(ModelSpec(arch="a4d-tiny", seed=5))
    visual = bb.model.visual
    visual.pool_type = "avg"  # average pooling reads every token of the last block
    try:
        assert not cls_only.eligible(visual)
    finally:
        visual.pool_type = "tok"
    assert not cls_only.eligible(load_backbone(ModelSpec(arch="a4d-small-cnn")).model.visual)
