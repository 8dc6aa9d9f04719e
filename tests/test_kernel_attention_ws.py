"""Kernel 1's warp-specialized variant (no memory, non-causal) against the reference.

On the CPU it runs in the Triton interpreter with 16 x 16 tiles; on an sm_90 GPU with
the production tiles (TMA descriptors built in the kernel, warp specialization).
"""

import pytest
import torch

from regvggt.ops.reference import attention_reference

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

from regvggt.kernels import attention as ka  # noqa: E402
from regvggt.kernels import attention_ws as kws  # noqa: E402
from regvggt.kernels import tuning  # noqa: E402

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"
if DEVICE == "cuda" and torch.cuda.get_device_capability()[0] != 9:
    pytest.skip("the warp-specialized kernel is for sm_90", allow_module_level=True)
if not kws._HAS_DEVICE_DESCRIPTORS or not kws._HAS_WARP_SPECIALIZE:
    pytest.skip("this Triton has no in-kernel tensor descriptors or warp-specialized loops", allow_module_level=True)

OUT_TOL = {torch.float16: (2e-3, 2e-3), torch.bfloat16: (1.6e-2, 1.6e-2)}
LSE_TOL = 1e-4


def _make(B, Sq, Sk, H, D, dtype, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, S, H, D, generator=g).to(dtype).to(DEVICE) for S in (Sq, Sk, Sk)]


def _check(q, k, v, scale):
    assert kws.supported(q, k)
    out, lse = kws.attention_ws(q, k, v, softmax_scale=scale)
    ref_out, ref_lse = attention_reference(q.double(), k.double(), v.double(), softmax_scale=scale)
    assert out.shape == q.shape and out.dtype == q.dtype and lse.dtype == torch.float32
    assert lse.shape == (q.shape[0], q.shape[2], q.shape[1])
    atol, rtol = OUT_TOL[q.dtype]
    torch.testing.assert_close(out.double(), ref_out, atol=atol, rtol=rtol)
    torch.testing.assert_close(lse.double(), ref_lse, atol=LSE_TOL, rtol=LSE_TOL)


# (B, Sq, Sk, H, D): tiles that run past a batch's rows (B > 1, lengths off the tile
# grid) must neither see the next batch's keys nor write its rows.
SHAPES = [
    (1, 37, 45, 2, 64),
    (2, 37, 45, 3, 64),   # key and query tiles cross into the next batch
    (2, 32, 32, 2, 128),  # whole tiles
    (3, 17, 5, 2, 128),   # fewer keys than a tile
    (2, 1, 70, 2, 64),    # one query row
    (1, 100, 200, 2, 128),  # many KV tiles: the pipeline's stages wrap around
]
if DEVICE == "cuda":  # the production tiles (128 rows): several query and KV tiles, partial ones
    SHAPES += [(2, 515, 777, 3, 64), (2, 515, 777, 3, 128), (1, 512, 1024, 4, 128)]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "B{}-Sq{}-Sk{}-H{}-D{}".format(*s))
@pytest.mark.parametrize("dtype", list(OUT_TOL), ids=str)
def test_matches_reference(shape, dtype):
    q, k, v = _make(*shape, dtype)
    _check(q, k, v, shape[-1] ** -0.5)


def test_negative_scale_and_strided_rows():
    """q/k/v sliced out of one packed (B, S, 3, H, D) projection: rows strided 3*H*D apart."""
    B, S, H, D = 2, 29, 2, 64
    g = torch.Generator().manual_seed(3)
    qkv = torch.randn(B, S, 3, H, D, generator=g).to(torch.bfloat16).to(DEVICE)
    q, k, v = qkv.unbind(2)
    assert q.stride(1) == 3 * H * D
    _check(q, k, v, -0.3)


def test_size_one_dims_with_any_stride():
    """A single query row per batch, its S stride arbitrary (as PyTorch allows for size-1 dims)."""
    q, k, v = _make(2, 1, 37, 2, 64, torch.float16, seed=4)
    q = q.as_strided(q.shape, (q.stride(0), 7, q.stride(2), 1))
    _check(q, k, v, 0.125)


