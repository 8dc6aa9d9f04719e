"""Pure-PyTorch reference of every kernel: the definition of correct.

Runs on any device, any head dim, and in float64. Layouts follow flash-attn
(``Hk`` K/V heads divide the ``H`` query heads: GQA / MQA):

* ``q``                  ``(B, Sq, H, D)``
* ``k, v``               ``(B, Sk, Hk, D)``
* ``k_cache, v_cache``   ``(B, Hk, L, D)``  (memory / arena prefix)
* ``lse``                ``(B, H, Sq)``     float32, natural log
* ``saliency``           ``(B, Hk, Sk)``    float32 (float64 for float64 inputs)
* ``index``              ``(B, Hk, topk)``  int64, ascending

Arithmetic is float32 (float64 for float64 inputs); outputs come back in the
input dtype, LSE and saliency in float32 unless the inputs are float64.

NaN in, NaN out (as flash-attn and SDPA): a NaN in query row i makes out row i
and lse i NaN; a NaN in key j makes every row that sees key j NaN; a NaN in
value j makes every row that sees key j NaN in that channel (rows that do not see
it may be NaN too: the kernels multiply masked keys by 0 within a tile, as
flash-attn does). Only a row that sees no key at all is defined whatever the
inputs: out 0, lse -inf. A NaN saliency ranks above every number in the top-k
(as ``torch.sort`` and ``torch.topk`` rank it), ties toward the lower index.
"""

from __future__ import annotations

import math

import torch

from .checks import check_real


def stats_dtype(dtype: torch.dtype) -> torch.dtype:
    """Arithmetic, LSE and saliency dtype for inputs of ``dtype``: float64 for float64, else float32."""
    return torch.float64 if dtype == torch.float64 else torch.float32


def default_scale(headdim: int, softmax_scale: float | None) -> float:
    """``softmax_scale`` (a finite real number), else 1/sqrt(headdim)."""
    if softmax_scale is None:
        if headdim < 1:
            raise ValueError(f"headdim must be >= 1, got {headdim}")
        return 1.0 / math.sqrt(headdim)
    return check_real("softmax_scale", softmax_scale)


