"""The image↔caption terms shared by pretraining and fine-tuning: symmetric InfoNCE on captions.

Why its own module: :mod:`a4d_edge.train.pretrain` trains both towers on these terms and
:mod:`a4d_edge.train.trainer` adds them to the A4D loss (``train.caption_weight``), so
neither training module imports the other for them. Captions come from
:mod:`a4d_edge.world.captions` (an object's properties, never an affordance word).
torch and open_clip are imported inside the functions.
"""

from __future__ import annotations


def encode_text_trimmed(model, tokens):
    """``model.encode_text`` on tokens cut after the longest caption's end token.

    Why: captions here are 5–30 tokens in a 32-token context, and the text tower's mask is
    causal, so positions after a caption's end token never reach its pooled feature:
    cutting them gives the same features for a fraction of the cost.
    """
    import torch
    from open_clip.model import text_global_pool

    mask = getattr(model, "attn_mask", None)
    if mask is None or getattr(model, "text_pool_type", "argmax") != "argmax" or not hasattr(model, "transformer"):
        return model.encode_text(tokens)
    n = int(tokens.argmax(dim=-1).max()) + 1
    t = tokens[:, :n]
    x = model.token_embedding(t) + model.positional_embedding[:n]
    x = model.transformer(x, attn_mask=mask[:n, :n])
    x = model.ln_final(x)
    x = text_global_pool(x, t, model.text_pool_type)
    if model.text_projection is not None:
        proj = model.text_projection
        x = proj(x) if isinstance(proj, torch.nn.Linear) else x @ proj
    return x


def contrastive_loss(a, b, logit_scale, positives=None):
    """Symmetric InfoNCE between rows of unit ``a`` and ``b``.

    ``positives`` [len(a), len(b)] 0/1: which pairs match (each row and column needs one);
    the target of each row (and column) is uniform over its matches. None: the diagonal.
    """
    import torch
    import torch.nn.functional as F

    logits = logit_scale * a @ b.T
    if positives is None:
        labels = torch.arange(len(a))
        return (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels)) / 2
    m = positives.float()
    return (F.cross_entropy(logits, m / m.sum(1, keepdim=True))
            + F.cross_entropy(logits.T, m.T / m.T.sum(1, keepdim=True))) / 2


def caption_targets(keys: list[str]):
    """Pairs with equal keys match: identical captions (or one object's images) are not negatives."""
    import torch

    return torch.tensor([[a == b for b in keys] for a in keys], dtype=torch.float32)


def caption_terms(model, tokenizer, z_views, objects, seed: int, draw: int, focuses, scale, keys=None,
                  per_object: int = 2):
    """The image↔caption terms of one batch: (full-caption loss, one-property loss, caption embeddings).

    ``z_views``: unit image embeddings, one [B, D] tensor per view of the same B objects;
    ``objects``: (key, spec, facts) per row. Full captions match each other when their
    ``keys`` are equal (default: identical text). Each object also gets ``per_object``
    one-property captions (random properties from ``focuses``); an image matches such a
    caption when its object has the same value of that property (``property_key``).
    Captions come from ``caption_rng(seed, key, draw + i)``: deterministic.
    """
    import torch
    import torch.nn.functional as F

    from ..world.captions import caption, caption_rng, focused_caption, property_key

    texts = [caption(spec, caption_rng(seed, k, draw), facts) for k, spec, facts in objects]
    # full captions and one-property ones apart: each batch is cut at its own longest caption
    zt = F.normalize(encode_text_trimmed(model, tokenizer(texts)).float(), dim=-1)

    def all_views(z_text, pos):
        return sum(contrastive_loss(z, z_text, scale, pos) for z in z_views) / len(z_views)

    l_full = all_views(zt, caption_targets(list(keys) if keys is not None else texts))
    l_focus = torch.zeros(())
    if focuses and per_object:
        f_texts, f_of = [], []
        for j, (k, spec, facts) in enumerate(objects):
            rng = caption_rng(seed, k, draw + 1)
            for f in rng.choice(list(focuses), size=min(per_object, len(focuses)), replace=False):
                f_texts.append(focused_caption(spec, rng, facts, str(f))[0])
                f_of.append((j, str(f)))
        values = {f: [property_key(spec, facts, f) for _, spec, facts in objects] for f in set(f for _, f in f_of)}
        pos = torch.tensor([[values[f][i] == values[f][j] for j, f in f_of] for i in range(len(objects))],
                           dtype=torch.float32)
        zf = F.normalize(encode_text_trimmed(model, tokenizer(f_texts)).float(), dim=-1)
        l_focus = all_views(zf, pos)
    return l_full, l_focus, zt
