"""KernelLauncher: the first launch of each variant goes through Triton, later ones straight to the compiled kernel."""

import pytest
import torch

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

from regvggt.kernels import _launch  # noqa: E402


class FakeCompiled:
    function, packed_metadata = "fn", "meta"

    def __init__(self):
        self.runs = []

    def run(self, *args):
        self.runs.append(args)


class FakeKernel:
    """Stands in for a @triton.jit function: kernel[grid](*args, **options) compiles (once per call here)."""

    def __init__(self):
        self.launches, self.compiled = [], []

    def __getitem__(self, grid):
        def launch(*args, **options):
            self.launches.append((grid, args, options))
            self.compiled.append(FakeCompiled())
            return self.compiled[-1]

        return launch


@pytest.fixture
def fast(monkeypatch):
    """The launch path of a GPU run (the interpreter always takes Triton's), fast launches on."""
    monkeypatch.setattr(_launch, "INTERPRET", False)
    previous = _launch.set_fast_launch(True)
    monkeypatch.setattr(_launch.torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(_launch, "_current_stream", lambda device: 7)
    yield
    _launch.set_fast_launch(previous)


def test_later_launches_call_the_compiled_kernel(fast):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    x = torch.zeros(64)
    launcher((3,), (x, 32, 2.0), (64, True), num_warps=4, num_stages=2)
    launcher((5, 2), (x, 48, 3.0), (64, True), num_warps=4, num_stages=2)  # same variant: 48 % 16 == 0 like 32
    assert len(kernel.launches) == 1
    assert kernel.launches[0] == ((3,), (x, 32, 2.0, 64, True), {"num_warps": 4, "num_stages": 2})
    (run,) = kernel.compiled[0].runs
    assert run == (5, 2, 1, 7, "fn", "meta", None, None, None, x, 48, 3.0, 64, True)


@pytest.mark.parametrize("change", [
    lambda a, c: ((a[0][1:],) + a[1:], c),            # pointer no longer 16-byte aligned
    lambda a, c: ((a[0].half(),) + a[1:], c),         # another dtype
    lambda a, c: ((a[0], 1, a[2]), c),                # an int equal to 1
    lambda a, c: ((a[0], 33, a[2]), c),               # an int not divisible by 16
    lambda a, c: ((a[0], 2**31, a[2]), c),            # an int that needs 64 bits
    lambda a, c: ((a[0], 32, 2), c),                  # an int where a float was
    lambda a, c: (a, (128, True)),                    # a constexpr
], ids=["alignment", "dtype", "one", "divisibility", "int64", "type", "constexpr"])
def test_every_specialization_gets_its_own_compiled_kernel(fast, change):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    args, consts = (torch.zeros(64), 32, 2.0), (64, True)
    launcher((1,), args, consts, num_warps=4, num_stages=2)
    launcher((1,), *change(args, consts), num_warps=4, num_stages=2)
    assert len(kernel.launches) == 2 and not kernel.compiled[0].runs


def test_options_are_part_of_the_variant(fast):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    args = (torch.zeros(64), 32, 2.0)
    launcher((1,), args, (64,), num_warps=4, num_stages=2)
    launcher((1,), args, (64,), num_warps=8, num_stages=2)
    assert len(kernel.launches) == 2


def test_disabled_launches_go_through_triton(fast):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    assert _launch.set_fast_launch(False) is True  # returns the previous setting
    assert not _launch.fast_launch_enabled()
    for _ in range(2):
        launcher((1,), (torch.zeros(4), 32), (64,), num_warps=4, num_stages=2)
    assert len(kernel.launches) == 2
    assert _launch.set_fast_launch(True) is False
    assert _launch.fast_launch_enabled()


def test_the_interpreter_takes_tritons_path(monkeypatch):
    monkeypatch.setattr(_launch, "INTERPRET", True)
    assert not _launch.fast_launch_enabled()


def test_launch_hooks_take_tritons_path(fast):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    hook = lambda *a: None  # noqa: E731
    _launch.knobs.runtime.launch_enter_hook.add(hook)
    try:
        for _ in range(2):
            launcher((1,), (torch.zeros(4), 32), (64,), num_warps=4, num_stages=2)
    finally:
        _launch.knobs.runtime.launch_enter_hook.remove(hook)
    assert len(kernel.launches) == 2
