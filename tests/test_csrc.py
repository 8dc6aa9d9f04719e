"""The C++ op torch.ops.regvggt.gather_append (csrc/) against the reference.

CPU always (where the extension is built); CUDA where it was built with nvcc
and a GPU is visible; the .cu file is compile-checked wherever nvcc exists.
"""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from regvggt.ops import gather_append as _ext
from regvggt.ops.reference import gather_append_reference

CSRC = Path(__file__).resolve().parents[1] / "csrc"
needs_ext = pytest.mark.skipif(not _ext.available(), reason=_ext.unavailable_reason() or "extension not built")
DEVICES = ["cpu"] + (["cuda"] if _ext.cuda_available() else [])
BITS = {torch.float64: torch.int64, torch.float32: torch.int32, torch.float16: torch.int16,
        torch.bfloat16: torch.int16}


def layout(x, kind):
    """Same values as x (B,S,H,D), with another memory layout."""
    if kind == "contig":
        return x.contiguous()
    if kind == "bhsd":
        return x.transpose(1, 2).contiguous().transpose(1, 2)
    if kind == "padded":  # one slice of a packed qkv-like buffer
        buf = torch.zeros(*x.shape[:3], 3 * x.shape[3], dtype=x.dtype, device=x.device)
        buf[..., x.shape[3] : 2 * x.shape[3]] = x
        return buf[..., x.shape[3] : 2 * x.shape[3]]
    if kind == "strided_d":  # no unit stride anywhere
        buf = torch.zeros(*x.shape[:3], 2 * x.shape[3], dtype=x.dtype, device=x.device)
        buf[..., ::2] = x
        return buf[..., ::2]
    raise ValueError(kind)


def case(B=2, Sk=37, H=3, D=16, n=7, C=13, dtype=torch.float32, device="cpu", seed=0):
    g = torch.Generator().manual_seed(seed)
    k = torch.randn(B, Sk, H, D, generator=g).to(dtype).to(device)
    v = torch.randn(B, Sk, H, D, generator=g).to(dtype).to(device)
    index = torch.stack([torch.randperm(Sk, generator=g)[:n].sort().values for _ in range(B * H)])
    index = index.reshape(B, H, n).to(device)
    ak = torch.full((B, H, C, D), -777.0, dtype=dtype, device=device)
    return k, v, index, ak, ak.clone()


def bitwise_equal(a, b):
    return torch.equal(a.contiguous().view(BITS[a.dtype]), b.contiguous().view(BITS[b.dtype]))


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16, torch.float64], ids=str)
@pytest.mark.parametrize("kind", ["contig", "bhsd", "padded", "strided_d"])
@pytest.mark.parametrize("D,n,start", [(16, 7, 3), (64, 10, 0), (5, 1, 12), (128, 13, 0)])
def test_matches_reference(device, dtype, kind, D, n, start):
    k, v, index, ak, av = case(D=D, n=n, dtype=dtype, device=device, seed=D + n)
    k, v = layout(k, kind), layout(v, kind)
    rk, rv = ak.clone(), av.clone()
    _ext.gather_append_native(k, v, index, ak, av, start)
    gather_append_reference(k, v, index, rk, rv, start)
    assert bitwise_equal(ak, rk) and bitwise_equal(av, rv)  # rows outside [start, start+n) untouched


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
def test_strided_index_and_arena_view(device):
    k, v, index, ak, av = case(B=2, Sk=11, H=4, D=8, n=3, C=9, device=device, seed=5)
    index = index.transpose(0, 1).contiguous().transpose(0, 1)  # (B,H,n) with B fastest
    big_k = torch.full((2, 4, 20, 8), 1.5, device=device)
    big_v = big_k.clone()
    ak, av = big_k[:, :, 4:13], big_v[:, :, 4:13]  # arena views into larger storage
    rk, rv = big_k.clone(), big_v.clone()
    _ext.gather_append_native(k, v, index, ak, av, 2)
    gather_append_reference(k, v, index, rk[:, :, 4:13], rv[:, :, 4:13], 2)
    assert torch.equal(big_k, rk) and torch.equal(big_v, rv)


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
def test_empty_index_is_a_no_op(device):
    k, v, index, ak, av = case(n=0, C=4, device=device)
    _ext.gather_append_native(k, v, index, ak, av, 4)
    assert bool((ak == -777).all()) and bool((av == -777).all())


