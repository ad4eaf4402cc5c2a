"""A ViT's last block computed for the class token alone: the same features, less work.

An open_clip ViT that pools its class token reads one row of the last block's output; the
other rows feed nothing. The last block still needs every token's keys and values, but the
query, the attention output, the output projection and the MLP are needed for the class
token only. The exported graph computes exactly that: on ViT-B-32 (50 tokens) it drops 288
of the last block's 354 M multiply-adds, 6.5 % of the tower, in float and in int8 alike.
Nothing is approximated: parity with the torch tower is proven by export's gate as for any
graph (0 decision flips at fp32).
"""

from __future__ import annotations


def _plain_attention(attn) -> bool:
    import torch

    identity = torch.nn.Identity
    return (attn.in_proj_weight is not None and attn.in_proj_bias is not None and attn.logit_scale is None
            and attn.head_scale is None
            and all(isinstance(getattr(attn, n), identity) for n in ("ln_q", "ln_k", "ln_inner")))


def eligible(tower) -> bool:
    """An open_clip ``VisionTransformer`` that pools its class token, with a plain last block."""
    try:
        from open_clip.transformer import Attention, ResidualAttentionBlock, VisionTransformer
    except ImportError:
        return False
    if not isinstance(tower, VisionTransformer):
        return False
    blocks = getattr(tower.transformer, "resblocks", None)
    if not blocks or getattr(tower, "attn_pool", None) is not None or getattr(tower, "output_tokens", False):
        return False
    last = blocks[-1]
    return (tower.pool_type == "tok" and type(last) is ResidualAttentionBlock and isinstance(last.attn, Attention)
            and _plain_attention(last.attn) and not hasattr(last, "ln_1_kv"))


def cls_only_tower(tower):
    """A module computing ``tower(pixels)`` with the last block on the class token only (shares weights).

    The last block is a submodule named ``resblocks_<index>``, so its nodes carry the block's
    index in their names as the other blocks' do (the int8 sensitivity scan groups by it)."""
    import torch
    import torch.nn.functional as F  # noqa: N812

    class ClsOnlyBlock(torch.nn.Module):
        def __init__(self, block):
            super().__init__()
            self.block = block

        def forward(self, x):
            last = self.block
            attn = last.attn
            n, length, c = x.shape
            y = last.ln_1(x)  # keys and values need every token
            w_q, w_k, w_v = attn.in_proj_weight.chunk(3)
            b_q, b_k, b_v = attn.in_proj_bias.chunk(3)
            heads, hd = attn.num_heads, attn.head_dim
            q = F.linear(y[:, :1], w_q, b_q).reshape(n, 1, heads, hd).transpose(1, 2)
            k = F.linear(y, w_k, b_k).reshape(n, length, heads, hd).transpose(1, 2)
            v = F.linear(y, w_v, b_v).reshape(n, length, heads, hd).transpose(1, 2)
            a = F.scaled_dot_product_attention(q, k, v, scale=attn.scale).transpose(1, 2).reshape(n, 1, c)
            cls = x[:, :1] + last.ls_1(attn.out_drop(attn.out_proj(a)))
            return cls + last.ls_2(last.mlp(last.ln_2(cls)))

    class ClsOnly(torch.nn.Module):
        def __init__(self, t):
            super().__init__()
            self.t = t
            blocks = t.transformer.resblocks
            self.last_name = f"resblocks_{len(blocks) - 1}"
            self.add_module(self.last_name, ClsOnlyBlock(blocks[-1]))

        def forward(self, pixels):
            t = self.t
            x = t._embeds(pixels)
            for r in t.transformer.resblocks[:-1]:
                x = r(x)
            cls = getattr(self, self.last_name)(x)
            pooled = t.ln_post(cls[:, 0])  # LayerNorm is per token: the same before or after pooling
            return pooled @ t.proj if t.proj is not None else pooled

    return ClsOnly(tower)
