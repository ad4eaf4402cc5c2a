"""Fold train-time branches into single convolutions before export and before timing torch.

MobileCLIP's image towers (MobileOne / FastViT / RepMixer blocks) train with parallel
branches and BatchNorms that fold into one convolution for inference; left as they are,
MobileCLIP2-S0 ran about 2× slower through onnxruntime (docs/performance.md). timm's
``reparameterize_model`` does the folding (open_clip has no helper of its own); it works
on a copy, so the backbone's weights — and the encoder fingerprint that bundles are
checked against — stay those of the trained model. Parity is then proven against the
unfolded torch model, like every other graph.
"""

from __future__ import annotations

import logging
from typing import Any

log = logging.getLogger(__name__)

_HOOKS = ("fuse", "reparameterize", "switch_to_deploy")


def reparameterizable(module: Any) -> int:
    """How many submodules carry a reparameterisation hook (0 for ViTs and plain ResNets)."""
    return sum(1 for m in module.modules() if any(hasattr(m, h) for h in _HOOKS))


def reparameterized(visual: Any) -> tuple[Any, int]:
    """``(module for inference, number of folded blocks)``: a folded copy, or ``visual`` itself if
    nothing folds."""
    n = reparameterizable(visual)
    if n == 0:
        return visual, 0
    from timm.utils.model import reparameterize_model

    folded = reparameterize_model(visual, inplace=False).eval()
    log.info("reparameterised %d blocks of %s (timm.utils.model.reparameterize_model)", n, type(visual).__name__)
    return folded, n
