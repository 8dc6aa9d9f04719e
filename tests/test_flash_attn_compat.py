"""``flash_attn_with_saliency`` as a drop-in for flash-attn's ``flash_attn_func``.

The reference here is written the way flash-attn's own tests write theirs
(``attention_ref``: einsum over repeated K/V heads, masks from their formulas,
softcap and ALiBi bias), independently of ``regvggt.ops.reference``. The seqlen
pairs are those of flash-attn's ``test_flash_attn_output`` and
``test_flash_attn_kvcache``; the criterion is theirs: our error against a
float32 reference is at most twice PyTorch's own error in the input dtype plus a
small slack. The CPU runs a subset (the Triton interpreter only in float32);
a GPU runs every pair.
"""

import math

import pytest
import torch

import regvggt
from helpers import backends_to_test

from conftest import DEVICE

GPU = DEVICE.type == "cuda"
SEQLENS = [(113, 203), (128, 217), (113, 211), (108, 256), (256, 512), (512, 256), (1024, 1024), (1023, 1024),
           (1024, 1023), (2048, 2048)]
KVCACHE_SEQLENS = [(1, 128), (1, 339), (3, 1024), (64, 800), (64, 256), (3, 799), (64, 2048), (16, 20000),
                   (128, 128)]
CPU_SEQLENS = [(5, 9), (17, 13), (33, 40)]
DTYPES = [torch.float16, torch.bfloat16] if GPU else [torch.float32, torch.bfloat16]


def _window_mask(seqlen_q, seqlen_k, window_size, device):
    """flash-attn's construct_local_mask: True where the key is hidden."""
    row = torch.arange(seqlen_q, device=device)[:, None]
    col = torch.arange(seqlen_k, device=device)
    if window_size[0] < 0:
        return col > row + seqlen_k - seqlen_q + window_size[1]
    right = torch.clamp(row + seqlen_k - seqlen_q + window_size[1], max=seqlen_k) if window_size[1] >= 0 else seqlen_k
    return (col > right) | (col < row + seqlen_k - seqlen_q - window_size[0])


