"""Public API: flash_attn_with_saliency, grid_query_index, regulated_attention, dispatch."""

import pytest
import torch

import regvggt
from regvggt import settings
from regvggt.ops import reference
from regvggt.ops.dispatch import select_backend

from helpers import OUT_TOL, STAT_TOL, backends_to_test, qkv, separated_qkv

DTYPES = [torch.float32, torch.float16, torch.bfloat16]


@pytest.mark.parametrize("dtype", DTYPES)
def test_attention_with_cache_matches_reference(device, dtype):
    q, k, v, kc, vc = qkv(2, 13, 11, 2, 32, dtype, device, cache_len=17)
    want_out, want_lse = reference.attention_reference(q, k, v, kc, vc)
    idx = torch.tensor([0, 4, 7, 12])
    want_sal = reference.saliency_reference(q, k, want_lse, idx)
    for name in backends_to_test(device, dtype):
        res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, saliency_queries=idx,
                                               return_lse=True, backend=name)
        assert isinstance(res, regvggt.AttentionResult)
        assert res.out.dtype == dtype and res.lse.dtype == torch.float32 and res.saliency.dtype == torch.float32
        assert res.lse.shape == (2, 2, 13) and res.saliency.shape == (2, 2, 11)
        torch.testing.assert_close(res.out, want_out, **OUT_TOL[dtype], msg=name)
        torch.testing.assert_close(res.lse, want_lse, **STAT_TOL[dtype], msg=name)
        torch.testing.assert_close(res.saliency, want_sal, **STAT_TOL[dtype], msg=name)


def test_bare_tensor_and_unrequested_fields(device):
    q, k, v = qkv(1, 5, 5, 2, 16, torch.float32, device)
    out = regvggt.flash_attn_with_saliency(q, k, v)
    assert isinstance(out, torch.Tensor) and out.shape == q.shape
    res = regvggt.flash_attn_with_saliency(q, k, v, return_lse=True)
    assert res.saliency is None and res.lse is not None
    res = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=[0, 2])
    assert res.lse is None and res.saliency.shape == (1, 2, 5)
    import numpy as np

    res_np = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=np.array([0, 2]))
    torch.testing.assert_close(res_np.saliency, res.saliency)


def test_float64_runs_on_the_reference(device):
    q, k, v = qkv(1, 6, 6, 2, 16, torch.float64, device)
    res = regvggt.flash_attn_with_saliency(q, k, v, return_lse=True)
    want_out, want_lse = reference.attention_reference(q, k, v)
    torch.testing.assert_close(res.out, want_out)
    torch.testing.assert_close(res.lse, want_lse)


def test_softmax_scale_and_causal(device):
    q, k, v, kc, vc = qkv(1, 9, 7, 2, 64, torch.float32, device, cache_len=3)
    for name in backends_to_test(device, torch.float32):
        res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=vc, softmax_scale=0.3, causal=True, return_lse=True,
                                               backend=name)
        want_out, want_lse = reference.attention_reference(q, k, v, kc, vc, softmax_scale=0.3, causal=True)
        torch.testing.assert_close(res.out, want_out, **OUT_TOL[torch.float32])
        torch.testing.assert_close(res.lse, want_lse, **STAT_TOL[torch.float32])


def test_non_contiguous_inputs(device):
    qkv_packed = torch.randn(1, 10, 3, 2, 32, device=device)  # (B, S, 3, H, D) as a fused projection gives
    q, k, v = qkv_packed.unbind(2)
    cache = torch.randn(1, 2, 20, 32, device=device)[:, :, 3:15]  # a strided arena-like view
    for name in backends_to_test(device, torch.float32):
        out = regvggt.flash_attn_with_saliency(q, k, v, k_cache=cache, v_cache=cache, backend=name)
        want, _ = reference.attention_reference(q, k, v, cache, cache)
        torch.testing.assert_close(out, want, **OUT_TOL[torch.float32])


def test_grid_query_index():
    idx = regvggt.grid_query_index(3, 5)
    assert idx.dtype == torch.long
    # rows 0 and 2, columns 0, 2, 4 of a 3x5 grid after 5 special tokens
    assert idx.tolist() == [5, 7, 9, 15, 17, 19]
    assert regvggt.grid_query_index(28, 37).numel() == 14 * 19
    assert regvggt.grid_query_index(4, 4, stride=1, offset=0).tolist() == list(range(16))
    assert regvggt.grid_query_index(7, 7, stride=3, offset=0).tolist() == [0, 3, 6, 21, 24, 27, 42, 45, 48]


def test_select_backend_env(monkeypatch):
    """$REGVGGT_BACKEND is read once (settings.reload() re-reads it), never on the call path."""
    cpu = torch.device("cpu")

    def use(value):
        if value is None:
            monkeypatch.delenv("REGVGGT_BACKEND", raising=False)
        else:
            monkeypatch.setenv("REGVGGT_BACKEND", value)
        settings.reload()

    try:
        use("reference")
        assert select_backend(cpu, torch.float32).name == "reference"
        use("bogus")
        with pytest.raises(ValueError, match="bogus"):
            select_backend(cpu, torch.float32)
        use("triton")
        with pytest.raises(RuntimeError, match="float64"):
            select_backend(cpu, torch.float64)
        with pytest.raises(RuntimeError, match="head dim 264"):
            select_backend(cpu, torch.float32, headdim=264)
        use(None)
        assert select_backend(cpu, torch.float64).name in ("cuda", "reference")
    finally:
        monkeypatch.undo()
        settings.reload()


def test_info_lists_every_backend(capsys):
    from regvggt import info

    assert info.main() == 0
    text = capsys.readouterr().out
    for name in ("reference", "triton", "cuda", "selected"):
        assert name in text


def test_regulated_attention_first_frame_is_the_anchor(device):
    q, k, v = qkv(1, 12, 12, 2, 16, torch.float32, device)
    arena = regvggt.KVArena(1, 2, 16, dtype=torch.float32, device=device)
    out = regvggt.regulated_attention(q, k, v, arena, topk=3)
    torch.testing.assert_close(out, reference.attention_reference(q, k, v)[0], **OUT_TOL[torch.float32])
    assert len(arena) == 12
    torch.testing.assert_close(arena.k, k.transpose(1, 2))


@pytest.mark.parametrize("head_specific", [True, False])
def test_regulate_picks_the_reference_topk(device, head_specific):
    q, k, v = separated_qkv(2, 21, 21, 3, 32, torch.float32, device, salient=6)
    kc, vc = torch.randn(2, 3, 9, 32, device=device), torch.randn(2, 3, 9, 32, device=device)
    idx = regvggt.grid_query_index(4, 4, offset=5)
    _, lse = reference.attention_reference(q, k, v, kc, vc)
    sal = reference.saliency_reference(q, k, lse, idx)
    if not head_specific:
        sal = sal.mean(1, keepdim=True).expand_as(sal)
    want = reference.topk_reference(sal, 4)
    for name in backends_to_test(device, torch.float32):
        arena = regvggt.KVArena(2, 3, 32, dtype=torch.float32, device=device)
        arena.append(kc.transpose(1, 2), vc.transpose(1, 2))
        chosen = arena.regulate(q, k, v, lse, saliency_queries=idx, topk=4, head_specific=head_specific,
                                backend=name)
        assert torch.equal(chosen, want), name
        assert len(arena) == 13
        gathered = k.transpose(1, 2).gather(2, want[..., None].expand(-1, -1, -1, 32))
        assert torch.equal(arena.k[:, :, 9:], gathered) and torch.equal(arena.k[:, :, :9], kc)
