"""Kernel 2 (saliency + top-k + gather into the arena) against regvggt.ops.reference.

On a machine without CUDA the Triton kernel runs under TRITON_INTERPRET=1 on
CPU tensors, with small blocks.
"""

import pytest
import torch

from regvggt.ops.reference import (
    attention_reference,
    gather_append_reference,
    saliency_reference,
    topk_reference,
)

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

from regvggt.kernels import _common  # noqa: E402
from regvggt.kernels import regulate as kr  # noqa: E402

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"


# saliency tolerance per input dtype: products are exact in fp32 for fp16/bf16,
# so only summation order and exp2-vs-exp differ from the reference
TOL = {
    torch.float32: dict(rtol=1e-4, atol=1e-6),
    torch.float16: dict(rtol=1e-4, atol=1e-6),
    torch.bfloat16: dict(rtol=1e-4, atol=1e-6),
}
DTYPES = list(TOL)
BITS = {torch.float32: torch.int32, torch.float16: torch.int16, torch.bfloat16: torch.int16}


def grid_index(h, w, stride=2, offset=5):
    rows = torch.arange(0, h, stride)
    cols = torch.arange(0, w, stride)
    return (offset + rows[:, None] * w + cols[None, :]).reshape(-1).to(DEVICE)


def layout(x, kind):
    """Same values as x (B,S,H,D), with a different memory layout."""
    if kind == "contig":
        return x.contiguous()
    if kind == "bhsd":  # a (B,H,S,D) buffer seen as (B,S,H,D)
        return x.transpose(1, 2).contiguous().transpose(1, 2)
    if kind == "padded":  # rows of a wider buffer, e.g. one slice of a packed qkv
        B, S, H, D = x.shape
        buf = torch.zeros(B, S, H, 3 * D, dtype=x.dtype, device=x.device)
        buf[..., D : 2 * D] = x
        return buf[..., D : 2 * D]
    raise ValueError(kind)


def make_inputs(B, S, H, D, dtype, *, L=7, topk=0, kind="contig", seed=0):
    """q/k/v (B,S,H,D) in dtype and lse (B,H,S) over [memory ; k], float32.

    ``topk`` keys per (b, h) are boosted along a per-head direction that all
    queries share, so the true top-k set is separated from the rest by a
    factor of about e^9 in saliency, far beyond rounding.
    """
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(H, D, generator=g)
    u = u / u.norm(dim=-1, keepdim=True) * (1.5 * D**0.5)
    q = torch.randn(B, S, H, D, generator=g) + u
    k = torch.randn(B, S, H, D, generator=g)
    v = torch.randn(B, S, H, D, generator=g)
    for b in range(B):
        for h in range(H):
            boost = torch.randperm(S, generator=g)[:topk]
            k[b, boost, h] += u[h]
    kc = torch.randn(B, H, L, D, generator=g)
    vc = torch.randn(B, H, L, D, generator=g)
    q, k, v, kc, vc = (t.to(dtype).to(DEVICE) for t in (q, k, v, kc, vc))
    _, lse = attention_reference(q, k, v, kc, vc)
    return layout(q, kind), layout(k, kind), layout(v, kind), lse.float()


def poisoned_arena(B, H, C, D, dtype):
    return torch.full((B, H, C, D), -777.0, dtype=dtype, device=DEVICE)


def bitwise_equal(a, b):
    return torch.equal(a.contiguous().view(BITS[a.dtype]), b.contiguous().view(BITS[b.dtype]))


# ---------------------------------------------------------------- saliency


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("D", [16, 32, 64, 128])
def test_saliency_matches_reference(dtype, D):
    B, h, w, H = 2, 5, 7, 2
    S = 5 + h * w  # 40 tokens, not a multiple of the block
    q, k, _, lse = make_inputs(B, S, H, D, dtype, seed=D)
    idx = grid_index(h, w)
    scale = D**-0.5
    got = kr.saliency(q, k, lse, idx, softmax_scale=scale)
    ref = saliency_reference(q, k, lse, idx, scale)
    assert got.dtype == torch.float32 and got.shape == (B, H, S)
    torch.testing.assert_close(got, ref, **TOL[dtype])


