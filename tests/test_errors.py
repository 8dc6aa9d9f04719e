"""Bad input gets a ValueError/TypeError that names the argument and what was received."""

import pytest
import torch

import regvggt


def _qkv(b=1, s=6, h=2, d=16, dtype=torch.float32):
    return tuple(torch.randn(b, s, h, d, dtype=dtype) for _ in range(3))


def test_rank_mismatch():
    q, k, v = _qkv()
    with pytest.raises(ValueError, match=r"q must be \(batch, seqlen, nheads, headdim\), got shape \(6, 2, 16\)"):
        regvggt.flash_attn_with_saliency(q[0], k, v)


def test_not_a_tensor():
    q, k, v = _qkv()
    with pytest.raises(TypeError, match="k must be a torch.Tensor, got list"):
        regvggt.flash_attn_with_saliency(q, [1, 2], v)


def test_shape_mismatch_between_q_and_k():
    q, _, _ = _qkv(h=2)
    _, k, v = _qkv(h=4)
    with pytest.raises(ValueError, match=r"k must be \(batch=1, seqlen_k, nheads_k, headdim=16\) with nheads_k dividing nheads=2.*got \(1, 6, 4, 16\)"):
        regvggt.flash_attn_with_saliency(q, k, v)


def test_k_v_shape_mismatch():
    q, k, _ = _qkv()
    v = torch.randn(1, 5, 2, 16)
    with pytest.raises(ValueError, match=r"k and v must have one shape"):
        regvggt.flash_attn_with_saliency(q, k, v)


def test_unsupported_headdim():
    """The Triton kernels take head dims that are multiples of 8 up to 256; a call naming that backend says why not."""
    q, k, v = _qkv(d=12)
    with pytest.raises(RuntimeError, match="backend 'triton' is unavailable.*head dim 12 unsupported"):
        regvggt.flash_attn_with_saliency(q, k, v, backend="triton")


def test_any_headdim_on_the_reference():
    q, k, v = _qkv(d=48)
    out = regvggt.flash_attn_with_saliency(q, k, v, backend="reference")
    torch.testing.assert_close(out, regvggt.reference.attention_reference(q, k, v)[0])


def test_dtype_mismatch():
    q, k, v = _qkv()
    with pytest.raises(TypeError, match="v has dtype torch.float16 but q has torch.float32"):
        regvggt.flash_attn_with_saliency(q, k, v.half())


def test_unsupported_dtype():
    q, k, v = (t.to(torch.int32) for t in _qkv())
    with pytest.raises(TypeError, match="q has dtype torch.int32"):
        regvggt.flash_attn_with_saliency(q, k, v)


def test_different_devices():
    q, k, v = _qkv()
    with pytest.raises(ValueError, match="k is on meta but q is on cpu"):
        regvggt.flash_attn_with_saliency(q, k.to("meta"), v)


def test_cache_errors():
    q, k, v = _qkv()
    kc = torch.randn(1, 2, 4, 16)
    with pytest.raises(ValueError, match="v_cache is None"):
        regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc)
    with pytest.raises(ValueError, match=r"k_cache must be \(batch=1, nheads_k=2, length, headdim=16\) in cache_layout='bhld'.*got shape \(1, 3, 4, 16\)"):
        regvggt.flash_attn_with_saliency(q, k, v, k_cache=torch.randn(1, 3, 4, 16), v_cache=kc)
    with pytest.raises(TypeError, match="v_cache has dtype torch.float16 but k has torch.float32"):
        regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=kc.half())
    with pytest.raises(ValueError, match="k_cache and v_cache must have one shape"):
        regvggt.flash_attn_with_saliency(q, k, v, k_cache=kc, v_cache=torch.randn(1, 2, 5, 16))


def test_query_index_errors():
    q, k, v = _qkv()
    with pytest.raises(ValueError, match=r"saliency_queries must index rows of q in \[0, 6\), got values in \[0, 6\]"):
        regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=torch.tensor([0, 6]))
    with pytest.raises(ValueError, match=r"got values in \[-1, 2\]"):
        regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=[-1, 2])
    with pytest.raises(TypeError, match="saliency_queries must hold integers, got dtype torch.float32"):
        regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match="non-empty 1-D"):
        regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="saliency_queries needs plain attention.*got causal"):
        regvggt.flash_attn_with_saliency(q, k, v, causal=True, saliency_queries=[0])
    with pytest.raises(ValueError, match="got window, softcap"):
        regvggt.flash_attn_with_saliency(q, k, v, window_size=(2, 2), softcap=5.0, saliency_queries=[0])


