"""``add_layer_norm``: a transformer block's residual add and LayerNorm in one pass.

``sum = x + residual * gamma`` (LayerScale and the residual add), then
``LayerNorm(sum)`` in the dtype the next matrix product takes. The model's
blocks call it between their matrix products (``regvggt.model.layers``); on a
GPU the Triton kernel (``regvggt.kernels.layer_norm``) does it in one launch.
Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import add_layer_norm_reference


def _check(x, weight, bias, residual, gamma):
    cols = x.shape[-1] if x.dim() else 0
    for name, t in (("weight", weight), ("bias", bias), ("gamma", gamma)):
        if t is not None and tuple(t.shape) != (cols,):
            raise ValueError(f"add_layer_norm: {name} must have shape ({cols},) (x's last dim), got {tuple(t.shape)}")
    if (residual is None) != (gamma is None):
        raise ValueError("add_layer_norm: residual and gamma go together (sum = x + residual * gamma)")
    if residual is not None and residual.shape != x.shape:
        raise ValueError(f"add_layer_norm: residual must have x's shape {tuple(x.shape)}, got {tuple(residual.shape)}")
    for t in (weight, bias, residual, gamma):
        if t is not None and t.device != x.device:
            raise ValueError(f"add_layer_norm: every tensor must be on x's device {x.device}, got one on {t.device}")


def add_layer_norm(
    x: torch.Tensor,
    weight: torch.Tensor | None,
    bias: torch.Tensor | None,
    eps: float,
    residual: torch.Tensor | None = None,
    gamma: torch.Tensor | None = None,
    out_dtype: torch.dtype | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """x (..., C) [+ residual (..., C) * gamma (C,)] -> (sum, LayerNorm(sum) over C in ``out_dtype``).

    ``sum`` is x itself without a residual. Arithmetic in float32 (float64 for float64); see
    ``add_layer_norm_reference``, which defines the result. ``backend``: as the attention API's.
    """
    _check(x, weight, bias, residual, gamma)
    name = select_backend(x.device, x.dtype, backend).name
    if name == "triton":
        from ..kernels import layer_norm

        if x.shape[-1] <= layer_norm.MAX_COLUMNS:
            weight, bias, gamma = (None if t is None else t.contiguous() for t in (weight, bias, gamma))
            return layer_norm.add_layer_norm(x, weight, bias, eps, residual, gamma, out_dtype)
        if backend == "triton":
            raise ValueError(f"add_layer_norm: the Triton kernel takes up to {layer_norm.MAX_COLUMNS} columns, "
                             f"got {x.shape[-1]}")
    return add_layer_norm_reference(x, weight, bias, eps, residual, gamma, out_dtype)


__all__ = ["add_layer_norm"]