@pytest.mark.parametrize("kind", ["bhsd", "padded"])
def test_saliency_strided_inputs(kind):
    B, S, H, D = 2, 41, 3, 32
    q, k, _, lse = make_inputs(B, S, H, D, torch.float32, kind=kind, seed=3)
    lse = lse.transpose(1, 2).contiguous().transpose(1, 2)  # (B,H,Sq) with H fastest
    idx = torch.tensor([0, 40, 7, 3, 3, 19], device=DEVICE)  # unsorted, repeated
    got = kr.saliency(q, k, lse, idx, softmax_scale=0.3)
    torch.testing.assert_close(got, saliency_reference(q, k, lse, idx, 0.3), **TOL[torch.float32])


def test_saliency_sq_ne_sk_and_empty_queries():
    B, H, D = 1, 2, 16
    q, _, _, lse = make_inputs(B, 23, H, D, torch.float32, seed=4)
    _, k, _, _ = make_inputs(B, 61, H, D, torch.float32, seed=5)
    idx = torch.arange(2, 23, 3, device=DEVICE)
    got = kr.saliency(q, k, lse, idx, softmax_scale=0.25)
    torch.testing.assert_close(got, saliency_reference(q, k, lse, idx, 0.25), **TOL[torch.float32])
    none = kr.saliency(q, k, lse, idx[:0], softmax_scale=0.25)
    assert torch.equal(none, torch.zeros_like(none))


# ---------------------------------------------------------------- regulate


def check_regulate(q, k, v, lse, idx, topk, start, C, scale, config=None):
    B, S, H, D = k.shape
    ak, av = poisoned_arena(B, H, C, D, k.dtype), poisoned_arena(B, H, C, D, k.dtype)
    chosen = kr.regulate(q, k, v, lse, idx, topk, ak, av, start, softmax_scale=scale, _config=config)
    assert chosen.dtype == torch.int64 and chosen.shape == (B, H, topk)
    assert bool((chosen[..., 1:] > chosen[..., :-1]).all()), "indices must be strictly ascending"
    # exact: the same top-k rule on the very values the kernel computed (same tiles, same sums)
    pass_config = {key: val for key, val in (config or {}).items() if key in kr.SALIENCY_SETTINGS}
    same = kr.saliency(q, k, lse, idx, softmax_scale=scale, _config=pass_config)
    assert torch.equal(chosen, topk_reference(same, topk))
    # and the reference's own saliency picks the same set (inputs are well separated)
    assert torch.equal(chosen, topk_reference(saliency_reference(q, k, lse, idx, scale), topk))
    rk, rv = poisoned_arena(B, H, C, D, k.dtype), poisoned_arena(B, H, C, D, k.dtype)
    gather_append_reference(k, v, chosen, rk, rv, start)
    assert bitwise_equal(ak, rk) and bitwise_equal(av, rv)  # rows outside [start, start+topk) untouched
    return chosen


CASES = [
    # B, (h, w), H, D, dtype, topk, start, extra capacity, layout
    (1, (5, 7), 2, 64, torch.bfloat16, 10, 40, 3, "contig"),
    (2, (5, 7), 3, 16, torch.float32, 4, 0, 0, "bhsd"),
    (2, (4, 8), 2, 32, torch.float16, 7, 13, 5, "padded"),
    (1, (6, 6), 2, 128, torch.bfloat16, 9, 1, 0, "contig"),
    (2, (3, 16), 1, 64, torch.float16, 1, 5, 2, "contig"),  # Sk = 53, prime
    (1, (4, 8), 2, 16, torch.float32, 37, 3, 1, "bhsd"),  # topk = Sk
]


