"""MobileCLIP's train-time branches are folded before export, with parity against the unfolded model."""

import collections

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("open_clip")
pytest.importorskip("timm")

from a4d_edge.backbone import ModelSpec, load_backbone
from a4d_edge.export.bench import torch_pipeline
from a4d_edge.export.encoder import export_encoder
from a4d_edge.export.pipeline import ExportOptions, export_fused
from a4d_edge.export.reparam import reparameterizable
from a4d_edge.method import AxisSet, CalibrationTables, project
from a4d_edge.preprocess import prepare
from a4d_edge.synthetic import shape_images
from a4d_edge.train.trainer import image_embeddings

pytestmark = [pytest.mark.torch, pytest.mark.slow]
ARCH, SIZE = "MobileCLIP2-S0", 64  # FastViT has no size-bound tensors: 64 px keeps the test fast


@pytest.fixture(scope="module")
def mobileclip():
    """Random MobileCLIP2-S0, BatchNorm statistics and affines far from identity, so folding
    them is not a no-op (the loading path from disk is tests/core/test_backbone.py's)."""
    bb = load_backbone(ModelSpec(arch=ARCH, image_size=SIZE, seed=3))
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for mod in bb.model.visual.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                c = mod.num_features
                mod.running_mean.copy_(torch.randn(c, generator=g) * 0.2)
                mod.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.5)
                mod.weight.copy_(torch.rand(c, generator=g) + 0.5)
                mod.bias.copy_(torch.randn(c, generator=g) * 0.1)
    return bb


def ops(model):
    return collections.Counter(n.op_type for n in model.graph.node)


def branch_sums(model):
    """Add/Sub of two tensors that are one Conv or BatchNorm away from the same input (or are it):
    the parallel branches of MobileOne, RepCPE's identity + conv. Residuals over deeper blocks
    do not match."""
    producer = {o: n for n in model.graph.node for o in n.output}
    weights = {t.name for t in model.graph.initializer}

    def source(t):
        n = producer.get(t)
        return n.input[0] if n is not None and n.op_type in ("Conv", "BatchNormalization") else t

    return sum(1 for n in model.graph.node if n.op_type in ("Add", "Sub") and len(n.input) == 2
               and not set(n.input) & weights
               and (source(n.input[0]) == source(n.input[1]) or source(n.input[0]) == n.input[1]
                    or source(n.input[1]) == n.input[0]))


def random_axes(bb, k=4):
    rng = np.random.default_rng(5)  # no text tower: only the image side is under test
    return AxisSet.from_text_embeddings([f"a{i}" for i in range(k)], rng.normal(size=(k, bb.embed_dim)),
                                        rng.normal(size=(k, bb.embed_dim)))


def images_for(bb, n):
    return np.stack([prepare(im, bb.preprocess) for im in shape_images(n, 64, seed=4)])


def test_exported_graph_has_no_train_time_branches(mobileclip):
    assert reparameterizable(mobileclip.model.visual) > 50  # MobileOne, RepMixer, RepCPE, large-kernel blocks
    unfolded = export_encoder(mobileclip.model, SIZE, reparameterize=False)
    folded = export_encoder(mobileclip.model, SIZE)
    assert branch_sums(unfolded) > 10 and branch_sums(folded) == 0
    assert ops(folded)["Conv"] < ops(unfolded)["Conv"]
    # the BatchNorms left are the attention stage's pre-norms (no conv to fold into)
    assert ops(folded)["BatchNormalization"] <= 2 < ops(unfolded)["BatchNormalization"]
    # the backbone itself is untouched: its fingerprint is still the trained weights'
    assert reparameterizable(mobileclip.model.visual) > 50


def test_folded_export_keeps_parity_with_the_unfolded_model(mobileclip, tmp_path):
    axes = random_axes(mobileclip, 8)
    fp = mobileclip.encoder_fingerprint()
    rep = export_fused(mobileclip, axes, CalibrationTables.identity(axes.k),
                       ExportOptions(out=str(tmp_path), int8="off", backends=("onnxruntime",), timing_repeats=2),
                       images_for(mobileclip, 12))
    assert rep["reparameterized_blocks"] > 50
    p = rep["parity"]["fp32"]
    assert p["decision_flips"] == 0 and p["uncertain_flips"] == 0, p
    assert p["max_abs_embedding"] < 1e-4 and p["max_abs_lambda"] < 1e-3, p
    assert rep["encoder_fingerprint"] == fp == mobileclip.encoder_fingerprint()


def test_bench_torch_side_runs_the_folded_tower_with_the_same_answers(mobileclip):
    axes = random_axes(mobileclip)
    images = images_for(mobileclip, 3)
    z = image_embeddings(mobileclip, images)  # the unfolded tower
    ref = project(z / np.linalg.norm(z, axis=1, keepdims=True), axes)
    np.testing.assert_allclose(torch_pipeline(mobileclip, axes)(images), ref, atol=1e-4)
