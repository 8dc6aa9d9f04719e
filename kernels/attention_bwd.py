"""Attention backward: gradients of (out, lse) over ``[k_cache ; k]``, recomputed from the saved LSE.

FlashAttention-2's scheme, deterministic (every gradient element has one writer):

* ``_attn_bwd_dkdv_kernel``: one program per (batch, K/V head, key tile of the whole
  context). It walks every query tile of every query head of its group (GQA) and
  accumulates ``dV = P^T dO`` and ``dK = scale * dS^T Q`` in fp32 registers.
* ``_attn_bwd_dq_kernel``: one program per (batch, query head, query tile); it walks
  every key tile and accumulates ``dQ = scale * dS K``.

``P = exp(s - lse)`` from the forward's natural-log LSE, ``dS = P * (dP - delta)``
with ``dP = dO V^T`` and ``delta = rowsum(dO * O) - dlse`` (the LSE's own gradient
folds in there, since d lse / d s = P). Scores ``s`` are the forward's: scaled q.k,
softcap ``c * tanh(s / c)`` (its derivative ``1 - tanh^2`` multiplies dS), ALiBi
``-slope * |i + Lk - Sq - j|``, and the bottom-right aligned causal / window mask.
Head dims are padded to a power of two inside the kernel (masked loads), never on the host.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import LOG2E_C, cdiv, dot_acc, interpreting, next_power_of_2, on_device, unit_last_stride


@triton.jit
def _context_rows(KC, K, off_b_c, off_b_k, stride_cs, stride_ks, rows, L, Lk, offs_d, d_valid):
    """(BLOCK_N, HEAD_DIM) rows ``rows`` of ``[KC ; K]`` for one (batch, K/V head); 0 outside."""
    in_cache = rows < L
    in_frame = (rows >= L) & (rows < Lk)
    c = tl.load(KC + off_b_c + rows[:, None] * stride_cs + offs_d[None, :],
                mask=in_cache[:, None] & d_valid[None, :], other=0.0)
    f = tl.load(K + off_b_k + (rows - L)[:, None] * stride_ks + offs_d[None, :],
                mask=in_frame[:, None] & d_valid[None, :], other=0.0)
    return tl.where(in_cache[:, None], c, f)


@triton.jit
def _store_context_rows(DKC, DK, off_b_c, off_b_k, stride_cs, stride_ks, rows, L, Lk, offs_d, d_valid, value):
    in_cache = rows < L
    in_frame = (rows >= L) & (rows < Lk)
    tl.store(DKC + off_b_c + rows[:, None] * stride_cs + offs_d[None, :], value,
             mask=in_cache[:, None] & d_valid[None, :])
    tl.store(DK + off_b_k + (rows - L)[:, None] * stride_ks + offs_d[None, :], value,
             mask=in_frame[:, None] & d_valid[None, :])


@triton.jit
def _probabilities(q, k, lse, offs_m, offs_n, Sq, Lk, qk_scale, softcap, slope, win_left, win_right,
                   PRECISION: tl.constexpr, UPCAST: tl.constexpr, HAS_SOFTCAP: tl.constexpr,
                   HAS_ALIBI: tl.constexpr, HAS_WINDOW: tl.constexpr):
    """-> P (BLOCK_M, BLOCK_N) fp32 of the forward, and the softcap derivative (1 where none)."""
    s = dot_acc(q, tl.trans(k), tl.zeros([q.shape[0], k.shape[0]], dtype=tl.float32), PRECISION, UPCAST) * qk_scale
    deriv = tl.full(s.shape, 1.0, tl.float32)
    if HAS_SOFTCAP:
        t = 1.0 - 2.0 / (tl.exp(2.0 * s / softcap) + 1.0)  # tanh(s / softcap), saturating to +-1
        s = softcap * t
        deriv = 1.0 - t * t
    shift = Lk - Sq
    dist = (offs_m[:, None] + shift) - offs_n[None, :]  # >= 0 left of the diagonal
    if HAS_ALIBI:
        s = s - slope * tl.abs(dist).to(tl.float32)
    visible = (offs_m < Sq)[:, None] & (offs_n < Lk)[None, :]
    if HAS_WINDOW:
        visible = visible & ((win_right < 0) | (dist >= -win_right)) & ((win_left < 0) | (dist <= win_left))
    lse_ref = tl.where(lse == float("-inf"), float("inf"), lse)  # a row that saw no key has P = 0
    p = tl.where(visible, tl.math.exp2((s - lse_ref[:, None]) * LOG2E_C), 0.0)
    return p, deriv


@triton.jit(do_not_specialize=["Sq", "L", "Sk"])
def _attn_bwd_dkdv_kernel(
    Q, K, V, KC, VC, DO, LSE, DELTA, DK, DV, DKC, DVC, SLOPES,
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_kcb, stride_kch, stride_kcs,
    stride_vcb, stride_vch, stride_vcs,
    stride_dob, stride_dos, stride_doh,
    stride_sb,
    H, HK, Sq, L, Sk, D, qk_scale, softcap, win_left, win_right,
    HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    HAS_SOFTCAP: tl.constexpr, HAS_ALIBI: tl.constexpr, HAS_WINDOW: tl.constexpr,
):
    """Grid (cdiv(L + Sk, BLOCK_N), B * HK). DK/DV (B,Sk,HK,D) and DKC/DVC (B,HK,L,D) contiguous;
    LSE/DELTA (B,H,Sq) fp32 contiguous."""
    pid_n = tl.program_id(0)
    pid_bh = tl.program_id(1)
    off_b = (pid_bh // HK).to(tl.int64)
    off_hk = (pid_bh % HK).to(tl.int64)
    group = H // HK
    Lk = L + Sk
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    d_valid = offs_d < D

    k = _context_rows(KC, K, off_b * stride_kcb + off_hk * stride_kch, off_b * stride_kb + off_hk * stride_kh,
                      stride_kcs, stride_ks, offs_n, L, Lk, offs_d, d_valid)
    v = _context_rows(VC, V, off_b * stride_vcb + off_hk * stride_vch, off_b * stride_vb + off_hk * stride_vh,
                      stride_vcs, stride_vs, offs_n, L, Lk, offs_d, d_valid)
    dk = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
    dv = tl.zeros([BLOCK_N, HEAD_DIM], dtype=tl.float32)
    for g in range(group):
        off_h = off_hk * group + g
        slope = 0.0
        if HAS_ALIBI:
            slope = tl.load(SLOPES + off_b * stride_sb + off_h)
        for start_m in range(0, Sq, BLOCK_M):
            offs_m = start_m + tl.arange(0, BLOCK_M)
            m_valid = offs_m < Sq
            qd_mask = m_valid[:, None] & d_valid[None, :]
            q = tl.load(Q + off_b * stride_qb + off_h * stride_qh + offs_m[:, None] * stride_qs + offs_d[None, :],
                        mask=qd_mask, other=0.0)
            do = tl.load(DO + off_b * stride_dob + off_h * stride_doh + offs_m[:, None] * stride_dos
                         + offs_d[None, :], mask=qd_mask, other=0.0)
            row = (off_b * H + off_h) * Sq + offs_m
            lse = tl.load(LSE + row, mask=m_valid, other=0.0)
            delta = tl.load(DELTA + row, mask=m_valid, other=0.0)
            p, deriv = _probabilities(q, k, lse, offs_m, offs_n, Sq, Lk, qk_scale, softcap, slope, win_left,
                                      win_right, PRECISION, UPCAST, HAS_SOFTCAP, HAS_ALIBI, HAS_WINDOW)
            dv = dot_acc(tl.trans(p.to(do.dtype)), do, dv, PRECISION, UPCAST)
            dp = dot_acc(do, tl.trans(v), tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32), PRECISION, UPCAST)
            ds = p * (dp - delta[:, None]) * deriv
            dk = dot_acc(tl.trans(ds.to(q.dtype)), q, dk, PRECISION, UPCAST)
    dk = dk * qk_scale
    _store_context_rows(DKC, DK, (off_b * HK + off_hk) * L * D, off_b * Sk * HK * D + off_hk * D, D, HK * D,
                        offs_n, L, Lk, offs_d, d_valid, dk.to(DK.dtype.element_ty))
    _store_context_rows(DVC, DV, (off_b * HK + off_hk) * L * D, off_b * Sk * HK * D + off_hk * D, D, HK * D,
                        offs_n, L, Lk, offs_d, d_valid, dv.to(DV.dtype.element_ty))


@triton.jit(do_not_specialize=["Sq", "L", "Sk"])
def _attn_bwd_dq_kernel(
    Q, K, V, KC, VC, DO, LSE, DELTA, DQ, SLOPES,
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_kcb, stride_kch, stride_kcs,
    stride_vcb, stride_vch, stride_vcs,
    stride_dob, stride_dos, stride_doh,
    stride_sb,
    H, HK, Sq, L, Sk, D, qk_scale, softcap, win_left, win_right,
    HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    HAS_SOFTCAP: tl.constexpr, HAS_ALIBI: tl.constexpr, HAS_WINDOW: tl.constexpr,
):
    """Grid (cdiv(Sq, BLOCK_M), B * H). DQ (B,Sq,H,D) contiguous."""
    pid_m = tl.program_id(0)
    pid_bh = tl.program_id(1)
    off_b = (pid_bh // H).to(tl.int64)
    off_h = (pid_bh % H).to(tl.int64)
    off_hk = off_h // (H // HK)
    Lk = L + Sk
    offs_m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    offs_d = tl.arange(0, HEAD_DIM)
    d_valid = offs_d < D
    m_valid = offs_m < Sq
    qd_mask = m_valid[:, None] & d_valid[None, :]
    q = tl.load(Q + off_b * stride_qb + off_h * stride_qh + offs_m[:, None] * stride_qs + offs_d[None, :],
                mask=qd_mask, other=0.0)
    do = tl.load(DO + off_b * stride_dob + off_h * stride_doh + offs_m[:, None] * stride_dos + offs_d[None, :],
                 mask=qd_mask, other=0.0)
    row = (off_b * H + off_h) * Sq + offs_m
    lse = tl.load(LSE + row, mask=m_valid, other=0.0)
    delta = tl.load(DELTA + row, mask=m_valid, other=0.0)
    slope = 0.0
    if HAS_ALIBI:
        slope = tl.load(SLOPES + off_b * stride_sb + off_h)
    dq = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)
    for start_n in range(0, Lk, BLOCK_N):
        offs_n = start_n + tl.arange(0, BLOCK_N)
        k = _context_rows(KC, K, off_b * stride_kcb + off_hk * stride_kch, off_b * stride_kb + off_hk * stride_kh,
                          stride_kcs, stride_ks, offs_n, L, Lk, offs_d, d_valid)
        v = _context_rows(VC, V, off_b * stride_vcb + off_hk * stride_vch, off_b * stride_vb + off_hk * stride_vh,
                          stride_vcs, stride_vs, offs_n, L, Lk, offs_d, d_valid)
        p, deriv = _probabilities(q, k, lse, offs_m, offs_n, Sq, Lk, qk_scale, softcap, slope, win_left, win_right,
                                  PRECISION, UPCAST, HAS_SOFTCAP, HAS_ALIBI, HAS_WINDOW)
        dp = dot_acc(do, tl.trans(v), tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32), PRECISION, UPCAST)
        ds = p * (dp - delta[:, None]) * deriv
        dq = dot_acc(ds.to(k.dtype), k, dq, PRECISION, UPCAST)
    tl.store(DQ + ((off_b * Sq + offs_m[:, None]) * H + off_h) * D + offs_d[None, :], (dq * qk_scale).to(
        DQ.dtype.element_ty), mask=qd_mask)


def _tiles(dtype: torch.dtype, head_dim: int) -> tuple[int, int, int]:
    """(BLOCK_M, BLOCK_N, num_warps): two (BLOCK, D) fp32 accumulators per program."""
    if interpreting():
        return 16, 16, 4
    if dtype == torch.float32 or head_dim > 64:
        return 32, 32, 4
    return 64, 64, 4


def attention_backward(grad_out, grad_lse, q, k, v, k_cache, v_cache, out, lse, *, softmax_scale: float,
                       causal: bool = False, window_size=(-1, -1), softcap: float = 0.0, alibi_slopes=None):
    """Gradients of ``attention_with_lse``'s (out, lse).

    grad_out (B,Sq,H,D), grad_lse (B,H,Sq) or None, q (B,Sq,H,D), k/v (B,Sk,HK,D),
    k_cache/v_cache (B,HK,L,D) or None, out/lse the forward's -> dq, dk, dv, dk_cache,
    dv_cache (None without a cache), each in its input's dtype. Any strides with a unit
    last stride; any head dim up to 256; HK divides H.
    """
    q, k, v, grad_out = (unit_last_stride(t) for t in (q, k, v, grad_out))
    B, Sq, H, D = q.shape
    Sk, HK = k.shape[1], k.shape[2]
    has_cache = k_cache is not None
    if has_cache:
        k_cache, v_cache = unit_last_stride(k_cache), unit_last_stride(v_cache)
        L = k_cache.shape[2]
    else:
        k_cache, v_cache, L = k, v, 0  # never dereferenced
    delta = (grad_out.float() * out.float()).sum(-1).transpose(1, 2)  # (B,H,Sq)
    if grad_lse is not None:
        delta = delta - grad_lse.float()
    delta = delta.contiguous()
    lse = lse.float().contiguous()
    dq = torch.empty((B, Sq, H, D), dtype=q.dtype, device=q.device)
    dk = torch.empty((B, Sk, HK, D), dtype=k.dtype, device=q.device)
    dv = torch.empty((B, Sk, HK, D), dtype=v.dtype, device=q.device)
    dkc = torch.empty((B, HK, L, D), dtype=k.dtype, device=q.device)
    dvc = torch.empty((B, HK, L, D), dtype=v.dtype, device=q.device)
    left, right = window_size
    if causal:
        right = 0
    has_window = left >= 0 or right >= 0
    slopes = alibi_slopes
    slope_stride = 0
    if slopes is not None:
        slopes = slopes.float().contiguous()
        slope_stride = H if slopes.dim() == 2 else 0
    bm, bn, nw = _tiles(q.dtype, D)
    strides = (
        *q.stride()[:3], *k.stride()[:3], *v.stride()[:3],
        *((*k_cache.stride()[:3], *v_cache.stride()[:3]) if has_cache else (0,) * 6),
        *grad_out.stride()[:3], slope_stride,
        H, HK, Sq, L, Sk, D, float(softmax_scale), float(softcap), int(left), int(right),
    )
    constexprs = dict(
        HEAD_DIM=max(16, next_power_of_2(D)), BLOCK_M=bm, BLOCK_N=bn,
        PRECISION="ieee" if q.dtype == torch.float32 else "tf32",
        UPCAST=interpreting() and q.dtype == torch.bfloat16,
        HAS_SOFTCAP=softcap > 0.0, HAS_ALIBI=slopes is not None, HAS_WINDOW=has_window,
        num_warps=nw, num_stages=1 if interpreting() else 2,
    )
    slopes_arg = slopes if slopes is not None else lse
    with on_device(q.device):
        _attn_bwd_dkdv_kernel[(cdiv(L + Sk, bn), B * HK)](
            q, k, v, k_cache, v_cache, grad_out, lse, delta, dk, dv, dkc, dvc, slopes_arg, *strides, **constexprs)
        _attn_bwd_dq_kernel[(cdiv(Sq, bm), B * H)](
            q, k, v, k_cache, v_cache, grad_out, lse, delta, dq, slopes_arg, *strides, **constexprs)
    return dq, dk, dv, (dkc if has_cache else None), (dvc if has_cache else None)


__all__ = ["attention_backward"]
