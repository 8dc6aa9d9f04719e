"""Backends and their dispatch.

Three implementations of the same three ops (attention with LSE, saliency,
regulate = saliency + top-k + gather into the arena):

* ``reference`` -- pure PyTorch (regvggt/reference.py); any device, float64 too.
* ``triton``    -- the Triton kernels of kernels/; CUDA tensors, or CPU tensors
  under ``TRITON_INTERPRET=1``.
* ``cuda``      -- the C++/CUDA extension ``regvggt._C``: the gather-append into
  the arena is native (CPU and CUDA); attention and saliency use PyTorch.

``REGVGGT_BACKEND=reference|triton|cuda`` picks one (unset = the first that
supports the inputs, in the order triton, cuda, reference; the Triton
interpreter is a test tool, so CPU tensors go to triton only when it is named
explicitly). Each backend says
why it cannot run via ``not_supported_reasons``; a named backend that cannot
run raises with those reasons.
"""

from __future__ import annotations

import functools
import os

import torch

from . import reference

BACKEND_ENV = "REGVGGT_BACKEND"
AUTO_ORDER = ("triton", "cuda", "reference")


class Backend:
    """One implementation of the kernel ops; subclasses override what they speed up."""

    name = "base"

    def not_supported_reasons(self, device: torch.device, dtype: torch.dtype) -> list[str]:
        return []

    def attention(self, q, k, v, k_cache, v_cache, softmax_scale, causal):
        return reference.attention_reference(q, k, v, k_cache, v_cache, softmax_scale, causal)

    def saliency(self, q, k, lse, query_index, softmax_scale):
        return reference.saliency_reference(q, k, lse, query_index, softmax_scale)

    def gather_append(self, k, v, index, arena_k, arena_v, start):
        reference.gather_append_reference(k, v, index, arena_k, arena_v, start)

    def regulate(self, q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific):
        sal = self.saliency(q, k, lse, query_index, softmax_scale)
        if not head_specific:
            sal = sal.mean(dim=1, keepdim=True).expand_as(sal)
        index = reference.topk_reference(sal, topk)
        self.gather_append(k, v, index, arena_k, arena_v, start)
        return index


class ReferenceBackend(Backend):
    name = "reference"


@functools.lru_cache(maxsize=1)
def _triton_import_error() -> str | None:
    try:
        import triton  # noqa: F401

        from .kernels import attention, regulate  # noqa: F401
    except Exception as exc:  # ImportError, or a kernel module failing to load
        return f"triton kernels not importable: {type(exc).__name__}: {exc}"
    return None


def _interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


class TritonBackend(Backend):
    name = "triton"

    def not_supported_reasons(self, device, dtype):
        reasons = []
        err = _triton_import_error()
        if err:
            reasons.append(err)
        if device.type == "cpu" and not _interpreting():
            reasons.append("CPU tensors need TRITON_INTERPRET=1 (the Triton interpreter)")
        elif device.type == "cuda" and _interpreting():
            reasons.append("TRITON_INTERPRET=1 runs CPU tensors only")
        elif device.type not in ("cpu", "cuda"):
            reasons.append(f"device type {device.type!r} is not supported")
        if device.type == "cuda" and torch.cuda.get_device_capability(device)[0] < 8:
            reasons.append("needs a GPU of compute capability >= 8.0")
        if dtype not in (torch.float16, torch.bfloat16, torch.float32):
            reasons.append(f"dtype {dtype} unsupported (float16, bfloat16, float32)")
        return reasons

    def attention(self, q, k, v, k_cache, v_cache, softmax_scale, causal):
        from .kernels.attention import attention_with_lse

        return attention_with_lse(q, k, v, k_cache, v_cache, softmax_scale=softmax_scale, causal=causal)

    def saliency(self, q, k, lse, query_index, softmax_scale):
        from .kernels.regulate import saliency

        return saliency(q, k, lse, query_index, softmax_scale=softmax_scale)

    def regulate(self, q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, head_specific):
        if not head_specific:  # shared indices: the fused kernel selects per head
            return super().regulate(q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale, False)
        from .kernels.regulate import regulate

        return regulate(q, k, v, lse, query_index, topk, arena_k, arena_v, start, softmax_scale=softmax_scale)

    def gather_append(self, k, v, index, arena_k, arena_v, start):
        native = BACKENDS["cuda"]
        chosen = BACKENDS["reference"] if native.not_supported_reasons(k.device, k.dtype) else native
        chosen.gather_append(k, v, index, arena_k, arena_v, start)


class CudaExtensionBackend(Backend):
    name = "cuda"

    def not_supported_reasons(self, device, dtype):
        from . import _ext

        if not _ext.available():
            return [f"C++ extension regvggt._C not built: {_ext.unavailable_reason()}"]
        if device.type == "cuda" and not _ext.cuda_available():
            return ["regvggt._C was built without CUDA (no nvcc or CUDA torch at build time)"]
        if device.type not in ("cpu", "cuda"):
            return [f"device type {device.type!r} is not supported"]
        return []

    def gather_append(self, k, v, index, arena_k, arena_v, start):
        from . import _ext

        _ext.gather_append(k, v, index, arena_k, arena_v, start)


BACKENDS: dict[str, Backend] = {
    b.name: b for b in (TritonBackend(), CudaExtensionBackend(), ReferenceBackend())
}


def calls_backend_directly(*tensors) -> bool:
    """Whether an eager call may skip its custom op and call the backend itself.

    The ``torch.library`` ops make the kernels visible to ``torch.compile``
    and fake tensors; in plain eager inference their dispatch costs tens of
    microseconds of host time per call, more than a small frame's GPU work.
    Plain tensors without grad, outside compilation, skip it.
    """
    if torch.compiler.is_compiling():
        return False
    return all(t is None or (type(t) is torch.Tensor and not t.requires_grad) for t in tensors)


def select_backend(device: torch.device, dtype: torch.dtype, name: str | None = None) -> Backend:
    """The backend named (argument, else ``$REGVGGT_BACKEND``), else the best that supports the inputs."""
    name = name or os.environ.get(BACKEND_ENV, "").strip().lower() or None
    if torch.compiler.is_compiling():  # traced once per graph; Dynamo would skip the cache anyway
        return _select_backend.__wrapped__(device, dtype, name)
    return _select_backend(device, dtype, name)


@functools.lru_cache(maxsize=256)  # a per-call host cost otherwise; inputs fully determine the answer
def _select_backend(device: torch.device, dtype: torch.dtype, name: str | None) -> Backend:
    if name in (None, "auto"):
        for candidate in AUTO_ORDER:
            if candidate == "triton" and device.type != "cuda":
                continue
            if not BACKENDS[candidate].not_supported_reasons(device, dtype):
                return BACKENDS[candidate]
        raise RuntimeError(f"no regvggt backend supports device {device}, dtype {dtype}")
    if name not in BACKENDS:
        raise ValueError(
            f"backend must be one of {', '.join(BACKENDS)} (or unset), got {name!r} "
            f"(from the argument or ${BACKEND_ENV})"
        )
    reasons = BACKENDS[name].not_supported_reasons(device, dtype)
    if reasons:
        raise RuntimeError(
            f"regvggt backend {name!r} is unavailable for device {device}, dtype {dtype}: " + "; ".join(reasons)
        )
    return BACKENDS[name]
