"""Kernel 2: LSE saliency -> per-head top-k -> gather into the KV arena, in one launch.

Layouts (flash-attn): q ``(B, Sq, H, D)``, k/v ``(B, Sk, HK, D)`` with HK dividing H (GQA),
lse float32 ``(B, H, Sq)``, saliency float32 ``(B, HK, Sk)`` (summed over each K/V head's
query heads), arena ``(B, HK, C, D)``, chosen ``(B, HK, topk)``. Head dims are padded to
a power of two inside the kernel (masked loads).
Reference: ``regvggt.ops.reference.saliency_reference`` / ``topk_reference`` /
``gather_append_reference``.

Design of the fused launch (grid ``(B*HK, cdiv(Sk, BLOCK_N))``):

1. Every program loads a ``(BLOCK_N, D)`` block of keys of one K/V head and sweeps
   all sampled queries of each of its query heads in ``(BLOCK_M, D)`` tiles: ``tl.dot`` (fp32 accumulate,
   IEEE for fp32 inputs), ``exp2(s * scale * log2e - lse * log2e)``, summed over
   the tiles elementwise in registers and over the query rows once at the end.
   Each tile's query index is loaded once, one tile ahead, and its LSE is
   gathered one tile ahead too (dependent loads Triton does not pipeline).
   The ``(Nq, Sk)`` attention map never exists; the column sums go to a
   ``(B, HK, Sk)`` float32 scratch.
2. An acq_rel atomic ticket per ``(b, h)`` elects the program that arrives last
   for its head; it alone sees the whole saliency row and runs the top-k and
   the gather, then re-zeroes its ticket so the cached ticket buffer is ready
   for the next launch (no memset launch per call).
3. Top-k: saliency is >= 0 (a NaN gets +NaN's bits, above +inf's, as torch.sort ranks
   it), so its fp32 bit pattern orders like its value;
   packing ``bits << 32 | (2**31 - 1 - j)`` into one int64 key makes every
   key unique and makes "max key" mean "largest value, then lowest index" -
   exactly ``topk_reference``'s tie rule - with a single ``tl.max`` per pick
   (topk picks over ``next_pow2(Sk)`` keys held in registers). For topk <= 64
   the picks stay in registers and a pairwise count ranks them by token index;
   beyond that a cumsum over the picked flags ranks them through the index row.
   Either way rows land in ascending order, and the chosen K/V rows are copied
   straight into the arena.

Sk > 4096 (the register budget of the tail) keeps the same launch but selects
by streaming the scratch row from L2 for every pick.

Default tiles: ``tuning.default_tiles``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import triton
import triton.language as tl

from ._common import (LOG2E, LOG2E_C, cdiv, interpreting, next_power_of_2, scratch, stream_key, unit_last_stride,
                      zeroed_tickets)
from ._launch import KernelLauncher
from .tuning import SALIENCY_SETTINGS, default_tiles, padded_head_dim

_MAX_TAIL_BLOCK = 4096  # keys the tail keeps in registers (int64 each)
_GATHER_BLOCK = 32
_MAX_PICKS = 64  # topk up to this keeps its picks in registers (a P x P rank)


@triton.jit
def _pack_keys(sal, offs, mask):
    """sal float32 >= 0 or NaN, offs int32 -> unique int64 keys: larger value, then lower index, wins.
    A NaN, whatever its sign bit and payload, ranks above +inf (as torch.sort ranks it)."""
    bits = tl.where(sal != sal, 0x7FC00000, sal.to(tl.int32, bitcast=True)).to(tl.int64)
    key = (bits << 32) + (2147483647 - offs).to(tl.int64)
    return tl.where(mask, key, -1)


@triton.jit
def _unpack_index(key):
    return (2147483647 - (key - ((key >> 32) << 32))).to(tl.int32)


@triton.jit
def _copy_kv_rows(k_base, sk_s, v_base, sv_s, ak_base, sak_c, av_base, sav_c, src_rows, dst_rows, mask,
                  D: tl.constexpr, HEAD_DIM: tl.constexpr):
    """arena_k/v[dst_rows[r], :] = k/v[src_rows[r], :] for the rows r in mask; rows are D contiguous elements.
    Both loads go out before either store (the stores may alias them, for all the compiler knows)."""
    offs_d = tl.arange(0, HEAD_DIM)[None, :]
    src = src_rows[:, None].to(tl.int64)
    dst = dst_rows[:, None].to(tl.int64)
    m = mask[:, None] & (offs_d < D)
    kx = tl.load(k_base + src * sk_s + offs_d, mask=m)
    vx = tl.load(v_base + src * sv_s + offs_d, mask=m)
    tl.store(ak_base + dst * sak_c + offs_d, kx, mask=m)
    tl.store(av_base + dst * sav_c + offs_d, vx, mask=m)


@triton.jit
def _store_picks(rows, valid, idx_row, start, k_base, sk_s, v_base, sv_s, ak_base, sak_c, av_base, sav_c,
                 D: tl.constexpr, HEAD_DIM: tl.constexpr):
    """rows (P,) token indices in pick order, valid (P,) -> index row and arena rows in ascending token order.

    A pick's rank is the number of picks with a lower token index (pairwise, P x P), so
    the rows go straight from registers to their arena slots: no index round trip."""
    rank = tl.sum(((rows[None, :] < rows[:, None]) & valid[None, :]).to(tl.int32), axis=1)
    tl.store(idx_row + rank, rows.to(tl.int64), mask=valid)
    _copy_kv_rows(k_base, sk_s, v_base, sv_s, ak_base, sak_c, av_base, sav_c, rows, start + rank, valid, D, HEAD_DIM)


@triton.jit
def _gather_from_index(idx_row, topk, start, k_base, sk_s, v_base, sv_s, ak_base, sak_c, av_base, sav_c,
                       D: tl.constexpr, HEAD_DIM: tl.constexpr, GATHER_BLOCK: tl.constexpr):
    """Copy the rows listed in idx_row[0:topk] (written by this program) to arena rows start + r."""
    for g0 in range(0, topk, GATHER_BLOCK):
        r = g0 + tl.arange(0, GATHER_BLOCK)
        m = r < topk
        rows = tl.load(idx_row + r, mask=m, other=0, cache_modifier=".cg")
        _copy_kv_rows(k_base, sk_s, v_base, sv_s, ak_base, sak_c, av_base, sav_c, rows, start + r, m, D, HEAD_DIM)


@triton.jit
def _sampled_lse2(lse_base, sl_s, rows, mask_m):
    """LSE of the sampled query rows in base-2 units; padded rows get +inf, hence exp2(-inf) = 0."""
    return tl.load(lse_base + rows * sl_s, mask=mask_m, other=float("inf")) * LOG2E_C


@triton.jit
def _attention_tile(q_base, sq_s, rows, mask_m, kt, lse2, qk_scale,
                    D: tl.constexpr, HEAD_DIM: tl.constexpr, IEEE: tl.constexpr, UPCAST: tl.constexpr):
    """Normalized attention p (BLOCK_M, BLOCK_N) of the sampled query rows (BLOCK_M,) of q in
    ``rows`` (``mask_m``: not padding) to the keys kt (BLOCK_N, D): exp2(q_i.k_j * qk_scale - lse2_i),
    lse2 (BLOCK_M,) from ``_sampled_lse2`` (padded rows give 0)."""
    offs_d = tl.arange(0, HEAD_DIM)
    qt = tl.load(q_base + rows[:, None] * sq_s + offs_d[None, :], mask=mask_m[:, None] & (offs_d < D)[None, :],
                 other=0.0)
    if UPCAST:
        s = tl.dot(qt.to(tl.float32), tl.trans(kt.to(tl.float32)), input_precision="ieee")
    elif IEEE:
        s = tl.dot(qt, tl.trans(kt), input_precision="ieee")
    else:
        s = tl.dot(qt, tl.trans(kt))
    return tl.exp2(s * qk_scale - lse2[:, None])


@triton.jit(do_not_specialize=["Sq", "start"])  # start moves every frame: no recompiles
def _regulate_kernel(
    q_ptr, k_ptr, v_ptr, lse_ptr, qidx_ptr, sal_ptr, ticket_ptr, index_ptr, ak_ptr, av_ptr,
    Sq, Sk, Nq, HK, group, topk, start,
    sq_b, sq_s, sq_h,
    sk_b, sk_s, sk_h,
    sv_b, sv_s, sv_h,
    sl_b, sl_h, sl_s,
    sak_b, sak_h, sak_c,
    sav_b, sav_h, sav_c,
    qk_scale,  # softmax_scale * log2(e)
    D: tl.constexpr,
    HEAD_DIM: tl.constexpr,  # D padded to a power of two
    BLOCK_M: tl.constexpr,
    BLOCK_N: tl.constexpr,
    IEEE: tl.constexpr,
    UPCAST: tl.constexpr,  # the interpreter multiplies bf16 as raw uint16: do it in fp32 (exact products)
    REGULATE: tl.constexpr,
    TAIL_BLOCK: tl.constexpr,
    SINGLE_TAIL: tl.constexpr,
    PICK_BLOCK: tl.constexpr,  # > 0: topk <= PICK_BLOCK, picks held in registers (single tail only)
    GATHER_BLOCK: tl.constexpr,
):
    pid_bh = tl.program_id(0)
    pid_n = tl.program_id(1)
    b = (pid_bh // HK).to(tl.int64)
    h = (pid_bh % HK).to(tl.int64)  # the K/V head; its query heads are h * group + g
    offs_d = tl.arange(0, HEAD_DIM)

    # ---- phase 1: saliency of BLOCK_N keys over all sampled queries ----
    # The query tiles are gathered through the index (index -> q rows and lse, two
    # dependent loads), so both are fetched one tile ahead by hand: the next tile's
    # index load hides under this tile's dot, its lse load under the next tile's. The
    # first index load goes out before the key block's, so the two latencies overlap.
    offs_t = tl.arange(0, BLOCK_M)
    offs_n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    mask_n = offs_n < Sk
    k_base = k_ptr + b * sk_b + h * sk_h
    kt = tl.load(k_base + offs_n[:, None] * sk_s + offs_d[None, :], mask=mask_n[:, None] & (offs_d < D)[None, :],
                 other=0.0)
    # p is summed over the query tiles (and query heads) elementwise, in registers, and over
    # the rows once at the end: a row reduction per tile would cross warps through shared memory.
    acc = tl.zeros([BLOCK_M, BLOCK_N], dtype=tl.float32)
    # A query row outside [0, Sq) (an index edited past its check) is masked like padding: never read.
    for g in range(group):
        hq = h * group + g
        mask_t = offs_t < Nq
        rows = tl.load(qidx_ptr + offs_t, mask=mask_t, other=0)
        mask_t = mask_t & (rows >= 0) & (rows < Sq)
        q_base = q_ptr + b * sq_b + hq * sq_h
        lse_base = lse_ptr + b * sl_b + hq * sl_h
        lse2 = _sampled_lse2(lse_base, sl_s, rows, mask_t)
        for m0 in range(0, Nq, BLOCK_M):
            offs_next = m0 + BLOCK_M + offs_t
            mask_next = offs_next < Nq
            rows_next = tl.load(qidx_ptr + offs_next, mask=mask_next, other=0)
            mask_next = mask_next & (rows_next >= 0) & (rows_next < Sq)
            acc += _attention_tile(q_base, sq_s, rows, mask_t, kt, lse2, qk_scale, D, HEAD_DIM, IEEE, UPCAST)
            lse2 = _sampled_lse2(lse_base, sl_s, rows_next, mask_next)
            rows, mask_t = rows_next, mask_next
    sal_row = sal_ptr + pid_bh.to(tl.int64) * Sk
    tl.store(sal_row + offs_n, tl.sum(acc, axis=0), mask=mask_n)

    if REGULATE:
        # ---- phase 2: the last program of this head picks and gathers ----
        tl.debug_barrier()  # all threads' scratch stores precede the release below
        ticket = tl.atomic_add(ticket_ptr + pid_bh, 1, sem="acq_rel", scope="gpu")
        if ticket == tl.num_programs(1) - 1:
            idx_row = index_ptr + pid_bh.to(tl.int64) * topk
            v_base = v_ptr + b * sv_b + h * sv_h
            ak_base = ak_ptr + b * sak_b + h * sak_h
            av_base = av_ptr + b * sav_b + h * sav_h
            if SINGLE_TAIL:
                offs = tl.arange(0, TAIL_BLOCK)
                msk = offs < Sk
                # .cg: the row was written by other SMs; read it from L2, not a stale L1
                sal = tl.load(sal_row + offs, mask=msk, other=0.0, cache_modifier=".cg")
                keys = _pack_keys(sal, offs, msk)
                if PICK_BLOCK > 0:  # topk <= PICK_BLOCK: the picks stay in registers
                    slot = tl.arange(0, PICK_BLOCK)
                    picked = tl.zeros([PICK_BLOCK], dtype=tl.int32)
                    for t in range(topk):
                        best = tl.max(keys, axis=0)
                        keys = tl.where(keys == best, -2, keys)
                        picked = tl.where(slot == t, _unpack_index(best), picked)
                    _store_picks(picked, slot < topk, idx_row, start, k_base, sk_s, v_base, sv_s,
                                 ak_base, sak_c, av_base, sav_c, D, HEAD_DIM)
                else:
                    for t in range(topk):
                        best = tl.max(keys, axis=0)
                        keys = tl.where(keys == best, -2, keys)
                    sel = keys == -2
                    rank = tl.cumsum(sel.to(tl.int32), axis=0) - 1
                    tl.store(idx_row + rank, offs.to(tl.int64), mask=sel)
                    tl.debug_barrier()
                    _gather_from_index(idx_row, topk, start, k_base, sk_s, v_base, sv_s,
                                       ak_base, sak_c, av_base, sav_c, D, HEAD_DIM, GATHER_BLOCK)
            else:
                # Sk beyond the register budget: stream the row from L2 for every pick
                # and mark picks in the scratch with -1.0 (saliency is never negative).
                for t in range(topk):
                    best = tl.full([], -1, tl.int64)
                    for c0 in range(0, Sk, TAIL_BLOCK):
                        offs = c0 + tl.arange(0, TAIL_BLOCK)
                        msk = offs < Sk
                        x = tl.load(sal_row + offs, mask=msk, other=0.0, cache_modifier=".cg")
                        best = tl.maximum(best, tl.max(_pack_keys(x, offs, msk), axis=0))
                    tl.debug_barrier()
                    tl.store(sal_row + _unpack_index(best), -1.0)
                    tl.debug_barrier()
                count = tl.full([], 0, tl.int32)
                for c0 in range(0, Sk, TAIL_BLOCK):
                    offs = c0 + tl.arange(0, TAIL_BLOCK)
                    msk = offs < Sk
                    x = tl.load(sal_row + offs, mask=msk, other=0.0, cache_modifier=".cg")
                    sel = (x == -1.0) & msk
                    rank = count + tl.cumsum(sel.to(tl.int32), axis=0) - 1
                    tl.store(idx_row + rank, offs.to(tl.int64), mask=sel)
                    count += tl.sum(sel.to(tl.int32), axis=0)
                tl.debug_barrier()
                _gather_from_index(idx_row, topk, start, k_base, sk_s, v_base, sv_s,
                                   ak_base, sak_c, av_base, sav_c, D, HEAD_DIM, GATHER_BLOCK)
            tl.store(ticket_ptr + pid_bh, 0)  # ready for the next launch


# ---------------------------------------------------------------- launcher


class _Prepared(NamedTuple):
    """What a kernel 2 launch's signature fixes: grid, the scalars before and after ``start``, constexprs."""

    grid: tuple
    head: tuple
    tail: tuple
    constexprs: tuple
    num_warps: int
    num_stages: int
    saliency_shape: tuple
    tickets: int


