"""linear_rows: a Linear layer (and GELU) over a few rows, the Triton kernel against the reference."""

import pytest
import torch

from regvggt.ops.linear_rows import MAX_ROWS, linear_rows
from regvggt.ops.reference import linear_rows_reference

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"


def randn(*shape, dtype=torch.float32):
    return torch.randn(*shape, device=DEVICE, dtype=torch.float64).to(dtype)


@pytest.mark.parametrize("rows", range(1, MAX_ROWS + 1))
@pytest.mark.parametrize("n_out, n_in", [(37, 300), (4100, 64), (8, 513)])  # tails in N and K; 8-row tiles
@pytest.mark.parametrize("with_bias, gelu", [(True, False), (True, True), (False, False)],
                         ids=["bias", "bias+gelu", "no-bias"])
def test_linear_rows_matches_the_reference_in_float64(rows, n_out, n_in, with_bias, gelu):
    x, w = randn(rows, n_in), randn(n_out, n_in) / n_in**0.5
    b = randn(n_out) if with_bias else None
    got = linear_rows(x, w, b, gelu=gelu, backend="triton")
    want = linear_rows_reference(x.double(), w.double(), None if b is None else b.double(), gelu)
    assert got.shape == (rows, n_out) and got.dtype == torch.float32
    torch.testing.assert_close(got.double(), want, rtol=2e-6, atol=2e-6)


def test_leading_dims_bf16_and_strided_rows():
    x = randn(2, 1, 96, dtype=torch.bfloat16)
    w, b = randn(40, 96, dtype=torch.bfloat16), randn(40, dtype=torch.bfloat16)
    got = linear_rows(x, w, b, gelu=True, backend="triton")
    assert got.shape == (2, 1, 40) and got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), linear_rows_reference(x.float(), w.float(), b.float(), True),
                               rtol=2e-2, atol=2e-2)  # float32 sums; one bf16 rounding (truncated in the interpreter)
    wide = randn(3, 200)[:, :96]  # rows of a wider buffer: unit stride along K
    w32 = randn(40, 96)
    torch.testing.assert_close(linear_rows(wide, w32, backend="triton"), linear_rows_reference(wide, w32),
                               rtol=1e-5, atol=1e-5)


def test_nan_in_is_nan_out():
    x, w, b = randn(2, 64), randn(16, 64), randn(16)
    x[1, 5] = float("nan")
    w[3, 7] = float("nan")
    got = linear_rows(x, w, b, backend="triton")
    assert got[1].isnan().all()  # a NaN in a row of x reaches every feature of that row
    assert got[0, 3].isnan() and not got[0, torch.arange(16) != 3].isnan().any()  # in a weight row: its feature


def test_the_op_routes_as_many_rows_as_the_kernel_unrolls():
    from regvggt.kernels import linear_rows as kernel

    assert kernel.MAX_ROWS == MAX_ROWS  # the op keeps its own copy: it must not import Triton


def test_more_rows_go_to_the_reference_and_bad_inputs_raise():
    x, w = randn(MAX_ROWS + 1, 32), randn(8, 32)
    torch.testing.assert_close(linear_rows(x, w), linear_rows_reference(x, w), rtol=0, atol=0)
    with pytest.raises(ValueError, match="at most"):
        linear_rows(x, w, backend="triton")
    with pytest.raises(ValueError, match="weight must be"):
        linear_rows(x, w[:, :31])
    with pytest.raises(ValueError, match="dtype"):
        linear_rows(x, w.double())
    with pytest.raises(ValueError, match="bias must be"):
        linear_rows(x, w, randn(7))
    empty = linear_rows(randn(2, 0), randn(5, 0), randn(5), backend="triton")  # no K: the bias
    assert empty.shape == (2, 5)


@pytest.mark.parametrize("tiles", [(2, 128, 2), (16, 64, 4)])
def test_other_tiles_give_the_same_products(tiles):
    from regvggt.kernels.linear_rows import linear_rows as kernel

    x, w, b = randn(3, 300), randn(37, 300) / 300**0.5, randn(37)
    torch.testing.assert_close(kernel(x, w, b, True, tiles=tiles), linear_rows_reference(x, w, b, True),
                               rtol=2e-6, atol=2e-6)
