"""Backends: which implementation of the ops can run an input, and why the others cannot.

* ``reference`` -- pure PyTorch (``reference.py``); any device, dtype and head dim, float64 too.
* ``triton``    -- the Triton kernels of ``regvggt.kernels``; CUDA tensors, or CPU tensors
  under ``TRITON_INTERPRET=1`` when named explicitly (the interpreter is a test tool).
* ``cuda``      -- the C++/CUDA extension ``regvggt._C``: the gather-append into the arena
  is native (CPU and CUDA); attention and saliency use the reference.

``select_backend`` takes the backend named by the call, else ``$REGVGGT_BACKEND``
(read once, ``settings.py``), else the first of ``AUTO_ORDER`` that supports the
input. Each backend states ``not_supported_reasons`` for an input (device, dtype,
head dim, the attention features it uses); a backend that cannot run, or an input no backend supports, raises with
every backend's reasons. The answer depends only on those few values, so it is
computed once per combination.
"""

from __future__ import annotations

import functools

import torch

from .. import settings
from . import gather_append

AUTO_ORDER = ("triton", "cuda", "reference")
TRITON_MAX_HEADDIM = 256  # every multiple of 8 up to it (padded to a power of two inside the kernels)
TRITON_DTYPES = (torch.float16, torch.bfloat16, torch.float32)
# what an attention call may ask for beyond plain attention over [memory ; frame] (``call_features``)
FEATURES = ("causal", "gqa", "window", "softcap", "alibi")
TRITON_FEATURES = FEATURES


class Backend:
    """One implementation of the ops; ``not_supported_reasons`` is empty where it runs."""

    name = "base"

    def not_supported_reasons(self, device: torch.device, dtype: torch.dtype, headdim: int | None = None,
                              features: tuple[str, ...] = ()) -> list[str]:
        return []


class ReferenceBackend(Backend):
    name = "reference"


@functools.cache
def _triton_import_error() -> str | None:
    try:
        import triton  # noqa: F401

        from ..kernels import attention, regulate  # noqa: F401
    except Exception as exc:  # ImportError, or a kernel module failing to load
        return f"triton kernels not importable: {type(exc).__name__}: {exc}"
    return None


class TritonBackend(Backend):
    name = "triton"

    def not_supported_reasons(self, device, dtype, headdim=None, features=()):
        reasons = []
        err = _triton_import_error()
        if err:
            reasons.append(err)
        if device.type == "cpu" and not settings.interpret:
            reasons.append("CPU tensors need TRITON_INTERPRET=1 (the Triton interpreter)")
        elif device.type == "cuda" and settings.interpret:
            reasons.append("TRITON_INTERPRET=1 runs CPU tensors only")
        elif device.type not in ("cpu", "cuda"):
            reasons.append(f"device type {device.type!r} is not supported")
        if device.type == "cuda" and torch.cuda.get_device_capability(device)[0] < 8:
            reasons.append("needs a GPU of compute capability >= 8.0")
        if dtype not in TRITON_DTYPES:
            reasons.append(f"dtype {dtype} unsupported (float16, bfloat16, float32)")
        if headdim is not None and (headdim % 8 or not 8 <= headdim <= TRITON_MAX_HEADDIM):
            reasons.append(f"head dim {headdim} unsupported (a multiple of 8 from 8 to {TRITON_MAX_HEADDIM})")
        missing = [f for f in features if f not in TRITON_FEATURES]
        if missing:
            reasons.append(f"{', '.join(missing)} not supported by the kernels")
        return reasons


class CudaExtensionBackend(Backend):
    name = "cuda"

    def not_supported_reasons(self, device, dtype, headdim=None, features=()):
        reason = gather_append.unavailable_reason(cuda=device.type == "cuda")
        if reason:
            return [reason]
        if device.type not in ("cpu", "cuda"):
            return [f"device type {device.type!r} is not supported"]
        return []


BACKENDS: dict[str, Backend] = {b.name: b for b in (TritonBackend(), CudaExtensionBackend(), ReferenceBackend())}


def calls_backend_directly(*tensors) -> bool:
    """Whether an eager call may skip its custom op and call the implementation itself.

    The ``torch.library`` ops make the kernels visible to ``torch.compile`` and
    fake tensors; in plain eager inference their dispatch costs tens of
    microseconds of host time per call, more than a small frame's GPU work.
    Plain tensors without grad, outside compilation, skip it.
    """
    if torch.compiler.is_compiling():
        return False
    for t in tensors:  # a loop, not all(generator): this runs on every call
        if t is not None and (type(t) is not torch.Tensor or t.requires_grad):
            return False
    return True


def call_features(causal: bool, gqa: bool, window_size=(-1, -1), softcap: float = 0.0, alibi: bool = False):
    """The ``FEATURES`` an attention call uses, as the tuple ``select_backend`` takes."""
    used = (causal, gqa, window_size != (-1, -1), softcap > 0.0, alibi)
    return tuple(f for f, on in zip(FEATURES, used) if on)


def select_backend(device: torch.device, dtype: torch.dtype, name: str | None = None, *,
                   headdim: int | None = None, features: tuple[str, ...] = ()) -> Backend:
    """The backend named (argument, else ``$REGVGGT_BACKEND``), else the best that supports the input."""
    name = name or settings.backend
    if torch.compiler.is_compiling():  # traced once per graph; Dynamo would skip the cache anyway
        return _select_backend.__wrapped__(device, dtype, name, headdim, features)
    return _select_backend(device, dtype, name, headdim, features)


def _describe(device, dtype, headdim, features) -> str:
    return (f"device {device}, dtype {dtype}" + ("" if headdim is None else f", head dim {headdim}")
            + (f", {', '.join(features)}" if features else ""))


@functools.lru_cache(maxsize=256)
def _select_backend(device: torch.device, dtype: torch.dtype, name: str | None, headdim: int | None,
                    features: tuple[str, ...]) -> Backend:
    if name in (None, "auto"):
        reasons = {}
        for candidate in AUTO_ORDER:
            if candidate == "triton" and device.type != "cuda":
                reasons[candidate] = ["CPU tensors go to triton only when it is named"]
                continue
            reasons[candidate] = BACKENDS[candidate].not_supported_reasons(device, dtype, headdim, features)
            if not reasons[candidate]:
                return BACKENDS[candidate]
        listing = "; ".join(f"{n}: {', '.join(r)}" for n, r in reasons.items())
        raise RuntimeError(f"no regvggt backend supports {_describe(device, dtype, headdim, features)} ({listing})")
    if name not in BACKENDS:
        raise ValueError(
            f"backend must be one of {', '.join(BACKENDS)} (or unset), got {name!r} "
            f"(from the argument or ${settings.BACKEND_ENV})"
        )
    reasons = BACKENDS[name].not_supported_reasons(device, dtype, headdim, features)
    if reasons:
        raise RuntimeError(
            f"regvggt backend {name!r} is unavailable for {_describe(device, dtype, headdim, features)}: " + "; ".join(reasons)
        )
    return BACKENDS[name]
