"""Kernel 1: forward attention with LSE over two KV sources (memory + current frame).

Layers, top to bottom:

* ``attention_with_lse``  the public entry point: one query per head goes to the
  single-query kernel (``attention_decode.py``), long D = 128 grids without a memory to
  the warp-specialized variant (``attention_ws.py``), the rest to the general launch.
* ``attention_plan`` / ``_launch_attention`` pick tiles and splits (``tuning.py``)
  and launch the general kernel.
* ``_attn_fwd_kernel``   FlashAttention-2 style forward: one program owns a
  ``BLOCK_M`` tile of queries of one (batch, head) and a range of KV tiles (all
  of them, or one *split*); it walks the cache tiles, then the current-frame
  tiles, with an online base-2 softmax in fp32. A whole-range program writes
  ``out`` and the natural-log LSE; a split writes a normalized fp32 partial
  output and a base-2 partial LSE, and the last split of a query tile to
  finish (an atomic ticket elects it) combines the partials by their LSE
  (``_common.merge_partials``): no merge launch.

The KV context is ``[k_cache ; k]`` of length ``Lk = L + Sk``; it is never
concatenated. Causal masking is bottom-right aligned over that whole context
(as flash-attn): query ``i`` sees key ``j`` iff ``j <= i + (Lk - Sq)``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import triton
import triton.language as tl

from . import attention_ws, tuning
from ._common import (
    LN2_C,
    LOG2E_C,
    LOG2E,
    cdiv,
    dot_acc,
    interpreting,
    last_to_finish,
    memory_args,
    merge_partials,
    new_partials,
    on_device,
    stream_key,
    unit_last_stride,
    zeroed_tickets,
)
from ._launch import KernelLauncher, not_recordable
from .attention_decode import launch_decode
from .tuning import AttentionPlan, attention_plan, choose_splits, decode_splits  # noqa: F401  (public here too)

# --------------------------------------------------------------------------- kernel


@triton.jit
def _load_rows(ptrs, rows_valid, d_valid, ROWS: tl.constexpr, PAD_D: tl.constexpr):
    """A (rows, HEAD_DIM) tile: bounds-checked on rows with ``ROWS``, on the padded head dim with ``PAD_D``."""
    if ROWS and PAD_D:
        return tl.load(ptrs, mask=rows_valid[:, None] & d_valid[None, :], other=0.0)
    elif ROWS:
        return tl.load(ptrs, mask=rows_valid[:, None], other=0.0)
    elif PAD_D:
        return tl.load(ptrs, mask=d_valid[None, :], other=0.0)
    else:
        return tl.load(ptrs)


@triton.jit
def _attn_tiles(
    acc, m_i, l_i, q,
    k_ptrs, v_ptrs, stride_kn, stride_vn,
    lo, hi, n_keys, key_off, offs_m, offs_n, d_valid, causal_shift, qk_scale,
    diag, left_shift, softcap2, slope2,
    MASK: tl.constexpr, CAUSAL: tl.constexpr, PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    BLOCK_N: tl.constexpr, PAD_D: tl.constexpr, WINDOW_LEFT: tl.constexpr, SOFTCAP: tl.constexpr,
    ALIBI: tl.constexpr,
):
    """Online-softmax update over the KV tiles starting at rows ``lo, lo+BLOCK_N, .. < hi``.

    acc (BLOCK_M, D) fp32, m_i / l_i (BLOCK_M,) fp32 in base-2 units, q (BLOCK_M, D).
    ``k_ptrs``/``v_ptrs`` (BLOCK_N, D) point at rows ``offs_n`` of this source.
    With ``MASK`` the tile is bounds-checked against ``n_keys`` (rows of this source) and
    masked: key j (context index ``key_off + row``) is hidden from query i past the right
    bound ``j > i + causal_shift`` (``CAUSAL``) or before the left one
    ``j < i + left_shift`` (``WINDOW_LEFT``); scores are soft-capped
    (``softcap2 * tanh(s / softcap2)``, base-2 units) and get ALiBi's
    ``-slope2 * |i + diag - j|``. Without ``MASK`` every key of every tile is visible.
    """
    for start_n in range(lo, hi, BLOCK_N):
        in_bounds = (start_n + offs_n) < n_keys
        k = _load_rows(k_ptrs + start_n * stride_kn, in_bounds, d_valid, MASK, PAD_D)
        qk = dot_acc(q, tl.trans(k), None, PRECISION, UPCAST)
        if MASK:
            key = (key_off + start_n + offs_n)[None, :]
            visible = in_bounds[None, :]
            if CAUSAL:
                visible = visible & (key <= (offs_m + causal_shift)[:, None])
            if WINDOW_LEFT:
                visible = visible & (key >= (offs_m + left_shift)[:, None])
            qk = qk * qk_scale
            if SOFTCAP:
                qk = softcap2 * (1.0 - 2.0 / (tl.math.exp2(qk * (2.0 * LOG2E_C / softcap2)) + 1.0))
            if ALIBI:
                qk = qk - slope2 * tl.abs((offs_m + diag)[:, None] - key).to(tl.float32)
            qk = tl.where(visible, qk, float("-inf"))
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
        v = _load_rows(v_ptrs + start_n * stride_vn, in_bounds, d_valid, MASK, PAD_D)
        acc = dot_acc(p.to(v.dtype), v, acc, PRECISION, UPCAST)
        m_i = m_new
    return acc, m_i, l_i


@triton.jit
def _attn_source(
    acc, m_i, l_i, q,
    k_ptrs, v_ptrs, stride_kn, stride_vn,
    lo, hi, n_keys, key_off, start_m, offs_m, offs_n, d_valid, causal_shift, qk_scale,
    diag, left_shift, softcap2, slope2,
    CAUSAL: tl.constexpr, PRECISION: tl.constexpr, UPCAST: tl.constexpr,
    BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr, PAD_D: tl.constexpr, WINDOW_LEFT: tl.constexpr,
    SOFTCAP: tl.constexpr, ALIBI: tl.constexpr,
):
    """Rows ``[lo, hi)`` of one KV source: full tiles unmasked, the rest masked.

    ``lo`` is a multiple of BLOCK_N; ``hi`` <= ``n_keys``. Under ``CAUSAL`` tiles past
    the block's last diagonal are skipped and only tiles crossing it are masked; a left
    window, softcap or ALiBi sends every tile through the masked path.
    """
    full_hi = hi
    if CAUSAL:
        # Keys at context index > start_m + BLOCK_M - 1 + shift are hidden from every row.
        hi = tl.minimum(hi, start_m + BLOCK_M + causal_shift - key_off)
        # Keys at context index <= start_m + shift are visible to every row.
        full_hi = tl.minimum(hi, start_m + causal_shift + 1 - key_off)
    if WINDOW_LEFT or SOFTCAP or ALIBI:
        full_hi = lo
    mid = lo + tl.maximum(full_hi - lo, 0) // BLOCK_N * BLOCK_N
    acc, m_i, l_i = _attn_tiles(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_kn, stride_vn,
        lo, mid, n_keys, key_off, offs_m, offs_n, d_valid, causal_shift, qk_scale, diag, left_shift, softcap2, slope2,
        False, CAUSAL, PRECISION, UPCAST, BLOCK_N, PAD_D, WINDOW_LEFT, SOFTCAP, ALIBI,
    )
    acc, m_i, l_i = _attn_tiles(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_kn, stride_vn,
        mid, hi, n_keys, key_off, offs_m, offs_n, d_valid, causal_shift, qk_scale, diag, left_shift, softcap2, slope2,
        True, CAUSAL, PRECISION, UPCAST, BLOCK_N, PAD_D, WINDOW_LEFT, SOFTCAP, ALIBI,
    )
    return acc, m_i, l_i


@triton.jit(do_not_specialize=["BH", "Sq", "Sk", "L", "splits_main", "tiles_main", "splits_tail", "tiles_tail",
                               "merge_lo"])  # BH: a tensor even at B*H = 1 (the int64 offsets call .to on it)
def _attn_fwd_kernel(
    Q, K, V, KC, VC, O, LSE, OP, LP, TICKETS, SLOPES,
    stride_qb, stride_qs, stride_qh,
    stride_kb, stride_ks, stride_kh,
    stride_vb, stride_vs, stride_vh,
    stride_kcb, stride_kch, stride_kcs,
    stride_vcb, stride_vch, stride_vcs,
    stride_ob, stride_os, stride_oh,
    stride_lb, stride_lh, stride_sb,
    H, BH, Sq, Sk, L, qk_scale, group, right, left, softcap2,
    splits_main, tiles_main, splits_tail, tiles_tail, merge_lo,
    HEAD_DIM: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
    HAS_CACHE: tl.constexpr, CAUSAL: tl.constexpr, SPLIT: tl.constexpr,
    PRECISION: tl.constexpr, UPCAST: tl.constexpr, D: tl.constexpr, PAD_D: tl.constexpr,
    WINDOW_LEFT: tl.constexpr, SOFTCAP: tl.constexpr, ALIBI: tl.constexpr,
):
    """One (query tile, KV split) work item of one (batch, head).

    Q (B,Sq,H,D), K/V (B,Sk,HK,D), KC/VC (B,HK,L,D), all with unit last stride; query
    head h reads K/V head h // group (GQA). D is padded to HEAD_DIM (a power of two) by
    masked loads. -> O (B,Sq,H,D) in the output dtype, LSE (B,H,Sq) natural log.
    Masks: ``CAUSAL`` hides key j from query i when j > i + L + Sk - Sq + right,
    ``WINDOW_LEFT`` when j < i + L + Sk - Sq - left; ``SOFTCAP`` (softcap2 = softcap * log2 e)
    and ``ALIBI`` (SLOPES (B or 1, H) fp32, batch stride stride_sb) change the scores. Rows >= merge_lo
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
    off_hk = off_h // group

    offs_m = start_m + tl.arange(0, BLOCK_M)
    offs_n = tl.arange(0, BLOCK_N)
    offs_d = tl.arange(0, HEAD_DIM)
    m_valid = offs_m < Sq
    d_valid = offs_d < D

    q_ptrs = Q + off_b * stride_qb + off_h * stride_qh + offs_m[:, None] * stride_qs + offs_d[None, :]
    q = _load_rows(q_ptrs, m_valid, d_valid, True, PAD_D)
    slope2 = 0.0
    if ALIBI:
        slope2 = tl.load(SLOPES + off_b * stride_sb + off_h) * LOG2E_C

    m_i = tl.full([BLOCK_M], float("-inf"), dtype=tl.float32)
    l_i = tl.zeros([BLOCK_M], dtype=tl.float32)
    acc = tl.zeros([BLOCK_M, HEAD_DIM], dtype=tl.float32)

    diag = L + Sk - Sq  # query i's own position in the context, bottom-right aligned
    causal_shift = diag + right
    left_shift = diag - left
    tiles_cache = tl.cdiv(L, BLOCK_N)
    t_hi = tl.minimum(t_lo + t_len, tiles_cache + tl.cdiv(Sk, BLOCK_N))

    if HAS_CACHE:
        kc_ptrs = KC + off_b * stride_kcb + off_hk * stride_kch + offs_n[:, None] * stride_kcs + offs_d[None, :]
        vc_ptrs = VC + off_b * stride_vcb + off_hk * stride_vch + offs_n[:, None] * stride_vcs + offs_d[None, :]
        c_lo = tl.minimum(t_lo, tiles_cache) * BLOCK_N
        c_hi = tl.minimum(tl.minimum(t_hi, tiles_cache) * BLOCK_N, L)
        acc, m_i, l_i = _attn_source(
            acc, m_i, l_i, q, kc_ptrs, vc_ptrs, stride_kcs, stride_vcs,
            c_lo, c_hi, L, 0, start_m, offs_m, offs_n, d_valid, causal_shift, qk_scale,
            diag, left_shift, softcap2, slope2,
            CAUSAL, PRECISION, UPCAST, BLOCK_M, BLOCK_N, PAD_D, WINDOW_LEFT, SOFTCAP, ALIBI,
        )

    k_ptrs = K + off_b * stride_kb + off_hk * stride_kh + offs_n[:, None] * stride_ks + offs_d[None, :]
    v_ptrs = V + off_b * stride_vb + off_hk * stride_vh + offs_n[:, None] * stride_vs + offs_d[None, :]
    s_lo = (tl.maximum(t_lo, tiles_cache) - tiles_cache) * BLOCK_N
    s_hi = tl.minimum((tl.maximum(t_hi, tiles_cache) - tiles_cache) * BLOCK_N, Sk)
    acc, m_i, l_i = _attn_source(
        acc, m_i, l_i, q, k_ptrs, v_ptrs, stride_ks, stride_vs,
        s_lo, s_hi, Sk, L, start_m, offs_m, offs_n, d_valid, causal_shift, qk_scale,
        diag, left_shift, softcap2, slope2,
        CAUSAL, PRECISION, UPCAST, BLOCK_M, BLOCK_N, PAD_D, WINDOW_LEFT, SOFTCAP, ALIBI,
    )

    # Rows that saw no key (causal, or an empty split) have l_i == 0 and m_i == -inf:
    # they get out = 0 and lse = -inf.
    l_ref = tl.where(l_i == 0.0, 1.0, l_i)
    out = acc * (1.0 / l_ref)[:, None]
    if CAUSAL or WINDOW_LEFT:  # p = 0 times a NaN value of a hidden key is NaN: such a row is still 0
        out = tl.where((l_i == 0.0)[:, None], 0.0, out)
    lse2 = tl.where(l_i == 0.0, float("-inf"), m_i + tl.math.log2(l_ref))

    o_ptrs = O + off_b * stride_ob + off_h * stride_oh + offs_m[:, None] * stride_os + offs_d[None, :]
    l_ptrs = LSE + off_b * stride_lb + off_h * stride_lh + offs_m
    if SPLIT and start_m >= merge_lo:
        rows = Sq - merge_lo
        row0 = pid_bh.to(tl.int64) * rows
        split_rows = BH.to(tl.int64) * rows  # int64: splits x B*H x rows may pass 2^31
        offs_r = offs_m - merge_lo
        part = row0 + (t_lo // t_len) * split_rows + offs_r
        tl.store(OP + part[:, None] * HEAD_DIM + offs_d[None, :], out, mask=m_valid[:, None])  # padded rows
        tl.store(LP + part, lse2, mask=m_valid)
        if last_to_finish(TICKETS + pid_bh * m_tiles + m_tile, n_splits):
            out, lse = merge_partials(OP, LP, row0, split_rows, n_splits, offs_r, m_valid, HEAD_DIM)
            tl.store(o_ptrs, out.to(O.dtype.element_ty), mask=m_valid[:, None] & d_valid[None, :])
            tl.store(l_ptrs, lse, mask=m_valid)
    else:
        tl.store(o_ptrs, out.to(O.dtype.element_ty), mask=m_valid[:, None] & d_valid[None, :])
        tl.store(l_ptrs, lse2 * LN2_C, mask=m_valid)


# --------------------------------------------------------------------------- launch


_launch_fwd = KernelLauncher(_attn_fwd_kernel, num_tensors=11)


class _Prepared(NamedTuple):
    """Everything of a general launch that its signature fixes (``_launch_attention``)."""

    grid: tuple
    scalars: tuple
    constexprs: tuple
    num_warps: int
    num_stages: int
    split: bool
    partial_shape: tuple  # (splits, B*H, rows, HEAD_DIM) when split
    tickets: int
    launch_key: tuple  # what the compiled variant depends on: the signature less the memory's length


_PREPARED: dict = {}  # launch signature -> _Prepared
_MAX_PREPARED = 4096


def launch_plan(q: torch.Tensor, k: torch.Tensor, cache_len: int, overrides=()) -> AttentionPlan:
    """The tiles and splits of the general launch of q (B,Sq,H,D) over ``cache_len`` memory rows and
    k's Sk current keys (``overrides``: ``attention_with_lse``'s tile and split arguments)."""
    B, Sq, H, D = q.shape
    return attention_plan(B, Sq, H, tuning.padded_head_dim(D), k.shape[1], cache_len, q.dtype, q.device,
                          **dict(overrides))


def _prepare(q, k, v, k_cache, v_cache, qk_scale, causal, window_size, softcap, alibi_slopes, overrides):
    B, Sq, H, D = q.shape
    Sk, HK = k.shape[1], k.shape[2]
    BH = B * H
    _, _, has_cache, L, cache_strides = memory_args(k_cache, v_cache, k, v)
    head_dim = tuning.padded_head_dim(D)
    left, right = window_size
    if causal:  # flash-attn: causal is the window (left, 0)
        right = 0
    bm, bn, nw, ns, s_main, per_main, s_tail, per_tail = launch_plan(q, k, L, overrides)
    m_tiles = cdiv(Sq, bm)
    split = s_main > 1 or s_tail > 1
    merge_lo = 0 if s_main > 1 else (m_tiles - 1) * bm if split else Sq  # rows >= merge_lo are merged
    grid = (BH * ((m_tiles - 1) * s_main + s_tail),) if split else (m_tiles * BH,)
    slope_stride = 0 if alibi_slopes is None or alibi_slopes.dim() == 1 else H
    scalars = (
        *q.stride()[:3], *k.stride()[:3], *v.stride()[:3], *cache_strides,
        Sq * H * D, H * D, D,  # out (B,Sq,H,D) contiguous
        H * Sq, Sq, slope_stride,  # lse (B,H,Sq) contiguous
        H, BH, Sq, Sk, L, qk_scale, H // HK, right, left, float(softcap) * LOG2E,
        s_main, per_main, s_tail, per_tail, merge_lo,
    )
    constexprs = (  # HEAD_DIM, BLOCK_M, BLOCK_N, HAS_CACHE, CAUSAL, SPLIT, PRECISION, UPCAST, D, PAD_D, WINDOW_LEFT,
                    # SOFTCAP, ALIBI
        head_dim, bm, bn, has_cache, right >= 0, split,
        "ieee" if q.dtype == torch.float32 else "tf32",  # ignored for 16-bit inputs
        interpreting() and q.dtype == torch.bfloat16, D, D != head_dim, left >= 0, softcap > 0.0,
        alibi_slopes is not None,
    )
    partial_shape = (max(s_main, s_tail), BH, Sq - merge_lo, head_dim)
    # The memory's length and the split sizes are unspecialized scalars: a growing memory keeps its variant.
    launch_key = (constexprs, nw, ns, q.shape, q.stride(), k.shape, k.stride(), v.stride(), cache_strides, q.dtype,
                  window_size, None if alibi_slopes is None else alibi_slopes.shape)
    return _Prepared(grid, scalars, constexprs, nw, ns, split, partial_shape, BH * m_tiles, launch_key)


def _launch_attention(q, k, v, k_cache, v_cache, qk_scale, causal, window_size=(-1, -1), softcap=0.0,
                      alibi_slopes=None, **overrides):
    """q (B,Sq,H,D), k/v (B,Sk,HK,D), k_cache/v_cache (B,HK,L,D) or None; qk_scale > 0
    already includes log2(e). -> out (B,Sq,H,D) q.dtype, lse (B,H,Sq) fp32.

    What the shapes, strides and options fix (tiles, splits, grid, scalar arguments, the compiled
    variant) is computed once per signature: a repeated call allocates its outputs and launches."""
    has_cache = k_cache is not None and k_cache.shape[2] > 0
    signature = (
        q.shape, q.stride(), k.shape, k.stride(), v.stride(), q.dtype, q.device,
        (k_cache.shape, k_cache.stride(), v_cache.stride()) if has_cache else None,
        qk_scale, bool(causal), window_size, softcap, None if alibi_slopes is None else alibi_slopes.shape,
        tuple(overrides.items()),
    )
    prep = _PREPARED.get(signature)
    if prep is None:
        prep = _prepare(q, k, v, k_cache, v_cache, qk_scale, causal, window_size, softcap, alibi_slopes,
                        tuple(overrides.items()))
        if len(_PREPARED) >= _MAX_PREPARED:
            _PREPARED.clear()
        _PREPARED[signature] = prep
    B, Sq, H, D = q.shape
    if not has_cache:  # the current K/V stand in: never dereferenced
        k_cache, v_cache = k, v
    out = torch.empty((B, Sq, H, D), dtype=q.dtype, device=q.device)
    lse = torch.empty((B, H, Sq), dtype=torch.float32, device=q.device)
    if prep.split:
        stream = stream_key(q.device)
        o_part, l_part = new_partials(*prep.partial_shape, q.device, stream)
        tickets = zeroed_tickets(q.device, prep.tickets, stream)
    else:
        o_part, l_part, tickets = out, lse, lse  # not written
    slopes = lse if alibi_slopes is None else alibi_slopes
    with on_device(q.device):
        _launch_fwd(
            prep.grid, (q, k, v, k_cache, v_cache, out, lse, o_part, l_part, tickets, slopes, *prep.scalars),
            prep.constexprs, num_warps=prep.num_warps, num_stages=prep.num_stages, signature=prep.launch_key,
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
    window_size: tuple[int, int] = (-1, -1),
    softcap: float = 0.0,
    alibi_slopes: torch.Tensor | None = None,
    num_splits: int | tuple[int, int] | None = None,
    block_m: int | None = None,
    block_n: int | None = None,
    num_warps: int | None = None,
    num_stages: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Attention of ``q`` over ``[k_cache ; k]`` with its log-sum-exp.

    q (B,Sq,H,D), k/v (B,Sk,HK,D), k_cache/v_cache (B,HK,L,D) or None (L may be 0), HK
    dividing H -> out (B,Sq,H,D) in q.dtype, lse float32 (B,H,Sq), natural log.

    Inputs are assumed validated (same dtype in {fp16, bf16, fp32}, D a multiple of 8 up
    to 256, same device, Sk >= 1); any strides with a unit last stride. Masks, softcap and
    ALiBi (float32 (H,) or (B, H) slopes) as flash-attn defines them, bottom-right aligned
    over the whole context; -1 window bounds are unlimited.
    ``num_splits``: KV splits, ``n`` for every query tile or ``(main, tail)`` for the
    full query tiles and the last one; None picks them from the SM count and the KV
    work. ``block_m``/``block_n``/``num_warps``/``num_stages`` override the per-head-dim
    defaults (for tuning).
    """
    q, k, v = unit_last_stride(q), unit_last_stride(k), unit_last_stride(v)
    if k_cache is not None:
        k_cache, v_cache = unit_last_stride(k_cache), unit_last_stride(v_cache)
    B, Sq, H, D = q.shape
    if q.numel() == 0:
        not_recordable()
        return (torch.zeros((B, Sq, H, D), dtype=q.dtype, device=q.device),
                torch.full((B, H, Sq), float("-inf"), dtype=torch.float32, device=q.device))
    scale = float(softmax_scale)
    if scale < 0.0:  # the kernel applies the scale after a row max: keep it positive
        q, scale = -q, -scale
    plain = window_size == (-1, -1) and softcap == 0.0 and alibi_slopes is None
    default_tiles = block_m is None and block_n is None and num_warps is None and num_stages is None
    if Sq == 1 and default_tiles and plain:
        return launch_decode(q, k, v, k_cache, v_cache, scale * LOG2E, num_splits=num_splits)
    if default_tiles and num_splits is None and plain and attention_ws.preferred(q, k, v, k_cache, causal):
        return attention_ws.attention_ws(q, k, v, softmax_scale=scale)
    return _launch_attention(
        q, k, v, k_cache, v_cache, scale * LOG2E, causal, window_size, softcap, alibi_slopes,
        num_splits=num_splits, block_m=block_m, block_n=block_n,
        num_warps=num_warps, num_stages=num_stages,
    )


__all__ = ["AttentionPlan", "attention_plan", "attention_with_lse", "choose_splits", "decode_splits", "launch_plan"]