def _bad_calls(device):
    """(exception, message regex, args) for every argument check of the op."""
    k, v, index, ak, av = case(B=2, Sk=37, H=3, D=16, n=7, C=13, device=device)
    return [
        (ValueError, r"k must be 4-D \(B, Sk, H, D\), got shape \[2, 37, 48\]",
         (k.flatten(2), v, index, ak, av, 0)),
        (ValueError, r"v must have k's shape \[2, 37, 3, 16\], got \[2, 36, 3, 16\]",
         (k, v[:, :36], index, ak, av, 0)),
        (TypeError, r"index must be torch.int64, got torch.int32", (k, v, index.int(), ak, av, 0)),
        (ValueError, r"index must be \(B, H, n\) = \(2, 3, n\), got shape \[2, 21\]",
         (k, v, index.flatten(1), ak, av, 0)),
        (ValueError, r"index must be \(B, H, n\) = \(2, 3, n\), got shape \[2, 1, 7\]",
         (k, v, index[:, :1], ak, av, 0)),
        (ValueError, r"arena_k must be \(B, H, C, D\) = \(2, 3, C, 16\), got shape \[2, 3, 13, 8\]",
         (k, v, index, ak[..., :8], av, 0)),
        (ValueError, r"arena_v must have arena_k's shape \[2, 3, 13, 16\], got \[2, 3, 12, 16\]",
         (k, v, index, ak, av[:, :, :12], 0)),
        (TypeError, r"v must have k's dtype torch.float32, got torch.float16", (k, v.half(), index, ak, av, 0)),
        (TypeError, r"arena_k must have k's dtype torch.float32, got torch.bfloat16",
         (k, v, index, ak.bfloat16(), av, 0)),
        (TypeError, r"arena_v must have k's dtype torch.float32, got torch.float64",
         (k, v, index, ak, av.double(), 0)),
        (ValueError, r"arena_k and arena_v need a unit stride in D",
         (k, v, index, ak.transpose(2, 3).contiguous().transpose(2, 3), av, 0)),
        (ValueError, r"start must be >= 0, got -1", (k, v, index, ak, av, -1)),
        (ValueError, r"rows \[start, start \+ n\) with start = 7 and n = 7 exceed the arena capacity C = 13",
         (k, v, index, ak, av, 7)),
    ]


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("which", range(13))
def test_argument_errors(device, which):
    exc, msg, args = _bad_calls(device)[which]
    with pytest.raises(exc, match=msg):
        _ext.gather_append_native(*args)


