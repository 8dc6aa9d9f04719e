"""Argument checks of the public API, made once per call.

Every error names the argument and shows what was received; shape and value
problems raise ``ValueError``, wrong types and dtypes ``TypeError``.
"""

from __future__ import annotations

import math
import numbers
import weakref
from collections.abc import Sequence

import torch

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
    """q (B,Sq,H,D), k/v (B,Sk,Hk,D) with Hk dividing H (GQA / MQA): one dtype, one device, matching B/D."""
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
    if d < 1:
        raise ValueError(f"q must have headdim >= 1, got {describe(q)}")
    hk = k.shape[2]
    if k.shape[0] != b or k.shape[3] != d or hk < 1 or h % hk:
        raise ValueError(
            f"k must be (batch={b}, seqlen_k, nheads_k, headdim={d}) with nheads_k dividing nheads={h} "
            f"to match q {tuple(q.shape)}, got {tuple(k.shape)}"
        )
    if k.shape[1] < 1:
        raise ValueError(f"k must hold at least one key, got {describe(k)}")


CACHE_LAYOUTS = ("bhld", "blhd")


def check_cache(k_cache, v_cache, k: torch.Tensor, layout: str = "bhld"):
    """k_cache/v_cache in ``layout`` or both None -> (B,Hk,L,D) views (no copy), or (None, None).

    ``"bhld"``: (batch, nheads_k, length, headdim), the arena's layout (default);
    ``"blhd"``: flash-attn's (batch, length, nheads_k, headdim).
    """
    if layout not in CACHE_LAYOUTS:
        raise ValueError(f"cache_layout must be 'bhld' or 'blhd', got {layout!r}")
    if k_cache is None and v_cache is None:
        return None, None
    if (k_cache is None) != (v_cache is None):
        missing = "v_cache" if v_cache is None else "k_cache"
        raise ValueError(f"k_cache and v_cache go together; {missing} is None")
    b, _, hk, d = k.shape
    want = (b, "length", hk, d) if layout == "blhd" else (b, hk, "length", d)
    names = ("batch", "length", "nheads_k", "headdim") if layout == "blhd" else ("batch", "nheads_k", "length", "headdim")
    for name, t in (("k_cache", k_cache), ("v_cache", v_cache)):
        check_tensor(name, t)
        if t.dim() != 4 or any(w != "length" and n != w for n, w in zip(t.shape, want)):
            spec = ", ".join(n if w == "length" else f"{n}={w}" for n, w in zip(names, want))
            raise ValueError(
                f"{name} must be ({spec}) in cache_layout={layout!r} to match k {tuple(k.shape)}, got {describe(t)}"
            )
        check_same(name, t, "k", k)
    if k_cache.shape != v_cache.shape:
        raise ValueError(
            f"k_cache and v_cache must have one shape, got {tuple(k_cache.shape)} and {tuple(v_cache.shape)}"
        )
    if layout == "blhd":
        return k_cache.transpose(1, 2), v_cache.transpose(1, 2)
    return k_cache, v_cache


def check_real(name: str, value) -> float:
    """A finite real number (int, float, NumPy scalar; not bool) -> float."""
    if value.__class__ is not float:
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
        value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return value


def check_window(window_size) -> tuple[int, int]:
    """(left, right) ints; -1 (any negative) is unlimited."""
    try:
        left, right = window_size
    except (TypeError, ValueError):
        raise TypeError(f"window_size must be a pair of ints (left, right), got {window_size!r}") from None
    if any(isinstance(x, bool) or not isinstance(x, int) for x in (left, right)):
        raise TypeError(f"window_size must be a pair of ints (left, right), got {window_size!r}")
    return max(left, -1), max(right, -1)


def check_alibi(alibi_slopes, q: torch.Tensor):
    """None, or float32 slopes (nheads,) or (batch, nheads) on q's device."""
    if alibi_slopes is None:
        return None
    check_tensor("alibi_slopes", alibi_slopes)
    b, _, h, _ = q.shape
    if tuple(alibi_slopes.shape) not in ((h,), (b, h)):
        raise ValueError(f"alibi_slopes must be (nheads={h},) or (batch={b}, nheads={h}), got {describe(alibi_slopes)}")
    if alibi_slopes.dtype != torch.float32:
        raise TypeError(f"alibi_slopes must be float32, got dtype {alibi_slopes.dtype}")
    if alibi_slopes.device != q.device:
        raise ValueError(f"alibi_slopes is on {alibi_slopes.device} but q is on {q.device}")
    return alibi_slopes


# Index tensors already checked: id -> (weak reference, tensor version, largest row, the
# int64 index on each device it was asked for, None where that is the index itself). The model passes one index to every layer,
# and re-checking a CUDA tensor's values would cost a host sync each call.
_checked_indices: dict = {}


def _forget(ref, key, table=_checked_indices) -> None:
    entry = table.get(key)
    if entry is not None and entry[0] is ref:
        del table[key]


def check_query_index(index, seqlen_q: int, device: torch.device) -> torch.Tensor:
    """Sampled query rows -> int64 (Nq,) on ``device``, every row in [0, seqlen_q).

    A tensor's values are checked once per version. An edit that skips the version counter
    (through ``.data`` or a NumPy view) is not seen: the kernels and the reference then leave
    a row outside [0, seqlen_q) out of the saliency, and never read it."""
    compiling = torch.compiler.is_compiling()  # values are data: checked in eager mode only
    entry = None if compiling else _checked_indices.get(id(index))
    if entry is not None and entry[0]() is index and entry[1] == index._version and entry[2] < seqlen_q:
        on_device = entry[3].get(device, entry)
        if on_device is not entry:
            return index if on_device is None else on_device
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
    if compiling:
        return index.to(device=device, dtype=torch.long)
    # inference tensors have no version counter: they are checked every call
    memo = not index.is_inference()
    entry = _checked_indices.get(id(index)) if memo else None
    if entry is not None and entry[0]() is index and entry[1] == index._version:
        lo, hi = 0, entry[2]
    else:
        lo, hi = int(index.min()), int(index.max())
        entry = None
    if lo < 0 or hi >= seqlen_q:
        raise ValueError(
            f"saliency_queries must index rows of q in [0, {seqlen_q}), got values in [{lo}, {hi}]"
        )
    converted = index.to(device=device, dtype=torch.long)
    if memo:
        if entry is None:
            key = id(index)
            entry = (weakref.ref(index, lambda ref, key=key: _forget(ref, key)), index._version, hi, {})
            _checked_indices[key] = entry
        entry[3][device] = None if converted is index else converted  # never a strong reference to index
    return converted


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