@pytest.mark.parametrize("B,hw,H,D,dtype,topk,start,extra,kind", CASES)
def test_regulate_matches_reference(B, hw, H, D, dtype, topk, start, extra, kind):
    h, w = hw
    S = 5 + h * w
    q, k, v, lse = make_inputs(B, S, H, D, dtype, topk=topk, kind=kind, seed=topk + D)
    check_regulate(q, k, v, lse, grid_index(h, w), topk, start, start + topk + extra, D**-0.5)


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("D", [16, 32, 64, 128])
def test_regulate_all_dtypes_and_head_dims(dtype, D):
    S, topk = 5 + 4 * 7, 6
    q, k, v, lse = make_inputs(2, S, 2, D, dtype, topk=topk, seed=D + 1)
    check_regulate(q, k, v, lse, grid_index(4, 7), topk, 2, 10, D**-0.5)


@pytest.mark.parametrize(
    "topk,config",
    [
        (10, None),
        (64, None),  # the most picks held in registers
        (10, {"max_picks": 0}),  # picks ranked by a cumsum over the row, via the index
        (70, None),  # topk > BLOCK_N, beyond the register picks
        (97, None),  # topk = Sk
        (10, {"tail_block": 16}),  # Sk beyond the register tail: streamed selection
        (70, {"tail_block": 32}),
        (1, {"tail_block": 16}),
    ],
)
def test_regulate_large_tails(topk, config):
    B, S, H, D = 2, 97, 2, 16  # 97 is prime
    q, k, v, lse = make_inputs(B, S, H, D, torch.float32, topk=topk, seed=topk)
    idx = torch.arange(5, S, 2, device=DEVICE)
    check_regulate(q, k, v, lse, idx, topk, 4, 4 + topk, D**-0.5, config)


@pytest.mark.parametrize("block_m", [16, 32, 128])  # 128: the GPU default up to D = 64
def test_regulate_many_query_tiles(block_m):
    B, S, H, D, topk = 1, 150, 2, 16, 6
    q, k, v, lse = make_inputs(B, S, H, D, torch.float32, topk=topk, seed=block_m)
    check_regulate(q, k, v, lse, torch.arange(S, device=DEVICE), topk, 0, topk, D**-0.5, {"block_m": block_m})


@pytest.mark.parametrize("block_n", [16, 32, 64])
def test_regulate_topk_all_in_one_block(block_n):
    """All of the top-k sit in one block (here the last, partial one)."""
    B, S, H, D, topk = 1, 75, 2, 16, 9
    q, k, v, lse = make_inputs(B, S, H, D, torch.float32, seed=block_n)
    hot = torch.arange(S - topk, S)
    k[:, hot] = q[:, 5:6] * 3.0 + 0.1 * torch.randn_like(k[:, hot])  # far above the rest
    _, lse = attention_reference(q, k, v)
    idx = torch.arange(5, S, 2, device=DEVICE)
    chosen = check_regulate(q, k, v, lse, idx, topk, 0, topk, D**-0.5, {"block_n": block_n})
    assert torch.equal(chosen, hot.to(DEVICE).expand(B, H, topk))


def test_regulate_ties_break_toward_lower_index():
    """Keys pointing away from every query have saliency exactly 0: a tie that
    must resolve to the lowest indices, as the reference's stable sort does."""
    B, S, H, D = 1, 45, 2, 32
    g = torch.Generator().manual_seed(7)
    u = torch.randn(H, D, generator=g)
    u = u / u.norm(dim=-1, keepdim=True) * D**0.5
    q = (torch.randn(B, S, H, D, generator=g) * 0.1 + u).to(DEVICE)
    k = (torch.randn(B, S, H, D, generator=g) * 0.1 - 40 * u).to(DEVICE)
    live = torch.tensor([3, 30, 44])
    k[:, live] = (torch.randn(B, 3, H, D, generator=g) * 0.1 + u).to(DEVICE)
    v = torch.randn(B, S, H, D, generator=g).to(DEVICE)
    _, lse = attention_reference(q, k, v)
    idx = torch.arange(5, S, 2, device=DEVICE)
    sal = kr.saliency(q, k, lse, idx, softmax_scale=D**-0.5)
    assert int((sal == 0).sum()) >= B * H * (S - 3)  # the ties really are exact
    ak, av = poisoned_arena(B, H, 8, D, k.dtype), poisoned_arena(B, H, 8, D, k.dtype)
    expect = torch.tensor([0, 1, 2, 3, 4, 30, 44], device=DEVICE).expand(B, H, 7)
    for config in ({"max_picks": 0}, {"block_n": 32, "block_m": 32}):
        assert torch.equal(kr.regulate(q, k, v, lse, idx, 7, ak, av, 1, softmax_scale=D**-0.5, _config=config),
                           expect)
    chosen = kr.regulate(q, k, v, lse, idx, 7, ak, av, 1, softmax_scale=D**-0.5)
    assert torch.equal(chosen, expect)
    assert torch.equal(chosen, topk_reference(sal, 7))
    # no sampled queries: every saliency is 0, so the lowest indices win
    none = kr.regulate(q, k, v, lse, idx[:0], 5, ak, av, 0, softmax_scale=D**-0.5)
    assert torch.equal(none, torch.arange(5, device=DEVICE).expand(B, H, 5))


