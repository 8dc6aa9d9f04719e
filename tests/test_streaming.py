"""Stream T frames through regulated_attention and compare with a reference loop."""

import pytest
import torch

import regvggt
from regvggt.ops import reference

from helpers import OUT_TOL, backends_to_test, separated_qkv


def _reference_stream(frames, idx, topk):
    """Plain-PyTorch RegVGGT memory: anchor = frame 1, then top-k per head per frame."""
    mem_k = mem_v = None
    outs = []
    for q, k, v in frames:
        if mem_k is None:
            out, _ = reference.attention_reference(q, k, v)
            mem_k, mem_v = k.transpose(1, 2).clone(), v.transpose(1, 2).clone()
        else:
            out, lse = reference.attention_reference(q, k, v, mem_k, mem_v)
            chosen = reference.topk_reference(reference.saliency_reference(q, k, lse, idx), topk)
            g = chosen[..., None].expand(-1, -1, -1, k.shape[-1])
            mem_k = torch.cat([mem_k, k.transpose(1, 2).gather(2, g)], 2)
            mem_v = torch.cat([mem_v, v.transpose(1, 2).gather(2, g)], 2)
        outs.append(out)
    return outs, mem_k, mem_v


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_multi_frame_stream_matches_reference_loop(device, dtype):
    b, h, d, gh, gw, topk, frames_n = 2, 2, 32, 4, 5, 3, 5
    n = 5 + gh * gw
    frames = [separated_qkv(b, n, n, h, d, dtype, device, salient=5) for _ in range(frames_n)]
    idx = regvggt.grid_query_index(gh, gw)
    want_outs, want_k, want_v = _reference_stream(frames, idx, topk)
    for name in backends_to_test(device, dtype):
        arena = regvggt.KVArena(b, h, d, dtype=dtype, device=device)
        for t, (q, k, v) in enumerate(frames):
            out = regvggt.regulated_attention(q, k, v, arena, saliency_queries=idx, topk=topk, backend=name)
            torch.testing.assert_close(out, want_outs[t], **OUT_TOL[dtype], msg=f"{name} frame {t}")
            assert len(arena) == n + t * topk  # |M_t| = N + (t-1) k
        assert torch.equal(arena.k, want_k) and torch.equal(arena.v, want_v), name
