"""``regulated_attention``: one regulated global-attention step (kernel 1 + kernel 2)."""

from __future__ import annotations

from typing import Optional

import torch

from .. import settings
from ..ops import checks
from ..ops.attention import attend
from ..ops.dispatch import call_features, select_backend
from ..ops.reference import default_scale
from .arena import KVArena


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
    return_chosen: bool = False,
):
    """Attend the current frame to ``[arena ; frame]``, then admit its top-k tokens.

    The first frame (empty arena) attends to itself and is appended whole: the
    anchor. Every later frame attends to the memory plus itself, and the
    ``topk`` keys per head with the largest saliency (from that attention's
    LSE) are appended to the arena. Inputs are checked and the backend chosen
    once for both kernels (once per call signature).

    Args:
        q: (B, S, H, D), k, v: (B, S, Hk, D) current frame, already normed and rotated; Hk divides H.
        arena: this layer's memory; grows by S (first frame) or ``topk`` tokens.
        saliency_queries: rows of q that score the keys (default: all rows),
            e.g. ``grid_query_index(h, w)``.
        return_chosen: also return the kept token indices (B, Hk, topk), ascending (None for the anchor).
    Returns:
        out (B, S, H, D), or ``(out, chosen)``; the arena (Hk heads) grows by ``topk`` rows per K/V head.
    """
    if not isinstance(arena, KVArena):
        raise TypeError(f"arena must be a KVArena, got {type(arena).__name__}")
    try:
        signature = (
            arena.batch, arena.nheads, arena.headdim, arena.dtype, arena.device, q.shape, q.dtype, q.device,
            k.shape, k.dtype, k.device, v.shape, v.dtype, v.device, softmax_scale, backend, settings.backend,
        ) if not torch.compiler.is_compiling() else None
    except AttributeError:
        signature = None
    impl, scale = _CHECKED.get(signature, lambda: _check_step(q, k, v, arena, softmax_scale, backend))
    if len(arena) == 0:
        out, _ = attend(impl, q, k, v, None, None, scale, False)
        arena._append(k, v)
        return (out, None) if return_chosen else out
    checks.check_topk(topk, k.shape[1])
    if saliency_queries is None:
        saliency_queries = arena._all_rows(q.shape[1], q.device)
    index = checks.check_query_index(saliency_queries, q.shape[1], q.device)
    out, lse = attend(impl, q, k, v, arena.k, arena.v, scale, False)
    chosen = arena._regulate(impl, q, k, v, lse, index, topk, scale, head_specific)
    return (out, chosen) if return_chosen else out


# a checked step -> (backend, scale)
_CHECKED = checks.CheckedCalls()


def _check_step(q, k, v, arena, softmax_scale, backend) -> tuple[str, float]:
    checks.check_qkv(q, k, v)
    arena.check_fits(k, v)
    impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1],
                          features=call_features(False, q.shape[2] != k.shape[2])).name
    return impl, default_scale(q.shape[-1], softmax_scale)