HUGE_STARTS = [2**63 - 1, 2**63 - 7, 2**62, 2**32 - 3]


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
def test_huge_start_is_rejected_without_overflow(device):
    """start + n would wrap past int64 and pass a ``start + n <= C`` check: the op must reject it
    before writing. In a child process, as a missed check corrupts the heap."""
    script = f"""
import torch
from regvggt.ops import gather_append as ext
k = v = torch.randn(2, 37, 3, 16, device={device!r})
index = torch.zeros(2, 3, 7, dtype=torch.long, device={device!r})
ak, av = (torch.full((2, 3, 13, 16), -777.0, device={device!r}) for _ in range(2))
for start in {HUGE_STARTS!r}:
    try:
        ext.gather_append_native(k, v, index, ak, av, start)
    except ValueError as exc:
        assert f"start = {{start}} and n = 7 exceed the arena capacity C = 13" in str(exc), exc
    else:
        raise SystemExit(f"start={{start}} passed")
assert bool((ak == -777).all()) and bool((av == -777).all())
print("ok")
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stdout + proc.stderr


@pytest.mark.parametrize("start", HUGE_STARTS + [-1])
def test_huge_start_is_rejected_by_the_python_paths(start):
    from regvggt.ops.gather_append import gather_append

    k, v, index, ak, av = case()
    with pytest.raises(ValueError, match=r"exceed the arena capacity C = 13|start must be >= 0"):
        gather_append_reference(k, v, index, ak, av, start)
    if not _ext.available():
        with pytest.raises(ValueError, match=r"exceed the arena capacity C = 13"):
            gather_append(k, v, index, ak, av, start)
    assert bool((ak == -777).all()) and bool((av == -777).all())


def test_huge_start_is_rejected_by_the_triton_regulate():
    pytest.importorskip("triton")
    np = pytest.importorskip("numpy")
    from regvggt.kernels import regulate

    q, k, v = (torch.randn(1, 9, 2, 16) for _ in range(3))
    ak, av = torch.zeros(1, 2, 13, 16), torch.zeros(1, 2, 13, 16)
    for start in (2**63 - 1, np.int64(2**63 - 2)):  # a NumPy int64 would wrap in start + topk
        with pytest.raises(ValueError, match=r"start = \d+ and topk = 3 do not fit the arena of capacity 13"):
            regulate.regulate(q, k, v, torch.zeros(1, 2, 9), torch.arange(9), 3, ak, av, start, softmax_scale=0.25)


@needs_ext
def test_index_values_checked_on_cpu_before_any_write():
    k, v, index, ak, av = case()
    index[1, 2, 3] = 37
    with pytest.raises(ValueError, match=r"index values must be in \[0, Sk\) = \[0, 37\), got min \d+ and max 37"):
        _ext.gather_append_native(k, v, index, ak, av, 0)
    index[1, 2, 3] = -2
    with pytest.raises(ValueError, match=r"got min -2 and max"):
        _ext.gather_append_native(k, v, index, ak, av, 0)
    assert bool((ak == -777).all()) and bool((av == -777).all())


@needs_ext
@pytest.mark.skipif("cuda" not in DEVICES, reason="needs the CUDA ops and a GPU")
def test_cuda_device_mismatch_and_out_of_range_rows():
    k, v, index, ak, av = case(device="cuda")
    with pytest.raises(ValueError, match=r"index must be on k's device cuda:0, got cpu"):
        _ext.gather_append_native(k, v, index.cpu(), ak, av, 0)
    index[0, 0, 2] = 1000  # skipped on the device: that arena row keeps its old value
    _ext.gather_append_native(k, v, index, ak, av, 1)
    assert bool((ak[0, 0, 3] == -777).all()) and bool((av[0, 0, 3] == -777).all())
    assert torch.equal(ak[0, 0, 2], k[0, index[0, 0, 1], 0])


@needs_ext
@pytest.mark.parametrize("device", DEVICES)
def test_opcheck(device):
    k, v, index, ak, av = case(device=device)
    torch.library.opcheck(torch.ops.regvggt.gather_append.default, (k, v, index, ak, av, 3))


@needs_ext
def test_torch_compile_traces_the_op():
    def append(k, v, index, ak, av):
        torch.ops.regvggt.gather_append(k, v, index, ak, av, 2)
        return ak.sum() + av.sum()

    k, v, index, ak, av = case()
    rk, rv = ak.clone(), av.clone()
    got = torch.compile(append, backend="aot_eager", fullgraph=True)(k, v, index, ak, av)
    gather_append_reference(k, v, index, rk, rv, 2)
    assert torch.equal(ak, rk) and torch.equal(av, rv)
    torch.testing.assert_close(got, rk.sum() + rv.sum())


@needs_ext
def test_reports_what_was_built():
    assert _ext.unavailable_reason() == ""
    assert _ext.cuda_available() == (bool(_ext._C.has_cuda()) and torch.cuda.is_available())
    if not _ext.cuda_available():
        assert _ext.unavailable_reason(cuda=True)


@pytest.mark.skipif(shutil.which("nvcc") is None, reason="nvcc not on PATH")
def test_cuda_source_compiles_with_nvcc(tmp_path):
    out = tmp_path / "gather_append_cuda.o"
    proc = subprocess.run(
        ["nvcc", "-c", "-std=c++17", "-arch=sm_90", str(CSRC / "gather_append_cuda.cu"), "-o", str(out)],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0
