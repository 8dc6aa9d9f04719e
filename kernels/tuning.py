"""Launch settings of the kernels: tile configs, KV splits, and which kernel 1 variant runs.

Kernel 1 (``attention.py``, ``attention_decode.py``, ``attention_ws.py``) and kernel 2
(``regulate.py``) read their defaults here; callers can override tiles per call.
Configs are ``(BLOCK_M, BLOCK_N, num_warps, num_stages)`` unless said otherwise.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch

from ._common import cdiv, interpreting, num_sms

# --------------------------------------------------------------------------- kernel 1 tiles

# 16-bit inputs on Hopper, per head dim.
# D <= 64: one warpgroup per 128-row tile, < 256 registers and 64 KiB of shared
# memory, so two CTAs share an SM and one's softmax overlaps the other's wgmma.
# D = 128: two warpgroups share the (128, 128) fp32 accumulator; 64-key tiles with a
# 3-deep pipeline run about 4% faster than 128-key tiles at B=4 8192^2.
# D = 256 (and head dims padded to it): a (64, 256) fp32 accumulator over 8 warps and
# 32-key tiles keep registers and shared memory (~100 KiB in 2 stages) within one CTA.
CONFIGS_16BIT = {
    16: (128, 64, 4, 3),
    32: (128, 64, 4, 3),
    64: (128, 64, 4, 3),
    128: (128, 64, 8, 3),
    256: (64, 32, 8, 2),
}
# Short grids (a StreamVGGT frame: 1041 queries x 16 heads): 128-row tiles give 144
# programs, about one wave, so 64-row tiles (twice the programs, several CTAs per SM)
# plus KV splits of the last tile fill the card better, at any context length
# (GPU time on an H100: 17.9 vs 22.2 us at 1041^2, 32.4 vs 40.3 us at 1041 x 2082;
# on an H200: 166 vs 235 us at 1041 x 12072). Used up to D = 64.
CONFIG_SHORT_GRID = (64, 64, 4, 3)
SHORT_GRID_MAX_HEAD_DIM = 64
# The same short grids over a long memory (a regulated layer after ~600 frames): 128-row
# tiles over 8 warps read each K/V tile once per 128 queries instead of 64, half the K/V
# traffic, and two such CTAs share an SM. With KV splits for two CTAs per SM they run even
# with the 64-row tiles at 8,192-12,072 keys and faster beyond (GPU time on an H100 at 1041
# queries: 375 vs 406 us at 32,072 keys, 1124-1191 vs 1332 at 102,072). Fewer queries than
# one such tile keep the 64-row tiles, which pad less.
CONFIG_LONG_MEMORY = (128, 64, 8, 3)
LONG_MEMORY_MIN_KEYS = 8192


def short_grid(programs: int, device: torch.device) -> bool:
    """Fewer than two waves of 128-row programs: the card would sit partly idle."""
    return programs < 2 * num_sms(device)


# fp32 inputs run the dots in IEEE fp32 (no tensor cores): small tiles.
# The FMA dot keeps a K-long slice of both operands per thread, so D = 128 needs
# narrow tiles to stay clear of spills (checked with ptxas for sm_90).
CONFIGS_FP32 = {
    16: (64, 32, 4, 2),
    32: (64, 32, 4, 2),
    64: (64, 32, 8, 2),
    128: (32, 16, 8, 2),
    256: (16, 16, 8, 2),
}
# The interpreter runs one numpy op per tile; small tiles make the CPU tests
# cover multi-tile loops, partial tiles and splits on short sequences.
CONFIG_INTERPRET = (16, 16, 4, 1)


def padded_head_dim(headdim: int) -> int:
    """The power of two >= 16 a head dim is padded to inside the kernels (masked loads, no host copies)."""
    return max(16, 1 << (headdim - 1).bit_length())


def attention_tiles(batch: int, seqlen_q: int, nheads: int, headdim: int, context: int,
                    dtype: torch.dtype, device: torch.device) -> tuple[int, int, int, int]:
    """The default (BLOCK_M, BLOCK_N, num_warps, num_stages) of kernel 1's general launch
    (``context``: the keys a query sees, memory and current frame)."""
    if device.type != "cuda" or interpreting():
        return CONFIG_INTERPRET
    if dtype == torch.float32:
        return CONFIGS_FP32[headdim]
    config = CONFIGS_16BIT[headdim]
    if headdim <= SHORT_GRID_MAX_HEAD_DIM and short_grid(cdiv(seqlen_q, config[0]) * batch * nheads, device):
        long_memory = context >= LONG_MEMORY_MIN_KEYS and seqlen_q >= CONFIG_LONG_MEMORY[0]  # measured at 1041
        return CONFIG_LONG_MEMORY if long_memory else CONFIG_SHORT_GRID
    return config


def resident_ctas(config: tuple[int, int, int, int]) -> int:
    """CTAs per SM the split model counts for a 16-bit config: two of the long-memory tiles
    (128 registers x 256 threads each, half the register file: ptxas for sm_90a), one for the
    others, whose split choices were measured under that model."""
    return 2 if config == CONFIG_LONG_MEMORY else 1


# --------------------------------------------------------------------------- kernel 1 splits

# Split counts tried, and the fewest KV tiles a split may own (a split's fixed cost -
# Q load, pipeline fill, epilogue, partial write - must stay small beside its loop).
SPLIT_CANDIDATES = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64)
MIN_TILES_PER_SPLIT = 2
# Cost model (H100-class): fp32-accumulated tile throughput per SM by input width,
# per-item fixed cost (Q load, pipeline fill, epilogue) in tiles, bandwidth for the
# fp32 partials (written once, read once), and the fixed cost of a merge (the last
# split's ticket and reads, on its query tile's critical path).
TILE_FLOPS_PER_S_PER_SM = {16: 3.0e12, 32: 0.35e12}
ITEM_OVERHEAD_TILES = 2
PARTIAL_BYTES_PER_S = 2.5e12
MERGE_FIXED_S = 4e-6
# A grid of this many waves already keeps every SM busy: no split.
SPLIT_MAX_WAVES = 4


def _lpt_finish(n_long: int, w_long: int, n_short: int, w_short: int, num_sms: int) -> int:
    """Finish time (in tiles) of ``n_long`` items of ``w_long`` dispatched before
    ``n_short`` items of ``w_short <= w_long`` onto ``num_sms`` SMs, each SM taking
    the next item when it has the least work (greedy, longest first)."""
    if n_long == 0:
        return cdiv(n_short, num_sms) * w_short
    waves = cdiv(n_long, num_sms)
    full = n_long - (waves - 1) * num_sms           # SMs that got `waves` long items
    finish = waves * w_long
    fits = (num_sms - full) * (w_long // w_short)   # short items hidden under `finish`
    if n_short <= fits:
        return finish
    return finish + cdiv(n_short - fits, num_sms) * w_short


def even_split(kv_tiles: int, splits: int) -> tuple[int, int]:
    """(splits, tiles per split) with no empty split."""
    per = cdiv(kv_tiles, splits)
    return cdiv(kv_tiles, per), per


@functools.lru_cache(maxsize=4096)
def choose_splits(
    m_tiles: int, batch_heads: int, kv_tiles: int, seqlen_q: int, *,
    num_sms: int, block_m: int, block_n: int, head_dim: int, elem_bits: int = 16, ctas_per_sm: int = 1,
) -> tuple[int, int]:
    """KV splits ``(main, tail)`` for the full query tiles and for the last one.

    Short-query / long-memory shapes leave the (query tile x head) grid at one or two
    partial waves. Splitting the KV range fills the SMs at the price of fp32 partials
    and a merge. The last query tile is usually mostly padding (1041 = 8*128 + 17), so
    splitting only it fills the spare SMs with short items at a tiny merge cost.
    Minimizes a greedy-scheduling time model plus merge traffic; (1, 1) when the grid
    already spans several waves. ``ctas_per_sm`` CTAs sharing an SM count as that many
    slots, each at that fraction of the SM's rate.
    """
    if m_tiles * batch_heads >= SPLIT_MAX_WAVES * num_sms or kv_tiles < 2 * MIN_TILES_PER_SPLIT:
        return 1, 1
    slots = num_sms * ctas_per_sm
    rate = TILE_FLOPS_PER_S_PER_SM[16 if elem_bits <= 16 else 32] / ctas_per_sm
    t_tile = 4.0 * block_m * block_n * head_dim / rate
    tail_rows = seqlen_q - (m_tiles - 1) * block_m
    row_bytes = 2.0 * 4.0 * (head_dim + 1)  # fp32 partial row + lse, written and read
    # (splits, tiles per split) of the candidates that leave no split empty or short, in their order
    splits = [(want, per) for want, (s, per) in ((want, even_split(kv_tiles, want)) for want in SPLIT_CANDIDATES)
              if s == want and (want == 1 or per >= MIN_TILES_PER_SPLIT)]
    best, best_t = (1, 1), math.inf
    for s_main, per_main in splits:
        for s_tail, per_tail in splits:
            if s_tail < s_main:
                continue
            t = t_tile * _lpt_finish(
                (m_tiles - 1) * batch_heads * s_main, per_main + ITEM_OVERHEAD_TILES,
                batch_heads * s_tail, per_tail + ITEM_OVERHEAD_TILES, slots,
            )
            if s_tail > 1:
                partial_rows = batch_heads * ((seqlen_q - tail_rows) * s_main * (s_main > 1) + tail_rows * s_tail)
                t += MERGE_FIXED_S + partial_rows * row_bytes / PARTIAL_BYTES_PER_S
            if t < best_t * 0.98:  # fewer splits unless clearly faster
                best, best_t = (s_main, s_tail), t
    return best


# --------------------------------------------------------------------------- kernel 1 plan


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
    bm, bn, nw, ns = attention_tiles(batch, seqlen_q, nheads, headdim, cache_len + seqlen_k, dtype, device)
    bm, bn = block_m or bm, block_n or bn
    nw, ns = num_warps or nw, num_stages or ns

    m_tiles = cdiv(seqlen_q, bm)
    kv_tiles = cdiv(cache_len, bn) + cdiv(seqlen_k, bn)
    if num_splits is None:
        s_main, s_tail = choose_splits(
            m_tiles, batch * nheads, kv_tiles, seqlen_q, num_sms=num_sms(device),
            block_m=bm, block_n=bn, head_dim=headdim, elem_bits=torch.finfo(dtype).bits,
            ctas_per_sm=resident_ctas((bm, bn, nw, ns)),
        )
    elif isinstance(num_splits, int):
        s_main = s_tail = num_splits
    else:
        s_main, s_tail = num_splits
    s_main, per_main = even_split(kv_tiles, max(1, min(int(s_main), kv_tiles)))
    s_tail, per_tail = even_split(kv_tiles, max(1, min(int(s_tail), kv_tiles)))
    return AttentionPlan(bm, bn, nw, ns, s_main, per_main, s_tail, per_tail)


# --------------------------------------------------------------------------- kernel 1, one query

# Key tile per head dim of the single-query kernel (its scores and weighted sum are
# elementwise products over a whole (BLOCK_N, D) tile): half the keys at D = 128.
DECODE_BLOCK_N = {16: 64, 32: 64, 64: 64, 128: 32, 256: 16}
DECODE_BLOCK_N_INTERPRET = 16
DECODE_WARPS, DECODE_STAGES = 4, 2
# Enough splits to give every SM several programs (one query per head is little work
# per program), each still long enough to amortize its partial write and the merge.
DECODE_PROGRAMS_PER_SM = 4
DECODE_MIN_TILES_PER_SPLIT = 4
# Partials the last split of a head reads per step of its merge (1: one split after another, each read waiting)
DECODE_MERGE_CHUNK = 16


def decode_block_n(headdim: int) -> int:
    return DECODE_BLOCK_N_INTERPRET if interpreting() else DECODE_BLOCK_N[padded_head_dim(headdim)]


def decode_splits(batch_heads: int, kv_tiles: int, device: torch.device) -> tuple[int, int]:
    """(splits, tiles per split) for the single-query kernel: ~4 programs per SM, >= 4 tiles each."""
    want = cdiv(DECODE_PROGRAMS_PER_SM * num_sms(device), batch_heads)
    want = max(1, min(want, kv_tiles // DECODE_MIN_TILES_PER_SPLIT))
    return even_split(kv_tiles, want)


# --------------------------------------------------------------------------- kernel 1, warp-specialized

# (BLOCK_M, BLOCK_N, num_warps, num_stages) per head dim, bf16/fp16 on sm_90: num_warps is
# the producer's; the two consumer warpgroups come on top (12 warps in all). (128, 128)
# tiles, 2 stages (176 KiB of shared memory at D = 128) are the fastest at B=4 8192^2
# (3850 us on an H100, against 4602 with (128, 64) tiles).
WS_CONFIGS = {64: (128, 128, 4, 2), 128: (128, 128, 4, 2)}
# More stages are refused on a GPU: at D = 64, (128, 128) tiles with 3 stages return wrong
# values (NaN at B=4 8192^2, Triton 3.6).
WS_MAX_STAGES = 2
WS_CONFIG_INTERPRET = (16, 16, 4, 1)
# attention_with_lse takes the warp-specialized kernel for D = 128 grids of >= this many
# waves of query tiles over >= this many keys: there its overlap of one consumer's softmax
# with the other's wgmma outweighs kernel 1's (3850 vs 4385 us at B=4 8192^2 on an H100);
# on shorter grids or contexts its pipeline fill and descriptor setup do not pay.
WS_ROUTE_HEAD_DIM = 128
WS_ROUTE_MIN_WAVES = 4
WS_ROUTE_MIN_KEYS = 4096


def long_grid(batch: int, seqlen_q: int, nheads: int, seqlen_k: int, num_sms: int) -> bool:
    """At least ``WS_ROUTE_MIN_WAVES`` waves of D = 128 query tiles over ``WS_ROUTE_MIN_KEYS`` keys or more."""
    return (cdiv(seqlen_q, WS_CONFIGS[WS_ROUTE_HEAD_DIM][0]) * batch * nheads >= WS_ROUTE_MIN_WAVES * num_sms
            and seqlen_k >= WS_ROUTE_MIN_KEYS)


# --------------------------------------------------------------------------- kernel 2

SALIENCY_SETTINGS = ("block_n", "block_m", "num_warps", "num_stages")  # the _config keys of the saliency pass


def default_tiles(dtype: torch.dtype, head_dim: int, *, interpreted: bool) -> tuple[int, int, int, int]:
    """(block_n, block_m, num_warps, num_stages) of a kernel 2 launch that overrides none of them.

    The interpreter takes small tiles. fp32 IEEE dots run on FMA units and need far more
    registers than tensor-core dots: (16 x 32) tiles keep them spill-free up to D = 128 on
    sm_90. 16-bit on sm_90: 32-key blocks (33 programs per head at Sk = 1041). Up to D = 64,
    128-query tiles with 4 warps take 3 dependent tile steps for 266 sampled queries instead
    of 5 (11.5 against 12.9 us GPU time at the StreamVGGT layer for 64-query tiles with
    8 warps). D = 128 keeps the 64-query tiles: 3 stages of 128-query tiles would need
    107 KiB of shared memory, more than sm_86/sm_89 give a block.
    The stages are the Q tiles' pipeline depth (the LSE gather is prefetched by hand).
    ``head_dim`` is the padded one (``padded_head_dim``).
    """
    if interpreted:
        return 16, 16, 4, 3
    if dtype == torch.float32:
        return 32, 16, 4, 3
    if head_dim > 128:  # D = 256: 2 stages of 32-query tiles stay within 100 KiB of shared memory
        return 32, 32, 4, 2
    return (32, 128, 4, 3) if head_dim <= 64 else (32, 64, 8, 4)
