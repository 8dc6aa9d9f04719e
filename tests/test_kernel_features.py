"""Kernels 1 and 2 beyond the StreamVGGT shapes: GQA / MQA, head dims padded inside the
kernels (8 to 256, multiples of 8), windows, softcap and ALiBi, against the reference.

CPU: the Triton interpreter on small awkward shapes; a GPU runs them in 16-bit too.
"""

import pytest
import torch

from regvggt.ops import reference

from conftest import DEVICE

pytest.importorskip("triton")
from regvggt.kernels.attention import attention_with_lse  # noqa: E402
from regvggt.kernels.regulate import regulate, saliency  # noqa: E402

DTYPES = [torch.float32] + ([torch.float16, torch.bfloat16] if DEVICE.type == "cuda" else [])
OUT_TOL = {torch.float32: 2e-5, torch.float16: 2e-3, torch.bfloat16: 1.6e-2}


def _make(*shape, dtype):
    return torch.randn(*shape, device=DEVICE).to(dtype)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("sq,sk,cache,h,hk,d", [
    (7, 7, 0, 4, 2, 8), (9, 13, 5, 6, 1, 40), (1, 9, 30, 4, 2, 48), (1, 5, 0, 2, 1, 256), (20, 3, 17, 3, 3, 96),
    (33, 18, 11, 2, 1, 256),
])
@pytest.mark.parametrize("causal,window,softcap,alibi", [
    (False, (-1, -1), 0.0, False), (True, (-1, -1), 0.0, False), (False, (4, 2), 0.0, False),
    (False, (-1, 3), 0.0, False), (False, (-1, -1), 2.5, True), (True, (6, -1), 1.5, True),
])
def test_attention_features(dtype, sq, sk, cache, h, hk, d, causal, window, softcap, alibi):
    q, k, v = _make(2, sq, h, d, dtype=dtype), _make(2, sk, hk, d, dtype=dtype), _make(2, sk, hk, d, dtype=dtype)
    kc, vc = (_make(2, hk, cache, d, dtype=dtype), _make(2, hk, cache, d, dtype=dtype)) if cache else (None, None)
    slopes = torch.rand(2, h, device=DEVICE) * 0.5 if alibi else None
    scale = d ** -0.5
    opts = dict(causal=causal, window_size=window, softcap=softcap, alibi_slopes=slopes)
    out, lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=scale, **opts)
    want_out, want_lse = reference.attention_reference(q, k, v, kc, vc, scale, **opts)
    tol = OUT_TOL[dtype]
    torch.testing.assert_close(out.float(), want_out.float(), atol=tol, rtol=tol)
    finite = torch.isfinite(want_lse)
    assert torch.equal(finite, torch.isfinite(lse))  # a query whose window holds no key has lse = -inf
    torch.testing.assert_close(lse[finite], want_lse[finite], atol=2e-4, rtol=2e-4)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("sq,sk,h,hk,d,topk", [(12, 11, 4, 2, 8, 3), (9, 21, 6, 1, 40, 5), (10, 17, 2, 2, 256, 4),
                                                (6, 9, 4, 4, 72, 2)])
def test_regulate_gqa_and_padded_head_dims(dtype, sq, sk, h, hk, d, topk):
    q, k, v = _make(1, sq, h, d, dtype=dtype), _make(1, sk, hk, d, dtype=dtype), _make(1, sk, hk, d, dtype=dtype)
    _, lse = reference.attention_reference(q, k, v)
    idx = torch.arange(0, sq, 2, device=DEVICE)
    scale = d ** -0.5
    want_sal = reference.saliency_reference(q, k, lse, idx, scale)
    sal = saliency(q, k, lse, idx, softmax_scale=scale)
    assert sal.shape == (1, hk, sk)
    torch.testing.assert_close(sal, want_sal.float(), atol=2e-4, rtol=2e-4)
    arena_k, arena_v = (torch.zeros(1, hk, topk + 3, d, device=DEVICE, dtype=dtype) for _ in range(2))
    chosen = regulate(q, k, v, lse, idx, topk, arena_k, arena_v, 3, softmax_scale=scale)
    want = reference.topk_reference(sal, topk)  # the kernel's own saliency decides exact ties
    assert torch.equal(chosen, want)
    ref_k, ref_v = torch.zeros_like(arena_k), torch.zeros_like(arena_v)
    reference.gather_append_reference(k, v, want, ref_k, ref_v, 3)
    assert torch.equal(arena_k, ref_k) and torch.equal(arena_v, ref_v)
