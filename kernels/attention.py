"""Kernel 1: forward attention with LSE over two KV sources (memory + current frame).

Layers, top to bottom:

* ``_attn_fwd_kernel``   FlashAttention-2 style forward: one program owns a
  ``BLOCK_M`` tile of queries of one (batch, head) and a range of KV tiles (all
  of them, or one *split*); it walks the cache tiles, then the current-frame
  tiles, with an online base-2 softmax in fp32. A whole-range program writes
  ``out`` and the natural-log LSE; a split writes a normalized fp32 partial
  output and a base-2 partial LSE, and the last split of a query tile to
  finish (an atomic ticket elects it) combines the partials by their LSE
  (``_merge_partials``): no merge launch.
* ``_attn_decode_kernel`` one query per head (the camera trunk's cached
  attention): elementwise scores over split KV ranges, merged as above.
* ``_launch_attention`` / ``_launch_decode`` pick blocks / splits and launch them.
* ``attention_with_lse``  the public entry point; long D = 128 grids without a memory
  go to the warp-specialized variant (``attention_ws.py``).

The KV context is ``[k_cache ; k]`` of length ``Lk = L + Sk``; it is never
concatenated. Causal masking is bottom-right aligned over that whole context
(as flash-attn): query ``i`` sees key ``j`` iff ``j <= i + (Lk - Sq)``.
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
from typing import NamedTuple

import torch
import triton
import triton.language as tl

from ._common import interpreting as _interpreting
from ._common import cdiv as _cdiv
from ._common import unit_last_stride as _unit_last_stride
from ._common import PDL_EARLY, PDL_LATE, dependent_launch_signal, gdc_launch_dependents, zeroed_tickets
from ._launch import KernelLauncher

LOG2E = 1.4426950408889634
_GDC_EARLY, _GDC_LATE = tl.constexpr(PDL_EARLY), tl.constexpr(PDL_LATE)  # in-kernel names of the signal




# --------------------------------------------------------------------------- kernels


@triton.jit
def _dot(a, b, acc, PRECISION: tl.constexpr, UPCAST: tl.constexpr):
    """acc + a @ b in fp32. ``UPCAST`` (interpreter + bf16 only): the interpreter's dot
    multiplies bf16 storage bits, so widen first; the products are exact either way."""
    if UPCAST:
        return tl.dot(a.to(tl.float32), b.to(tl.float32), acc, input_precision="ieee")
    return tl.dot(a, b, acc, input_precision=PRECISION)


@triton.jit
def _attn_tiles(
    acc, m_i, l_i, q,
    k_ptrs, v_ptrs, stride_kn, stride_vn,
    lo, hi, n_keys, key_off, offs_m, offs_n, causal_shift, qk_scale,
    MASK: tl.constexpr, CAUSAL: tl.constexpr, PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    BLOCK_N: tl.constexpr,
):
    """Online-softmax update over the KV tiles starting at rows ``lo, lo+BLOCK_N, .. < hi``.

    acc (BLOCK_M, D) fp32, m_i / l_i (BLOCK_M,) fp32 in base-2 units, q (BLOCK_M, D).
    ``k_ptrs``/``v_ptrs`` (BLOCK_N, D) point at rows ``offs_n`` of this source.
    With ``MASK`` the tile is bounds-checked against ``n_keys`` (rows of this source)
    and, if ``CAUSAL``, masked by the diagonal; ``key_off`` is the source's offset
    in the whole context. Without ``MASK`` every key of every tile is visible.
    """
    for start_n in range(lo, hi, BLOCK_N):
        if MASK:
            in_bounds = (start_n + offs_n) < n_keys
            k = tl.load(k_ptrs + start_n * stride_kn, mask=in_bounds[:, None], other=0.0)
        else:
            k = tl.load(k_ptrs + start_n * stride_kn)
        qk = _dot(q, tl.trans(k), None, PRECISION, UPCAST)
        if MASK:
            visible = in_bounds[None, :]
            if CAUSAL:
                visible = visible & ((key_off + start_n + offs_n)[None, :] <= (offs_m + causal_shift)[:, None])
            qk = tl.where(visible, qk * qk_scale, float("-inf"))
            m_new = tl.maximum(m_i, tl.max(qk, 1))
            # A row may have seen no key yet: keep exp2 away from (-inf) - (-inf).
            m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)
            p = tl.math.exp2(qk - m_ref[:, None])
            alpha = tl.math.exp2(m_i - m_ref)
        else:
            # scale > 0 (the launcher guarantees it), so max(qk) * scale == max(qk * scale);
            # the scale then folds into one FMA per score.
            m_new = tl.maximum(m_i, tl.max(qk, 1) * qk_scale)
            p = tl.math.exp2(qk * qk_scale - m_new[:, None])
            alpha = tl.math.exp2(m_i - m_new)
        l_i = l_i * alpha + tl.sum(p, 1)
        acc = acc * alpha[:, None]
        if MASK:
            v = tl.load(v_ptrs + start_n * stride_vn, mask=in_bounds[:, None], other=0.0)
        else:
            v = tl.load(v_ptrs + start_n * stride_vn)
        acc = _dot(p.to(v.dtype), v, acc, PRECISION, UPCAST)
        m_i = m_new
    return acc, m_i, l_i


@triton.jit
def _attn_source(
    acc, m_i, l_i, q,
    k_ptrs, v_ptrs, stride_kn, stride_vn,
    lo, hi, n_keys, key_off, start_m, offs_m, offs_n, causal_shift, qk_scale,
    CAUSAL: tl.constexpr, PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
):
    """Rows ``[lo, hi)`` of one KV source: full tiles unmasked, the rest masked.

    ``lo`` is a multiple of BLOCK_N; ``hi`` <= ``n_keys``. Under ``CAUSAL`` tiles past
    the block's last diagonal are skipped and only tiles crossing it are masked.
    """
    full_hi = hi
    if CAUSAL:
        # Keys at context index > start_m + BLOCK_M - 1 + shift are hidden from every row.
        hi = tl.minimum(hi, start_m + BLOCK_M + causal_shift - key_off)
        # Keys at context index <= start_m + shift are visible to every row.
        full_hi = tl.minimum(hi, start_m + causal_shift + 1 - key_off)
    mid = lo + tl.maximum(full_hi - lo, 0) // BLOCK_N * BLOCK_N
    acc, m_i, l_i = _attn_tiles(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_kn, stride_vn,
        lo, mid, n_keys, key_off, offs_m, offs_n, causal_shift, qk_scale,
        False, CAUSAL, PRECISION, UPCAST, BLOCK_N,
    )
    acc, m_i, l_i = _attn_tiles(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_kn, stride_vn,
        mid, hi, n_keys, key_off, offs_m, offs_n, causal_shift, qk_scale,
        True, CAUSAL, PRECISION, UPCAST, BLOCK_N,
    )
    return acc, m_i, l_i


@triton.jit
def _merge_partials(OP, LP, row0, split_rows, n_splits, offs_r, r_valid,
                    HEAD_DIM: tl.constexpr):
    """Combine ``n_splits`` normalized fp32 partials of the rows ``offs_r`` by their base-2 LSE.

    Row r of split s is OP[row0 + s * split_rows + r, :] (D floats), LP[...] its LSE;
    row0 and split_rows are int64
    -> (out fp32 (R, D), lse natural log (R,)):
    ``out = sum_s 2^(lse_s - lse) * out_s`` with ``lse = log2 sum_s 2^lse_s``.
    Partials come from other SMs: read from L2 (.cg), never a stale L1.
    """
    offs_d = tl.arange(0, HEAD_DIM)
    m = tl.full(offs_r.shape, float("-inf"), dtype=tl.float32)
    l = tl.zeros(offs_r.shape, dtype=tl.float32)
    acc = tl.zeros([offs_r.shape[0], HEAD_DIM], dtype=tl.float32)
    for s in range(n_splits):
        rows = row0 + s * split_rows + offs_r
        lse_s = tl.load(LP + rows, mask=r_valid, other=float("-inf"), cache_modifier=".cg")
        o_s = tl.load(OP + rows[:, None] * HEAD_DIM + offs_d[None, :], mask=r_valid[:, None], other=0.0,
                      cache_modifier=".cg")
        m_new = tl.maximum(m, lse_s)
        m_ref = tl.where(m_new == float("-inf"), 0.0, m_new)
        alpha = tl.math.exp2(m - m_ref)
        w = tl.math.exp2(lse_s - m_ref)
        l = l * alpha + w
        acc = acc * alpha[:, None] + w[:, None] * o_s
        m = m_new
    l_ref = tl.where(l == 0.0, 1.0, l)
    out = acc * (1.0 / l_ref)[:, None]
    lse = tl.where(l == 0.0, float("-inf"), (m + tl.math.log2(l_ref)) * 0.6931471805599453)
    return out, lse


@triton.jit
def _last_to_finish(ticket_ptr, group_size):
    """True in the program that completes its group; it re-zeroes the ticket for the next launch.
    The caller's partial stores precede the acq_rel ticket, the winner's loads follow it."""
    tl.debug_barrier()  # every thread's stores are issued before the release
    last = tl.atomic_add(ticket_ptr, 1, sem="acq_rel", scope="gpu") == group_size - 1
    if last:
        tl.store(ticket_ptr, 0)
    return last


@triton.jit(do_not_specialize=["BH", "Sq", "Sk", "L", "splits_main", "tiles_main", "splits_tail", "tiles_tail",
                               "merge_lo"])  # BH: a tensor even at B*H = 1 (the int64 offsets call .to on it)
def _attn_fwd_kernel(
    Q, K, V, KC, VC, O, LSE, OP, LP, TICKETS,
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_kcb, stride_kch, stride_kcs,
    stride_vcb, stride_vch, stride_vcs,
    stride_ob, stride_os, stride_oh,
    stride_lb, stride_lh,
    H, BH, Sq, Sk, L, qk_scale,
    splits_main, tiles_main, splits_tail, tiles_tail, merge_lo,
    HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    HAS_CACHE: tl.constexpr, CAUSAL: tl.constexpr, SPLIT: tl.constexpr,
    PRECISION: tl.constexpr, UPCAST: tl.constexpr, GDC: tl.constexpr,
):
    """One (query tile, KV split) work item of one (batch, head).

    Q (B,Sq,H,D), K/V (B,Sk,H,D), KC/VC (B,H,L,D), all with unit last stride
    -> O (B,Sq,H,D) in the output dtype, LSE (B,H,Sq) natural log. Rows >= merge_lo
       (SPLIT only) first go through OP (splits,B*H,Sq-merge_lo,D) fp32 normalized
       partials and LP (splits,B*H,Sq-merge_lo) base-2 partial LSE; the last split of
       each query tile (ticket TICKETS[b*h * m_tiles + m_tile]) merges them into O / LSE.

    The context's KV tiles are numbered cache first (cdiv(L, BLOCK_N) of them), then
    current frame. 1-D grids:
    * not SPLIT: cdiv(Sq, BLOCK_M) * B*H programs, one per query tile, query tiles
      fastest so the programs reading one head's K/V run together (L2 reuse);
    * SPLIT: B*H * items programs, heads fastest. Items [0, n_main) are the full query
      tiles, ``splits_main`` splits of ``tiles_main`` KV tiles each; the others cut the
      last (partial) query tile into pieces of ``tiles_tail`` KV tiles. Every long item
      is dispatched before the short ones (longest first balances the SMs).
    """
    # GDC (``_common.dependent_launch_signal``): where a dependent-launched successor
    # (kernel 2) may start launching: at the start, or after the KV loop.
    if GDC == _GDC_EARLY:
        gdc_launch_dependents()
    pid = tl.program_id(0)
    m_tiles = tl.cdiv(Sq, BLOCK_M)
    if SPLIT:
        pid_bh = pid % BH
        pid_item = pid // BH
        n_main = (m_tiles - 1) * splits_main
        if pid_item < n_main:
            m_tile = pid_item // splits_main
            t_lo = (pid_item % splits_main) * tiles_main
            t_len = tiles_main
            n_splits = splits_main
        else:
            m_tile = m_tiles - 1
            t_lo = (pid_item - n_main) * tiles_tail
            t_len = tiles_tail
            n_splits = splits_tail
    else:
        m_tile = pid % m_tiles
        pid_bh = pid // m_tiles
        t_lo = 0
        t_len = tiles_main
    start_m = m_tile * BLOCK_M
    off_b = (pid_bh // H).to(tl.int64)
    off_h = (pid_bh % H).to(tl.int64)

    offs_m = start_m + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    m_valid = offs_m < Sq

    q_ptrs = Q + off_b * stride_qb + off_h * stride_qh + offs_m[:, None] * stride_qs + offs_d[None, :]
    q = tl.load(q_ptrs, mask=m_valid[:, None], other=0.0)

    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)

    causal_shift = L + Sk - Sq
    tiles_cache = tl.cdiv(L, BLOCK_N)
    t_hi = tl.minimum(t_lo + t_len, tiles_cache + tl.cdiv(Sk, BLOCK_N))

    if HAS_CACHE:
        kc_ptrs = KC + off_b * stride_kcb + off_h * stride_kch + offs_n[:, None] * stride_kcs + offs_d[None, :]
        vc_ptrs = VC + off_b * stride_vcb + off_h * stride_vch + offs_n[:, None] * stride_vcs + offs_d[None, :]
        c_lo = tl.minimum(t_lo, tiles_cache) * BLOCK_N
        c_hi = tl.minimum(tl.minimum(t_hi, tiles_cache) * BLOCK_N, L)
        acc, m_i, l_i = _attn_source(
            acc, m_i, l_i, q, kc_ptrs, vc_ptrs, stride_kcs, stride_vcs,
            c_lo, c_hi, L, 0, start_m, offs_m, offs_n, causal_shift, qk_scale,
            CAUSAL, PRECISION, UPCAST, BLOCK_M, BLOCK_N,
        )

    k_ptrs = K + off_b * stride_kb + off_h * stride_kh + offs_n[:, None] * stride_ks + offs_d[None, :]
    v_ptrs = V + off_b * stride_vb + off_h * stride_vh + offs_n[:, None] * stride_vs + offs_d[None, :]
    s_lo = (tl.maximum(t_lo, tiles_cache) - tiles_cache) * BLOCK_N
    s_hi = tl.minimum((tl.maximum(t_hi, tiles_cache) - tiles_cache) * BLOCK_N, Sk)
    acc, m_i, l_i = _attn_source(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_ks, stride_vs,
        s_lo, s_hi, Sk, L, start_m, offs_m, offs_n, causal_shift, qk_scale,
        CAUSAL, PRECISION, UPCAST, BLOCK_M, BLOCK_N,
    )
    if GDC == _GDC_LATE:
        gdc_launch_dependents()

    # Rows that saw no key (causal, or an empty split) have l_i == 0 and m_i == -inf:
    # they get out = 0 and lse = -inf.
    l_ref = tl.where(l_i == 0.0, 1.0, l_i)
    out = acc * (1.0 / l_ref)[:, None]
    lse2 = tl.where(l_i == 0.0, float("-inf"), m_i + tl.math.log2(l_ref))

    o_ptrs = O + off_b * stride_ob + off_h * stride_oh + offs_m[:, None] * stride_os + offs_d[None, :]
    l_ptrs = LSE + off_b * stride_lb + off_h * stride_lh + offs_m
    if SPLIT and start_m >= merge_lo:
        rows = Sq - merge_lo
        row0 = pid_bh.to(tl.int64) * rows
        split_rows = BH.to(tl.int64) * rows  # int64: splits x B*H x rows may pass 2^31
        offs_r = offs_m - merge_lo
        part = row0 + (t_lo // t_len) * split_rows + offs_r
        tl.store(OP + part[:, None] * HEAD_DIM + offs_d[None, :], out, mask=m_valid[:, None])
        tl.store(LP + part, lse2, mask=m_valid)
        if _last_to_finish(TICKETS + pid_bh * m_tiles + m_tile, n_splits):
            out, lse = _merge_partials(OP, LP, row0, split_rows, n_splits, offs_r, m_valid, HEAD_DIM)
            tl.store(o_ptrs, out.to(O.dtype.element_ty), mask=m_valid[:, None])
            tl.store(l_ptrs, lse, mask=m_valid)
    else:
        tl.store(o_ptrs, out.to(O.dtype.element_ty), mask=m_valid[:, None])
        tl.store(l_ptrs, lse2 * 0.6931471805599453, mask=m_valid)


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
    H, BH, Sk, L, qk_scale, tiles_per_split,
    HEAD_DIM: tl.constexpr, BLOCK_N: tl.constexpr, HAS_CACHE: tl.constexpr,
):
    """One query per (batch, head) over ``[KC ; K]``: grid (B*H, splits), one KV range each.

    Q (B,1,H,D) -> O (B,1,H,D), LSE (B,H,1), through OP (splits,B*H,D) normalized fp32
    partials and LP (splits,B*H) base-2 LSE, merged by the last split of the head to
    finish (ticket TICKETS[b*h]). Always this way, even with one split: the stream's
    growing memory then never switches variants (a mid-stream compile, ~0.4 s).
    A 1-row tile would waste 15/16 of a ``tl.dot`` (and its FMA form spills at D=128),
    so scores and the weighted sum are elementwise products reduced over D and keys.
    """
    pid_bh = tl.program_id(0)
    split = tl.program_id(1)
    off_b = (pid_bh // H).to(tl.int64)
    off_h = (pid_bh % H).to(tl.int64)
    offs_d = tl.arange(0, HEAD_DIM)
    offs_n = tl.arange(0, BLOCK_N)
    q = tl.load(Q + off_b * stride_qb + off_h * stride_qh + offs_d).to(tl.float32) * qk_scale

    m_i = tl.full([], float("-inf"), tl.float32)
    l_i = tl.zeros([], tl.float32)
    acc = tl.zeros([HEAD_DIM], tl.float32)
    cache_tiles = tl.cdiv(L, BLOCK_N) if HAS_CACHE else 0
    lo = split * tiles_per_split
    hi = tl.minimum(lo + tiles_per_split, cache_tiles + tl.cdiv(Sk, BLOCK_N))
    for t in range(lo, hi):
        if t < cache_tiles:
            rows = t * BLOCK_N + offs_n
            valid = rows < L
            k_ptrs = KC + off_b * stride_kcb + off_h * stride_kch + rows[:, None] * stride_kcs
            v_ptrs = VC + off_b * stride_vcb + off_h * stride_vch + rows[:, None] * stride_vcs
        else:
            rows = (t - cache_tiles) * BLOCK_N + offs_n
            valid = rows < Sk
            k_ptrs = K + off_b * stride_kb + off_h * stride_kh + rows[:, None] * stride_ks
            v_ptrs = V + off_b * stride_vb + off_h * stride_vh + rows[:, None] * stride_vs
        k = tl.load(k_ptrs + offs_d[None, :], mask=valid[:, None], other=0.0).to(tl.float32)
        s = tl.where(valid, tl.sum(k * q[None, :], axis=1), float("-inf"))
        m_new = tl.maximum(m_i, tl.max(s, axis=0))  # finite: every tile holds a valid key
        p = tl.math.exp2(s - m_new)
        alpha = tl.math.exp2(m_i - m_new)
        v = tl.load(v_ptrs + offs_d[None, :], mask=valid[:, None], other=0.0).to(tl.float32)
        l_i = l_i * alpha + tl.sum(p, axis=0)
        acc = acc * alpha + tl.sum(p[:, None] * v, axis=0)
        m_i = m_new

    row = split.to(tl.int64) * BH + pid_bh
    tl.store(OP + row * HEAD_DIM + offs_d, acc / l_i)
    tl.store(LP + row, m_i + tl.math.log2(l_i))
    if _last_to_finish(TICKETS + pid_bh, tl.num_programs(1)):
        offs_r = tl.arange(0, 16)  # one row, in a tile of 16 (masked rows cost nothing)
        first = offs_r < 1
        out, lse = _merge_partials(OP, LP, pid_bh.to(tl.int64), BH.to(tl.int64), tl.num_programs(1), offs_r, first,
                                   HEAD_DIM)
        tl.store(O + off_b * stride_ob + off_h * stride_oh + offs_r[:, None] * 0 + offs_d[None, :],
                 out.to(O.dtype.element_ty), mask=first[:, None])
        tl.store(LSE + off_b * stride_lb + off_h * stride_lh + offs_r * 0, lse, mask=first)


# --------------------------------------------------------------------------- heuristics

# (BLOCK_M, BLOCK_N, num_warps, num_stages) per head dim for 16-bit inputs on Hopper.
# D <= 64: one warpgroup per 128-row tile, < 256 registers and 64 KiB of shared
# memory, so two CTAs share an SM and one's softmax overlaps the other's wgmma.
# D = 128: two warpgroups share the (128, 128) fp32 accumulator; 64-key tiles with a
# 3-deep pipeline measured 4% faster than 128-key tiles at B=4 8192^2 (H100 run 5).
_CONFIGS_16BIT = {
    16: (128, 64, 4, 3),
    32: (128, 64, 4, 3),
    64: (128, 64, 4, 3),
    128: (128, 64, 8, 3),
}
# Short grids (a StreamVGGT frame: 1041 queries x 16 heads): 128-row tiles give 144
# programs, about one wave, so 64-row tiles (twice the programs, several CTAs per SM)
# plus KV splits of the last tile fill the card better, at any context length
# (H100 run 5, GPU time: 17.9 vs 22.2 us at 1041^2, 32.4 vs 40.3 us at 1041 x 2082;
# H200 run 1: 166 vs 235 us at 1041 x 12072).
_CONFIG_SHORT_GRID = (64, 64, 4, 3)


def _short_grid(programs: int, device: torch.device) -> bool:
    return programs < 2 * _num_sms(device)


# fp32 inputs run the dots in IEEE fp32 (no tensor cores): small tiles.
# The FMA dot keeps a K-long slice of both operands per thread, so D = 128 needs
# narrow tiles to stay clear of spills (checked with ptxas for sm_90).
_CONFIGS_FP32 = {
    16: (64, 32, 4, 2),
    32: (64, 32, 4, 2),
    64: (64, 32, 8, 2),
    128: (32, 16, 8, 2),
}
# The interpreter runs one numpy op per tile; small tiles make the CPU tests
# cover multi-tile loops, partial tiles and splits on short sequences.
_CONFIG_INTERPRET = (16, 16, 4, 1)

# single-query (decode) kernel: key tile per head dim, and enough splits to fill the card
_DECODE_BLOCK_N = {16: 64, 32: 64, 64: 64, 128: 32}
_DECODE_PROGRAMS_PER_SM = 4
_DECODE_MIN_TILES_PER_SPLIT = 4
_SPLIT_CANDIDATES = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64)
_MIN_TILES_PER_SPLIT = 2
# Cost model (H100-class): fp32-accumulated tile throughput per SM by input width,
# per-item fixed cost (Q load, pipeline fill, epilogue) in tiles, bandwidth for the
# fp32 partials (written once, read once), and the fixed cost of a merge (tuned when it
# was a launch of its own; now the last split's ticket and reads, still on its critical path).
_TILE_FLOPS_PER_S_PER_SM = {16: 3.0e12, 32: 0.35e12}
_ITEM_OVERHEAD_TILES = 2
_PARTIAL_BYTES_PER_S = 2.5e12
_MERGE_FIXED_S = 4e-6




@functools.lru_cache(maxsize=None)
def _sm_count(device_index: int) -> int:
    return torch.cuda.get_device_properties(device_index).multi_processor_count


def _num_sms(device: torch.device) -> int:
    if device.type != "cuda":
        return 132  # H100 SXM: only shapes the split choice of the CPU tests
    return _sm_count(device.index if device.index is not None else torch.cuda.current_device())


def _lpt_finish(n_long: int, w_long: int, n_short: int, w_short: int, num_sms: int) -> int:
    """Finish time (in tiles) of ``n_long`` items of ``w_long`` dispatched before
    ``n_short`` items of ``w_short <= w_long`` onto ``num_sms`` SMs, each SM taking
    the next item when it has the least work (greedy, longest first)."""
    if n_long == 0:
        return _cdiv(n_short, num_sms) * w_short
    waves = _cdiv(n_long, num_sms)
    full = n_long - (waves - 1) * num_sms           # SMs that got `waves` long items
    finish = waves * w_long
    fits = (num_sms - full) * (w_long // w_short)   # short items hidden under `finish`
    if n_short <= fits:
        return finish
    return finish + _cdiv(n_short - fits, num_sms) * w_short


def _even_split(kv_tiles: int, splits: int) -> tuple[int, int]:
    """(splits, tiles per split) with no empty split."""
    per = _cdiv(kv_tiles, splits)
    return _cdiv(kv_tiles, per), per


@functools.lru_cache(maxsize=4096)
def choose_splits(
    m_tiles: int, batch_heads: int, kv_tiles: int, seqlen_q: int, *,
    num_sms: int, block_m: int, block_n: int, head_dim: int, elem_bits: int = 16,
) -> tuple[int, int]:
    """KV splits ``(main, tail)`` for the full query tiles and for the last one.

    Short-query / long-memory shapes leave the (query tile x head) grid at one or two
    partial waves. Splitting the KV range fills the SMs at the price of fp32 partials
    and a merge. The last query tile is usually mostly padding (1041 = 8*128 + 17), so
    splitting only it fills the spare SMs with short items at a tiny merge cost.
    Minimizes a greedy-scheduling time model plus merge traffic; (1, 1) when the grid
    already spans several waves.
    """
    if m_tiles * batch_heads >= 4 * num_sms or kv_tiles < 2 * _MIN_TILES_PER_SPLIT:
        return 1, 1
    t_tile = 4.0 * block_m * block_n * head_dim / _TILE_FLOPS_PER_S_PER_SM[16 if elem_bits <= 16 else 32]
    tail_rows = seqlen_q - (m_tiles - 1) * block_m
    row_bytes = 2.0 * 4.0 * (head_dim + 1)  # fp32 partial row + lse, written and read
    best, best_t = (1, 1), math.inf
    for want_main in _SPLIT_CANDIDATES:
        s_main, per_main = _even_split(kv_tiles, want_main)
        if s_main != want_main or (s_main > 1 and per_main < _MIN_TILES_PER_SPLIT):
            continue
        for want_tail in _SPLIT_CANDIDATES:
            s_tail, per_tail = _even_split(kv_tiles, want_tail)
            if s_tail != want_tail or s_tail < s_main or (s_tail > 1 and per_tail < _MIN_TILES_PER_SPLIT):
                continue
            t = t_tile * _lpt_finish(
                (m_tiles - 1) * batch_heads * s_main, per_main + _ITEM_OVERHEAD_TILES,
                batch_heads * s_tail, per_tail + _ITEM_OVERHEAD_TILES, num_sms,
            )
            if s_tail > 1:
                partial_rows = batch_heads * ((seqlen_q - tail_rows) * s_main * (s_main > 1) + tail_rows * s_tail)
                t += _MERGE_FIXED_S + partial_rows * row_bytes / _PARTIAL_BYTES_PER_S
            if t < best_t * 0.98:  # fewer splits unless clearly faster
                best, best_t = (s_main, s_tail), t
    return best


# --------------------------------------------------------------------------- launcher


class AttentionPlan(NamedTuple):
    """Launch parameters: tiles, warps, pipeline depth and the KV splits of the
    full query tiles (``splits_main`` x ``tiles_main`` KV tiles) and of the last one."""

    block_m: int
    block_n: int
    num_warps: int
    num_stages: int
    splits_main: int
    tiles_main: int
    splits_tail: int
    tiles_tail: int


@functools.lru_cache(maxsize=4096)
def attention_plan(
    batch: int, seqlen_q: int, nheads: int, headdim: int, seqlen_k: int, cache_len: int,
    dtype: torch.dtype, device: torch.device, *,
    num_splits=None, block_m=None, block_n=None, num_warps=None, num_stages=None,
) -> AttentionPlan:
    """The launch :func:`attention_with_lse` makes for these sizes (overrides as there)."""
    device = torch.device(device)
    if _interpreting() or device.type != "cuda":
        bm, bn, nw, ns = _CONFIG_INTERPRET
    elif dtype == torch.float32:
        bm, bn, nw, ns = _CONFIGS_FP32[headdim]
    else:
        bm, bn, nw, ns = _CONFIGS_16BIT[headdim]
        if headdim <= 64 and _short_grid(_cdiv(seqlen_q, bm) * batch * nheads, device):
            bm, bn, nw, ns = _CONFIG_SHORT_GRID
    bm, bn = block_m or bm, block_n or bn
    nw, ns = num_warps or nw, num_stages or ns

    m_tiles = _cdiv(seqlen_q, bm)
    kv_tiles = _cdiv(cache_len, bn) + _cdiv(seqlen_k, bn)
    if num_splits is None:
        s_main, s_tail = choose_splits(
            m_tiles, batch * nheads, kv_tiles, seqlen_q, num_sms=_num_sms(device),
            block_m=bm, block_n=bn, head_dim=headdim, elem_bits=torch.finfo(dtype).bits,
        )
    elif isinstance(num_splits, int):
        s_main = s_tail = num_splits
    else:
        s_main, s_tail = num_splits
    s_main, per_main = _even_split(kv_tiles, max(1, min(int(s_main), kv_tiles)))
    s_tail, per_tail = _even_split(kv_tiles, max(1, min(int(s_tail), kv_tiles)))
    return AttentionPlan(bm, bn, nw, ns, s_main, per_main, s_tail, per_tail)


_launch_fwd = KernelLauncher(_attn_fwd_kernel, num_tensors=10)
_launch_decode_kernel = KernelLauncher(_attn_decode_kernel, num_tensors=10)


def _on_device(device: torch.device):
    """Triton launches on the current CUDA device, not the tensors': switch only when they differ."""
    if device.type != "cuda" or device.index == torch.cuda.current_device():
        return contextlib.nullcontext()
    return torch.cuda.device(device)


