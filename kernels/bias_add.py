"""``bias_add_``: a convolution's bias added in place over a channels-last map, at the memory's rate.

PyTorch adds a convolution's bias after cuDNN's kernel, in a broadcast kernel of its own that reads and
writes the map at about 40% of the card's bandwidth (the bias's zero strides keep it off the vectorized
path). The DPT heads' maps reach 224 x 296 x 256 float32 (68 MB). In channels-last memory the channel is
the fastest index, so for a power-of-two channel count dividing ``BLOCK`` a program's channels are its
lanes' indices masked: the map streams in contiguous blocks, the bias stays in cache. Each sum is the
eager add's (float32, rounded to the map's dtype).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from ._common import cdiv, on_device
from ._launch import KernelLauncher

BLOCK = 1024  # elements per program; a multiple of every channel count the kernel takes


@triton.jit(do_not_specialize=["numel", "channel_mask"])  # one variant for every map
def _bias_add_kernel(Y, BIAS, numel, channel_mask, BLOCK: tl.constexpr):
    """Grid (cdiv(numel, BLOCK),): Y[i] += BIAS[i % channels] over the flat elements, channels = mask + 1."""
    lanes = tl.arange(0, BLOCK)
    offs = tl.program_id(0).to(tl.int64) * BLOCK + lanes
    valid = offs < numel
    y = tl.load(Y + offs, mask=valid, other=0.0)
    b = tl.load(BIAS + (lanes & channel_mask), mask=valid, other=0.0)  # a block starts at channel 0
    tl.store(Y + offs, (y.to(tl.float32) + b.to(tl.float32)).to(Y.dtype.element_ty), mask=valid)


_launch = KernelLauncher(_bias_add_kernel, num_tensors=2)


def takes(channels: int) -> bool:
    """Whether the kernel takes maps of ``channels`` channels: a power of two dividing ``BLOCK``."""
    return 0 < channels <= BLOCK and channels & (channels - 1) == 0


def bias_add_(y: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """y (B,C,H,W) channels-last and dense, bias (C,) contiguous, one dtype, ``takes(C)`` -> y, with
    ``bias[c]`` added to every element of channel c.

    Checked by the caller (``regvggt.ops.bias_add``).
    """
    numel = y.numel()
    if numel:
        with on_device(y.device):
            _launch((cdiv(numel, BLOCK),), (y, bias, numel, y.shape[1] - 1), (BLOCK,), num_warps=4, num_stages=1)
    return y


__all__ = ["bias_add_", "takes"]
