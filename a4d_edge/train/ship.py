"""Make a trained checkpoint shippable: BatchNorm scale folded into convolutions, fp16 values.

Why fold: the exporter folds each BatchNorm into the convolution before it, and the
product ``w·γ/√(var+ε)`` is no longer fp16-representable, so those weights (most of a
CNN) stay float32 in the graph. Done here first — ``w' = w·γ/√(var+ε)``, ``mean' =
mean·γ/√(var+ε)``, ``var' = 1 − ε`` (so ``√(var'+ε)`` is exactly 1), ``γ' = 1``, β kept —
the eval-mode function is unchanged and the exporter's fold multiplies by exactly 1, so
the rounded weights stay fp16 in the graph (half its size). Train-mode BatchNorm
(batch statistics) of a folded model no longer applies γ: fine-tune the image tower
from the unfolded checkpoint, not the shipped one.

Why fp16 values: the shipped checkpoint, the bundle and the graph must share one encoder
fingerprint; rounding every float tensor before calibration makes the fp16-stored file
lossless.
"""

from __future__ import annotations

import logging
from pathlib import Path

log = logging.getLogger(__name__)


def _conv_bn_pairs(module):
    """(conv, bn) pairs where ``bn`` normalises the output of ``conv`` (registration order, matching channels)."""
    import torch.nn as nn

    pairs, last_conv = [], None
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            last_conv = m
        elif isinstance(m, nn.BatchNorm2d):
            if last_conv is None or last_conv.out_channels != m.num_features:
                raise ValueError(f"cannot tell which convolution {m} follows; not folding")
            pairs.append((last_conv, m))
            last_conv = None
    return pairs


def unit_variance(eps: float) -> float:
    """A float32 var' with fl(√(var' + ε)) == 1 exactly (1 − ε itself may round either way)."""
    import torch

    e = torch.tensor(eps, dtype=torch.float32)
    v = torch.ones((), dtype=torch.float32) - e
    while torch.sqrt(v + e) != 1.0:
        v = torch.nextafter(v, torch.zeros(()))
    return float(v)


def fold_batchnorm_scale(visual) -> int:
    """Fold every BatchNorm's scale into its convolution in place; returns how many were folded."""
    import torch

    pairs = _conv_bn_pairs(visual)
    with torch.no_grad():
        for conv, bn in pairs:
            one_minus = unit_variance(bn.eps)
            s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
            conv.weight.mul_(s.view(-1, *([1] * (conv.weight.ndim - 1))))
            if conv.bias is not None:
                conv.bias.mul_(s)
            bn.running_mean.mul_(s)
            bn.running_var.fill_(one_minus)
            bn.weight.fill_(1.0)
    log.info("folded %d BatchNorm scales into their convolutions", len(pairs))
    return len(pairs)


def round_state_fp16(state: dict, keep: set[str] | frozenset[str] = frozenset()) -> dict:
    """Every float tensor but those in ``keep`` rounded to fp16-representable values (kept float32)."""
    return {k: (v.half().float() if v.is_floating_point() and k not in keep else v) for k, v in state.items()}


def save_fp16(state: dict, path: str | Path) -> Path:
    """Store float tensors as fp16 where that is lossless (all but a folded BatchNorm's var'); ints untouched."""
    import torch

    path = Path(path)
    out = {k: (v.half() if v.is_floating_point() and torch.equal(v.half().float(), v.float()) else v)
           for k, v in state.items()}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(out, tmp)
    tmp.replace(path)
    return path


def shippable_checkpoint(src: str | Path, dst: str | Path, arch: str, fold_bn: bool = True, seed: int = 0) -> dict:
    """``src`` state dict → ``dst``: BatchNorm folded (optional) and every float rounded to fp16.

    Returns what was done (for the recipe report). The result loads with
    ``load_backbone(ModelSpec(arch=arch, weights=dst))``.
    """
    import torch
    import torch.nn as nn

    from ..backbone import ModelSpec, load_backbone

    bb = load_backbone(ModelSpec(arch=arch, weights=str(src), seed=seed))
    folded = fold_batchnorm_scale(bb.model.visual) if fold_bn else 0
    # var' = 1 − ε must stay exact (fp16 would round it to 1 and break the exact fold)
    keep = {f"visual.{n}.running_var" for n, m in bb.model.visual.named_modules()
            if isinstance(m, nn.BatchNorm2d)} if fold_bn else set()
    state = round_state_fp16(bb.model.state_dict(), keep)
    torch.save(state, dst)
    return {"batchnorm_folded": folded, "fp16_rounded": True}
