"""``gather_append``: write chosen K/V rows of the current frame into the arena (C++/CUDA op).

Importing ``regvggt._C`` (built from csrc/ by setup.py) registers
``torch.ops.regvggt.gather_append`` (CPU always, CUDA when the extension was
compiled with nvcc). This module says whether that happened and why not,
registers the op's fake (meta) implementation so torch.compile can trace
through it, and falls back to the reference where the extension cannot run.
"""

from __future__ import annotations

import torch

from .reference import gather_append_reference

_C = None
_IMPORT_ERROR = ""
try:
    from .. import _C  # noqa: F811  (the import registers the ops)
except ImportError as exc:  # not built, or built against another torch
    _IMPORT_ERROR = (
        f"regvggt._C is not built or failed to load ({exc}); it is built against the torch installed at "
        "build time: reinstall from the source with `pip install --no-build-isolation .` (an isolated build "
        "sees no torch), with the torch that runs it"
    )


def available() -> bool:
    """Whether the C++ ops (CPU at least) are registered."""
    return _C is not None


def cuda_available() -> bool:
    """Whether the CUDA kernels were compiled in and a CUDA device is visible."""
    return _C is not None and bool(_C.has_cuda()) and torch.cuda.is_available()


def unavailable_reason(cuda: bool = False) -> str:
    """Why the extension (``cuda=True``: its CUDA ops) cannot be used; "" when it can."""
    if _C is None:
        return _IMPORT_ERROR
    if cuda and not _C.has_cuda():
        return "regvggt._C was built without CUDA (no CUDA torch, nvcc or GPU at build time)"
    if cuda and not torch.cuda.is_available():
        return "no CUDA device is visible"
    return ""


def gather_append_native(k, v, index, arena_k, arena_v, start: int) -> None:
    """Write the chosen rows of the current frame into the arena, in place.

    k/v (B,Sk,H,D), index int64 (B,H,n) -> arena_k/arena_v (B,H,C,D) (k's dtype,
    unit stride in D) rows [start, start+n) receive ``k[b, index[b,h,i], h]``.
    Bad arguments raise ValueError/TypeError naming the argument. On CPU index
    values are checked; on CUDA they are not (that would sync): rows whose index
    is outside [0, Sk) are skipped.
    """
    reason = unavailable_reason(cuda=k.device.type == "cuda")
    if reason:
        raise RuntimeError(f"gather_append: {reason}")
    torch.ops.regvggt.gather_append(k, v, index, arena_k, arena_v, int(start))


def gather_append(k, v, index, arena_k, arena_v, start: int) -> None:
    """The native op where it runs, else the reference (same arguments and semantics)."""
    if unavailable_reason(cuda=k.device.type == "cuda"):
        gather_append_reference(k, v, index, arena_k, arena_v, start)
    else:
        torch.ops.regvggt.gather_append(k, v, index, arena_k, arena_v, int(start))


if _C is not None:

    @torch.library.register_fake("regvggt::gather_append")
    def _gather_append_fake(k, v, index, arena_k, arena_v, start):
        return None


__all__ = ["available", "cuda_available", "unavailable_reason", "gather_append", "gather_append_native"]
