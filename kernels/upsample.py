"""Bilinear upsampling with aligned corners over channels-last maps, and the add that follows it, in one pass.

The DPT heads upsample five times per head and frame, the last to the full
image (128 float32 channels at 392 x 518: 104 MB written). PyTorch's NHWC kernel
takes several times the memory floor there, and the uv-embedding add after the
last one reads and writes the map again. Here one program writes a run of output
pixels of one row, all channels (contiguous in memory), from the four input
rows' loads. Same float32 arithmetic as PyTorch's ``align_corners=True`` kernel:
``src = dst * (in - 1) / (out - 1)``, the lower neighbour ``floor(src)``, the
upper one clamped to the edge.
"""

from __future__ import annotations

import numpy as np
import torch
import triton
import triton.language as tl

from ._common import cdiv, next_power_of_2, on_device
from ._launch import KernelLauncher

MAX_CHANNELS = 1024  # a pixel's channels in one tile


NO_ADD, DENSE_ADD, GRID_ADD = 0, 1, 2  # ADD_MODE: nothing; a (1 or B, H, W, C) map; two tables (see below)


@triton.jit
def _upsample_add_kernel(
    X, ADD, ADD_Y, OUT,
    stride_xb, stride_xh, stride_xw, stride_ab, stride_ah, stride_aw, stride_ob, stride_oh, stride_ow,
    channels, in_h, in_w, out_h, out_w, scale_h, scale_w, split,
    ADD_MODE: tl.constexpr, BLOCK_W: tl.constexpr, BLOCK_C: tl.constexpr,
):
    """Grid (B * out_h, cdiv(out_w, BLOCK_W)): X (B, in_h, in_w, C) -> OUT (B, out_h, out_w, C) [+ the add].

    DENSE_ADD: ADD (1 or B, out_h, out_w, C). GRID_ADD: channels below ``split`` add ADD[x, c]
    (out_w, split; row stride ``stride_aw``), the others ADD_Y[y, c - split] (out_h, C - split; row
    stride ``stride_ah``): a map that varies along one axis per channel group, as the uv embedding.
    """
    pid = tl.program_id(0)
    off_b = (pid // out_h).to(tl.int64)
    oy = pid % out_h
    ox = tl.program_id(1) * BLOCK_W + tl.arange(0, BLOCK_W)
    offs_c = tl.arange(0, BLOCK_C)
    valid = (ox < out_w)[:, None] & (offs_c < channels)[None, :]

    sy = scale_h * oy.to(tl.float32)
    y0 = sy.to(tl.int32)  # src >= 0: truncation is floor
    y1 = tl.minimum(y0 + 1, in_h - 1)
    wy = sy - y0.to(tl.float32)
    sx = scale_w * ox.to(tl.float32)
    x0 = sx.to(tl.int32)
    x1 = tl.minimum(x0 + 1, in_w - 1)
    wx = (sx - x0.to(tl.float32))[:, None]

    base = X + off_b * stride_xb + offs_c[None, :]
    row0, row1 = base + y0 * stride_xh, base + y1 * stride_xh
    col0, col1 = (x0 * stride_xw)[:, None], (x1 * stride_xw)[:, None]
    p00 = tl.load(row0 + col0, mask=valid, other=0.0).to(tl.float32)
    p01 = tl.load(row0 + col1, mask=valid, other=0.0).to(tl.float32)
    p10 = tl.load(row1 + col0, mask=valid, other=0.0).to(tl.float32)
    p11 = tl.load(row1 + col1, mask=valid, other=0.0).to(tl.float32)
    top = (1.0 - wx) * p00 + wx * p01
    bottom = (1.0 - wx) * p10 + wx * p11
    out = (1.0 - wy) * top + wy * bottom
    out = out.to(OUT.dtype.element_ty)
    if ADD_MODE != 0:  # the sum of the stored upsampled value, as two PyTorch ops would give
        if ADD_MODE == 1:
            add = tl.load(ADD + off_b * stride_ab + oy * stride_ah + (ox * stride_aw)[:, None] + offs_c[None, :],
                          mask=valid, other=0.0)
        else:
            along_x = (offs_c < split)[None, :]
            from_x = tl.load(ADD + (ox * stride_aw)[:, None] + offs_c[None, :], mask=valid & along_x, other=0.0)
            from_y = tl.load(ADD_Y + oy * stride_ah + (offs_c - split)[None, :], mask=valid & ~along_x, other=0.0)
            add = tl.where(along_x, from_x, from_y)
        out = (out.to(tl.float32) + add.to(tl.float32)).to(OUT.dtype.element_ty)
    tl.store(OUT + off_b * stride_ob + oy * stride_oh + (ox * stride_ow)[:, None] + offs_c[None, :], out, mask=valid)


_launch = KernelLauncher(_upsample_add_kernel, num_tensors=4)


def _scale(src: int, dst: int) -> float:
    """PyTorch's aligned-corners scale, (in - 1) / (out - 1) in float32 (0 for a one-pixel output)."""
    return float(np.float32(src - 1) / np.float32(dst - 1)) if dst > 1 else 0.0


def upsample_bilinear_add(x, size, add=None, grid_add=None):
    """x (B, C, H, W) channels-last -> (B, C, *size) channels-last, [+ add (1 or B, C, *size), channels-last]
    [+ the map of ``grid_add`` = (along_x (W', Cx), along_y (H', C - Cx)), unit channel stride].

    Checked by the caller (``regvggt.ops.upsample``): layouts, shapes, C <= ``MAX_CHANNELS``.
    """
    B, C, in_h, in_w = x.shape
    out_h, out_w = size
    out = torch.empty((B, C, out_h, out_w), dtype=x.dtype, device=x.device, memory_format=torch.channels_last)
    if out.numel() == 0:
        return out
    block_c = next_power_of_2(C)
    block_w = max(1, min(64, 4096 // block_c))
    if grid_add is not None:
        a, a_y = grid_add
        mode, split, add_strides = GRID_ADD, a.shape[1], (0, a_y.stride(0), a.stride(0))
    else:
        a = a_y = add if add is not None else x
        mode, split = (NO_ADD if add is None else DENSE_ADD), 0
        add_strides = (0 if a.shape[0] == 1 else a.stride(0), a.stride(2), a.stride(3))
    with on_device(x.device):
        _launch(
            (B * out_h, cdiv(out_w, block_w)),
            (x, a, a_y, out,
             x.stride(0), x.stride(2), x.stride(3), *add_strides, out.stride(0), out.stride(2), out.stride(3),
             C, in_h, in_w, out_h, out_w, _scale(in_h, out_h), _scale(in_w, out_w), split),
            (mode, block_w, block_c),
            num_warps=4, num_stages=1,
        )
    return out


__all__ = ["MAX_CHANNELS", "upsample_bilinear_add"]