def _group(t: torch.Tensor, nheads: int) -> torch.Tensor:
    """(B, Hk, ...) K/V heads -> (B, H, ...): query head h reads K/V head h // (H // Hk) (GQA / MQA)."""
    return t if t.shape[1] == nheads else t.repeat_interleave(nheads // t.shape[1], dim=1)


def visible_keys(seqlen_q: int, seqlen_k: int, causal: bool, window_size=(-1, -1), device=None):
    """(Sq, Lk) bool: which of the ``Lk`` context keys query ``i`` sees, or None when it sees all.

    Bottom-right aligned over the whole context, as flash-attn: with
    ``shift = Lk - Sq`` query i sees key j iff ``i + shift - left <= j <= i + shift + right``;
    a negative bound is unlimited, and ``causal`` sets ``right = 0``.
    """
    left, right = window_size
    if causal:
        right = 0
    if left < 0 and right < 0:
        return None
    qi = torch.arange(seqlen_q, device=device)[:, None] + (seqlen_k - seqlen_q)
    kj = torch.arange(seqlen_k, device=device)[None, :]
    visible = torch.ones(seqlen_q, seqlen_k, dtype=torch.bool, device=device)
    if right >= 0:
        visible &= kj <= qi + right
    if left >= 0:
        visible &= kj >= qi - left
    return visible


def scores_reference(q, keys, softmax_scale, causal=False, window_size=(-1, -1), softcap=0.0, alibi_slopes=None):
    """Attention logits of every query over the whole context, in the arithmetic dtype.

    q (B,Sq,H,D), keys (B,H,Lk,D) already grouped to H heads -> (B,H,Sq,Lk):
    ``s = q.k * scale``, then ``softcap * tanh(s / softcap)`` when softcap > 0,
    plus ALiBi's ``-slope * |i + Lk - Sq - j|`` (slopes (H,) or (B,H)), and
    ``-inf`` where the mask hides the key.
    """
    acc = stats_dtype(q.dtype)
    scores = (q.transpose(1, 2).to(acc) @ keys.to(acc).transpose(-1, -2)) * softmax_scale
    if softcap > 0.0:
        scores = softcap * torch.tanh(scores / softcap)
    sq, lk = scores.shape[-2:]
    if alibi_slopes is not None:
        slopes = alibi_slopes.to(acc).reshape(-1 if alibi_slopes.dim() == 2 else 1, scores.shape[1], 1, 1)
        dist = (torch.arange(sq, device=q.device)[:, None] + (lk - sq) - torch.arange(lk, device=q.device)[None, :])
        scores = scores - slopes * dist.abs().to(acc)
    visible = visible_keys(sq, lk, causal, window_size, q.device)
    if visible is not None:
        scores = scores.masked_fill(~visible, float("-inf"))
    return scores


def attention_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: torch.Tensor | None = None,
    v_cache: torch.Tensor | None = None,
    softmax_scale: float | None = None,
    causal: bool = False,
    window_size: tuple[int, int] = (-1, -1),
    softcap: float = 0.0,
    alibi_slopes: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over ``[k_cache ; k]``, flash-attn's ``flash_attn_func`` semantics.

    q (B,Sq,H,D), k/v (B,Sk,Hk,D), k_cache/v_cache (B,Hk,L,D) or None, Hk dividing H
    -> out (B,Sq,H,D) in q.dtype, lse (B,H,Sq) (natural log; -inf for a query that sees no key).
    Masks (``causal``, ``window_size``) are bottom-right aligned over the whole context
    (``visible_keys``); ``softcap`` and ``alibi_slopes`` as in ``scores_reference``.
    """
    acc = stats_dtype(q.dtype)
    scale = default_scale(q.shape[-1], softmax_scale)
    if softcap != 0.0:
        softcap = check_real("softcap", softcap)
    h = q.shape[2]
    kh, vh = k.transpose(1, 2).to(acc), v.transpose(1, 2).to(acc)  # (B,Hk,Sk,D)
    if k_cache is not None:
        kh = torch.cat([k_cache.to(acc), kh], dim=2)
        vh = torch.cat([v_cache.to(acc), vh], dim=2)
    scores = scores_reference(q, _group(kh, h), scale, causal, window_size, softcap, alibi_slopes)
    lse = torch.logsumexp(scores, dim=-1)  # (B,H,Sq)
    probs = torch.exp(scores - lse[..., None])  # NaN scores stay NaN: NaN in, NaN out
    masked = causal or window_size[0] >= 0 or window_size[1] >= 0
    if masked:  # a row that sees no key has probs (-inf) - (-inf) = NaN: it is out 0, lse -inf
        no_key = torch.isneginf(lse)[..., None]
        probs = probs.masked_fill(no_key, 0.0)
    out = probs @ _group(vh, h)
    if masked:  # 0 * a NaN value is still NaN
        out = out.masked_fill(no_key, 0.0)
    out = out.transpose(1, 2).to(q.dtype).contiguous()  # (B,Sq,H,D) row-major, as the kernels
    return out, lse.to(acc)  # autocast may have run the products in 16 bits


def attention_backward_reference(grad_out, grad_lse, q, k, v, k_cache, v_cache, softmax_scale, causal=False,
                                 window_size=(-1, -1), softcap=0.0, alibi_slopes=None):
    """Gradients of ``attention_reference``'s (out, lse) -> (dq, dk, dv, dk_cache, dv_cache).

    Recomputes the forward in the arithmetic dtype under autograd; ``grad_lse`` may be
    None. Cache gradients are None without a cache. Each gradient has its input's dtype.
    """
    acc = stats_dtype(q.dtype)
    has_cache = k_cache is not None
    inputs = [t.detach().to(acc).requires_grad_() for t in ((q, k, v, k_cache, v_cache) if has_cache else (q, k, v))]
    with torch.enable_grad():
        out, lse = attention_reference(*inputs[:3], *(inputs[3:] if has_cache else (None, None)), softmax_scale,
                                       causal, window_size, softcap, alibi_slopes)
        out = out.to(acc)  # the output rounding is not differentiated
        outputs, grads = [out], [grad_out.to(acc)]
        if grad_lse is not None:
            # rows that see no key have lse = -inf and no gradient
            outputs.append(torch.where(torch.isfinite(lse), lse, torch.zeros_like(lse)))
            grads.append(grad_lse.to(acc))
        result = torch.autograd.grad(outputs, inputs, grads, allow_unused=True)
    originals = (q, k, v, k_cache, v_cache)
    result = [torch.zeros_like(x) if g is None else g.to(x.dtype) for g, x in zip(result, originals)]
    return (*result, *((None, None) if not has_cache else ()))


def saliency_reference(
    q: torch.Tensor,
    k: torch.Tensor,
    lse: torch.Tensor,
    query_index: torch.Tensor,
    softmax_scale: float | None = None,
) -> torch.Tensor:
    """Column sums of the normalized attention of the sampled queries.

    q (B,Sq,H,D), k (B,Sk,Hk,D), lse (B,H,Sq) over the *whole* context,
    query_index (Nq,) rows of q -> saliency (B,Hk,Sk):
    ``S_j = sum_i exp(q_i . k_j * scale - lse_i)`` for i in query_index, summed
    over the query heads that share K/V head (GQA: ``H // Hk`` of them).
    A row outside [0, Sq) is never read: it counts as q_i = 0, lse_i = +inf, i.e. adds 0
    (as the kernels mask it; the API's checks reject such an index before any backend runs).
    """
    acc = stats_dtype(q.dtype)
    scale = default_scale(q.shape[-1], softmax_scale)
    b, sq, h, _ = q.shape
    hk = k.shape[2]
    query_index = query_index.to(q.device)  # an index may live on the CPU beside CUDA q
    rows = query_index.clamp(0, max(sq - 1, 0))
    valid = (rows == query_index)[:, None]  # (Nq, 1)
    qs = torch.where(valid[..., None], q[:, rows], 0).transpose(1, 2).to(acc)  # (B,H,Nq,D)
    lse_s = torch.where(valid.T, lse[:, :, rows], float("inf"))[..., None].to(acc)  # (B,H,Nq,1)
    kh = _group(k.transpose(1, 2).to(acc), h)  # (B,H,Sk,D)
    scores = (qs @ kh.transpose(-1, -2)) * scale - lse_s
    return torch.exp(scores).sum(dim=2).reshape(b, hk, h // hk, -1).sum(dim=2)


def topk_reference(saliency: torch.Tensor, topk: int) -> torch.Tensor:
    """Indices of the ``topk`` largest values along the last dim, ascending.

    saliency (..., Sk) -> (..., topk) int64. Ties break toward the lower index.
    """
    order = torch.sort(saliency, dim=-1, descending=True, stable=True).indices
    return order[..., :topk].sort(dim=-1).values


def select_reference(saliency: torch.Tensor, topk: int, head_specific: bool = True) -> torch.Tensor:
    """The rows each K/V head keeps: saliency (B,Hk,Sk) -> (B,Hk,topk) ascending.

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

    k/v (B,Sk,Hk,D), index (B,Hk,n) -> arena_k/arena_v (B,Hk,C,D) rows
    [start, start+n) receive ``k[b, index[b,h,i], h]``; they must lie in [0, C).
    """
    n = index.shape[-1]
    if start < 0 or n > min(arena_k.shape[2], arena_v.shape[2]) - start:  # no sum: a NumPy int64 would wrap
        raise ValueError(f"gather_append: rows [start, start + n) with start = {start} and n = {n} exceed the "
                         f"arena capacity C = {arena_k.shape[2]}")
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
    """Saliency -> top-k -> gather into the arena at ``start``; returns (B,Hk,topk).

    With ``head_specific=False`` the saliency is averaged over heads and every
    head keeps the same indices (the paper's ablation).
    """
    index = select_reference(saliency_reference(q, k, lse, query_index, softmax_scale), topk, head_specific)
    gather_append_reference(k, v, index, arena_k, arena_v, start)
    return index


def add_layer_norm_reference(
    x: torch.Tensor,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    eps: float,
    residual: torch.Tensor | None = None,
    gamma: torch.Tensor | None = None,
    out_dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A block's residual add and LayerNorm: x (..., C) [+ residual (..., C) * gamma (C,)] -> (sum, normed).

    ``sum`` is x without a residual, else ``x + residual * gamma`` in PyTorch's promoted dtype;
    ``normed`` = LayerNorm over C of ``sum`` in float32 (float64 for float64), in ``out_dtype``
    (default x's): what autocast's float32 LayerNorm and the next Linear's cast compute.
    """
    total = x if residual is None else x + residual * gamma
    stats = stats_dtype(total.dtype)
    normed = torch.nn.functional.layer_norm(
        total.to(stats), (x.shape[-1],), None if weight is None else weight.to(stats),
        None if bias is None else bias.to(stats), eps)
    return total, normed.to(out_dtype or x.dtype)


def rope_2d_reference(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """The aggregator's 2D RoPE: x (B,N,H,D), cos/sin broadcastable to it -> ``x * cos + rot(x) * sin``, where
    rot turns the quarters (a, b, c, d) of D into (-b, a, -d, c): rotate-half within each half (y, then x)."""
    a, b, c, d = x.chunk(4, dim=-1)
    return x * cos + torch.cat((-b, a, -d, c), dim=-1) * sin


def qk_norm_rope_reference(
    qkv: torch.Tensor,
    q_weight: torch.Tensor,
    q_bias: torch.Tensor,
    k_weight: torch.Tensor,
    k_bias: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    eps: float,
    out_dtype: torch.dtype | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-head LayerNorm of q and k, then 2D RoPE: qkv (B,N,3,H,D), weights (D,), cos/sin (N,D) -> q, k (B,N,H,D).

    float32 arithmetic (float64 for float64), the result in ``out_dtype`` (default qkv's): what
    autocast's float32 LayerNorm, the rotation in float32 and the cast to v's dtype compute.
    """
    stats = stats_dtype(qkv.dtype)
    rot_cos, rot_sin = cos[:, None].to(stats), sin[:, None].to(stats)

    def one(t, weight, bias):
        t = torch.nn.functional.layer_norm(t.to(stats), (t.shape[-1],), weight.to(stats), bias.to(stats), eps)
        return rope_2d_reference(t, rot_cos, rot_sin).to(out_dtype or qkv.dtype)

    return one(qkv[:, :, 0], q_weight, q_bias), one(qkv[:, :, 1], k_weight, k_bias)


def upsample_bilinear_add_reference(x: torch.Tensor, size: tuple[int, int],
                                    add: torch.Tensor | None = None) -> torch.Tensor:
    """Bilinear upsampling with aligned corners, then an add: x (B,C,H,W) -> (B,C,*size) [+ add (1 or B,C,*size)]."""
    out = torch.nn.functional.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)
    return out if add is None else out + add


def bias_add_reference(y: torch.Tensor, bias: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """A convolution's bias, added in place as PyTorch's convolution adds it, then ``add`` as the eager add after
    the convolution: y (B,C,H,W), bias (C,), add (B or 1,C,H,W) -> y."""
    y.add_(bias.view(1, -1, 1, 1))
    return y if add is None else y.add_(add)


def sum_relu_reference(x: torch.Tensor, y: torch.Tensor, z: torch.Tensor,
                       bias: torch.Tensor | None = None) -> torch.Tensor:
    """A DPT fusion block's join: ``relu(x + ((y + bias) + z))``, as eager PyTorch's adds and ReLU; y is the
    lateral unit's last convolution, bias (C,) its bias where it ran without it."""
    if bias is not None:
        y = y + bias.view(1, -1, 1, 1)
    return torch.relu(x + (y + z))


def linear_rows_reference(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                          gelu: bool = False) -> torch.Tensor:
    """A Linear layer, then ``nn.GELU()`` (exact, erf) with ``gelu``: x (..., K), weight (N, K) -> (..., N)."""
    out = torch.nn.functional.linear(x, weight, bias)
    return torch.nn.functional.gelu(out) if gelu else out
