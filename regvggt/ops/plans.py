"""Plans per call signature: what a public call checks and decides once, looked up by one key.

A call's checks, its backend choice and the set-up of its launches cost more host time
than the GPU needs for a 1041-token frame. So each public call builds one key with
``call_key`` from its tensors (sizes, strides, dtype, device, requires_grad, exact type,
16-byte alignment) and its options (type and value); the first call with a new key runs every check and
builds a *plan* (a callable holding the chosen backend, the resolved options and the
launches), later calls with the same key look the plan up and run it. A call that fails
its checks stores nothing, so a bad input raises every time.

``NativeReplay`` is the launches' part of a plan: the Python launch path on the first call,
recorded on the second, and from then on replayed from C++ (``regvggt._C.KernelProgram``:
outputs allocated and every compiled Triton kernel started with ``cuLaunchKernel``, no
Python in between). Where that cannot be (no CUDA build, the interpreter, launch hooks, a
launch path with work outside the recorded kernels) the Python path keeps running.
"""

from __future__ import annotations

import struct
import weakref

import torch

from .gather_append import _C

_NATIVE_PROGRAM = getattr(_C, "KernelProgram", None)


_PLAIN_TYPES = (type(None), bool, int, float, str, torch.dtype, torch.device)


def _python_call_key(*values) -> tuple:
    """``call_key`` without the extension: the same facts (alignment aside: no native launches here)."""
    return tuple(_python_value_key(value) for value in values)


def _python_value_key(value):
    if isinstance(value, torch.Tensor):
        return (value.shape, value.stride(), value.dtype, value.device, value.requires_grad, value.__class__,
                value.is_neg(), value.is_conj())
    if value.__class__ is tuple:
        return (tuple, *map(_python_value_key, value))
    if value.__class__ in _PLAIN_TYPES:
        return value.__class__, value
    raise TypeError("call_key takes tensors, None, bool, int, float, str, torch.dtype, torch.device "
                    "and tuples of them")


# (*values) -> a hashable value equal for two calls iff their tensors agree in sizes, strides, dtype, device,
# requires_grad, exact type (and, with the extension, 16-byte alignment), and their other values in type and
# value; TypeError for a value of any other type (such a call goes without a plan).
call_key = getattr(_C, "call_key", None) or _python_call_key


class PlanCache:
    """Plans by key, at most ``limit`` of them (a full cache starts over: keys come from call
    signatures, which a program repeats; a stream of distinct ones must not grow memory)."""

    def __init__(self, limit: int = 4096):
        self._plans: dict = {}
        self._limit = limit
        _CACHES.add(self)

    def get(self, key):
        """The plan stored for ``key``, or None (also for a None or unhashable key: never stored)."""
        try:
            return self._plans.get(key)
        except TypeError:
            return None

    def lookup(self, key, build):
        """The plan for ``key``; on a miss ``build()`` makes it (raising for bad input, storing nothing).
        ``key`` None (e.g. under torch.compile) or unhashable: built every call, never stored."""
        plan = None if key is None else self.get(key)
        if plan is None:
            plan = build()
            if key is not None:
                try:
                    if len(self._plans) >= self._limit:
                        self._plans.clear()
                    self._plans[key] = plan
                except TypeError:
                    pass
        return plan

    def __len__(self) -> int:
        return len(self._plans)

    def clear(self) -> None:
        self._plans.clear()


_CACHES: weakref.WeakSet = weakref.WeakSet()


def clear_plans() -> None:
    """Forget every plan (each is rebuilt, checks included, on its next call)."""
    for cache in list(_CACHES):
        cache.clear()


# --------------------------------------------------------------------------- native replay


def native_available(device: torch.device) -> bool:
    """Whether launches on ``device`` can be replayed from C++ now (CUDA build, fast launches, no hooks).
    Read when a plan records; ``set_fast_launch`` drops every plan, launch hooks (profilers) should be
    set before the calls they are to see."""
    if _NATIVE_PROGRAM is None or device.type != "cuda":
        return False
    from ..kernels import _launch

    if clear_plans not in _launch._setting_listeners:
        _launch._setting_listeners.append(clear_plans)
    return _launch.fast_launch_enabled() and not _launch._hooked()


class NativeReplay:
    """``replay.run(*inputs, *integers)`` -> tuple of outputs, as ``fn`` computes them.

    ``fn`` must do its GPU work only through the kernels' ``KernelLauncher`` launches and return
    tensors it allocated; ``integers`` names, per trailing integer argument, the kernel
    parameters that take it (a name, or a tuple of names of parameters of several kernels):
    values that change between calls of one key, e.g. the arena row ``start``.
    The first call runs ``fn``; the second runs it under recording and builds a
    ``KernelProgram`` from what it launched; later calls run the program. A recording that
    does not replay exactly (a launch the C++ side does not support, a kernel argument that is
    none of the inputs, outputs or per-stream working memory, a named parameter no launch has)
    keeps ``fn``.
    """

    def __init__(self, fn, num_inputs: int, integers: tuple[str | tuple[str, ...], ...] = ()):
        self.fn = fn
        self.num_inputs = num_inputs
        self.integers = {name: i for i, names in enumerate(integers)
                         for name in ((names,) if isinstance(names, str) else names)}
        self.run = self._first

    def _first(self, *args):
        self.run = self._record
        return self.fn(*args)

    def _record(self, *args):
        inputs = args[: self.num_inputs]
        device = next(t.device for t in inputs if t is not None)
        if not native_available(device):
            self.run = self.fn
            return self.fn(*args)
        from ..kernels import _launch

        with _launch.recording() as launches:
            outputs = self.fn(*args)
        program = build_program(launches, inputs, outputs, self.integers)
        self.run = self.fn if program is None else program
        return outputs


