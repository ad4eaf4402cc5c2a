"""The image tower as an ONNX graph (TorchScript exporter, opset 17).

Input ``pixels`` float32 [N, 3, S, S] (already normalised), output ``features`` [N, D]
(not normalised: the fused graph's head normalises, as the reference does). Towers with
train-time branches (MobileCLIP) are reparameterised first, on a copy (export/reparam.py).
"""

from __future__ import annotations

import io

import onnx


def export_encoder(model, image_size: int, opset: int = 17, reparameterize: bool = True,
                   cls_only: bool = True) -> onnx.ModelProto:
    """``cls_only``: a ViT pooling its class token computes its last block for that token alone
    (export/cls_only.py): the same features for 6.5 % less work on ViT-B-32."""
    import torch

    from . import cls_only as co
    from .reparam import reparameterized

    visual = reparameterized(model.visual)[0] if reparameterize else model.visual
    if cls_only and co.eligible(visual):
        visual = co.cls_only_tower(visual)

    class Visual(torch.nn.Module):
        def __init__(self, tower):
            super().__init__()
            self.visual = tower

        def forward(self, pixels):
            return self.visual(pixels)

    wrapper = Visual(visual).eval()
    dummy = torch.zeros(1, 3, image_size, image_size)
    # The fused MHA fast path exports as aten::_native_multi_head_attention, which the
    # TorchScript exporter does not know (docs/design.md §8).
    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    buf = io.BytesIO()
    try:
        with torch.no_grad():
            # torch's stub says a path; the exporter takes any binary file object too
            torch.onnx.export(wrapper, (dummy,), buf,  # type: ignore[arg-type]
                              input_names=["pixels"], output_names=["features"],
                              dynamic_axes={"pixels": {0: "N"}, "features": {0: "N"}}, opset_version=opset,
                              do_constant_folding=True, dynamo=False)
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)
    return onnx.load_from_string(buf.getvalue())