def _memory_args(k_cache, v_cache, k, v):
    """-> (k_cache, v_cache, has_cache, L, the six (B, H, L) strides of both) for a kernel launch.
    Without a memory the current K/V stand in: never dereferenced, any pointer of the dtype will do."""
    if k_cache is None or k_cache.shape[2] == 0:
        return k, v, False, 0, (0,) * 6
    return k_cache, v_cache, True, k_cache.shape[2], (*k_cache.stride()[:3], *v_cache.stride()[:3])


def _new_partials(splits: int, batch_heads: int, rows: int, head_dim: int, device):
    """fp32 scratch for split programs: normalized outputs (splits,B*H,rows,D) and base-2 LSE (splits,B*H,rows)."""
    return (torch.empty((splits, batch_heads, rows, head_dim), dtype=torch.float32, device=device),
            torch.empty((splits, batch_heads, rows), dtype=torch.float32, device=device))


def decode_splits(batch_heads: int, kv_tiles: int, device: torch.device) -> tuple[int, int]:
    """(splits, tiles per split) for the single-query kernel: ~4 programs per SM, >= 4 tiles each."""
    want = _cdiv(_DECODE_PROGRAMS_PER_SM * _num_sms(device), batch_heads)
    want = max(1, min(want, kv_tiles // _DECODE_MIN_TILES_PER_SPLIT))
    return _even_split(kv_tiles, want)


def _launch_decode(q, k, v, k_cache, v_cache, qk_scale, num_splits=None):
    """q (B,1,H,D): one query per head (causal masking is then a no-op) -> out, lse."""
    B, _, H, D = q.shape
    Sk, BH = k.shape[1], B * H
    k_cache, v_cache, has_cache, L, cache_strides = _memory_args(k_cache, v_cache, k, v)
    bn = 16 if _interpreting() else _DECODE_BLOCK_N[D]
    kv_tiles = _cdiv(L, bn) + _cdiv(Sk, bn)
    if num_splits is None:
        splits, per = decode_splits(BH, kv_tiles, q.device)
    else:
        n = num_splits if isinstance(num_splits, int) else max(num_splits)
        splits, per = _even_split(kv_tiles, max(1, min(int(n), kv_tiles)))
    out = torch.empty_like(q)
    lse = torch.empty((B, H, 1), dtype=torch.float32, device=q.device)
    o_part, l_part = _new_partials(splits, BH, 1, D, q.device)
    with _on_device(q.device):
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
                H, BH, Sk, L, qk_scale, per,
            ),
            (D, bn, has_cache),  # HEAD_DIM, BLOCK_N, HAS_CACHE
            num_warps=4, num_stages=2,
        )
    return out, lse