def _scalar_cell(ty: str, value) -> int | None:
    """One kernel parameter of Triton type ``ty`` as the 8-byte cell cuLaunchKernel reads, or None."""
    if ty in ("i1", "i8", "i16", "i32", "u1", "u8", "u16", "u32"):
        bits = int(ty[1:])
        return int(value) & ((1 << bits) - 1)
    if ty in ("i64", "u64"):
        return int(value) & ((1 << 64) - 1)
    if ty in ("fp32", "f32"):
        return struct.unpack("<I", struct.pack("<f", float(value)))[0]
    if ty == "fp64":
        return struct.unpack("<Q", struct.pack("<d", float(value)))[0]
    return None


def _is_fresh(t) -> bool:
    """An output the recorded function allocated: contiguous, its own whole storage."""
    return (isinstance(t, torch.Tensor) and t.is_contiguous() and t.storage_offset() == 0
            and t.untyped_storage().nbytes() == t.numel() * t.element_size())


def build_program(launches, inputs, outputs, integers: dict):
    """Recorded launches (``kernels._launch.recording``) of a call with ``inputs`` that returned
    ``outputs`` -> a ``KernelProgram`` replaying them for other tensors of the same key, or None.
    ``integers``: kernel parameter name -> index of the integer argument it takes; a name that no
    launch has gives None (the recorded value would be replayed for every call)."""
    if (not launches or None in launches or not isinstance(outputs, tuple)
            or not all(_is_fresh(t) for t in outputs)):
        return None
    named = {name for compiled, _, _ in launches for name in getattr(getattr(compiled, "src", None), "signature", ())}
    if not named.issuperset(integers):
        return None
    slots = [*inputs, *outputs]
    by_pointer: dict = {}
    for i, t in enumerate(slots):
        if t is not None:
            by_pointer.setdefault(t.data_ptr(), []).append(i)
    if any(len(by_pointer[t.data_ptr()]) > 1 for t in outputs):
        return None
    program = _NATIVE_PROGRAM(len(inputs), len(set(integers.values())), list(outputs))
    for record in launches:
        launch = _launch_of(record, slots, by_pointer, integers)
        if launch is None:
            return None
        program.add_launch(*launch)
    return program


def _launch_of(record, slots, by_pointer, integers):
    """One recorded launch -> ``KernelProgram.add_launch``'s arguments, or None if it cannot be replayed.
    Working memory the Python launch took from ``kernels._common`` (split partials, tickets) becomes
    the program's own per-stream buffer of that slot (same size, zeroed where tickets live)."""
    from ..kernels._common import scratch_slot

    compiled, grid, args = record
    meta = getattr(compiled, "metadata", None)
    if (compiled is None or compiled.function is None or meta is None or getattr(meta, "num_ctas", 1) != 1
            or getattr(meta, "launch_pdl", False) or getattr(meta, "launch_cooperative_grid", False)
            or getattr(meta, "global_scratch_size", 0) or getattr(meta, "profile_scratch_size", 0)
            or getattr(meta, "tensordesc_meta", None)):
        return None
    signature = compiled.src.signature
    if len(signature) != len(args):
        return None
    cells, pointers, ints, scratch = [], [], [], []
    for (name, ty), value in zip(signature.items(), args):
        if name in integers:  # a per-call value: the kernel must take it as a plain i32/i64
            if ty not in ("i32", "i64"):
                return None
            ints.append((len(cells), integers[name], ty == "i64"))
            cells.append(0)
            continue
        if ty == "constexpr":
            continue
        if not isinstance(ty, str):  # tuples of arguments: not used by our kernels
            return None
        if ty.startswith("*"):
            if not isinstance(value, torch.Tensor):
                return None
            slot = next((i for i, t in enumerate(slots) if t is value), None)
            owners = by_pointer.get(value.data_ptr(), ())
            if slot is None and len(owners) == 1:  # a view of one input (a transpose): the tensor at its address
                slot = owners[0]
            if slot is None and not owners:  # the kernels' per-stream working memory: the program's own
                work = scratch_slot(value)
                if work is None:
                    return None
                scratch.append((len(cells), _SCRATCH_IDS.setdefault(work[0], len(_SCRATCH_IDS)),
                                value.numel() * value.element_size(), work[1]))
            elif slot is None:
                return None
            else:
                pointers.append((len(cells), slot))
            cells.append(0)
        else:
            cell = _scalar_cell(ty, value)
            if cell is None:
                return None
            cells.append(cell)
    cells += [0, 0]  # Triton's global and profile scratch pointers (neither used: sizes checked above)
    g = (*grid, 1, 1)[:3]
    return (compiled.function, (int(g[0]), int(g[1]), int(g[2])), 32 * meta.num_warps, meta.shared, cells,
            pointers, ints, scratch)


_SCRATCH_IDS: dict = {}  # working-memory slot name -> the program's slot number
