"""Per-head LayerNorm of q and k, then their 2D RoPE, from the qkv projection in one pass.

Eager PyTorch makes a block's q and k in about twenty launches (a contiguous copy and
a float32 cast per LayerNorm, the rotation's negations, concatenation, products and
sum, the final cast); this reads each q/k row of the qkv projection once and writes q
and k contiguous in the attention's dtype. Same float32 arithmetic as
``regvggt.ops.reference.qk_norm_rope_reference``.

RoPE here is the aggregator's: the head dim in quarters (a, b, c, d), the first half
rotating with the token's y, the second with its x, rotate-half within each half:
``x * cos + (-b, a, -d, c) * sin``.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import next_power_of_2, on_device
from ._launch import KernelLauncher


@triton.jit
def _norm_rotate(src, offs, partner_offs, valid, W, BIAS, offs_d, partner_d, d_valid, cos, sin_signed, head_dim, eps):
    """LayerNorm over D of the rows at ``src + offs`` (H, D), then the rotation; float32."""
    x = tl.load(src + offs, mask=valid, other=0.0).to(tl.float32)
    xp = tl.load(src + partner_offs, mask=valid, other=0.0).to(tl.float32)  # each element's rotation partner
    mean = tl.sum(x, axis=1) / head_dim
    centered = tl.where(valid, x - mean[:, None], 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(centered * centered, axis=1) / head_dim + eps)
    w = tl.load(W + offs_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    b = tl.load(BIAS + offs_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    wp = tl.load(W + partner_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    bp = tl.load(BIAS + partner_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    normed = centered * rstd[:, None] * w + b
    normed_partner = (xp - mean[:, None]) * rstd[:, None] * wp + bp
    return normed * cos + normed_partner * sin_signed


@triton.jit
def _qk_norm_rope_kernel(
    QKV, QW, QB, KW, KB, COS, SIN, Q, K,
    stride_b, stride_n, stride_which, stride_h, stride_cos, stride_qb, stride_qn, stride_qh,
    seqlen, heads, head_dim, eps,
    BLOCK_H: tl.constexpr, BLOCK_D: tl.constexpr,
):
    """One token per program: QKV (B,N,3,H,D) rows 0 and 1, weights (D,), COS/SIN (N,D) -> Q, K (B,N,H,D)."""
    pid = tl.program_id(0)
    off_b = (pid // seqlen).to(tl.int64)
    off_n = (pid % seqlen).to(tl.int64)
    offs_h = tl.arange(0, BLOCK_H)[:, None]
    offs_d = tl.arange(0, BLOCK_D)
    d_valid = offs_d < head_dim
    quarter = head_dim // 4
    first_of_pair = (offs_d // quarter) % 2 == 0  # a and c pair with b and d, a quarter further on
    partner_d = tl.where(first_of_pair, offs_d + quarter, offs_d - quarter)
    valid = (offs_h < heads) & d_valid[None, :]
    cos = tl.load(COS + off_n * stride_cos + offs_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    sin = tl.load(SIN + off_n * stride_cos + offs_d, mask=d_valid, other=0.0).to(tl.float32)[None, :]
    sin_signed = tl.where(first_of_pair[None, :], -sin, sin)
    src = QKV + off_b * stride_b + off_n * stride_n
    offs = offs_h * stride_h + offs_d[None, :]
    partner_offs = offs_h * stride_h + partner_d[None, :]
    dst = off_b * stride_qb + off_n * stride_qn + offs_h * stride_qh + offs_d[None, :]
    q = _norm_rotate(src, offs, partner_offs, valid, QW, QB, offs_d, partner_d, d_valid, cos, sin_signed, head_dim, eps)
    tl.store(Q + dst, q.to(Q.dtype.element_ty), mask=valid)
    k = _norm_rotate(src + stride_which, offs, partner_offs, valid, KW, KB, offs_d, partner_d, d_valid, cos,
                     sin_signed, head_dim, eps)
    tl.store(K + dst, k.to(K.dtype.element_ty), mask=valid)


_launch = KernelLauncher(_qk_norm_rope_kernel, num_tensors=9)


def qk_norm_rope(qkv, q_weight, q_bias, k_weight, k_bias, cos, sin, eps: float, out_dtype=None):
    """qkv (B,N,3,H,D) (unit stride in D), weights/biases (D,), cos/sin (N,D) -> q, k (B,N,H,D) contiguous,
    ``out_dtype`` (default qkv's). Shapes are checked by the caller (``regvggt.ops.qk_norm_rope``)."""
    B, N, _, H, D = qkv.shape
    q = torch.empty((B, N, H, D), dtype=out_dtype or qkv.dtype, device=qkv.device)
    k = torch.empty_like(q)
    if q.numel() == 0:
        return q, k
    block_h, block_d = next_power_of_2(H), next_power_of_2(D)
    with on_device(qkv.device):
        _launch(
            (B * N,),
            (qkv, q_weight, q_bias, k_weight, k_bias, cos, sin, q, k,
             *qkv.stride()[:4], cos.stride(0), *q.stride()[:3], N, H, D, float(eps)),
            (block_h, block_d),
            num_warps=min(8, max(1, block_h * block_d // 256)), num_stages=1,
        )
    return q, k


__all__ = ["qk_norm_rope"]