def attention_ref(q, k, v, causal=False, window_size=(-1, -1), softcap=0.0, alibi_slopes=None, upcast=True,
                  scale=None):
    """flash-attn's test reference: q (B,Sq,H,D), k/v (B,Sk,Hk,D) -> out (B,Sq,H,D) in q's dtype."""
    dtype = q.dtype
    if upcast:
        q, k, v = q.float(), k.float(), v.float()
    sq, sk, h = q.shape[1], k.shape[1], q.shape[2]
    k = k.repeat_interleave(h // k.shape[2], dim=2)
    v = v.repeat_interleave(h // v.shape[2], dim=2)
    scale = 1.0 / math.sqrt(q.shape[-1]) if scale is None else scale
    scores = torch.einsum("bthd,bshd->bhts", q * scale, k)
    if softcap > 0:
        scores = torch.tanh(scores / softcap) * softcap
    if alibi_slopes is not None:
        row = torch.arange(sq, device=q.device)[:, None]
        col = torch.arange(sk, device=q.device)[None, :]
        slopes = alibi_slopes.reshape(-1 if alibi_slopes.dim() == 2 else 1, h, 1, 1)
        scores = scores + (-slopes * (row + sk - sq - col).abs()).to(scores.dtype)
    if causal:
        window_size = (window_size[0], 0)
    if window_size != (-1, -1):
        scores = scores.masked_fill(_window_mask(sq, sk, window_size, q.device), float("-inf"))
    attn = torch.softmax(scores, dim=-1).nan_to_num(0.0)
    return torch.einsum("bhts,bshd->bthd", attn, v).to(dtype)


def _inputs(b, sq, sk, h, hk, d, dtype, requires_grad=False):
    make = lambda *s: torch.randn(*s, device=DEVICE, dtype=dtype).requires_grad_(requires_grad)  # noqa: E731
    return make(b, sq, h, d), make(b, sk, hk, d), make(b, sk, hk, d)


def _check(out, out_ref, out_pt, slack=1e-5):
    err, pt_err = (out - out_ref).abs().max().item(), (out_pt - out_ref).abs().max().item()
    assert err <= 2 * pt_err + slack, f"max error {err:.3e} > 2 x PyTorch's {pt_err:.3e} + {slack}"


def _backends(dtype, feature_free=True):
    names = backends_to_test(DEVICE, dtype)
    if not feature_free:  # the Triton backend refuses what its kernels lack; the call says so (test_errors)
        names = [n for n in names if not regvggt.ops.dispatch.BACKENDS[n].not_supported_reasons(
            DEVICE, dtype, None, ("gqa", "window", "softcap", "alibi"))]
    return names


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seqlen_q,seqlen_k", SEQLENS if GPU else CPU_SEQLENS)
@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("d", [64] if not GPU else [32, 64, 128])
def test_flash_attn_output(dtype, seqlen_q, seqlen_k, causal, d):
    q, k, v = _inputs(2, seqlen_q, seqlen_k, 4, 4, d, dtype)
    out_ref = attention_ref(q, k, v, causal=causal)
    out_pt = attention_ref(q, k, v, causal=causal, upcast=False)
    for name in _backends(dtype):
        _check(regvggt.flash_attn_with_saliency(q, k, v, 0.0, None, causal, backend=name), out_ref, out_pt)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("mha_type", ["mha", "gqa", "mqa"])
@pytest.mark.parametrize("d", [8, 40, 48, 80, 96, 256] if GPU else [8, 40, 256])
@pytest.mark.parametrize("local,softcap,alibi", [(False, 0.0, False), (True, 0.0, False), (False, 5.0, False),
                                                  (False, 0.0, True), (True, 5.0, True)])
@pytest.mark.parametrize("causal", [False, True])
def test_flash_attn_features(dtype, mha_type, d, local, softcap, alibi, causal):
    h, hk = 6, {"mha": 6, "gqa": 2, "mqa": 1}[mha_type]
    sq, sk = (113, 203) if GPU else (9, 14)
    q, k, v = _inputs(2, sq, sk, h, hk, d, dtype)
    window = tuple(torch.randint(0, sk, (2,)).tolist()) if local else (-1, -1)
    slopes = torch.rand(2, h, device=DEVICE) * 0.3 if alibi else None
    args = dict(causal=causal, window_size=window, softcap=softcap, alibi_slopes=slopes)
    out_ref, out_pt = attention_ref(q, k, v, **args), attention_ref(q, k, v, upcast=False, **args)
    for name in _backends(dtype, feature_free=False):
        out = regvggt.flash_attn_with_saliency(q, k, v, 0.0, None, causal, window, softcap, slopes, backend=name)
        _check(out, out_ref, out_pt)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("mha_type", ["mha", "gqa"])
@pytest.mark.parametrize("local,softcap,alibi,causal", [(False, 0.0, False, False), (False, 0.0, False, True),
                                                         (True, 3.0, True, False)])
def test_flash_attn_backward(dtype, mha_type, local, softcap, alibi, causal):
    """Gradients of q, k, v against autograd through the float32 reference (flash-attn's criterion)."""
    h, hk = 4, {"mha": 4, "gqa": 2}[mha_type]
    sq, sk = (113, 211) if GPU else (7, 12)
    q, k, v = _inputs(2, sq, sk, h, hk, 48, dtype, requires_grad=True)
    window = (3, 2) if local else (-1, -1)
    slopes = torch.rand(h, device=DEVICE) * 0.3 if alibi else None
    args = dict(causal=causal, window_size=window, softcap=softcap, alibi_slopes=slopes)
    g = torch.randn(2, sq, h, 48, device=DEVICE, dtype=dtype)
    want = torch.autograd.grad(attention_ref(q, k, v, **args), (q, k, v), g)
    pt = torch.autograd.grad(attention_ref(q, k, v, upcast=False, **args), (q, k, v), g)
    for name in _backends(dtype, feature_free=False):
        out = regvggt.flash_attn_with_saliency(q, k, v, 0.0, None, causal, window, softcap, slopes, backend=name)
        for got, ref, low in zip(torch.autograd.grad(out, (q, k, v), g), want, pt):
            _check(got, ref, low, slack=1e-4)


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("seqlen_q,seqlen_k", KVCACHE_SEQLENS if GPU else [(1, 7), (3, 20), (8, 8)])
@pytest.mark.parametrize("causal", [False, True])
@pytest.mark.parametrize("mha_type", ["mha", "gqa"])
def test_flash_attn_kvcache(dtype, seqlen_q, seqlen_k, causal, mha_type):
    """A memory in flash-attn's (B, L, Hk, D) layout, attended as [cache ; new keys] (its k=/v= append)."""
    h, hk, d, new = 6, {"mha": 6, "gqa": 2}[mha_type], 64, min(seqlen_q, 5)
    q, k, v = _inputs(2, seqlen_q, new, h, hk, d, dtype)
    k_cache, v_cache = (torch.randn(2, seqlen_k, hk, d, device=DEVICE, dtype=dtype) for _ in range(2))
    k_all, v_all = torch.cat([k_cache, k], 1), torch.cat([v_cache, v], 1)
    out_ref = attention_ref(q, k_all, v_all, causal=causal)
    out_pt = attention_ref(q, k_all, v_all, causal=causal, upcast=False)
    for name in _backends(dtype, feature_free=mha_type == "mha"):
        out = regvggt.flash_attn_with_saliency(q, k, v, causal=causal, k_cache=k_cache, v_cache=v_cache,
                                               cache_layout="blhd", backend=name)
        _check(out, out_ref, out_pt)
        # the same memory in the arena's (B, Hk, L, D) layout gives the same result
        same = regvggt.flash_attn_with_saliency(q, k, v, causal=causal, k_cache=k_cache.transpose(1, 2).contiguous(),
                                                v_cache=v_cache.transpose(1, 2).contiguous(), backend=name)
        torch.testing.assert_close(same, out, atol=0, rtol=0)


def test_positional_arguments_follow_flash_attn_func():
    q, k, v = _inputs(1, 6, 6, 2, 2, 16, torch.float32)
    scale = 0.3
    got = regvggt.flash_attn_with_saliency(q, k, v, 0.0, scale, True, backend="reference")
    torch.testing.assert_close(got, attention_ref(q, k, v, causal=True, scale=scale), atol=2e-6, rtol=2e-6)
    out, lse, probs = regvggt.flash_attn_with_saliency(q, k, v, 0.0, scale, True, (-1, -1), 0.0, None, False, True,
                                                       backend="reference")
    assert probs is None and lse.shape == (1, 2, 6) and lse.dtype == torch.float32
    torch.testing.assert_close(out, got)
    with pytest.raises(TypeError):  # ours are keyword-only
        regvggt.flash_attn_with_saliency(q, k, v, 0.0, scale, True, (-1, -1), 0.0, None, False, True, k)


def test_blhd_memory_whose_length_equals_nheads_is_read_in_its_layout():
    """A (B, L, Hk, D) memory with L == Hk used to pass as (B, Hk, L, D); the layout keyword decides."""
    q, k, v = _inputs(1, 4, 3, 2, 2, 16, torch.float64)
    kc, vc = (torch.randn(1, 2, 2, 16, dtype=torch.float64, device=DEVICE) for _ in range(2))  # L = 2 = Hk
    out = regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, cache_layout="blhd", backend="reference")
    torch.testing.assert_close(out, attention_ref(q, torch.cat([kc, k], 1), torch.cat([vc, v], 1)))
    with pytest.raises(ValueError, match="cache_layout must be 'bhld' or 'blhd'"):
        regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, cache_layout="BLHD")


