"""Kernel 1 for one query per (batch, head): the camera trunk's cached attention.

Same result as ``attention.attention_with_lse`` for Sq = 1 (causal masking is then a
no-op), which routes such calls here. Elementwise scores over split KV ranges of
``[k_cache ; k]``; the last split of each head to finish merges the partials by their
LSE (``_merge_splits``: kernel 1's ``_common.merge_partials`` merges a query tile's rows split by split,
this one row's splits a chunk at a time).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from . import tuning
from ._common import LN2_C, cdiv, last_to_finish, memory_args, new_partials, on_device, zeroed_tickets
from ._launch import KernelLauncher


@triton.jit(do_not_specialize=["BH", "L", "tiles_per_split"])  # L, tiles: move every frame (no recompiles); BH as above
def _attn_decode_kernel(
    Q, K, V, KC, VC, O, LSE, OP, LP, TICKETS,
    stride_qb, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_kcb, stride_kch, stride_kcs,
    stride_vcb, stride_vch, stride_vcs,
    stride_ob, stride_oh,
    stride_lb, stride_lh,
    H, BH, Sk, L, qk_scale, tiles_per_split, group,
    HEAD_DIM: tl.constexpr, BLOCK_N: tl.constexpr, HAS_CACHE: tl.constexpr, D: tl.constexpr,
    MERGE_CHUNK: tl.constexpr,
):
    """One query per (batch, head) over ``[KC ; K]``: grid (B*H, splits), one KV range each.

    Q (B,1,H,D), K/V (B,Sk,HK,D), KC/VC (B,HK,L,D) (head h reads K/V head h // group), D padded
    to HEAD_DIM by masked loads -> O (B,1,H,D), LSE (B,H,1), through OP (splits,B*H,HEAD_DIM) normalized fp32
    partials and LP (splits,B*H) base-2 LSE, merged by the last split of the head to
    finish (ticket TICKETS[b*h]). Always this way, even with one split: the stream's
    growing memory then never switches variants (a mid-stream compile, ~0.4 s).
    A 1-row tile would waste 15/16 of a ``tl.dot`` (and its FMA form spills at D=128),
    so scores and the weighted sum are elementwise products reduced over D and keys.
    A tile's V load is issued beside its K load, so the two reads wait once.
    The split's BLOCK_N running states are combined once, after its loop.
    """
    pid_bh = tl.program_id(0)
    split = tl.program_id(1)
    off_b = (pid_bh // H).to(tl.int64)
    off_h = (pid_bh % H).to(tl.int64)
    off_hk = off_h // group
    offs_d = tl.arange(0, HEAD_DIM)
    d_valid = offs_d < D
    offs_n = tl.arange(0, BLOCK_N)
    q = tl.load(Q + off_b * stride_qb + off_h * stride_qh + offs_d, mask=d_valid, other=0.0).to(tl.float32) * qk_scale

    # Each of the tile's BLOCK_N rows runs its own online softmax over the keys that land in it (key j in row
    # j % BLOCK_N): inside the loop only the score's sum over D reduces (within a warp), no reduction across the
    # rows (warps, through shared memory, behind barriers) as one running state for the whole split would need.
    m_rows = tl.full([BLOCK_N], float("-inf"), tl.float32)
    l_rows = tl.zeros([BLOCK_N], tl.float32)
    acc_rows = tl.zeros([BLOCK_N, HEAD_DIM], tl.float32)
    cache_tiles = tl.cdiv(L, BLOCK_N) if HAS_CACHE else 0
    lo = split * tiles_per_split
    hi = tl.minimum(lo + tiles_per_split, cache_tiles + tl.cdiv(Sk, BLOCK_N))
    for t in range(lo, hi):
        if t < cache_tiles:
            rows = t * BLOCK_N + offs_n
            valid = rows < L
            k_ptrs = KC + off_b * stride_kcb + off_hk * stride_kch + rows[:, None] * stride_kcs
            v_ptrs = VC + off_b * stride_vcb + off_hk * stride_vch + rows[:, None] * stride_vcs
        else:
            rows = (t - cache_tiles) * BLOCK_N + offs_n
            valid = rows < Sk
            k_ptrs = K + off_b * stride_kb + off_hk * stride_kh + rows[:, None] * stride_ks
            v_ptrs = V + off_b * stride_vb + off_hk * stride_vh + rows[:, None] * stride_vs
        kv_mask = valid[:, None] & d_valid[None, :]
        k = tl.load(k_ptrs + offs_d[None, :], mask=kv_mask, other=0.0).to(tl.float32)
        v = tl.load(v_ptrs + offs_d[None, :], mask=kv_mask, other=0.0).to(tl.float32)
        s = tl.where(valid, tl.sum(k * q[None, :], axis=1), float("-inf"))
        m_new = tl.maximum(m_rows, s)
        m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)  # a row without a key yet: p and alpha 0, not NaN
        p = tl.math.exp2(s - m_ref)
        alpha = tl.math.exp2(m_rows - m_ref)
        l_rows = l_rows * alpha + p
        acc_rows = acc_rows * alpha[:, None] + p[:, None] * v
        m_rows = m_new
    m_i = tl.max(m_rows, axis=0)  # finite: every tile holds a valid key
    w = tl.math.exp2(m_rows - m_i)
    l_i = tl.sum(l_rows * w, axis=0)
    acc = tl.sum(acc_rows * w[:, None], axis=0)

    row = split.to(tl.int64) * BH + pid_bh
    tl.store(OP + row * HEAD_DIM + offs_d, acc / l_i)
    tl.store(LP + row, m_i + tl.math.log2(l_i))
    if last_to_finish(TICKETS + pid_bh, tl.num_programs(1)):
        out, lse = _merge_splits(OP, LP, pid_bh.to(tl.int64), BH.to(tl.int64), tl.num_programs(1), HEAD_DIM,
                                 MERGE_CHUNK)
        tl.store(O + off_b * stride_ob + off_h * stride_oh + offs_d, out.to(O.dtype.element_ty), mask=d_valid)
        tl.store(LSE + off_b * stride_lb + off_h * stride_lh, lse)


@triton.jit
def _merge_splits(OP, LP, row, n_rows, n_splits, HEAD_DIM: tl.constexpr, CHUNK: tl.constexpr):
    """One row's ``n_splits`` normalized fp32 partials combined by their base-2 LSE, ``CHUNK`` splits a load: split s
    is OP[s * n_rows + row, :] (HEAD_DIM floats), LP[...] its LSE; row and n_rows int64
    -> (out fp32 (HEAD_DIM,), lse natural log): ``out = sum_s 2^(lse_s - lse) * out_s``, ``lse = log2 sum_s 2^lse_s``.
    The chunk's reads are independent, so they wait once rather than once per split (33 splits at 16 heads).
    Partials come from other SMs: read from L2 (.cg), never a stale L1."""
    offs_s = tl.arange(0, CHUNK)
    offs_d = tl.arange(0, HEAD_DIM)
    m = tl.full([], float("-inf"), tl.float32)
    l = tl.zeros([], tl.float32)
    acc = tl.zeros([HEAD_DIM], tl.float32)
    for s0 in range(0, n_splits, CHUNK):
        split = s0 + offs_s
        valid = split < n_splits
        rows = split.to(tl.int64) * n_rows + row
        lse_s = tl.load(LP + rows, mask=valid, other=float("-inf"), cache_modifier=".cg")
        o_s = tl.load(OP + rows[:, None] * HEAD_DIM + offs_d[None, :], mask=valid[:, None], other=0.0,
                      cache_modifier=".cg")
        m_new = tl.maximum(m, tl.max(lse_s, axis=0))
        m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)
        w = tl.math.exp2(lse_s - m_ref)
        alpha = tl.math.exp2(m - m_ref)
        l = l * alpha + tl.sum(w, axis=0)
        acc = acc * alpha + tl.sum(w[:, None] * o_s, axis=0)
        m = m_new
    l_ref = tl.where(l == 0.0, 1.0, l)
    return acc * (1.0 / l_ref), tl.where(l == 0.0, float("-inf"), (m + tl.math.log2(l_ref)) * LN2_C)


_launch_decode_kernel = KernelLauncher(_attn_decode_kernel, num_tensors=10)


def decode_plan(q: torch.Tensor, k: torch.Tensor, cache_len: int) -> tuple[int, int]:
    """(splits, KV tiles per split) of ``launch_decode`` for q (B,1,H,D) over ``cache_len`` memory rows and
    k's Sk current keys, by default."""
    bn = tuning.decode_block_n(q.shape[-1])
    kv_tiles = cdiv(cache_len, bn) + cdiv(k.shape[1], bn)
    return tuning.decode_splits(q.shape[0] * q.shape[2], kv_tiles, q.device)


def launch_decode(q, k, v, k_cache, v_cache, qk_scale, num_splits=None):
    """q (B,1,H,D), k/v (B,Sk,HK,D), k_cache/v_cache (B,HK,L,D) or None; qk_scale > 0
    already includes log2(e). -> out (B,1,H,D) q.dtype, lse (B,H,1) fp32."""
    B, _, H, D = q.shape
    Sk, BH = k.shape[1], B * H
    k_cache, v_cache, has_cache, L, cache_strides = memory_args(k_cache, v_cache, k, v)
    bn = tuning.decode_block_n(D)
    if num_splits is None:
        splits, per = decode_plan(q, k, L)
    else:
        kv_tiles = cdiv(L, bn) + cdiv(Sk, bn)
        n = num_splits if isinstance(num_splits, int) else max(num_splits)
        splits, per = tuning.even_split(kv_tiles, max(1, min(int(n), kv_tiles)))
    out = torch.empty_like(q)
    lse = torch.empty((B, H, 1), dtype=torch.float32, device=q.device)
    head_dim = tuning.padded_head_dim(D)
    o_part, l_part = new_partials(splits, BH, 1, head_dim, q.device)
    with on_device(q.device):
        _launch_decode_kernel(
            (BH, splits),
            (
                q, k, v, k_cache, v_cache, out, lse, o_part, l_part, zeroed_tickets(q.device, BH),
                q.stride(0), q.stride(2),
                *k.stride()[:3],
                *v.stride()[:3],
                *cache_strides,
                out.stride(0), out.stride(2),
                *lse.stride()[:2],
                H, BH, Sk, L, qk_scale, per, H // k.shape[2],
            ),
            (head_dim, bn, has_cache, D, tuning.DECODE_MERGE_CHUNK),  # HEAD_DIM, BLOCK_N, HAS_CACHE, D, MERGE_CHUNK
            num_warps=tuning.DECODE_WARPS, num_stages=tuning.DECODE_STAGES,
        )
    return out, lse


__all__ = ["launch_decode"]
