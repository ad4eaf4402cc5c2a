"""The A4D per-sample loss: −log( e^{s⁺/T} / (e^{s⁺/T} + e^{s⁻/T}) ), s± = cos(z, z±)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def a4d_loss(z: torch.Tensor, z_pos: torch.Tensor, z_neg: torch.Tensor, aff: torch.Tensor, label: torch.Tensor,
             temperature: float) -> torch.Tensor:
    """Mean loss over a batch.

    z: [B, D] unit image embeddings; z_pos/z_neg: [K, D] unit text embeddings of the
    affordance and antonym prompts; aff: [B] axis index; label: [B] in {0, 1}.
    z⁺ is the affordance end when the label is 1, else the antonym end.
    """
    zp = z_pos[aff]
    zn = z_neg[aff]
    s_aff = (z * zp).sum(-1)
    s_ant = (z * zn).sum(-1)
    lab = label.bool()
    s_plus = torch.where(lab, s_aff, s_ant)
    s_minus = torch.where(lab, s_ant, s_aff)
    logits = torch.stack([s_plus, s_minus], dim=1) / temperature
    return F.cross_entropy(logits, torch.zeros_like(aff))