def test_gradients_reach_the_memory():
    q, k, v = _inputs(1, 5, 4, 4, 2, 16, torch.float64, requires_grad=True)
    kc, vc = (torch.randn(1, 2, 3, 16, dtype=torch.float64, device=DEVICE, requires_grad=True) for _ in range(2))
    res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, return_lse=True, backend="reference")
    loss = res.out.square().sum() + res.lse.sum()
    grads = torch.autograd.grad(loss, (q, k, v, kc, vc))
    k_all = torch.cat([kc.transpose(1, 2), k], 1)
    v_all = torch.cat([vc.transpose(1, 2), v], 1)
    kr, vr = k_all.repeat_interleave(2, 2), v_all.repeat_interleave(2, 2)
    s = torch.einsum("bthd,bshd->bhts", q / 4.0, kr)
    out = torch.einsum("bhts,bshd->bthd", s.softmax(-1), vr)
    want = torch.autograd.grad(out.square().sum() + s.logsumexp(-1).sum(), (q, k, v, kc, vc))
    for got, ref in zip(grads, want):
        torch.testing.assert_close(got, ref)


def test_gqa_saliency_sums_each_kv_heads_query_group():
    q, k, v = _inputs(1, 8, 8, 4, 2, 16, torch.float64)
    res = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=[0, 3, 5], return_lse=True, backend="reference")
    assert res.saliency.shape == (1, 2, 8)
    probs = torch.einsum("bthd,bshd->bhts", q / 4.0, k.repeat_interleave(2, 2)).softmax(-1)[:, :, [0, 3, 5]]
    torch.testing.assert_close(res.saliency, probs.sum(2).reshape(1, 2, 2, 8).sum(2))


