"""``KernelLauncher``: launch a ``@triton.jit`` kernel with less host time per call.

``kernel[grid](*args)`` re-binds every argument, rebuilds the specialization
key and looks the compiled kernel up on each call: tens of microseconds of
host time, more than the GPU needs for one 1041-token frame's attention. The
first launch of each variant goes through Triton as usual; we keep the
``CompiledKernel`` it returns under a key that is at least as fine as
Triton's own (argument dtypes, 16-byte alignment of pointers, integers equal
to 1 / divisible by 16 / 32- vs 64-bit, every constexpr and launch option),
and later launches call it directly.

The interpreter, launch hooks (profilers set them) and ``set_fast_launch(False)``
always take Triton's own path; the interpreter's one launch at a time.

``recording()`` collects what each launch of the calling thread ran (compiled kernel, grid,
every argument), for ``regvggt.ops.plans`` to replay from C++.
"""

from __future__ import annotations

import contextlib
import threading
from typing import NamedTuple

import torch
from triton import knobs

from ._common import INTERPRET, interpreted_launch

_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_MAX_VARIANTS = 4096  # cached launch keys per kernel (the compiled kernels themselves are Triton's)


def _current_stream(device: int) -> int:
    return torch._C._cuda_getCurrentRawStream(device)


def _hooked() -> bool:
    """A profiler registered launch hooks (Triton keeps them in chains, empty by default)."""
    hooks = (knobs.runtime.launch_enter_hook, knobs.runtime.launch_exit_hook)
    return any(h is not None and getattr(h, "calls", True) for h in hooks)


_fast_launch = True
_recorder = threading.local()


class LaunchRecord(NamedTuple):
    """One launch: Triton's ``CompiledKernel`` (None in the interpreter), the grid, and every
    parameter's value in the kernel's order (runtime ones, then constexprs)."""

    compiled: object
    grid: tuple
    args: tuple


def not_recordable() -> None:
    """Tell an active recording that this call does GPU work outside ``KernelLauncher`` launches
    (a direct ``kernel[grid]``, a torch op writing an output): it cannot be replayed from the record."""
    launches = getattr(_recorder, "launches", None)
    if launches is not None:
        launches.append(None)


@contextlib.contextmanager
def recording():
    """``with recording() as launches:`` -> the ``LaunchRecord`` of every launch this thread makes inside
    (None for work ``not_recordable`` reported)."""
    launches: list[LaunchRecord] = []
    previous = getattr(_recorder, "launches", None)
    _recorder.launches = launches
    try:
        yield launches
    finally:
        _recorder.launches = previous


_setting_listeners: list = []  # called when fast launches are switched (plans replayed natively drop them)


def set_fast_launch(enabled: bool) -> bool:
    """Launch through the cached compiled kernels (True, the default) or always through
    Triton's ``kernel[grid](...)`` (False, e.g. to profile Triton's own launch path).
    Returns the previous setting."""
    global _fast_launch
    previous, _fast_launch = _fast_launch, bool(enabled)
    for listener in _setting_listeners:
        listener()
    return previous


def fast_launch_enabled() -> bool:
    return _fast_launch and not INTERPRET


class KernelLauncher:
    """``launcher(grid, args, constexprs, num_warps=, num_stages=)``
    == ``kernel[grid](*args, *constexprs, num_warps=, num_stages=)``.

    ``args`` are the runtime parameters, the first ``num_tensors`` of them
    tensors, and ``constexprs`` the compile-time ones, together in the
    kernel's parameter order (runtime ones first).
    """

    def __init__(self, kernel, num_tensors: int):
        self.kernel = kernel
        self.num_tensors = num_tensors
        self._compiled: dict = {}

    def variant_key(self, args: tuple) -> tuple:
        """What Triton specializes a launch on, computed in a few list comprehensions (no per-argument calls)."""
        tensors, scalars = args[: self.num_tensors], args[self.num_tensors :]
        ints = [s for s in scalars if s.__class__ is int]
        return (
            tuple([t.dtype for t in tensors]),
            tuple([t.data_ptr() & 15 == 0 for t in tensors]),
            tuple([s.__class__ for s in scalars]),
            tuple([(s & 15) + 16 * (s == 1) for s in ints]),  # divisible by 16; equal to 1
            not ints or (min(ints) >= _I32_MIN and max(ints) <= _I32_MAX),  # 32- vs 64-bit
        )

    def __call__(self, grid: tuple[int, ...], args: tuple, constexprs: tuple, *, num_warps: int, num_stages: int,
                 signature=None):
        """``signature`` (optional): a hashable value the caller guarantees to determine everything
        Triton specializes on but pointer alignment (dtypes, scalar values' classes and divisibility,
        constexprs, launch options); the variant is then looked up without scanning the scalars."""
        compiled = self._launch(grid, args, constexprs, num_warps, num_stages, signature)
        launches = getattr(_recorder, "launches", None)
        if launches is not None:
            launches.append(LaunchRecord(compiled, grid, (*args, *constexprs)))
        return compiled

    def _launch(self, grid, args, constexprs, num_warps, num_stages, signature):
        if not fast_launch_enabled() or _hooked():
            # the interpreter: one launch at a time, tickets clean after an interrupted one
            with interpreted_launch() if INTERPRET else contextlib.nullcontext():
                return self.kernel[grid](*args, *constexprs, num_warps=num_warps, num_stages=num_stages)
        device = torch.cuda.current_device()
        if signature is not None:
            pointers = 0
            for t in args[: self.num_tensors]:
                pointers |= t.data_ptr()
            key = (device, signature) if pointers & 15 == 0 else None  # every tensor 16-byte aligned
        else:
            key = None
        if key is None:
            key = (device, constexprs, num_warps, num_stages, self.variant_key(args))
        compiled = self._compiled.get(key)
        if compiled is None:
            compiled = self.kernel[grid](*args, *constexprs, num_warps=num_warps, num_stages=num_stages)
            if len(self._compiled) >= _MAX_VARIANTS:
                self._compiled.clear()
            self._compiled[key] = compiled
            return compiled
        g1 = grid[1] if len(grid) > 1 else 1
        g2 = grid[2] if len(grid) > 2 else 1
        compiled.run(
            grid[0], g1, g2, _current_stream(device), compiled.function,
            compiled.packed_metadata, None, None, None, *args, *constexprs,
        )
        return compiled
