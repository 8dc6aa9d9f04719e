"""A transformer block's residual add and LayerNorm in one pass: ``s = x + residual * gamma``, ``LN(s)``.

Eager PyTorch spends four to five memory-bound launches here (the LayerScale
product, the add, the float32 LayerNorm, autocast's cast for the next Linear);
this reads x (and the residual branch) once and writes the sum and the normed
rows, the latter directly in the dtype the next matrix product takes. Same
float32 arithmetic as ``regvggt.ops.reference.add_layer_norm_reference``.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import next_power_of_2, on_device, unit_last_stride
from ._launch import KernelLauncher

MAX_COLUMNS = 16384  # one row per program, held in registers


@triton.jit
def _add_layer_norm_kernel(
    X, RES, GAMMA, W, BIAS, SUM, OUT,
    stride_x, stride_res, stride_sum, stride_out, n_cols, eps,
    HAS_RESIDUAL: tl.constexpr, HAS_WEIGHT: tl.constexpr, HAS_BIAS: tl.constexpr, BLOCK: tl.constexpr,
):
    """One row per program: X (rows, C) [+ RES (rows, C) * GAMMA (C,)] -> SUM (rows, C), OUT = LN(sum) (rows, C)."""
    row = tl.program_id(0).to(tl.int64)
    cols = tl.arange(0, BLOCK)
    valid = cols < n_cols
    x = tl.load(X + row * stride_x + cols, mask=valid, other=0.0).to(tl.float32)
    if HAS_RESIDUAL:
        r = tl.load(RES + row * stride_res + cols, mask=valid, other=0.0).to(tl.float32)
        g = tl.load(GAMMA + cols, mask=valid, other=0.0).to(tl.float32)
        x = x + r * g
        tl.store(SUM + row * stride_sum + cols, x.to(SUM.dtype.element_ty), mask=valid)
    mean = tl.sum(x, axis=0) / n_cols
    centered = tl.where(valid, x - mean, 0.0)
    rstd = 1.0 / tl.sqrt(tl.sum(centered * centered, axis=0) / n_cols + eps)
    y = centered * rstd
    if HAS_WEIGHT:
        y = y * tl.load(W + cols, mask=valid, other=0.0).to(tl.float32)
    if HAS_BIAS:
        y = y + tl.load(BIAS + cols, mask=valid, other=0.0).to(tl.float32)
    tl.store(OUT + row * stride_out + cols, y.to(OUT.dtype.element_ty), mask=valid)


_launch = KernelLauncher(_add_layer_norm_kernel, num_tensors=7)


def add_layer_norm(x, weight, bias, eps: float, residual=None, gamma=None, out_dtype=None):
    """x (..., C) [+ residual (..., C) * gamma (C,)] -> (sum, LN(sum) in ``out_dtype``).

    ``sum`` is x itself without a residual, else a new tensor of the promoted dtype of
    (x, residual, gamma), as eager PyTorch's ``x + residual * gamma``. Shapes and C <=
    ``MAX_COLUMNS`` are checked by the caller (``regvggt.ops.layer_norm``).
    """
    cols = x.shape[-1]
    x2 = unit_last_stride(x.reshape(-1, cols))
    rows = x2.shape[0]
    out = torch.empty(x.shape, dtype=out_dtype or x.dtype, device=x.device)
    out2 = out.view(-1, cols)
    if residual is None:
        total, res2, total2 = x, x2, x2
    else:
        total = torch.empty(x.shape, dtype=torch.promote_types(x.dtype, torch.promote_types(residual.dtype, gamma.dtype)),
                            device=x.device)
        res2, total2 = unit_last_stride(residual.reshape(-1, cols)), total.view(-1, cols)
    if rows == 0:
        return total, out
    block = next_power_of_2(cols)
    with on_device(x.device):
        _launch(
            (rows,),
            (x2, res2, gamma if gamma is not None else x2, weight if weight is not None else x2,
             bias if bias is not None else x2, total2, out2,
             x2.stride(0), res2.stride(0), total2.stride(0), out2.stride(0), cols, float(eps)),
            (residual is not None, weight is not None, bias is not None, block),
            num_warps=min(16, max(1, block // 256)), num_stages=1,
        )
    return total, out


__all__ = ["MAX_COLUMNS", "add_layer_norm"]
