"""``flash_attn_with_saliency``: attention over ``[memory ; current frame]`` with LSE and saliency.

A drop-in for ``flash_attn_func(q, k, v)`` that can also attend to a KV memory
(``k_cache``/``v_cache``, e.g. ``arena.k``/``arena.v``) without concatenating
it, and return the per-query log-sum-exp and the per-key saliency of sampled
queries -- the two things RegVGGT's regulation needs.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from . import _checks
from .backends import BACKENDS, calls_backend_directly, select_backend
from .reference import default_scale


class AttentionResult(NamedTuple):
    """out (B,Sq,H,D) in q.dtype; lse (B,H,Sq) float32; saliency (B,H,Sk) float32 (or None)."""

    out: torch.Tensor
    lse: Optional[torch.Tensor]
    saliency: Optional[torch.Tensor]


def _stats_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


@torch.library.custom_op("regvggt::attention_lse", mutates_args=())
def attention_lse(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: Optional[torch.Tensor],
    v_cache: Optional[torch.Tensor],
    softmax_scale: float,
    causal: bool,
    backend: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Checked-input attention op: -> out (B,Sq,H,D), lse (B,H,Sq). Visible to torch.compile."""
    return BACKENDS[backend].attention(q, k, v, k_cache, v_cache, softmax_scale, causal)


@attention_lse.register_fake
def _(q, k, v, k_cache, v_cache, softmax_scale, causal, backend):
    b, sq, h, _ = q.shape
    return torch.empty_like(q), q.new_empty((b, h, sq), dtype=_stats_dtype(q.dtype))


@torch.library.custom_op("regvggt::saliency", mutates_args=())
def saliency_op(
    q: torch.Tensor, k: torch.Tensor, lse: torch.Tensor, query_index: torch.Tensor, softmax_scale: float, backend: str
) -> torch.Tensor:
    """Checked-input saliency op: -> (B,H,Sk) column sums of exp(q_i.k_j*scale - lse_i)."""
    return BACKENDS[backend].saliency(q, k, lse, query_index, softmax_scale)


@saliency_op.register_fake
def _(q, k, lse, query_index, softmax_scale, backend):
    return q.new_empty((k.shape[0], k.shape[2], k.shape[1]), dtype=_stats_dtype(q.dtype))


def flash_attn_with_saliency(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: Optional[torch.Tensor] = None,
    v_cache: Optional[torch.Tensor] = None,
    softmax_scale: Optional[float] = None,
    causal: bool = False,
    saliency_queries=None,
    return_lse: bool = False,
    *,
    dropout_p: float = 0.0,
    backend: Optional[str] = None,
):
    """Attention of ``q`` over ``[k_cache ; k]``, optionally with LSE and saliency.

    Args:
        q: (batch, seqlen_q, nheads, headdim), float16 / bfloat16 / float32
            (float64 on the reference backend); headdim in {16, 32, 64, 128}.
        k, v: (batch, seqlen_k, nheads, headdim), the current frame's keys/values.
        k_cache, v_cache: (batch, nheads, length, headdim) memory, or None;
            any strides (``arena.k`` views are fine), length may be 0.
        softmax_scale: defaults to 1/sqrt(headdim).
        causal: bottom-right aligned mask over the whole context (as flash-attn).
        saliency_queries: rows of ``q`` (1-D ints) whose normalized attention to
            the current keys is summed into the saliency, or None.
        return_lse: also return the log-sum-exp over the whole context.
        dropout_p: accepted for drop-in compatibility; must be 0.
        backend: "reference" | "triton" | "cuda"; default ``$REGVGGT_BACKEND`` or the best available.

    Returns:
        ``out`` (batch, seqlen_q, nheads, headdim) when neither LSE nor saliency
        is asked for, else ``AttentionResult(out, lse, saliency)`` with
        lse (batch, nheads, seqlen_q) float32, natural log, and saliency
        (batch, nheads, seqlen_k) float32; unrequested fields are None.
        (float64 inputs give float64 lse and saliency.)
    """
    _checks.check_qkv(q, k, v)
    has_cache = _checks.check_cache(k_cache, v_cache, q)
    if dropout_p != 0.0:
        raise ValueError(f"dropout_p must be 0.0 (inference only), got {dropout_p}")
    scale = default_scale(q.shape[-1], softmax_scale)
    index = None
    if saliency_queries is not None:
        if causal:
            raise ValueError("saliency_queries needs causal=False: saliency is defined over the unmasked frame")
        index = _checks.check_query_index(saliency_queries, q.shape[1], q.device)
    impl = select_backend(q.device, q.dtype, backend).name
    k_cache, v_cache = (k_cache, v_cache) if has_cache else (None, None)
    direct = calls_backend_directly(q, k, v, k_cache, v_cache)
    args = (q, k, v, k_cache, v_cache, scale, bool(causal))
    out, lse = BACKENDS[impl].attention(*args) if direct else attention_lse(*args, impl)
    if index is None and not return_lse:
        return out
    sal = None
    if index is not None:
        args = (q, k, lse, index, scale)
        sal = BACKENDS[impl].saliency(*args) if direct else saliency_op(*args, impl)
    return AttentionResult(out, lse if return_lse else None, sal)
