"""``arena_attention``: the frame over [arena ; frame] as the API computes it, one plan while the arena grows.

On a machine without CUDA the Triton kernels run under TRITON_INTERPRET=1 on CPU tensors.
"""

import pytest
import torch

import regvggt
from regvggt.memory import attention as module
from regvggt.memory.attention import arena_attention
from regvggt.ops.reference import attention_reference

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"


def randn(*shape, dtype):
    return torch.randn(*shape, device=DEVICE).to(dtype)


@pytest.mark.parametrize("seqlen_q", [1, 19], ids=["one query", "a frame"])
@pytest.mark.parametrize("kv_heads", [4, 2], ids=["mha", "gqa"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_arena_attention_is_the_api_call_over_the_arena_as_it_grows(seqlen_q, kv_heads, dtype):
    torch.manual_seed(0)
    arena = regvggt.KVArena(2, kv_heads, 16, dtype=dtype, device=DEVICE)
    plans = len(module._PLANS)
    for step in range(5):
        q = randn(2, seqlen_q, 4, 16, dtype=dtype)
        k, v = randn(2, seqlen_q, kv_heads, 16, dtype=dtype), randn(2, seqlen_q, kv_heads, 16, dtype=dtype)
        out, lse = arena_attention(q, k, v, arena, return_lse=True)
        want = regvggt.flash_attn_with_saliency(q, k, v, k_cache=arena.k, v_cache=arena.v, return_lse=True)
        torch.testing.assert_close(out, want.out, rtol=0, atol=0)  # the same kernels on the same inputs
        torch.testing.assert_close(lse, want.lse, rtol=0, atol=0)
        assert torch.equal(arena_attention(q, k, v, arena), out)
        if dtype == torch.float32:  # and the reference's values
            ref, ref_lse = attention_reference(*(t.double() for t in (q, k, v, arena.k, arena.v)))
            torch.testing.assert_close(out, ref.float(), rtol=1e-4, atol=1e-5)
            torch.testing.assert_close(lse, ref_lse.float(), rtol=1e-4, atol=1e-5)
        arena.append(k, v)  # the memory grows between calls, as a stream's does
    assert len(module._PLANS) == plans + 1  # one plan for the stream's every length


def test_arena_attention_keeps_nan_in_and_rejects_what_does_not_fit():
    arena = regvggt.KVArena(1, 2, 16, device=DEVICE)
    k, v = torch.randn(1, 3, 2, 16, device=DEVICE), torch.randn(1, 3, 2, 16, device=DEVICE)
    arena.append(k, v)
    q = torch.randn(1, 3, 2, 16, device=DEVICE)
    q[0, 1, 0, 0] = float("nan")
    out = arena_attention(q, k, v, arena)
    assert out[0, 1, 0].isnan().all() and not out[0, 0].isnan().any() and not out[0, 1, 1].isnan().any()
    with pytest.raises(TypeError, match="KVArena"):
        arena_attention(q, k, v, object())
    with pytest.raises(ValueError, match="for this arena"):
        arena_attention(q, k, v, regvggt.KVArena(1, 4, 16, device=DEVICE))  # heads the arena does not hold
