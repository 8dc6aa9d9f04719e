"""Pure-PyTorch reference of every kernel: the definition of correct.

Runs on any device and in float64. Layouts follow flash-attn:

* ``q, k, v``            ``(B, S, H, D)``
* ``k_cache, v_cache``   ``(B, H, L, D)``   (memory / arena prefix)
* ``lse``                ``(B, H, Sq)``     float32, natural log
* ``saliency``           ``(B, H, Sk)``     float32 (float64 for float64 inputs)
* ``index``              ``(B, H, topk)``   int64, ascending

Arithmetic is float32 (float64 for float64 inputs); outputs come back in the
input dtype, LSE and saliency in float32 unless the inputs are float64.
"""

from __future__ import annotations

import math

import torch


def stats_dtype(dtype: torch.dtype) -> torch.dtype:
    """Arithmetic, LSE and saliency dtype for inputs of ``dtype``: float64 for float64, else float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def default_scale(headdim: int, softmax_scale: float | None) -> float:
    return 1.0 / math.sqrt(headdim) if softmax_scale is None else float(softmax_scale)


def attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: torch.Tensor | None = None,
    v_cache: torch.Tensor | None = None,
    softmax_scale: float | None = None,
    causal: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over ``[k_cache ; k]``.

    q (B,Sq,H,D), k/v (B,Sk,H,D), k_cache/v_cache (B,H,L,D) or None
    -> out (B,Sq,H,D) in q.dtype, lse (B,H,Sq).
    ``causal`` is bottom-right aligned over the whole context (as flash-attn):
    query i sees key j iff j <= i + (L + Sk - Sq).
    """
    acc = stats_dtype(q.dtype)
    scale = default_scale(q.shape[-1], softmax_scale)
    qh = q.transpose(1, 2).to(acc)  # (B,H,Sq,D)
    kh = k.transpose(1, 2).to(acc)
    vh = v.transpose(1, 2).to(acc)
    if k_cache is not None:
        kh = torch.cat([k_cache.to(acc), kh], dim=2)
        vh = torch.cat([v_cache.to(acc), vh], dim=2)
    scores = (qh @ kh.transpose(-1, -2)) * scale  # (B,H,Sq,Lk)
    if causal:
        sq, lk = scores.shape[-2:]
        qi = torch.arange(sq, device=q.device)[:, None]
        kj = torch.arange(lk, device=q.device)[None, :]
        scores = scores.masked_fill(kj > qi + (lk - sq), float("-inf"))
    lse = torch.logsumexp(scores, dim=-1)  # (B,H,Sq); -inf for a fully masked row
    probs = torch.exp(scores - lse[..., None]).nan_to_num(0.0)
    out = (probs @ vh).transpose(1, 2).to(q.dtype).contiguous()  # (B,Sq,H,D) row-major, as the kernels
    return out, lse.to(acc)


def saliency_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    lse: torch.Tensor,
    query_index: torch.Tensor,
    softmax_scale: float | None = None,
) -> torch.Tensor:
    """Column sums of the normalized attention of the sampled queries.

    q (B,Sq,H,D), k (B,Sk,H,D), lse (B,H,Sq) over the *whole* context,
    query_index (Nq,) rows of q -> saliency (B,H,Sk):
    ``S_j = sum_i exp(q_i . k_j * scale - lse_i)`` for i in query_index.
    """
    acc = stats_dtype(q.dtype)
    scale = default_scale(q.shape[-1], softmax_scale)
    qs = q[:, query_index].transpose(1, 2).to(acc)  # (B,H,Nq,D)
    kh = k.transpose(1, 2).to(acc)  # (B,H,Sk,D)
    scores = (qs @ kh.transpose(-1, -2)) * scale - lse[:, :, query_index, None].to(acc)
    return torch.exp(scores).sum(dim=2)


def topk_reference(saliency: torch.Tensor, topk: int) -> torch.Tensor:
    """Indices of the ``topk`` largest values along the last dim, ascending.

    saliency (..., Sk) -> (..., topk) int64. Ties break toward the lower index.
    """
    order = torch.sort(saliency, dim=-1, descending=True, stable=True).indices
    return order[..., :topk].sort(dim=-1).values


def select_reference(saliency: torch.Tensor, topk: int, head_specific: bool = True) -> torch.Tensor:
    """The rows each head keeps: saliency (B,H,Sk) -> (B,H,topk) ascending.

    ``head_specific=False`` ranks the head-averaged saliency, so every head keeps
    the same rows (the paper's ablation).
    """
    if not head_specific:
        saliency = saliency.mean(dim=1, keepdim=True).expand_as(saliency)
    return topk_reference(saliency, topk)


def gather_append_reference(
    k: torch.Tensor,
    v: torch.Tensor,
    index: torch.Tensor,
    arena_k: torch.Tensor,
    arena_v: torch.Tensor,
    start: int,
) -> None:
    """Write the chosen rows of the current frame into the arena, in place.

    k/v (B,Sk,H,D), index (B,H,n) -> arena_k/arena_v (B,H,C,D) rows
    [start, start+n) receive ``k[b, index[b,h,i], h]``.
    """
    n = index.shape[-1]
    gidx = index[..., None].expand(-1, -1, -1, k.shape[-1])
    arena_k[:, :, start : start + n] = k.transpose(1, 2).gather(2, gidx).to(arena_k.dtype)
    arena_v[:, :, start : start + n] = v.transpose(1, 2).gather(2, gidx).to(arena_v.dtype)


def regulate_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    lse: torch.Tensor,
    query_index: torch.Tensor,
    topk: int,
    arena_k: torch.Tensor,
    arena_v: torch.Tensor,
    start: int,
    softmax_scale: float | None = None,
    head_specific: bool = True,
) -> torch.Tensor:
    """Saliency -> top-k -> gather into the arena at ``start``; returns (B,H,topk).

    With ``head_specific=False`` the saliency is averaged over heads and every
    head keeps the same indices (the paper's ablation).
    """
    index = select_reference(saliency_reference(q, k, lse, query_index, softmax_scale), topk, head_specific)
    gather_append_reference(k, v, index, arena_k, arena_v, start)
    return index
