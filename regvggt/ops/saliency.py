"""Saliency: per-key column sums of the normalized attention of sampled queries.

``S_j = sum_i exp(q_i . k_j * scale - lse_i)`` over the sampled query rows ``i``
and the current frame's keys ``j``, with ``lse`` the log-sum-exp over the whole
context. Asked for through ``flash_attn_with_saliency(..., saliency_queries=)``.
Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import calls_backend_directly
from .reference import saliency_reference, stats_dtype


def _triton_saliency(q, k, lse, query_index, softmax_scale):
    from ..kernels.regulate import saliency

    return saliency(q, k, lse, query_index, softmax_scale=softmax_scale)


# backend -> q, k, lse, query_index, softmax_scale -> saliency (B,H,Sk)
IMPLEMENTATIONS = {"triton": _triton_saliency, "cuda": saliency_reference, "reference": saliency_reference}


@torch.library.custom_op("regvggt::saliency", mutates_args=())
def saliency_op(
    q: torch.Tensor, k: torch.Tensor, lse: torch.Tensor, query_index: torch.Tensor, softmax_scale: float, backend: str
) -> torch.Tensor:
    """Checked-input saliency op: -> (B,H,Sk) column sums of exp(q_i.k_j*scale - lse_i)."""
    return IMPLEMENTATIONS[backend](q, k, lse, query_index, softmax_scale)


@saliency_op.register_fake
def _(q, k, lse, query_index, softmax_scale, backend):
    return q.new_empty((k.shape[0], k.shape[2], k.shape[1]), dtype=stats_dtype(q.dtype))


def saliency_of(backend: str, q, k, lse, query_index, softmax_scale: float, direct=None) -> torch.Tensor:
    """Checked inputs, a chosen backend: q (B,Sq,H,D), k (B,Sk,Hk,D), lse (B,H,Sq), query_index (Nq,) -> (B,Hk,Sk).
    ``direct``: ``calls_backend_directly`` of the inputs, when the caller knows it."""
    if calls_backend_directly(q, k, lse) if direct is None else direct:
        return IMPLEMENTATIONS[backend](q, k, lse, query_index, softmax_scale)
    return saliency_op(q, k, lse, query_index, softmax_scale, backend)
