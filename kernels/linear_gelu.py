"""``linear_gelu``: ``gelu(x @ w.T + bias)`` for many half-precision rows, the GELU in the product's epilogue.

A block's MLP runs fc1 (1024 -> 4096) and then the exact GELU (``nn.GELU()``) over its 4096-wide output:
cuBLAS writes that output, and the GELU reads it and writes it again (72 times a frame, 0.45 ms on an H200
at one stream, 3.6 ms at eight on an H100). Here the GELU is applied to the accumulator tile before its only
store. The sums are float32 as cuBLAS's; the bias is added to them, the result rounded to the output dtype
(as the product leaves cuBLAS), and the GELU taken on that rounded value in float32 and rounded again (as
``F.gelu`` computes it), so each element is what the two eager ops give for the same float32 sum.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import cdiv, dot_acc, interpreting, on_device
from ._launch import KernelLauncher


@triton.jit
def _linear_gelu_kernel(X, W, BIAS, OUT, n_rows, n_out, n_in, stride_x, stride_w, stride_out,
                        HAS_BIAS: tl.constexpr, EVEN_K: tl.constexpr, BLOCK_M: tl.constexpr,
                        BLOCK_N: tl.constexpr, BLOCK_K: tl.constexpr, GROUP_M: tl.constexpr,
                        UPCAST: tl.constexpr):
    """Grid (cdiv(n_rows, BLOCK_M) * cdiv(n_out, BLOCK_N),): OUT[m, n] = gelu(sum_k X[m, k] W[n, k] + BIAS[n]).
    Programs run GROUP_M row tiles down one column of W before the next column, so a wave shares its tiles in L2."""
    pid = tl.program_id(0)
    tiles_m, tiles_n = tl.cdiv(n_rows, BLOCK_M), tl.cdiv(n_out, BLOCK_N)
    group = pid // (GROUP_M * tiles_n)
    first_m = group * GROUP_M
    group_rows = tl.minimum(tiles_m - first_m, GROUP_M)
    pid_m = first_m + (pid % (GROUP_M * tiles_n)) % group_rows
    pid_n = (pid % (GROUP_M * tiles_n)) // group_rows
    m = pid_m * BLOCK_M + tl.arange(0, BLOCK_M)
    n = pid_n * BLOCK_N + tl.arange(0, BLOCK_N)
    k = tl.arange(0, BLOCK_K)
    # rows past the ends read rows inside (wrapped), so the loads need no row mask; they are never stored
    x_tile = X + (m % n_rows).to(tl.int64)[:, None] * stride_x + k[None, :]
    w_tile = W + (n % n_out).to(tl.int64)[:, None] * stride_w + k[None, :]
    acc = tl.zeros((BLOCK_M, BLOCK_N), dtype=tl.float32)
    for k0 in range(0, n_in, BLOCK_K):
        if EVEN_K:
            x = tl.load(x_tile)
            w = tl.load(w_tile)
        else:
            x = tl.load(x_tile, mask=(k0 + k < n_in)[None, :], other=0.0)
            w = tl.load(w_tile, mask=(k0 + k < n_in)[None, :], other=0.0)
        acc = dot_acc(x, tl.trans(w), acc, "ieee", UPCAST)
        x_tile += BLOCK_K
        w_tile += BLOCK_K
    if HAS_BIAS:
        acc += tl.load(BIAS + n, mask=n < n_out, other=0.0).to(tl.float32)[None, :]
    dtype = OUT.dtype.element_ty
    y = acc.to(dtype).to(tl.float32)  # the product as it leaves F.linear, then nn.GELU()'s exact form in float32
    y = 0.5 * y * (1.0 + tl.math.erf(y * 0.7071067811865476))
    out = OUT + m.to(tl.int64)[:, None] * stride_out + n[None, :]
    tl.store(out, y.to(dtype), mask=(m < n_rows)[:, None] & (n < n_out)[None, :])


_launch = KernelLauncher(_linear_gelu_kernel, num_tensors=4)

# (BLOCK_M, BLOCK_N, BLOCK_K, GROUP_M, num_warps, num_stages)
Tiles = tuple[int, int, int, int, int, int]
TILES: Tiles = (128, 256, 64, 8, 8, 3)


def default_tiles(rows: int, n_out: int) -> Tiles:
    """The tiles of a product over ``rows`` rows of x into ``n_out`` features."""
    return TILES


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *,
                tiles: Tiles | None = None) -> torch.Tensor:
    """x (M, K) with unit stride along K, weight (N, K) contiguous, bias (N,) or None, one half-precision
    dtype -> (M, N) = ``gelu(x @ weight.T + bias)`` (exact GELU), float32 sums. ``tiles``: instead of
    ``default_tiles`` (``benchmarks/bench_linear_gelu.py`` sweeps them).

    Checked by the caller (``regvggt.ops.linear_gelu``).
    """
    rows, n_in = x.shape
    n_out = weight.shape[0]
    out = torch.empty(rows, n_out, dtype=x.dtype, device=x.device)
    if rows and n_out:
        bm, bn, bk, group, warps, stages = tiles or default_tiles(rows, n_out)
        with on_device(x.device):
            _launch((cdiv(rows, bm) * cdiv(n_out, bn),),
                    (x, weight, weight if bias is None else bias, out, rows, n_out, n_in,
                     x.stride(0), weight.stride(0), out.stride(0)),
                    (bias is not None, n_in % bk == 0, bm, bn, bk, group, interpreting() and x.dtype == torch.bfloat16),
                    num_warps=warps, num_stages=stages)
    return out


__all__ = ["TILES", "default_tiles", "linear_gelu"]
