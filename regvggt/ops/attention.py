"""``flash_attn_with_saliency``: attention over ``[memory ; current frame]`` with LSE and saliency.

A drop-in for ``flash_attn_func(q, k, v)`` that can also attend to a KV memory
(``k_cache``/``v_cache``, e.g. ``arena.k``/``arena.v``) without concatenating
it, and return the per-query log-sum-exp and the per-key saliency of sampled
queries -- the two things RegVGGT's regulation needs.

Layers: ``attend`` (checked inputs, a chosen backend) -> the ``regvggt::attention_lse``
custom op (seen by torch.compile and fake tensors) or, in plain eager calls, the
backend's implementation directly.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from . import checks
from .dispatch import calls_backend_directly, select_backend
from .reference import attention_reference, default_scale, stats_dtype
from .saliency import saliency_of


class AttentionResult(NamedTuple):
    """out (B,Sq,H,D) in q.dtype; lse (B,H,Sq) float32; saliency (B,H,Sk) float32 (or None)."""

    out: torch.Tensor
    lse: Optional[torch.Tensor]
    saliency: Optional[torch.Tensor]


def _triton_attention(q, k, v, k_cache, v_cache, softmax_scale, causal):
    from ..kernels.attention import attention_with_lse

    return attention_with_lse(q, k, v, k_cache, v_cache, softmax_scale=softmax_scale, causal=causal)


# backend -> q, k, v, k_cache, v_cache, softmax_scale, causal -> (out, lse)
IMPLEMENTATIONS = {"triton": _triton_attention, "cuda": attention_reference, "reference": attention_reference}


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
    return IMPLEMENTATIONS[backend](q, k, v, k_cache, v_cache, softmax_scale, causal)


@attention_lse.register_fake
def _(q, k, v, k_cache, v_cache, softmax_scale, causal, backend):
    b, sq, h, _ = q.shape
    return torch.empty_like(q), q.new_empty((b, h, sq), dtype=stats_dtype(q.dtype))


def attend(backend: str, q, k, v, k_cache, v_cache, softmax_scale: float, causal: bool):
    """Checked inputs, a chosen backend -> (out, lse); the memory is None or (B,H,L,D), L may be 0."""
    if calls_backend_directly(q, k, v, k_cache, v_cache):
        return IMPLEMENTATIONS[backend](q, k, v, k_cache, v_cache, softmax_scale, causal)
    return attention_lse(q, k, v, k_cache, v_cache, softmax_scale, causal, backend)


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
            (float64 on the reference backend); the Triton kernels take headdim
            16, 32, 64 or 128, the reference any.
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
        (float64 inputs give float64 lse and saliency.) Saliency is not differentiable.
    """
    checks.check_qkv(q, k, v)
    has_cache = checks.check_cache(k_cache, v_cache, q)
    if dropout_p != 0.0:
        raise ValueError(f"dropout_p must be 0.0 (inference only), got {dropout_p}")
    scale = default_scale(q.shape[-1], softmax_scale)
    index = None
    if saliency_queries is not None:
        if causal:
            raise ValueError("saliency_queries needs causal=False: saliency is defined over the unmasked frame")
        index = checks.check_query_index(saliency_queries, q.shape[1], q.device)
    impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1]).name
    if not has_cache:
        k_cache = v_cache = None
    out, lse = attend(impl, q, k, v, k_cache, v_cache, scale, bool(causal))
    if index is None and not return_lse:
        return out
    sal = None if index is None else saliency_of(impl, q, k, lse, index, scale)
    return AttentionResult(out, lse if return_lse else None, sal)
