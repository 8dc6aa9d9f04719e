"""``linear_rows``: a Linear layer (and its GELU) over a few rows, as the camera head's trunk runs it.

The camera trunk multiplies one float32 token per stream by 2048-wide weights, 16 times a frame;
the time is the weights' read. On a GPU the Triton kernel (``regvggt.kernels.linear_rows``) reads
each weight once for up to ``MAX_ROWS`` rows, with the GELU in the same pass. Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import linear_rows_reference

MAX_ROWS = 8  # as the kernel's


def linear_rows(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None, gelu: bool = False,
                backend: str | None = None) -> torch.Tensor:
    """x (..., K), weight (N, K), bias (N,) or None, one dtype and device -> (..., N):
    ``F.linear(x, weight, bias)``, then the exact GELU with ``gelu``.

    ``linear_rows_reference`` defines the result (sums in float32: the same values to rounding). The
    Triton kernel takes at most ``MAX_ROWS`` rows of x (the product of its leading dims) with unit stride
    along K and a contiguous weight; others go to the reference. ``backend``: as the attention API's.
    """
    if weight.dim() != 2 or x.shape[-1:] != weight.shape[1:]:
        raise ValueError(f"linear_rows: weight must be (N, K) with K = x.shape[-1], got x {tuple(x.shape)}, "
                         f"weight {tuple(weight.shape)}")
    others = [("weight", weight)] + ([("bias", bias)] if bias is not None else [])
    for name, t in others:
        if t.dtype != x.dtype or t.device != x.device:
            raise ValueError(f"linear_rows: {name} must have x's dtype {x.dtype} and device {x.device}, "
                             f"got {t.dtype}, {t.device}")
    if bias is not None and bias.shape != weight.shape[:1]:
        raise ValueError(f"linear_rows: bias must be ({weight.shape[0]},), got {tuple(bias.shape)}")
    rows = x.reshape(x.shape[:-1].numel(), x.shape[-1])
    fits = (rows.shape[0] <= MAX_ROWS and (rows.shape[-1] <= 1 or rows.stride(-1) == 1)
            and weight.is_contiguous() and (bias is None or bias.is_contiguous()))
    if select_backend(x.device, x.dtype, backend).name == "triton":
        if fits:
            from ..kernels import linear_rows as kernel

            return kernel.linear_rows(rows, weight, bias, gelu).reshape(*x.shape[:-1], weight.shape[0])
        if backend == "triton":
            raise ValueError(f"linear_rows: the Triton kernel takes at most {MAX_ROWS} rows with unit stride along "
                             "K and a contiguous weight and bias")
    return linear_rows_reference(x, weight, bias, gelu)


__all__ = ["MAX_ROWS", "linear_rows"]
