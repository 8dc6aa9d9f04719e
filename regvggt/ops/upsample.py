"""``upsample_bilinear_add``: bilinear upsampling with aligned corners, and the add after it, in one pass.

The DPT heads' refinement and output stages call it (``regvggt.model.dpt_head``);
on a GPU, over channels-last maps, the Triton kernel (``regvggt.kernels.upsample``)
writes each output pixel once. Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import upsample_bilinear_add_reference


def upsample_bilinear_add(x: torch.Tensor, size: tuple[int, int], add: torch.Tensor | None = None,
                          backend: str | None = None) -> torch.Tensor:
    """x (B,C,H,W) -> ``interpolate(x, size, "bilinear", align_corners=True)`` [+ add (1 or B, C, *size)].

    ``upsample_bilinear_add_reference`` defines the result. The Triton kernel takes channels-last
    x and add (others go to the reference); its output is channels-last. ``backend``: as the attention API's.
    """
    if x.dim() != 4:
        raise ValueError(f"upsample_bilinear_add: x must be (B, C, H, W), got {tuple(x.shape)}")
    size = tuple(int(s) for s in size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"upsample_bilinear_add: size must be two positive ints (H, W), got {size}")
    want = (x.shape[1], *size)
    if add is not None and (add.dim() != 4 or tuple(add.shape[1:]) != want or add.shape[0] not in (1, x.shape[0])):
        raise ValueError(f"upsample_bilinear_add: add must be (1 or {x.shape[0]}, {want[0]}, {size[0]}, {size[1]}), "
                         f"got {tuple(add.shape)}")
    if select_backend(x.device, x.dtype, backend).name == "triton":
        from ..kernels import upsample

        layout_ok = all(t is None or t.is_contiguous(memory_format=torch.channels_last) for t in (x, add))
        if layout_ok and x.shape[1] <= upsample.MAX_CHANNELS and (add is None or add.dtype == x.dtype):
            return upsample.upsample_bilinear_add(x, size, add)
        if backend == "triton":
            raise ValueError(f"upsample_bilinear_add: the Triton kernel takes channels-last x and add of x's dtype "
                             f"with up to {upsample.MAX_CHANNELS} channels")
    return upsample_bilinear_add_reference(x, size, add)


__all__ = ["upsample_bilinear_add"]