def test_dropout_rejected():
    q, k, v = _qkv()
    with pytest.raises(ValueError, match="dropout_p must be 0.0"):
        regvggt.flash_attn_with_saliency(q, k, v, dropout_p=0.1)


def _arena_and_lse(h=2, d=16, dtype=torch.float32):
    q, k, v = _qkv(h=h, d=d, dtype=dtype)
    arena = regvggt.KVArena(1, h, d, dtype=dtype)
    arena.append(k, v)
    lse = regvggt.flash_attn_with_saliency(q, k, v, k_cache=arena.k, v_cache=arena.v, return_lse=True).lse
    return arena, q, k, v, lse


def test_topk_out_of_range():
    arena, q, k, v, lse = _arena_and_lse()
    with pytest.raises(ValueError, match=r"topk must be in \[1, seqlen_k=6\], got 0"):
        arena.regulate(q, k, v, lse, topk=0)
    with pytest.raises(ValueError, match=r"topk must be in \[1, seqlen_k=6\], got 7"):
        arena.regulate(q, k, v, lse, topk=7)
    with pytest.raises(TypeError, match="topk must be an int, got float"):
        arena.regulate(q, k, v, lse, topk=2.0)
    assert len(arena) == 6  # nothing appended by a rejected call


def test_arena_of_another_shape_dtype_device():
    q, k, v = _qkv()
    with pytest.raises(ValueError, match=r"k must be \(batch=1, seqlen, nheads=4, headdim=16\) for this arena"):
        regvggt.KVArena(1, 4, 16).append(k, v)
    with pytest.raises(ValueError, match=r"nheads=2, headdim=32\) for this arena"):
        regvggt.KVArena(1, 2, 32).append(k, v)
    with pytest.raises(TypeError, match="k has dtype torch.float32 but the arena holds torch.bfloat16"):
        regvggt.KVArena(1, 2, 16, dtype=torch.bfloat16).append(k, v)
    with pytest.raises(ValueError, match="k is on cpu but the arena is on meta"):
        regvggt.KVArena(1, 2, 16, device="meta").append(k, v)
    arena, q, k, v, lse = _arena_and_lse()
    with pytest.raises(TypeError, match="k has dtype torch.float16 but the arena holds torch.float32"):
        arena.regulate(q.half(), k.half(), v.half(), lse, topk=2)


def test_lse_shape_checked():
    arena, q, k, v, lse = _arena_and_lse()
    with pytest.raises(ValueError, match=r"lse must be \(batch=1, nheads=2, seqlen_q=6\)"):
        arena.regulate(q, k, v, lse[:, :, :3], topk=2)


def test_arena_constructor_errors():
    with pytest.raises(ValueError, match="nheads must be >= 1, got 0"):
        regvggt.KVArena(1, 0, 16)
    with pytest.raises(TypeError, match="headdim must be an int, got float"):
        regvggt.KVArena(1, 2, 16.0)
    with pytest.raises(TypeError, match="dtype must be a torch.dtype"):
        regvggt.KVArena(1, 2, 16, dtype="float32")
    with pytest.raises(TypeError, match="arena must be a KVArena"):
        q, k, v = _qkv()
        regvggt.regulated_attention(q, k, v, arena=None)


def test_grid_query_index_errors():
    with pytest.raises(ValueError, match="stride must be >= 1, got 0"):
        regvggt.grid_query_index(4, 4, stride=0)
    with pytest.raises(TypeError, match="h must be an int"):
        regvggt.grid_query_index(4.0, 4)


def test_query_index_checked_under_inference_mode():
    q, k, v = _qkv()
    with torch.inference_mode():
        idx = torch.tensor([0, 5])
        res = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=idx)
        assert res.saliency.shape == (1, 2, 6)
        with pytest.raises(ValueError, match=r"got values in \[0, 6\]"):
            regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=torch.tensor([0, 6]))
