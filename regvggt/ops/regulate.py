"""Regulate: saliency -> per-head top-k -> gather those K/V rows into the arena (kernel 2).

Used through ``KVArena.regulate`` and ``regulated_attention``; the Triton backend
fuses the three steps into one launch, the others compose them (``reference.py``
defines the result: ties break toward the lower token index, indices ascending).
"""

from __future__ import annotations

import torch

from . import saliency
from .dispatch import calls_backend_directly
from .gather_append import gather_append
from .reference import regulate_reference, select_reference


def _composed(backend: str, q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific):
    """The backend's saliency, the reference top-k, the native (or reference) gather."""
    sal = saliency.IMPLEMENTATIONS[backend](q, k, lse, query_index, softmax_scale)
    index = select_reference(sal, topk, head_specific)
    gather_append(k, v, index, arena_k, arena_v, start)
    return index


def _native_regulate(*args):
    return _composed("cuda", *args)


def _triton_regulate(q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific):
    if not head_specific:  # shared rows: the fused kernel selects per head
        return _composed("triton", q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, False)
    from ..kernels import regulate

    return regulate.regulate(q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale=softmax_scale)


# backend -> (q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific) -> (B,H,topk)
IMPLEMENTATIONS = {"triton": _triton_regulate, "cuda": _native_regulate, "reference": regulate_reference}


@torch.library.custom_op("regvggt::regulate", mutates_args=("arena_k", "arena_v"))
def regulate_op(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    lse: torch.Tensor,
    query_index: torch.Tensor,
    topk: int,
    arena_k: torch.Tensor,
    arena_v: torch.Tensor,
    start: int,
    softmax_scale: float,
    head_specific: bool,
    backend: str,
) -> torch.Tensor:
    """Checked-input regulation: saliency -> top-k -> gather into arena rows [start, start+topk).

    -> chosen indices (B,H,topk) int64, ascending.
    """
    return IMPLEMENTATIONS[backend](q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale,
                                    head_specific)


@regulate_op.register_fake
def _(q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific, backend):
    return q.new_empty((k.shape[0], k.shape[2], topk), dtype=torch.long)


def regulate_into(backend: str, q, k, v, lse, query_index, topk: int, arena_k, arena_v, start: int,
                  softmax_scale: float, head_specific: bool) -> torch.Tensor:
    """Checked inputs, a chosen backend, room for ``topk`` rows at ``start`` -> chosen indices (B,H,topk)."""
    args = (q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific)
    if calls_backend_directly(q, k, v, lse, arena_k):
        return IMPLEMENTATIONS[backend](*args)
    return regulate_op(*args, backend)