_PREPARED: dict = {}  # launch signature -> _Prepared (its inputs passed the checks)
_MAX_PREPARED = 4096


def _prepare(q, k, v, lse, query_index, arena_k, arena_v, topk, softmax_scale, regulate, config):
    B, _, H, D = q.shape
    Sk, HK = k.shape[1], k.shape[2]
    head_dim = padded_head_dim(D)
    interp = q.device.type == "cpu" or interpreting()
    config = dict(config)
    tiles = default_tiles(q.dtype, head_dim, interpreted=interp)
    block_n, block_m, num_warps, num_stages = (config.get(name, default) if config.get(name) is not None else default
                                               for name, default in zip(SALIENCY_SETTINGS, tiles))
    tail_block = config.get("tail_block") or _MAX_TAIL_BLOCK
    max_picks = config.get("max_picks", _MAX_PICKS)
    tail = min(max(next_power_of_2(Sk), 16), tail_block)
    head = (q.shape[1], Sk, query_index.numel(), HK, H // HK, topk)
    tail_scalars = (
        *q.stride()[:3], *k.stride()[:3],
        *(v.stride()[:3] if regulate else (0, 0, 0)),
        *lse.stride(),
        *(arena_k.stride()[:3] if regulate else (0, 0, 0)),
        *(arena_v.stride()[:3] if regulate else (0, 0, 0)),
        float(softmax_scale) * LOG2E,
    )
    constexprs = (  # D, HEAD_DIM, BLOCK_M, BLOCK_N, IEEE, UPCAST, REGULATE, TAIL_BLOCK, SINGLE_TAIL, PICK_BLOCK, GATHER_BLOCK
        D, head_dim, block_m, block_n, q.dtype == torch.float32, interp and q.dtype == torch.bfloat16, regulate,
        tail, Sk <= tail, max(next_power_of_2(topk), 16) if topk <= max_picks else 0, _GATHER_BLOCK,
    )
    return _Prepared((B * HK, cdiv(Sk, block_n)), head, tail_scalars, constexprs, num_warps, num_stages,
                     (B, HK, Sk), B * HK)


def _launch(q, k, v, lse, query_index, sal, index, arena_k, arena_v, topk, start, softmax_scale, config=None,
            check=None):
    """Saliency into ``sal`` (B,HK,Sk) when ``index`` is None; else the whole regulate into index/arena.
    The signature's checks (``check``) and launch settings are worked out on its first call only."""
    regulate = index is not None
    config = tuple(sorted((config or {}).items()))
    signature = (
        q.shape, q.stride(), k.shape, k.stride(), q.dtype, k.dtype, q.device, lse.shape, lse.stride(), lse.dtype,
        query_index.shape, query_index.dtype, topk, float(softmax_scale), regulate, config,
        (v.shape, v.stride(), v.dtype, arena_k.shape, arena_k.stride(), arena_k.dtype, arena_v.shape,
         arena_v.stride(), arena_v.dtype) if regulate else None,
    )
    prep = _PREPARED.get(signature)
    if prep is None:
        if check is not None:
            check()
        prep = _prepare(q, k, v, lse, query_index, arena_k, arena_v, topk, softmax_scale, regulate, config)
        if len(_PREPARED) >= _MAX_PREPARED:
            _PREPARED.clear()
        _PREPARED[signature] = prep
    if regulate:
        stream = stream_key(q.device)
        sal = scratch(q.device, "saliency", prep.saliency_shape, torch.float32, stream)
        tensors = (q, k, v, lse, query_index, sal, zeroed_tickets(q.device, prep.tickets, stream), index, arena_k,
                   arena_v)
    else:
        tensors = (q, k, sal, lse, query_index, sal, sal, sal, sal, sal)  # sal stands in for what is not read
    _launch_regulate(prep.grid, (*tensors, *prep.head, start, *prep.tail), prep.constexprs,
                     num_warps=prep.num_warps, num_stages=prep.num_stages, signature=signature)


_launch_regulate = KernelLauncher(_regulate_kernel, num_tensors=10)


def _check_common(q, k, lse, query_index):
    if (q.dim() != 4 or k.dim() != 4 or q.shape[0] != k.shape[0] or q.shape[3] != k.shape[3]
            or q.shape[2] % k.shape[2]):
        raise ValueError(f"q (B,Sq,H,D) and k (B,Sk,HK,D), HK dividing H, must agree, got q {tuple(q.shape)}, "
                         f"k {tuple(k.shape)}")
    if q.shape[-1] % 8 or not 8 <= q.shape[-1] <= 256:
        raise ValueError(f"head dim must be a multiple of 8 from 8 to 256, got q {tuple(q.shape)}")
    if q.dtype not in (torch.float16, torch.bfloat16, torch.float32) or k.dtype != q.dtype:
        raise TypeError(f"q and k must share a dtype in fp16/bf16/fp32, got q {q.dtype}, k {k.dtype}")
    B, Sq, H, _ = q.shape
    if lse.shape != (B, H, Sq) or lse.dtype != torch.float32:
        raise ValueError(f"lse must be float32 (B,H,Sq)={(B, H, Sq)}, got {lse.dtype} {tuple(lse.shape)}")
    if query_index.dim() != 1 or query_index.dtype != torch.int64:
        raise ValueError(f"query_index must be int64 (Nq,), got {query_index.dtype} {tuple(query_index.shape)}")


def _check_regulate(q, k, v, lse, query_index, topk, arena_k, arena_v):
    _check_common(q, k, lse, query_index)
    B, Sk, HK, D = k.shape
    if v.shape != k.shape or v.dtype != k.dtype:
        raise ValueError(f"v must match k {k.dtype} {tuple(k.shape)}, got {v.dtype} {tuple(v.shape)}")
    if not 0 <= topk <= Sk:
        raise ValueError(f"topk must be in [0, Sk={Sk}], got {topk}")
    for name, a in (("arena_k", arena_k), ("arena_v", arena_v)):
        if (a.dim() != 4 or a.shape[0] != B or a.shape[1] != HK or a.shape[3] != D or a.dtype != k.dtype
                or a.stride(-1) != 1):
            raise ValueError(f"{name} must be ({B},{HK},C,{D}) {k.dtype} with unit last stride, "
                             f"got {a.dtype} {tuple(a.shape)} strides {a.stride()}")


def saliency(q, k, lse, query_index, *, softmax_scale: float, _config: dict | None = None) -> torch.Tensor:
    """Column sums of the normalized attention of the sampled queries.

    q (B,Sq,H,D), k (B,Sk,HK,D), lse float32 (B,H,Sq), query_index int64 (Nq,) rows of q
    -> saliency float32 (B,HK,Sk): S_j = sum_i exp(q_i.k_j*scale - lse_i), i in query_index,
    summed over the query heads h * H/HK ... of each K/V head h. Rows of query_index outside
    [0, Sq) are left out (never read), as ``saliency_reference`` defines.
    ``_config`` (``SALIENCY_SETTINGS``) is for benchmarks and tests. The shape checks run on a
    signature's first call.
    """
    if k.dim() != 4 or k.numel() == 0:
        _check_common(q, k, lse, query_index)
        return torch.empty((*k.shape[:1], *k.shape[2:3], *k.shape[1:2]), dtype=torch.float32, device=q.device)
    B, Sk, HK, _ = k.shape
    sal = torch.empty((B, HK, Sk), dtype=torch.float32, device=q.device)
    q, k, query_index = unit_last_stride(q), unit_last_stride(k), query_index.contiguous()
    _launch(q, k, None, lse, query_index, sal, None, None, None, 0, 0, softmax_scale, _config,
            check=lambda: _check_common(q, k, lse, query_index))
    return sal


def regulate(q, k, v, lse, query_index, topk: int, arena_k, arena_v, start: int, *,
             softmax_scale: float, _config: dict | None = None) -> torch.Tensor:
    """Saliency -> per-(b, K/V head) top-k -> write k/v rows into arena_k/arena_v (B,HK,C,D) at rows [start, start+topk).

    q (B,Sq,H,D), k/v (B,Sk,HK,D), lse float32 (B,H,Sq), query_index int64 (Nq,),
    arena_k/arena_v (B,HK,C,D) in k's dtype with C >= start + topk
    -> chosen indices (B,HK,topk) int64, ascending (each K/V head ranks its query heads' summed saliency).
    Ties break toward the lower token index; NaN saliency ranks above every number. Rows of
    query_index outside [0, Sq) are left out of the saliency. ``_config`` (block_n, block_m, num_warps, num_stages,
    tail_block, max_picks) is for benchmarks and tests. The shape checks run on a signature's first call.
    """
    B, HK = k.shape[0], k.shape[2]
    if start < 0 or topk > min(arena_k.shape[2], arena_v.shape[2]) - start:  # no sum: a NumPy int64 would wrap
        raise ValueError(f"rows [start, start + topk) with start = {start} and topk = {topk} do not fit the arena "
                         f"of capacity {arena_k.shape[2]}")
    index = torch.empty((B, HK, topk), dtype=torch.int64, device=q.device)
    if B * HK * topk == 0:
        _check_regulate(q, k, v, lse, query_index, topk, arena_k, arena_v)
        return index
    q, k, v, query_index = unit_last_stride(q), unit_last_stride(k), unit_last_stride(v), query_index.contiguous()
    _launch(q, k, v, lse, query_index, None, index, arena_k, arena_v, topk, start, softmax_scale, _config,
            check=lambda: _check_regulate(q, k, v, lse, query_index, topk, arena_k, arena_v))
    return index


__all__ = ["SALIENCY_SETTINGS", "default_tiles", "regulate", "saliency"]
