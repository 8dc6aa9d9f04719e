"""``qk_norm_rope``: per-head LayerNorm of q and k, then the aggregator's 2D RoPE, from one qkv projection.

The frame and global blocks call it between the qkv projection and attention
(``regvggt.model.layers``); on a GPU the Triton kernel
(``regvggt.kernels.qk_norm_rope``) reads each q/k row once and writes q and k in
the attention's dtype. Not differentiable.
"""

from __future__ import annotations

import torch

from .dispatch import select_backend
from .reference import qk_norm_rope_reference


def _check(qkv, weights, cos, sin):
    if qkv.dim() != 5 or qkv.shape[2] != 3:
        raise ValueError(f"qk_norm_rope: qkv must be (B, N, 3, H, D), got {tuple(qkv.shape)}")
    n, d = qkv.shape[1], qkv.shape[-1]
    if d % 4:
        raise ValueError(f"qk_norm_rope: the head dim must be a multiple of 4 for 2D RoPE, got {d}")
    for name, t in zip(("q_weight", "q_bias", "k_weight", "k_bias"), weights):
        if tuple(t.shape) != (d,):
            raise ValueError(f"qk_norm_rope: {name} must have shape ({d},), got {tuple(t.shape)}")
    for name, t in (("cos", cos), ("sin", sin)):
        if tuple(t.shape) != (n, d):
            raise ValueError(f"qk_norm_rope: {name} must have shape (N, D) = ({n}, {d}), got {tuple(t.shape)}")
    for t in (*weights, cos, sin):
        if t.device != qkv.device:
            raise ValueError(f"qk_norm_rope: every tensor must be on qkv's device {qkv.device}, got one on {t.device}")


def qk_norm_rope(
    qkv: torch.Tensor,
    q_weight: torch.Tensor,
    q_bias: torch.Tensor,
    k_weight: torch.Tensor,
    k_bias: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    eps: float,
    out_dtype: torch.dtype | None = None,
    backend: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """qkv (B,N,3,H,D), LayerNorm weights and biases (D,), RoPE cos/sin (N,D) -> q, k (B,N,H,D) in ``out_dtype``.

    ``qk_norm_rope_reference`` defines the result. ``backend``: as the attention API's.
    """
    weights = (q_weight, q_bias, k_weight, k_bias)
    _check(qkv, weights, cos, sin)
    if select_backend(qkv.device, qkv.dtype, backend, headdim=qkv.shape[-1]).name == "triton":
        from ..kernels import qk_norm_rope as kernel

        if qkv.stride(-1) != 1:
            qkv = qkv.contiguous()
        weights = [t.contiguous() for t in weights]
        return kernel.qk_norm_rope(qkv, *weights, cos.contiguous(), sin.contiguous(), eps, out_dtype)
    return qk_norm_rope_reference(qkv, *weights, cos, sin, eps, out_dtype)


__all__ = ["qk_norm_rope"]