def test_opcheck_with_autograd():
    q, k, v = _inputs(1, 5, 7, 4, 2, 8, torch.float64, requires_grad=True)
    kc, vc = (torch.randn(1, 2, 3, 8, dtype=torch.float64, device=DEVICE, requires_grad=True) for _ in range(2))
    slopes = torch.rand(4, device=DEVICE)
    op = torch.ops.regvggt.attention_lse.default
    checks = ("test_schema", "test_autograd_registration", "test_faketensor")  # the AOT-dispatch checks take ~20 s
    torch.library.opcheck(op, (q, k, v, kc, vc, 0.3, True, 2, -1, 4.0, slopes, "reference"), test_utils=checks)
    torch.library.opcheck(op, (q, k, v, None, None, 0.3, False, -1, -1, 0.0, None, "reference"), test_utils=checks)


def test_backward_through_the_triton_backend():
    """The public call's autograd on the Triton backend runs the backward kernel."""
    if regvggt.ops.dispatch.BACKENDS["triton"].not_supported_reasons(DEVICE, torch.float32, 16, ("causal",)):
        pytest.skip("triton backend unavailable")
    q, k, v = _inputs(1, 9, 6, 2, 2, 16, torch.float32, requires_grad=True)
    kc, vc = (torch.randn(1, 2, 5, 16, device=DEVICE, requires_grad=True) for _ in range(2))
    res = regvggt.flash_attn_with_saliency(q, k, v, causal=True, k_cache=kc, v_cache=vc, return_lse=True,
                                           backend="triton")
    g = torch.randn_like(res.out)
    got = torch.autograd.grad((res.out * g).sum() + res.lse.sum(), (q, k, v, kc, vc))
    ref = regvggt.flash_attn_with_saliency(q, k, v, causal=True, k_cache=kc, v_cache=vc, return_lse=True,
                                           backend="reference")
    want = torch.autograd.grad((ref.out * g).sum() + ref.lse.sum(), (q, k, v, kc, vc))
    for x, y in zip(got, want):
        torch.testing.assert_close(x, y, atol=2e-4, rtol=2e-4)
