"""``bias_add_``: a convolution's bias added to its output in place.

The DPT heads call it after each convolution without its bias (``regvggt.model.dpt_head``): on a GPU,
over channels-last maps, the Triton kernel (``regvggt.kernels.bias_add``) streams the map once at the
memory's rate, where PyTorch's broadcast add runs at about 40% of it. Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import bias_add_reference


def bias_add_(y: torch.Tensor, bias: torch.Tensor, backend: str | None = None) -> torch.Tensor:
    """y (B,C,H,W), bias (C,) of y's dtype and device -> y, with ``bias[c]`` added to channel c in place.

    ``bias_add_reference`` defines the result (the same sums exactly). The Triton kernel takes a dense
    channels-last y whose channel count is a power of two up to 1024 and a contiguous bias; others go to
    the reference. ``backend``: as the attention API's.
    """
    if y.dim() != 4 or bias.shape != y.shape[1:2]:
        raise ValueError(f"bias_add_: bias must be (C,) for y (B, C, H, W), got y {tuple(y.shape)}, "
                         f"bias {tuple(bias.shape)}")
    if bias.dtype != y.dtype or bias.device != y.device:
        raise ValueError(f"bias_add_: bias must have y's dtype {y.dtype} and device {y.device}, got {bias.dtype}, "
                         f"{bias.device}")
    if select_backend(y.device, y.dtype, backend).name == "triton":
        from ..kernels import bias_add as kernel

        if kernel.takes(y.shape[1]) and y.is_contiguous(memory_format=torch.channels_last) and bias.is_contiguous():
            return kernel.bias_add_(y, bias)
        if backend == "triton":
            raise ValueError("bias_add_: the Triton kernel takes a dense channels-last y with a power-of-two "
                             "channel count up to 1024 and a contiguous bias")
    return bias_add_reference(y, bias)


__all__ = ["bias_add_"]
