"""``regulated_attention``: one regulated global-attention step (kernel 1 + kernel 2)."""

from __future__ import annotations

from typing import Optional

import torch

from .arena import KVArena
from .attention import flash_attn_with_saliency


def regulated_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    arena: KVArena,
    saliency_queries=None,
    topk: int = 10,
    softmax_scale: Optional[float] = None,
    head_specific: bool = True,
    backend: Optional[str] = None,
) -> torch.Tensor:
    """Attend the current frame to ``[arena ; frame]``, then admit its top-k tokens.

    The first frame (empty arena) attends to itself and is appended whole: the
    anchor. Every later frame attends to the memory plus itself, and the
    ``topk`` keys per head with the largest saliency (from that attention's
    LSE) are appended to the arena.

    Args:
        q, k, v: (B, S, H, D) current frame, already normed and rotated.
        arena: this layer's memory; grows by S (first frame) or ``topk`` tokens.
        saliency_queries: rows of q that score the keys (default: all rows),
            e.g. ``grid_query_index(h, w)``.
    Returns:
        out (B, S, H, D).
    """
    if not isinstance(arena, KVArena):
        raise TypeError(f"arena must be a KVArena, got {type(arena).__name__}")
    if len(arena) == 0:
        out = flash_attn_with_saliency(q, k, v, softmax_scale=softmax_scale, backend=backend)
        arena.append(k, v)
        return out
    res = flash_attn_with_saliency(
        q, k, v, k_cache=arena.k, v_cache=arena.v, softmax_scale=softmax_scale, return_lse=True, backend=backend
    )
    arena.regulate(
        q, k, v, res.lse, saliency_queries=saliency_queries, topk=topk,
        softmax_scale=softmax_scale, head_specific=head_specific, backend=backend,
    )
    return res.out
