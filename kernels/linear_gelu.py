"""``linear_gelu``: ``gelu(x @ w.T + bias)`` for many half-precision rows, the GELU in the product's epilogue.

A block's MLP runs fc1 (1024 -> 4096) and then the exact GELU (``nn.GELU()``) over its 4096-wide output:
cuBLAS writes that output, and the GELU reads it and writes it again (72 times a frame). Here the GELU is
applied to the accumulator tile before its only store. The sums are float32 as cuBLAS's; the bias is added
to them, the result rounded to the output dtype (as the product leaves cuBLAS), and the GELU taken on that
rounded value in float32 and rounded again (as ``F.gelu`` computes it), so each element is what the two
eager ops give for the same float32 sum.

The kernel is persistent (a program per SM, or two, walking the output tiles) and moves its tiles with
TMA: descriptors built in the kernel (in launch-time global scratch, ``attention_ws._scratch_allocator``)
read x and W tiles past the ends as zeros and clip the stores, so no program masks a load.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import triton
import triton.language as tl

from ._common import cdiv, dot_acc, interpreting, num_sms, on_device
from ._launch import KernelLauncher
from .attention_ws import _scratch_allocator


@triton.jit
def _linear_gelu_kernel(X, W, BIAS, OUT, n_rows, n_out, n_in, stride_x, stride_w, stride_out, n_programs,
                        HAS_BIAS: tl.constexpr, BLOCK_M: tl.constexpr, BLOCK_N: tl.constexpr,
                        BLOCK_K: tl.constexpr, GROUP_M: tl.constexpr,
                        SUBTILE: tl.constexpr, FLATTEN: tl.constexpr, UPCAST: tl.constexpr):
    """Grid (n_programs,), each program the output tiles pid, pid + n_programs, ...:
    OUT[m, n] = gelu(sum_k X[m, k] W[n, k] + BIAS[n]). Tiles run GROUP_M row tiles down one column of W before the
    next column, so the programs of a wave share their tiles in L2. ``SUBTILE``: the epilogue in two halves of
    BLOCK_N / 2 columns (fewer live registers and staging shared memory at once)."""
    x_desc = tl.make_tensor_descriptor(X, [n_rows, n_in], [stride_x, 1], [BLOCK_M, BLOCK_K])
    w_desc = tl.make_tensor_descriptor(W, [n_out, n_in], [stride_w, 1], [BLOCK_N, BLOCK_K])
    OUT_N: tl.constexpr = BLOCK_N // 2 if SUBTILE else BLOCK_N
    out_desc = tl.make_tensor_descriptor(OUT, [n_rows, n_out], [stride_out, 1], [BLOCK_M, OUT_N])
    tiles_m, tiles_n = tl.cdiv(n_rows, BLOCK_M), tl.cdiv(n_out, BLOCK_N)
    k_tiles = tl.cdiv(n_in, BLOCK_K)
    dtype = OUT.dtype.element_ty
    for tile in tl.range(tl.program_id(0), tiles_m * tiles_n, n_programs, flatten=FLATTEN):
        group = tile // (GROUP_M * tiles_n)
        first_m = group * GROUP_M
        group_rows = tl.minimum(tiles_m - first_m, GROUP_M)
        m0 = (first_m + (tile % (GROUP_M * tiles_n)) % group_rows) * BLOCK_M
        n0 = ((tile % (GROUP_M * tiles_n)) // group_rows) * BLOCK_N
        acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
        for kk in range(k_tiles):
            x = x_desc.load([m0, kk * BLOCK_K])
            w = w_desc.load([n0, kk * BLOCK_K])
            acc = dot_acc(x, tl.trans(w), acc, "ieee", UPCAST)  # 16-bit inputs: the precision is ignored
        if HAS_BIAS:
            n = n0 + tl.arange(0, BLOCK_N)
            acc += tl.load(BIAS + n, mask=n < n_out, other=0.0).to(tl.float32)[None, :]
        y = acc.to(dtype).to(tl.float32)  # the product as it leaves F.linear, then nn.GELU()'s exact form
        y = (0.5 * y * (1.0 + tl.math.erf(y * 0.7071067811865476))).to(dtype)
        if SUBTILE:
            left, right = tl.split(tl.permute(tl.reshape(y, (BLOCK_M, 2, OUT_N)), (0, 2, 1)))
            out_desc.store([m0, n0], left)
            out_desc.store([m0, n0 + OUT_N], right)
        else:
            out_desc.store([m0, n0], y)


_launch = KernelLauncher(_linear_gelu_kernel, num_tensors=4)


class Tiles(NamedTuple):
    block_m: int
    block_n: int
    block_k: int
    group_m: int
    num_warps: int
    num_stages: int
    programs_per_sm: int  # resident programs per SM the grid counts on
    subtile: bool
    flatten: bool  # the tile and K loops as one, so the next tile's loads overlap this tile's epilogue


DEFAULT_TILES = Tiles(128, 256, 64, 8, 8, 3, 1, True, False)
INTERPRET_TILES = Tiles(32, 32, 32, 2, 4, 1, 1, True, False)  # several tiles, K steps and programs on a CPU


def default_tiles(rows: int, n_out: int) -> Tiles:
    """The tiles of a product over ``rows`` rows of x into ``n_out`` features."""
    return INTERPRET_TILES if interpreting() else DEFAULT_TILES


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
                tiles: Tiles | None = None) -> torch.Tensor:
    """x (M, K) with unit stride along K, weight (N, K) contiguous, bias (N,) or None, one half-precision
    dtype, 16-byte aligned rows of x, weight and the output (TMA's rule: N a multiple of 8) -> (M, N) = ``gelu(x @ weight.T + bias)`` (exact GELU), float32
    sums. ``tiles``: instead of ``default_tiles`` (``benchmarks/bench_linear_gelu.py`` sweeps them).

    Checked by the caller (``regvggt.ops.linear_gelu``).
    """
    rows, n_in = x.shape
    n_out = weight.shape[0]
    out = torch.empty(rows, n_out, dtype=x.dtype, device=x.device)
    if rows and n_out:
        t = Tiles(*(tiles or default_tiles(rows, n_out)))
        work = cdiv(rows, t.block_m) * cdiv(n_out, t.block_n)
        programs = min(work, t.programs_per_sm * num_sms(x.device))
        with on_device(x.device), _scratch_allocator():
            _launch((programs,), (x, weight, weight if bias is None else bias, out, rows, n_out, n_in,
                                  x.stride(0), weight.stride(0), out.stride(0), programs),
                    (bias is not None, t.block_m, t.block_n, t.block_k, t.group_m, t.subtile, t.flatten,
                     interpreting() and x.dtype == torch.bfloat16),
                    num_warps=t.num_warps, num_stages=t.num_stages)
    return out


def aligned(x: torch.Tensor) -> bool:
    """Whether TMA can read the rows of a 2-D x: a 16-byte aligned base and row stride."""
    return x.data_ptr() % 16 == 0 and (x.stride(0) * x.element_size()) % 16 == 0


__all__ = ["DEFAULT_TILES", "Tiles", "aligned", "default_tiles", "linear_gelu"]
