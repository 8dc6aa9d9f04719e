"""``upsample_bilinear_add``: bilinear upsampling with aligned corners, and the add after it, in one pass.

The DPT heads' refinement and output stages call it (``regvggt.model.dpt_head``);
on a GPU, over channels-last maps, the Triton kernel (``regvggt.kernels.upsample``)
writes each output pixel once. Not differentiable.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .dispatch import select_backend
from .reference import upsample_bilinear_add_reference


class GridAdd(NamedTuple):
    """A (1, Cx + Cy, H, W) map held as two tables: channel ``c < Cx`` of pixel (y, x) is ``along_x[x, c]``,
    channel ``Cx + c`` is ``along_y[y, c]`` (the DPT heads' uv embedding: its u half varies along x only,
    its v half along y only). along_x: (W, Cx), along_y: (H, Cy), one dtype and device."""

    along_x: torch.Tensor
    along_y: torch.Tensor

    @property
    def shape(self) -> tuple[int, int, int, int]:
        return (1, self.along_x.shape[1] + self.along_y.shape[1], self.along_y.shape[0], self.along_x.shape[0])

    def dense(self) -> torch.Tensor:
        """The map itself, (1, Cx + Cy, H, W), channels-last."""
        _, _, h, w = self.shape
        return torch.cat((self.along_x.T[:, None, :].expand(-1, h, -1), self.along_y.T[:, :, None].expand(-1, -1, w)),
                         dim=0)[None].contiguous(memory_format=torch.channels_last)


def upsample_bilinear_add(x: torch.Tensor, size: tuple[int, int], add: torch.Tensor | GridAdd | None = None,
                          backend: str | None = None) -> torch.Tensor:
    """x (B,C,H,W) -> ``interpolate(x, size, "bilinear", align_corners=True)`` [+ add (1 or B, C, *size)].

    ``add`` may be a ``GridAdd`` (its map is added, never built on the kernel's path).
    ``upsample_bilinear_add_reference`` defines the result. The Triton kernel takes channels-last
    x and add (others go to the reference); its output is channels-last. ``backend``: as the attention API's.
    """
    if x.dim() != 4:
        raise ValueError(f"upsample_bilinear_add: x must be (B, C, H, W), got {tuple(x.shape)}")
    size = tuple(int(s) for s in size)
    if len(size) != 2 or min(size) < 1:
        raise ValueError(f"upsample_bilinear_add: size must be two positive ints (H, W), got {size}")
    want = (x.shape[1], *size)
    grid = add if isinstance(add, GridAdd) else None
    if grid is not None:
        tables = (grid.along_x, grid.along_y)
        if (any(t.dim() != 2 for t in tables) or grid.shape[1:] != want or grid.along_y.dtype != grid.along_x.dtype
                or any(t.device != x.device for t in tables)):
            raise ValueError(f"upsample_bilinear_add: a GridAdd must hold along_x ({size[1]}, Cx) and along_y "
                             f"({size[0]}, {want[0]} - Cx) of one dtype, on x's device {x.device}, got "
                             f"{tuple(grid.along_x.shape)} and {tuple(grid.along_y.shape)}")
    elif add is not None and (add.dim() != 4 or tuple(add.shape[1:]) != want or add.shape[0] not in (1, x.shape[0])):
        raise ValueError(f"upsample_bilinear_add: add must be (1 or {x.shape[0]}, {want[0]}, {size[0]}, {size[1]}), "
                         f"got {tuple(add.shape)}")
    elif add is not None and add.device != x.device:
        raise ValueError(f"upsample_bilinear_add: add must be on x's device {x.device}, got {add.device}")
    if select_backend(x.device, x.dtype, backend).name == "triton":
        from ..kernels import upsample

        if grid is not None:
            add_ok = grid.along_x.dtype == x.dtype and all(t.stride(1) == 1 or t.shape[1] <= 1 for t in tables)
        else:
            add_ok = add is None or (add.dtype == x.dtype and add.is_contiguous(memory_format=torch.channels_last))
        if add_ok and x.is_contiguous(memory_format=torch.channels_last) and x.shape[1] <= upsample.MAX_CHANNELS:
            return upsample.upsample_bilinear_add(x, size, None if grid else add, grid)
        if backend == "triton":
            raise ValueError(f"upsample_bilinear_add: the Triton kernel takes channels-last x and add of x's dtype "
                             f"with up to {upsample.MAX_CHANNELS} channels")
    return upsample_bilinear_add_reference(x, size, grid.dense() if grid is not None else add)


__all__ = ["GridAdd", "upsample_bilinear_add"]
