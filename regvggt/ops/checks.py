"""Argument checks of the public API, made once per call.

Every error names the argument and shows what was received; shape and value
problems raise ``ValueError``, wrong types and dtypes ``TypeError``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch.utils.weak import WeakIdKeyDictionary

SUPPORTED_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)


def describe(t: torch.Tensor) -> str:
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def check_tensor(name: str, t) -> torch.Tensor:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    return t


def check_same(name: str, t: torch.Tensor, ref_name: str, ref: torch.Tensor) -> None:
    """``t`` must share dtype and device with ``ref``."""
    if t.dtype != ref.dtype:
        raise TypeError(
            f"{name} has dtype {t.dtype} but {ref_name} has {ref.dtype}; they must match"
        )
    if t.device != ref.device:
        raise ValueError(
            f"{name} is on {t.device} but {ref_name} is on {ref.device}; they must be on one device"
        )


def check_qkv(q, k, v) -> None:
    """q (B,Sq,H,D), k/v (B,Sk,H,D): one dtype, one device, matching B/H/D."""
    for name, t in (("q", q), ("k", k), ("v", v)):
        check_tensor(name, t)
        if t.dim() != 4:
            raise ValueError(f"{name} must be (batch, seqlen, nheads, headdim), got {describe(t)}")
    if q.dtype not in SUPPORTED_DTYPES:
        raise TypeError(
            f"q has dtype {q.dtype}; supported: float16, bfloat16, float32, float64"
        )
    check_same("k", k, "q", q)
    check_same("v", v, "q", q)
    if k.shape != v.shape:
        raise ValueError(f"k and v must have one shape, got k {tuple(k.shape)} and v {tuple(v.shape)}")
    b, _, h, d = q.shape
    if (k.shape[0], k.shape[2], k.shape[3]) != (b, h, d):
        raise ValueError(
            f"k must be (batch={b}, seqlen_k, nheads={h}, headdim={d}) to match q {tuple(q.shape)}, "
            f"got {tuple(k.shape)}"
        )
    if k.shape[1] < 1:
        raise ValueError(f"k must hold at least one key, got {describe(k)}")


def check_cache(k_cache, v_cache, q: torch.Tensor) -> bool:
    """k_cache/v_cache (B,H,L,D) or both None; returns whether a cache is given."""
    if k_cache is None and v_cache is None:
        return False
    if (k_cache is None) != (v_cache is None):
        missing = "v_cache" if v_cache is None else "k_cache"
        raise ValueError(f"k_cache and v_cache go together; {missing} is None")
    b, _, h, d = q.shape
    for name, t in (("k_cache", k_cache), ("v_cache", v_cache)):
        check_tensor(name, t)
        if t.dim() != 4 or (t.shape[0], t.shape[1], t.shape[3]) != (b, h, d):
            raise ValueError(
                f"{name} must be (batch={b}, nheads={h}, length, headdim={d}) to match q "
                f"{tuple(q.shape)}, got {describe(t)}"
            )
        check_same(name, t, "q", q)
    if k_cache.shape != v_cache.shape:
        raise ValueError(
            f"k_cache and v_cache must have one shape, got {tuple(k_cache.shape)} and {tuple(v_cache.shape)}"
        )
    return True


# Index tensors already checked, with the tensor version and the largest row seen:
# the model passes the same index every layer, and re-checking a CUDA tensor
# would cost a host sync each call.
_checked_indices = WeakIdKeyDictionary()  # tensor -> (version, max row)


def check_query_index(index, seqlen_q: int, device: torch.device) -> torch.Tensor:
    """Sampled query rows -> int64 (Nq,) on ``device``, every row in [0, seqlen_q)."""
    if not isinstance(index, torch.Tensor) and hasattr(index, "__array__"):  # NumPy arrays
        index = torch.as_tensor(index)
    if not isinstance(index, torch.Tensor):
        if not isinstance(index, Sequence) or not all(isinstance(i, int) for i in index):
            raise TypeError(
                f"saliency_queries must be a 1-D integer tensor or a sequence of ints, got {type(index).__name__}"
            )
        index = torch.tensor(index, dtype=torch.long)
    if index.dtype in (torch.bool,) or index.dtype.is_floating_point or index.dtype.is_complex:
        raise TypeError(f"saliency_queries must hold integers, got dtype {index.dtype}")
    if index.dim() != 1 or index.numel() == 0:
        raise ValueError(f"saliency_queries must be a non-empty 1-D index, got {describe(index)}")
    if torch.compiler.is_compiling():  # values are data: checked in eager mode only
        return index.to(device=device, dtype=torch.long)
    # inference tensors have no version counter: they are checked every call
    memo = not index.is_inference()
    seen = _checked_indices.get(index) if memo else None
    if seen is not None and seen[0] == index._version:
        lo, hi = 0, seen[1]
    else:
        lo, hi = int(index.min()), int(index.max())
        if lo >= 0 and memo:
            _checked_indices[index] = (index._version, hi)
    if lo < 0 or hi >= seqlen_q:
        raise ValueError(
            f"saliency_queries must index rows of q in [0, {seqlen_q}), got values in [{lo}, {hi}]"
        )
    return index.to(device=device, dtype=torch.long)


def check_topk(topk, seqlen_k: int) -> int:
    if isinstance(topk, bool) or not isinstance(topk, int):
        raise TypeError(f"topk must be an int, got {type(topk).__name__}")
    if not 1 <= topk <= seqlen_k:
        raise ValueError(f"topk must be in [1, seqlen_k={seqlen_k}], got {topk}")
    return topk


def check_lse(lse, q: torch.Tensor) -> None:
    """lse float32 (B,H,Sq) on q's device."""
    check_tensor("lse", lse)
    b, sq, h, _ = q.shape
    if tuple(lse.shape) != (b, h, sq):
        raise ValueError(f"lse must be (batch={b}, nheads={h}, seqlen_q={sq}), got {describe(lse)}")
    if lse.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"lse must be float32, got dtype {lse.dtype}")
    if lse.device != q.device:
        raise ValueError(f"lse is on {lse.device} but q is on {q.device}; they must be on one device")


def check_positive_int(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value