def _launch_attention(q, k, v, k_cache, v_cache, qk_scale, causal, **overrides):
    """q (B,Sq,H,D), k/v (B,Sk,H,D), k_cache/v_cache (B,H,L,D) or None; qk_scale > 0
    already includes log2(e). -> out (B,Sq,H,D) q.dtype, lse (B,H,Sq) fp32."""
    B, Sq, H, D = q.shape
    Sk = k.shape[1]
    BH = B * H
    k_cache, v_cache, has_cache, L, cache_strides = _memory_args(k_cache, v_cache, k, v)

    bm, bn, nw, ns, s_main, per_main, s_tail, per_tail = attention_plan(
        B, Sq, H, D, Sk, L, q.dtype, q.device, **overrides)
    m_tiles = _cdiv(Sq, bm)
    split = s_main > 1 or s_tail > 1
    merge_lo = 0 if s_main > 1 else (m_tiles - 1) * bm if split else Sq  # rows >= merge_lo are merged

    out = torch.empty((B, Sq, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, Sq), dtype=torch.float32, device=q.device)
    if split:
        o_part, l_part = _new_partials(max(s_main, s_tail), BH, Sq - merge_lo, D, q.device)
        tickets = zeroed_tickets(q.device, BH * m_tiles)
        grid = (BH * ((m_tiles - 1) * s_main + s_tail),)
    else:
        o_part, l_part, tickets = out, lse, lse  # not written
        grid = (m_tiles * BH,)

    interp = _interpreting()
    with _on_device(q.device):
        _launch_fwd(
            grid,
            (
                q, k, v, k_cache, v_cache, out, lse, o_part, l_part, tickets,
                *q.stride()[:3],
                *k.stride()[:3],
                *v.stride()[:3],
                *cache_strides,
                *out.stride()[:3],
                *lse.stride()[:2],
                H, BH, Sq, Sk, L, qk_scale,
                s_main, per_main, s_tail, per_tail, merge_lo,
            ),
            (  # HEAD_DIM, BLOCK_M, BLOCK_N, HAS_CACHE, CAUSAL, SPLIT, PRECISION, UPCAST, GDC
                D, bm, bn, has_cache, bool(causal), split,
                "ieee" if q.dtype == torch.float32 else "tf32",  # ignored for 16-bit inputs
                interp and q.dtype == torch.bfloat16, dependent_launch_signal(q.device),
            ),
            num_warps=nw, num_stages=ns,
        )
    return out, lse


