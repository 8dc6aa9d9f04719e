"""linear_gelu: a Linear layer and the exact GELU in its epilogue, the Triton kernel against the reference."""

import pytest
import torch
import torch.nn.functional as F

from regvggt.ops.linear_gelu import linear_gelu
from regvggt.ops.reference import linear_gelu_reference

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
# one rounding of the product, then one of the GELU: 1 ulp at most where float32 sums in another order round
# the other way (the interpreter truncates bf16 instead of rounding)
ULP = {torch.float16: 2.0**-10, torch.bfloat16: 2.0**-7 if DEVICE == "cuda" else 2.0**-6}


def randn(*shape, dtype=torch.float32):
    return torch.randn(*shape, device=DEVICE, dtype=torch.float64).to(dtype)


def rounded_twice(x, w, b, dtype):
    """What F.linear then F.gelu give in ``dtype`` for the float64 sums: the product rounded to dtype, the GELU
    taken on it in float32 and rounded again."""
    y = x.double() @ w.double().T + (0 if b is None else b.double())
    return F.gelu(y.to(dtype).float()).to(dtype)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("rows, n_out, n_in", [(37, 80, 96), (130, 256, 128), (9, 304, 64)],
                         ids=["tails", "even", "one-k-tile"])
@pytest.mark.parametrize("with_bias", [True, False], ids=["bias", "no-bias"])
def test_linear_gelu_matches_the_reference(dtype, rows, n_out, n_in, with_bias):
    x, w = randn(rows, n_in, dtype=dtype), (randn(n_out, n_in) / n_in**0.5).to(dtype)
    b = randn(n_out, dtype=dtype) if with_bias else None
    got = linear_gelu(x, w, b, backend="triton")
    want = rounded_twice(x, w, b, dtype)
    assert got.shape == (rows, n_out) and got.dtype == dtype
    torch.testing.assert_close(got.float(), want.float(), rtol=ULP[dtype], atol=ULP[dtype])


@pytest.mark.skipif(DEVICE != "cuda", reason="cuBLAS and CUDA's erf: the interpreter's NumPy erf differs in the tails")
@pytest.mark.parametrize("rows", [1041, 8328])  # a frame's tokens at one and eight streams
def test_linear_gelu_rounds_as_cublas_then_f_gelu(rows):
    x = randn(rows, 1024, dtype=torch.bfloat16)
    w, b = (randn(4096, 1024) / 32).bfloat16(), (randn(4096) / 4).bfloat16()
    got, eager = linear_gelu(x, w, b), F.gelu(F.linear(x, w, b))
    torch.testing.assert_close(got.float(), eager.float(), rtol=ULP[torch.bfloat16], atol=ULP[torch.bfloat16])
    # the product rounded before the GELU, as F.linear leaves it: without that step about a third would differ
    assert (got == eager).float().mean() > 0.999


def test_leading_dims_and_strided_rows():
    x = randn(2, 3, 200, dtype=torch.float16)[..., :96]  # rows of a wider buffer (16-byte aligned): unit stride along K
    w, b = (randn(40, 96) / 10).half(), randn(40, dtype=torch.float16)
    got = linear_gelu(x, w, b, backend="triton")
    assert got.shape == (2, 3, 40)
    torch.testing.assert_close(got.float(), linear_gelu_reference(x.float(), w.float(), b.float()),
                               rtol=4e-3, atol=4e-3)


def test_nan_in_is_nan_out():
    x, w, b = randn(20, 64, dtype=torch.float16), randn(16, 64, dtype=torch.float16), randn(16, dtype=torch.float16)
    x[1, 5] = float("nan")
    w[3, 7] = float("nan")
    got = linear_gelu(x, w, b, backend="triton")
    assert got[1].isnan().all()  # a NaN in a row of x reaches every feature of that row
    others = torch.arange(20) != 1
    assert got[others, 3].isnan().all() and not got[others][:, torch.arange(16) != 3].isnan().any()


