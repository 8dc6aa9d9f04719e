"""``relu(x + (y + z))`` over three maps of one layout, in one pass.

In each DPT fusion block the lateral unit's output (its branch plus its
rectified input) is added to the running map, and the next unit starts by
rectifying that sum; the sum itself is never used again. Eager PyTorch spends
two adds and a ReLU on it (five reads, three writes of the map); this reads the
three maps once and writes the result. Each add rounds to the maps' dtype, as
the eager ops do, so the result is theirs exactly.
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import cdiv, on_device
from ._launch import KernelLauncher

BLOCK = 1024  # elements per program


@triton.jit
def _sum_relu_kernel(X, Y, Z, OUT, numel, BLOCK: tl.constexpr):
    """Grid (cdiv(numel, BLOCK),): OUT = relu(X + (Y + Z)) over the flat elements."""
    offs = tl.program_id(0).to(tl.int64) * BLOCK + tl.arange(0, BLOCK)
    valid = offs < numel
    x = tl.load(X + offs, mask=valid, other=0.0)
    y = tl.load(Y + offs, mask=valid, other=0.0)
    z = tl.load(Z + offs, mask=valid, other=0.0)
    dtype = OUT.dtype.element_ty
    inner = (y.to(tl.float32) + z.to(tl.float32)).to(dtype)
    total = (x.to(tl.float32) + inner.to(tl.float32)).to(dtype).to(tl.float32)
    out = tl.where(total > 0.0, total, tl.where(total == total, 0.0, total))  # NaN stays NaN, as torch.relu
    tl.store(OUT + offs, out.to(dtype), mask=valid)


_launch = KernelLauncher(_sum_relu_kernel, num_tensors=4)


def sum_relu(x, y, z):
    """x, y, z of one shape, dtype and dense layout (the same strides) -> relu(x + (y + z)) in that layout.

    Checked by the caller (``regvggt.ops.sum_relu``).
    """
    out = torch.empty_like(x)
    numel = x.numel()
    if numel:
        with on_device(x.device):
            _launch((cdiv(numel, BLOCK),), (x, y, z, out, numel), (BLOCK,), num_warps=4, num_stages=1)
    return out


__all__ = ["sum_relu"]