def test_regulate_relaunch_reuses_tickets():
    """The tail re-zeroes the cached tickets, so back-to-back launches of
    different sizes (more and fewer heads) keep choosing correctly."""
    for B, H, seed in [(1, 3, 0), (2, 4, 1), (1, 1, 2), (2, 4, 3)]:
        S, topk = 5 + 4 * 7, 5
        q, k, v, lse = make_inputs(B, S, H, 16, torch.float32, topk=topk, seed=seed)
        check_regulate(q, k, v, lse, grid_index(4, 7), topk, 0, topk, 0.25)
    assert int(_common.zeroed_tickets(torch.device(DEVICE), 1).count_nonzero()) == 0


def test_regulate_zero_topk_writes_nothing():
    q, k, v, lse = make_inputs(1, 20, 2, 16, torch.float32, seed=9)
    ak, av = poisoned_arena(1, 2, 4, 16, k.dtype), poisoned_arena(1, 2, 4, 16, k.dtype)
    chosen = kr.regulate(q, k, v, lse, torch.arange(20, device=DEVICE), 0, ak, av, 4, softmax_scale=0.25)
    assert chosen.shape == (1, 2, 0)
    assert bool((ak == -777).all()) and bool((av == -777).all())


def test_regulate_rejects_bad_arena():
    q, k, v, lse = make_inputs(1, 20, 2, 16, torch.float32, seed=9)
    idx = torch.arange(20, device=DEVICE)
    ak = poisoned_arena(1, 2, 4, 16, k.dtype)
    with pytest.raises(ValueError, match="capacity 4"):
        kr.regulate(q, k, v, lse, idx, 3, ak, ak.clone(), 2, softmax_scale=0.25)
    with pytest.raises(ValueError, match="arena_v"):
        kr.regulate(q, k, v, lse, idx, 3, ak, ak.half(), 0, softmax_scale=0.25)


@pytest.mark.skipif(DEVICE != "cuda", reason="races only show on a GPU")
def test_regulate_repeated_launches_are_deterministic():
    B, h, w, H, D = 1, 28, 37, 16, 64  # the StreamVGGT frame: 1041 tokens
    S = 5 + h * w
    q, k, v, lse = make_inputs(B, S, H, D, torch.bfloat16, seed=11)
    idx = grid_index(h, w)
    C = 10 * 50
    ak, av = poisoned_arena(B, H, C, D, k.dtype), poisoned_arena(B, H, C, D, k.dtype)
    first = kr.regulate(q, k, v, lse, idx, 10, ak, av, 0, softmax_scale=D**-0.5)
    assert torch.equal(first, topk_reference(kr.saliency(q, k, lse, idx, softmax_scale=D**-0.5), 10))
    for i in range(1, 50):
        again = kr.regulate(q, k, v, lse, idx, 10, ak, av, 10 * i, softmax_scale=D**-0.5)
        assert torch.equal(again, first)
    torch.cuda.synchronize()
    assert bitwise_equal(ak[:, :, 10:20], ak[:, :, :10]) and bitwise_equal(av[:, :, -10:], av[:, :, :10])
