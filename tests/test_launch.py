"""KernelLauncher: the first launch of each variant goes through Triton, later ones straight to the compiled kernel."""

import pytest
import torch

from kernels import _launch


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
    monkeypatch.setattr(_launch, "fast_launch_enabled", lambda: True)
    monkeypatch.setattr(_launch.torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(_launch, "_current_stream", lambda device: 7)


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


def test_dependent_launch_is_an_option_of_the_variant(fast):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    args = (torch.zeros(64), 32, 2.0)
    launcher((1,), args, (64,), num_warps=4, num_stages=2)
    launcher((1,), args, (64,), num_warps=4, num_stages=2, launch_pdl=True)
    launcher((1,), args, (64,), num_warps=4, num_stages=2, launch_pdl=True)
    assert [options for _, _, options in kernel.launches] == [
        {"num_warps": 4, "num_stages": 2}, {"num_warps": 4, "num_stages": 2, "launch_pdl": True}]
    assert len(kernel.compiled[1].runs) == 1


def test_dependent_launch_needs_a_gpu_and_opt_in(monkeypatch):
    from kernels import _common

    monkeypatch.setenv("REGVGGT_PDL", "1")
    assert not _common.dependent_launch(torch.device("cpu"))
    monkeypatch.setattr(_common, "_capability", lambda index: (9, 0))
    monkeypatch.setattr(_common, "interpreting", lambda: False)
    assert _common.dependent_launch(torch.device("cuda", 0))
    monkeypatch.setattr(_common, "_capability", lambda index: (8, 0))
    assert not _common.dependent_launch(torch.device("cuda", 0))
    monkeypatch.setattr(_common, "_capability", lambda index: (9, 0))
    monkeypatch.setenv("REGVGGT_PDL", "0")
    assert not _common.dependent_launch(torch.device("cuda", 0))
    monkeypatch.setenv("REGVGGT_PDL", "1")
    monkeypatch.setattr(_common, "gdc_wait", None)  # a Triton without grid dependency control
    assert not _common.dependent_launch(torch.device("cuda", 0))


def test_dependent_launch_signal_placement(monkeypatch):
    from kernels import _common

    monkeypatch.setattr(_common, "_capability", lambda index: (9, 0))
    monkeypatch.setattr(_common, "interpreting", lambda: False)
    gpu = torch.device("cuda", 0)
    for value, signal in (("0", _common.PDL_OFF), ("1", _common.PDL_EARLY), ("early", _common.PDL_EARLY),
                          ("late", _common.PDL_LATE)):
        monkeypatch.setenv("REGVGGT_PDL", value)
        assert _common.dependent_launch_signal(gpu) == signal
        assert _common.dependent_launch(gpu) == (signal != _common.PDL_OFF)
        assert _common.dependent_launch_signal(torch.device("cpu")) == _common.PDL_OFF
    monkeypatch.setenv("REGVGGT_PDL", "yes")
    with pytest.raises(ValueError, match="REGVGGT_PDL"):
        _common.dependent_launch_signal(gpu)


def test_disabled_launches_go_through_triton(monkeypatch):
    kernel = FakeKernel()
    launcher = _launch.KernelLauncher(kernel, num_tensors=1)
    monkeypatch.setenv("REGVGGT_TRITON_FAST_LAUNCH", "0")
    for _ in range(2):
        launcher((1,), (torch.zeros(4), 32), (64,), num_warps=4, num_stages=2)
    assert len(kernel.launches) == 2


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