def test_other_dtypes_go_to_the_reference_and_bad_inputs_raise():
    x, w = randn(12, 32), randn(8, 32)
    torch.testing.assert_close(linear_gelu(x, w), linear_gelu_reference(x, w), rtol=0, atol=0)
    with pytest.raises(ValueError, match="bf16 or fp16"):
        linear_gelu(x, w, backend="triton")
    half, w12 = x.half(), randn(12, 32, dtype=torch.float16)  # 12 features: output rows of 24 bytes
    torch.testing.assert_close(linear_gelu(half, w12), linear_gelu_reference(half, w12), rtol=0, atol=0)
    with pytest.raises(ValueError, match="multiple of 8"):
        linear_gelu(half, w12, backend="triton")
    with pytest.raises(ValueError, match="aligned"):
        linear_gelu(randn(12, 41, dtype=torch.float16)[:, 1:33], w.half(), backend="triton")  # 82-byte rows
    with pytest.raises(ValueError, match="weight must be"):
        linear_gelu(x, w[:, :31])
    with pytest.raises(ValueError, match="dtype"):
        linear_gelu(x, w.double())
    with pytest.raises(ValueError, match="bias must be"):
        linear_gelu(x, w, randn(7))
    b = randn(8, dtype=torch.float16)
    no_k = linear_gelu(half[:, :0], w.half()[:, :0], b)  # every row: the bias's GELU (the reference's)
    torch.testing.assert_close(no_k, F.gelu(b.float()).half().expand(12, 8), rtol=0, atol=0)
    assert linear_gelu(half[:0], w.half(), backend="triton").shape == (0, 8)


@pytest.mark.parametrize("tiles", [(64, 64, 32, 2, 4, 2, 1, False, False), (32, 128, 64, 1, 4, 3, 2, True, True),
                                   (16, 32, 16, 4, 4, 1, 1, False, True)],
                         ids=["whole-epilogue", "two-per-sm-flattened", "many-tiles-flattened"])
def test_other_tiles_give_the_same_products(tiles):
    from regvggt.kernels.linear_gelu import linear_gelu as kernel

    x, w, b = randn(70, 96, dtype=torch.float16), (randn(136, 96) / 10).half(), randn(136, dtype=torch.float16)
    want = kernel(x, w, b)
    torch.testing.assert_close(kernel(x, w, b, tiles=tiles), want, rtol=ULP[torch.float16], atol=ULP[torch.float16])


@pytest.mark.parametrize("autocast", [False, True], ids=["bf16-weights", "autocast"])
def test_an_mlp_takes_the_epilogue_only_where_it_computes_what_f_linear_would(autocast, monkeypatch):
    from regvggt.model import layers

    mlp = layers.Mlp(64, 256).to(DEVICE, torch.bfloat16)
    x = randn(2, 40, 64, dtype=torch.bfloat16)
    monkeypatch.setattr(layers, "GELU_EPILOGUE_MIN_ROWS", 80)  # a small product stands in for 4 frames' rows
    calls = []
    monkeypatch.setattr(layers, "linear_gelu", lambda *a: calls.append(a) or linear_gelu(*a))
    with torch.no_grad(), torch.autocast(DEVICE, dtype=torch.bfloat16, enabled=autocast):
        got = mlp(x)
        want = mlp.fc2(F.gelu(mlp.fc1(x)))
        on_gpu = DEVICE == "cuda"
        assert layers.gelu_in_epilogue(x, mlp.fc1) == on_gpu and bool(calls) == on_gpu
        assert not layers.gelu_in_epilogue(x[:, :39], mlp.fc1)  # fewer rows: cuBLAS's
        with torch.autocast(DEVICE, dtype=torch.float16):  # F.linear would compute in fp16
            assert not layers.gelu_in_epilogue(x, mlp.fc1)
        monkeypatch.setattr(layers, "gelu_epilogue_kernel", False)
        assert not layers.gelu_in_epilogue(x, mlp.fc1)
    torch.testing.assert_close(got.float(), want.float(), rtol=2**-6, atol=2**-6)