# --------------------------------------------------------------------------- public


def attention_with_lse(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    k_cache: torch.Tensor | None = None,
    v_cache: torch.Tensor | None = None,
    *,
    softmax_scale: float,
    causal: bool = False,
    num_splits: int | tuple[int, int] | None = None,
    block_m: int | None = None,
    block_n: int | None = None,
    num_warps: int | None = None,
    num_stages: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over ``[k_cache ; k]`` with its log-sum-exp.

    q (B,Sq,H,D), k/v (B,Sk,H,D), k_cache/v_cache (B,H,L,D) or None (L may be 0)
    -> out (B,Sq,H,D) in q.dtype, lse float32 (B,H,Sq), natural log.

    Inputs are assumed validated (same dtype in {fp16, bf16, fp32}, D in
    {16, 32, 64, 128}, same device, Sk >= 1); any strides with a unit last stride.
    ``num_splits``: KV splits, ``n`` for every query tile or ``(main, tail)`` for the
    full query tiles and the last one; None picks them from the SM count and the KV
    work. ``block_m``/``block_n``/``num_warps``/``num_stages`` override the per-head-dim
    defaults (for tuning).
    """
    q, k, v = _unit_last_stride(q), _unit_last_stride(k), _unit_last_stride(v)
    if k_cache is not None:
        k_cache, v_cache = _unit_last_stride(k_cache), _unit_last_stride(v_cache)
    B, Sq, H, D = q.shape
    if q.numel() == 0:
        return (torch.zeros((B, Sq, H, D), dtype=q.dtype, device=q.device),
                torch.full((B, H, Sq), float("-inf"), dtype=torch.float32, device=q.device))
    scale = float(softmax_scale)
    if scale < 0.0:  # the kernel applies the scale after a row max: keep it positive
        q, scale = -q, -scale
    default_tiles = block_m is None and block_n is None and num_warps is None and num_stages is None
    if Sq == 1 and default_tiles:
        return _launch_decode(q, k, v, k_cache, v_cache, scale * LOG2E, num_splits=num_splits)
    if default_tiles and num_splits is None and D == 128:
        from . import attention_ws  # it builds on this module: imported on first use

        if attention_ws.preferred(q, k, v, k_cache, causal):  # long D = 128 grids, no memory
            return attention_ws.attention_ws(q, k, v, softmax_scale=scale)
    return _launch_attention(
        q, k, v, k_cache, v_cache, scale * LOG2E, causal,
        num_splits=num_splits, block_m=block_m, block_n=block_n,
        num_warps=num_warps, num_stages=num_stages,
    )
