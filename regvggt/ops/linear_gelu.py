"""``linear_gelu``: a Linear layer and the exact GELU after it, as a block's MLP runs fc1.

On a GPU the Triton kernel (``regvggt.kernels.linear_gelu``) applies the GELU to the product's tiles
before their only store, where cuBLAS and ``F.gelu`` write the 4096-wide output and then read and
write it again. Half precision (the aggregator's and DINOv2's dtype under autocast). Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import linear_gelu_reference

DTYPES = (torch.bfloat16, torch.float16)  # the kernel's
ROW_ALIGN = 8  # output features: 16-byte rows of 16-bit values


def linear_gelu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None,
                backend: str | None = None) -> torch.Tensor:
    """x (..., K), weight (N, K), bias (N,) or None, one dtype and device -> (..., N):
    ``F.gelu(F.linear(x, weight, bias))`` (exact GELU).

    ``linear_gelu_reference`` defines the result (float32 sums: the same values to the product's rounding).
    The Triton kernel takes bf16 or fp16 with unit stride along K, a contiguous weight and bias and 16-byte
    aligned rows (TMA's rule; N a multiple of 8); others go to the reference. ``backend``: as the attention API's.
    """
    if weight.dim() != 2 or x.shape[-1:] != weight.shape[1:]:
        raise ValueError(f"linear_gelu: weight must be (N, K) with K = x.shape[-1], got x {tuple(x.shape)}, "
                         f"weight {tuple(weight.shape)}")
    others = [("weight", weight)] + ([("bias", bias)] if bias is not None else [])
    for name, t in others:
        if t.dtype != x.dtype or t.device != x.device:
            raise ValueError(f"linear_gelu: {name} must have x's dtype {x.dtype} and device {x.device}, "
                             f"got {t.dtype}, {t.device}")
    if bias is not None and bias.shape != weight.shape[:1]:
        raise ValueError(f"linear_gelu: bias must be ({weight.shape[0]},), got {tuple(bias.shape)}")
    rows = x.reshape(x.shape[:-1].numel(), x.shape[-1])
    if select_backend(x.device, x.dtype, backend).name == "triton":
        from ..kernels import linear_gelu as kernel

        fits = (x.dtype in DTYPES and rows.shape[-1] > 0 and rows.stride(-1) == 1 and kernel.aligned(rows)
                and weight.is_contiguous() and kernel.aligned(weight) and weight.shape[0] % ROW_ALIGN == 0
                and (bias is None or bias.is_contiguous()))
        if fits:
            return kernel.linear_gelu(rows, weight, bias).reshape(*x.shape[:-1], weight.shape[0])
        if backend == "triton":
            raise ValueError("linear_gelu: the Triton kernel takes bf16 or fp16 x with unit stride along K > 0, a "
                             "contiguous weight and bias, 16-byte aligned rows of x and weight, and N a multiple of "
                             f"{ROW_ALIGN} (TMA's rule for the output's rows)")
    return linear_gelu_reference(x, weight, bias)


__all__ = ["linear_gelu"]
