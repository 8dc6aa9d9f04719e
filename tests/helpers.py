"""Shared test data and tolerances."""

import torch

from regvggt.ops.dispatch import BACKENDS

# Tolerances per dtype for outputs in that dtype, against the reference run on the same inputs.
OUT_TOL = {
    torch.float64: dict(atol=1e-10, rtol=1e-10),
    torch.float32: dict(atol=2e-5, rtol=2e-5),
    torch.float16: dict(atol=2e-3, rtol=2e-3),
    torch.bfloat16: dict(atol=1.6e-2, rtol=1.6e-2),
}
# LSE and saliency are accumulated in float32 by every backend.
STAT_TOL = {
    torch.float64: dict(atol=1e-10, rtol=1e-10),
    torch.float32: dict(atol=2e-5, rtol=2e-5),
    torch.float16: dict(atol=2e-4, rtol=2e-4),
    torch.bfloat16: dict(atol=2e-4, rtol=2e-4),
}


def backends_to_test(device: torch.device, dtype: torch.dtype) -> list[str]:
    """Backends to run API-level tests on; the slow Triton interpreter only for float32
    (its dtypes are covered in depth by the kernel tests)."""
    names = [n for n, b in BACKENDS.items() if not b.not_supported_reasons(device, dtype)]
    if device.type == "cpu" and dtype != torch.float32:
        names = [n for n in names if n != "triton"]
    return names


def qkv(b, sq, sk, h, d, dtype, device, cache_len=None):
    """Random q (B,Sq,H,D), k/v (B,Sk,H,D) and optionally a cache (B,H,L,D)."""
    make = lambda *shape: torch.randn(*shape, device=device).to(dtype)  # noqa: E731
    q, k, v = make(b, sq, h, d), make(b, sk, h, d), make(b, sk, h, d)
    if cache_len is None:
        return q, k, v
    return q, k, v, make(b, h, cache_len, d), make(b, h, cache_len, d)


def separated_qkv(b, sq, sk, h, d, dtype, device, salient=8, boost=3.0):
    """q, k, v where a random subset of keys per head gets far more attention.

    Saliency values then differ by large gaps, so top-k choices cannot flip with rounding.
    """
    q, k, v = qkv(b, sq, sk, h, d, dtype, device)
    direction = torch.randn(b, 1, h, d, device=device)
    q = (q.float() * 0.3 + direction).to(dtype)
    k = k.float() * 0.3
    for bi in range(b):
        for hi in range(h):
            rows = torch.randperm(sk, device=device)[:salient]
            weights = torch.linspace(1.0, 2.0, salient, device=device)[:, None]
            k[bi, rows, hi] += boost * weights * direction[bi, 0, hi] / direction[bi, 0, hi].norm()
    return q, k.to(dtype), v