def test_does_not_write_past_its_rows():
    """out/lse are fresh tensors: what a tile computes for rows past Sq goes nowhere."""
    q, k, v = _make(2, 19, 23, 2, 64, torch.float16, seed=5)
    out, lse = kws.attention_ws(q, k, v, softmax_scale=0.125)
    ref_out, ref_lse = attention_reference(q.double(), k.double(), v.double(), softmax_scale=0.125)
    torch.testing.assert_close(out[1].double(), ref_out[1], atol=2e-3, rtol=2e-3)
    torch.testing.assert_close(lse[1].double(), ref_lse[1], atol=1e-4, rtol=1e-4)


def test_unsupported_inputs_are_refused():
    q, k, v = _make(1, 16, 16, 2, 64, torch.bfloat16)
    f32 = [t.float() for t in (q, k, v)]
    assert not kws.supported(*f32[:2])
    assert not kws.supported(q, k, causal=True)
    assert not kws.supported(q, k, k_cache=torch.zeros(1, 2, 3, 64, dtype=q.dtype, device=q.device))
    assert kws.supported(q, k, k_cache=torch.zeros(1, 2, 0, 64, dtype=q.dtype, device=q.device))
    d32 = [t[..., :32].contiguous() for t in (q, k, v)]
    assert not kws.supported(*d32[:2])
    heads_apart = q.transpose(1, 2).contiguous().transpose(1, 2)  # (B,S,H,D) view of a (B,H,S,D) tensor
    assert not kws.supported(heads_apart, k)
    for args in (f32, d32, (heads_apart, k, v)):
        with pytest.raises(ValueError, match="attention_ws"):
            kws.attention_ws(*args, softmax_scale=0.125)


def test_attention_with_lse_takes_it_on_long_d128_grids_only():
    assert kws.long_grid is tuning.long_grid  # the routing predicate, importable from both
    assert kws.long_grid(4, 8192, 16, 8192, num_sms=132)  # 4096 query tiles: 31 waves
    assert kws.long_grid(1, 8192, 16, 4096, num_sms=132)
    assert not kws.long_grid(1, 1041, 16, 12072, num_sms=132)  # the StreamVGGT frame: split-KV kernel 1
    assert not kws.long_grid(4, 8192, 16, 1024, num_sms=132)  # too few keys for the pipeline to pay
    q, k, v = _make(1, 16, 16, 2, 128, torch.bfloat16)
    if DEVICE == "cpu":
        assert not kws.preferred(q, k, v)  # the interpreter keeps the uniform kernel


@pytest.mark.skipif(DEVICE != "cuda", reason="routing happens for GPU launches")
def test_attention_with_lse_routes_and_matches_reference():
    q, k, v = _make(1, 8192, 4096, 16, 128, torch.bfloat16, seed=6)
    assert kws.preferred(q, k, v)
    out, lse = ka.attention_with_lse(q, k, v, softmax_scale=128**-0.5)
    uniform_out, uniform_lse = ka.attention_with_lse(q, k, v, softmax_scale=128**-0.5, num_splits=1)
    ref_out, ref_lse = attention_reference(q.float(), k.float(), v.float(), softmax_scale=128**-0.5)
    torch.testing.assert_close(out.float(), ref_out, atol=1.6e-2, rtol=1.6e-2)
    torch.testing.assert_close(lse, ref_lse, atol=LSE_TOL, rtol=LSE_TOL)
    torch.testing.assert_close(out, uniform_out, atol=1.6e-2, rtol=1.6e-2)
    torch.testing.assert_close(lse, uniform_lse, atol=LSE_TOL, rtol=LSE_TOL)


@pytest.mark.skipif(DEVICE != "cuda", reason="the interpreter has no pipeline stages")
def test_more_than_two_stages_are_refused():
    q, k, v = _make(1, 64, 64, 2, 64, torch.bfloat16)
    with pytest.raises(ValueError, match="num_stages"):
        kws.attention_ws(q, k, v, softmax_scale=0.125, num_stages=3)
