"""Triton attention backward against the reference's gradients (recomputed under autograd).

CPU: the interpreter on small awkward shapes (odd lengths, a memory, GQA, padded head dims,
every mask and score option); a GPU runs the same cases in 16-bit too.
"""

import pytest
import torch

from regvggt.ops.reference import attention_backward_reference, attention_reference

from conftest import DEVICE

pytest.importorskip("triton")
from regvggt.kernels.attention_bwd import attention_backward  # noqa: E402

DTYPES = [torch.float32] + ([torch.float16, torch.bfloat16] if DEVICE.type == "cuda" else [])
TOL = {torch.float32: 2e-4, torch.float16: 1e-2, torch.bfloat16: 5e-2}


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("b,sq,sk,cache,h,hk,d", [
    (1, 7, 7, 0, 2, 2, 16), (2, 9, 13, 5, 4, 2, 40), (1, 20, 3, 17, 3, 1, 8), (1, 1, 9, 30, 2, 2, 64),
    (1, 33, 18, 0, 2, 1, 96),
])
@pytest.mark.parametrize("causal,window,softcap,alibi,with_dlse", [
    (False, (-1, -1), 0.0, False, False), (True, (-1, -1), 0.0, False, True), (False, (4, 2), 0.0, False, False),
    (False, (-1, -1), 3.0, True, True), (True, (6, -1), 2.0, True, False),
])
def test_backward_matches_reference(dtype, b, sq, sk, cache, h, hk, d, causal, window, softcap, alibi, with_dlse):
    make = lambda *s: torch.randn(*s, device=DEVICE).to(dtype)  # noqa: E731
    q, k, v = make(b, sq, h, d), make(b, sk, hk, d), make(b, sk, hk, d)
    kc, vc = (make(b, hk, cache, d), make(b, hk, cache, d)) if cache else (None, None)
    slopes = torch.rand(b, h, device=DEVICE) * 0.5 if alibi else None
    scale = d ** -0.5
    opts = dict(causal=causal, window_size=window, softcap=softcap, alibi_slopes=slopes)
    out, lse = attention_reference(q, k, v, kc, vc, scale, **opts)
    g_out = make(b, sq, h, d)
    g_lse = torch.randn(b, h, sq, device=DEVICE) if with_dlse else None
    want = attention_backward_reference(g_out, g_lse, q, k, v, kc, vc, scale, **opts)
    got = attention_backward(g_out, g_lse, q, k, v, kc, vc, out, lse, softmax_scale=scale, **opts)
    for name, x, y in zip(("dq", "dk", "dv", "dk_cache", "dv_cache"), got, want):
        if y is None:
            assert x is None
            continue
        assert x.shape == y.shape and x.dtype == y.dtype, name
        tol = TOL[dtype] * max(1.0, y.abs().max().item())
        torch.testing.assert_close(x.float(), y.float(), atol=tol, rtol=TOL[dtype], msg=name)
