"""Shared by the Triton kernels: interpreter detection and compatibility, input layout,
the ticket counters of the kernels whose last program per group finishes the work.

CPU runs go through the Triton interpreter (``TRITON_INTERPRET=1``). The Triton 3.6
interpreter turns a computed scalar into a loop bound with
``int(array)``, but its scalars are 1-element 1-D arrays, which NumPy >= 2.4
refuses to convert (triton-lang/triton#9171). Routing ``__index__`` through
``.item()`` restores it; a no-op where NumPy still accepts the conversion.
"""

from __future__ import annotations

import functools
import os

import torch

try:  # grid dependency control (programmatic dependent launch), Triton >= 3.3
    from triton.language.extra.cuda import gdc_launch_dependents, gdc_wait
except ImportError:
    gdc_launch_dependents = gdc_wait = None


def interpreting() -> bool:
    return os.environ.get("TRITON_INTERPRET", "0") == "1"


def cdiv(a: int, b: int) -> int:
    """Host-side ceil division (``triton.cdiv`` is a JIT callable: microseconds per host call)."""
    return -(-a // b)


def next_power_of_2(n: int) -> int:
    """Smallest power of two >= n (n >= 1), host side, like ``cdiv``."""
    return 1 << (n - 1).bit_length()


@functools.cache
def _capability(index: int) -> tuple[int, int]:
    return torch.cuda.get_device_capability(index)


def capability(device: torch.device) -> tuple[int, int]:
    """(major, minor) compute capability of a CUDA device, looked up once per device."""
    return _capability(device.index if device.index is not None else torch.cuda.current_device())


def dependent_launch_supported(device: torch.device) -> bool:
    """Programmatic dependent launch needs sm_90+ (``griddepcontrol``) and a real launch."""
    if device.type != "cuda" or interpreting() or gdc_wait is None:
        return False
    return capability(device)[0] >= 9


PDL_OFF, PDL_EARLY, PDL_LATE = 0, 1, 2
# REGVGGT_PDL -> where kernel 1 signals ``griddepcontrol.launch_dependents``
_PDL_SIGNALS = {"0": PDL_OFF, "1": PDL_EARLY, "early": PDL_EARLY, "late": PDL_LATE}


def dependent_launch_signal(device: torch.device) -> int:
    """``REGVGGT_PDL``: 0 (unset, ``0``) no dependent launch; ``1``/``early``: kernel 1
    lets kernel 2 launch at its start; ``late``: after its KV loop, before its epilogue
    (kernel 2's programs are then placed on a nearly idle card, not beside kernel 1's).
    Either way kernel 2 waits for kernel 1's completion with ``gdc_wait`` before its first load."""
    value = os.environ.get("REGVGGT_PDL", "0")
    if value not in _PDL_SIGNALS:
        raise ValueError(f"REGVGGT_PDL must be one of {sorted(_PDL_SIGNALS)}, got {value!r}")
    signal = _PDL_SIGNALS[value]
    return signal if signal and dependent_launch_supported(device) else PDL_OFF


def dependent_launch(device: torch.device) -> bool:
    """Whether kernel 2 launches dependent on the kernel before it: its programs may
    start while that kernel finishes, and wait for it with ``gdc_wait``
    (``griddepcontrol.wait``). Opt-in (``dependent_launch_signal``): on an H100 the early
    signal made the regulated layer slower (47.9 vs 45.4 us GPU time at 1041 x 2082) and
    the late one gained nothing (45.4 us; benchmarks/RESULTS.md runs 6 and 7)."""
    return dependent_launch_signal(device) != PDL_OFF


def unit_last_stride(t: torch.Tensor) -> torch.Tensor:
    """The kernels take any strides but a unit one on the last (head) dim."""
    return t if t.stride(-1) == 1 else t.contiguous()


_TICKETS: dict = {}


def zeroed_tickets(device: torch.device, n: int) -> torch.Tensor:
    """A zeroed int32 buffer of >= n atomic tickets, cached per (device, stream).

    A kernel that elects the last program of a group with an atomic ticket has
    that program re-zero the ticket, so the buffer is zero again between launches
    ordered on one stream (no memset launch per call); kernels share it because
    they never overlap on one stream, and separate streams get separate buffers.
    """
    stream = torch.cuda.current_stream(device).stream_id if device.type == "cuda" else 0
    key = (device.type, device.index, stream)
    buf = _TICKETS.get(key)
    if buf is None or buf.numel() < n:
        buf = torch.zeros(max(n, 256), dtype=torch.int32, device=device)
        _TICKETS[key] = buf
    return buf


def patch_interpreter_index() -> None:
    import numpy as np

    try:
        int(np.zeros(1, dtype=np.int32))
        return
    except TypeError:
        pass
    from triton.runtime import interpreter

    original = interpreter._patch_lang_tensor
    if getattr(original, "_index_via_item", False):
        return

    def patched(tensor, scope):
        original(tensor, scope)
        scope.set_attr(tensor, "__index__", lambda self: int(self.handle.data.item()))

    patched._index_via_item = True
    interpreter._patch_lang_tensor = patched


if interpreting():
    patch_interpreter_index()
