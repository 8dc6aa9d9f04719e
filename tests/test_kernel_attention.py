"""Kernel 1 (attention with LSE over [memory ; current]) against the reference.

On a machine without CUDA the Triton kernels run in the interpreter on CPU
tensors, with small blocks, so short awkward sequences still cover multi-tile
loops, partial tiles, splits and their merge. With CUDA the same cases run on
the GPU with the production block sizes.
"""

import pytest
import torch

from regvggt.ops.reference import attention_reference

pytest.importorskip("triton")  # conftest has set TRITON_INTERPRET on a CPU-only machine before this import

from regvggt.kernels import _common, attention_decode, tuning  # noqa: E402
from regvggt.kernels import attention as kattn  # noqa: E402

attention_with_lse = kattn.attention_with_lse

DEVICE = "cuda" if torch.cuda.is_available() else "cpu"

# (atol, rtol) against a float64 reference computed from the same rounded inputs.
# LSE accumulates in fp32 whatever the input dtype.
OUT_TOL = {
    torch.float32: (1e-5, 1e-5),
    torch.float16: (2e-3, 2e-3),
    torch.bfloat16: (1.6e-2, 1.6e-2),
}
LSE_TOL = {
    torch.float32: (1e-5, 1e-5),
    torch.float16: (1e-4, 1e-4),
    torch.bfloat16: (1e-4, 1e-4),
}
DTYPES = list(OUT_TOL)


def _make(B, Sq, Sk, L, H, D, dtype, seed=0):
    """q (B,Sq,H,D), k/v (B,Sk,H,D), cache (B,H,L,D) or None when L is None."""
    g = torch.Generator().manual_seed(seed)
    t = lambda *s: torch.randn(*s, generator=g).to(dtype).to(DEVICE)
    q, k, v = t(B, Sq, H, D), t(B, Sk, H, D), t(B, Sk, H, D)
    kc = vc = None
    if L is not None:
        kc, vc = t(B, H, L, D), t(B, H, L, D)
    return q, k, v, kc, vc


def _reference(q, k, v, kc, vc, scale, causal):
    d = lambda x: None if x is None else x.double()
    return attention_reference(d(q), d(k), d(v), d(kc), d(vc), softmax_scale=scale, causal=causal)


def _check(q, k, v, kc=None, vc=None, *, scale=None, causal=False, num_splits=None):
    D = q.shape[-1]
    scale = D ** -0.5 if scale is None else scale
    out, lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=scale, causal=causal, num_splits=num_splits)
    ref_out, ref_lse = _reference(q, k, v, kc, vc, scale, causal)

    assert out.shape == q.shape and out.dtype == q.dtype and out.device == q.device
    assert lse.shape == (q.shape[0], q.shape[2], q.shape[1]) and lse.dtype == torch.float32
    assert not out.isnan().any() and not lse.isnan().any()
    # Rows with no visible key: lse = -inf and out = 0, exactly where the reference has them.
    hidden = torch.isneginf(ref_lse)
    assert torch.equal(torch.isneginf(lse).cpu(), hidden.cpu())
    atol, rtol = OUT_TOL[q.dtype]
    torch.testing.assert_close(out.double(), ref_out.double(), atol=atol, rtol=rtol)
    atol, rtol = LSE_TOL[q.dtype]
    torch.testing.assert_close(lse.double()[~hidden], ref_lse[~hidden], atol=atol, rtol=rtol)
    return out, lse


# (B, Sq, Sk, L, H, D): L=None means no cache at all. Prime / non-block-multiple
# lengths on purpose; the interpreter's blocks are 16 x 16.
SHAPES = [
    (1, 37, 37, None, 2, 64),   # frame 1: self-attention only
    (2, 23, 41, 0, 3, 32),      # empty cache tensor
    (2, 37, 29, 53, 3, 16),     # B > 1, cache longer than the frame
    (1, 19, 31, 149, 2, 64),    # long memory, short frame
    (1, 67, 61, 11, 2, 128),    # short memory, cache ends mid-tile
    (1, 32, 32, 64, 2, 64),     # every length a block multiple
    (2, 1, 5, 71, 2, 32),       # single query (decode-like)
    (1, 13, 1, 17, 2, 16),      # single current key
]


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "B{}-Sq{}-Sk{}-L{}-H{}-D{}".format(*s))
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_matches_reference(shape, dtype):
    q, k, v, kc, vc = _make(*shape, dtype)
    _check(q, k, v, kc, vc)


# (shape, dtype, causal, num_splits): a representative slice of the cross product.
CASES = [
    ((2, 37, 29, 53, 3, 16), torch.float32, True, None),
    ((2, 37, 29, 53, 3, 16), torch.bfloat16, True, 1),
    ((1, 19, 31, 149, 2, 64), torch.float16, True, 3),
    ((1, 19, 31, 149, 2, 64), torch.float32, False, 1),
    ((1, 19, 31, 149, 2, 64), torch.bfloat16, False, 4),
    ((1, 67, 61, 11, 2, 128), torch.float32, True, (1, 5)),
    ((1, 67, 61, 11, 2, 128), torch.float16, False, (2, 3)),
    ((2, 23, 41, 0, 3, 32), torch.bfloat16, True, 2),
    ((1, 37, 37, None, 2, 64), torch.float32, True, (3, 1)),
    ((2, 1, 5, 71, 2, 32), torch.float16, True, 5),
    ((1, 13, 1, 17, 2, 16), torch.bfloat16, True, 2),
    ((1, 32, 32, 64, 2, 64), torch.float32, False, 6),
]


@pytest.mark.parametrize("shape,dtype,causal,num_splits", CASES,
                         ids=lambda x: str(x).replace(" ", "") if not isinstance(x, torch.dtype) else str(x))
def test_causal_and_splits(shape, dtype, causal, num_splits):
    q, k, v, kc, vc = _make(*shape, dtype, seed=1)
    _check(q, k, v, kc, vc, causal=causal, num_splits=num_splits)


# Single query per head (the camera trunk's cached attention): the decode kernel.
# (B, Sk, L, H, D, num_splits); 16-key tiles in the interpreter.
DECODE = [
    (1, 1, None, 2, 128, None),   # first frame: attends to itself only
    (2, 1, 0, 3, 64, None),       # empty cache tensor
    (1, 1, 15, 2, 128, None),     # cache ends mid-tile
    (2, 3, 64, 2, 32, 1),         # block-multiple cache, one split
    (1, 1, 201, 2, 16, 3),        # splits over cache tiles only
    (1, 5, 47, 4, 128, 4),        # a split spans cache and current tiles
    (3, 1, 333, 2, 64, None),     # auto splits over a long memory
    (1, 1, 40, 1, 64, 2),         # B*H = 1 (a GPU compile would make it a constant)
    (1, 1, 700, 2, 64, 40),       # more splits than the merge reads at once (16), the last chunk part full
]


@pytest.mark.parametrize("case", DECODE, ids=lambda c: "B{}-Sk{}-L{}-H{}-D{}-splits{}".format(*c))
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_single_query_decode(case, dtype):
    B, Sk, L, H, D, splits = case
    q, k, v, kc, vc = _make(B, 1, Sk, L, H, D, dtype, seed=Sk + (L or 0))
    _check(q, k, v, kc, vc, num_splits=splits)
    _check(q, k, v, kc, vc, num_splits=splits, causal=True)  # one query sees every key


@pytest.mark.parametrize("chunk", [1, 4])
def test_decode_merges_the_same_in_any_chunk(chunk, monkeypatch):
    monkeypatch.setattr(tuning, "DECODE_MERGE_CHUNK", chunk)  # 1: split after split
    q, k, v, kc, vc = _make(2, 1, 1, 300, 2, 64, torch.float32, seed=chunk)
    _check(q, k, v, kc, vc, num_splits=19)


def test_decode_splits_fill_the_card_and_never_go_empty():
    decode_splits = tuning.decode_splits
    assert kattn.decode_splits is decode_splits  # still importable from attention
    cpu = torch.device("cpu")  # 132 SMs assumed off the GPU
    assert decode_splits(16, 2, cpu) == (1, 2)           # too little work to split
    splits, per = decode_splits(16, 1251, cpu)             # 40,000 entries in 32-key tiles
    assert splits == 33 and (splits - 1) * per < 1251 <= splits * per
    assert decode_splits(4096, 1251, cpu)[0] == 1         # enough heads already


def test_decode_variant_stays_fixed_while_the_memory_grows(monkeypatch):
    """One compiled decode kernel for a whole stream: from 1 split to many, no new
    constexpr or launch option appears (each would be a mid-stream compile)."""
    variants = set()

    def record(grid, args, constexprs, **options):
        variants.add((constexprs, tuple(sorted(options.items()))))

    monkeypatch.setattr(attention_decode, "_launch_decode_kernel", record)
    q, k, v = (torch.randn(1, 1, 2, 32, device=DEVICE) for _ in range(3))
    for L in range(1, 2000, 37):
        kc = torch.randn(1, 2, L, 32, device=DEVICE)
        attention_decode.launch_decode(q, k, v, kc, kc, 1.0)
    assert len(variants) == 1


@pytest.mark.parametrize("D", [16, 32, 64, 128])
@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_head_dims_split(D, dtype):
    q, k, v, kc, vc = _make(1, 21, 18, 43, 2, D, dtype, seed=D)
    _check(q, k, v, kc, vc, num_splits=3)


def test_causal_diagonal_alignment():
    # Every offset of the diagonal against the KV tiles of both sources (16-key tiles
    # in the interpreter): a tile that ends right at the first row's diagonal must be
    # masked, one that ends just before it need not be.
    for delta in range(-3, 19):
        q, k, v, kc, vc = _make(1, 20, 20 + delta, 3, 1, 16, torch.float32, seed=delta + 10)
        _check(q, k, v, kc, vc, causal=True, num_splits=1 if delta % 2 else 2)


@pytest.mark.parametrize("num_splits", [1, 4])
def test_rows_without_keys(num_splits):
    # Causal with Sq > L + Sk: the first Sq - Lk queries see nothing.
    q, k, v, kc, vc = _make(2, 45, 9, 7, 2, 32, torch.float32, seed=2)
    out, lse = _check(q, k, v, kc, vc, causal=True, num_splits=num_splits)
    hidden = 45 - (7 + 9)
    assert torch.isneginf(lse[:, :, :hidden]).all()
    assert (out[:, :hidden] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=str)
def test_noncontiguous_inputs(dtype):
    B, S, L, C, H, D = 2, 29, 41, 64, 3, 32
    g = torch.Generator().manual_seed(3)
    qkv = torch.randn(B, S, 3, H, D, generator=g).to(dtype).to(DEVICE)   # fused projection output
    q, k, v = qkv.unbind(2)
    arena = torch.randn(2, B, H, C, D, generator=g).to(dtype).to(DEVICE)  # growable arena, prefix valid
    kc, vc = arena[0, :, :, :L], arena[1, :, :, :L]
    assert not q.is_contiguous() and not kc.is_contiguous()
    _check(q, k, v, kc, vc)
    _check(q, k, v, kc, vc, causal=True, num_splits=3)
    # (B,L,H,D) memory seen as (B,H,L,D): a head stride smaller than the row stride.
    kc2 = torch.randn(B, L, H, D, generator=g).to(dtype).to(DEVICE).transpose(1, 2)
    vc2 = torch.randn(B, L, H, D, generator=g).to(dtype).to(DEVICE).transpose(1, 2)
    _check(q, k, v, kc2, vc2, num_splits=2)
    # A last dim that is not contiguous is copied, not misread.
    q_t = q.contiguous().transpose(-1, -2).contiguous().transpose(-1, -2)
    assert q_t.stride(-1) != 1
    _check(q_t, k, v, kc, vc)


def test_softmax_scale():
    q, k, v, kc, vc = _make(1, 17, 23, 31, 2, 64, torch.float32, seed=4)
    _check(q, k, v, kc, vc, scale=0.3)
    _check(q, k, v, kc, vc, scale=-0.2, num_splits=2)
    _check(q, k, v, kc, vc, scale=0.0)


def test_split_invariance():
    # The merge must reproduce the single-pass result up to fp32 rounding.
    q, k, v, kc, vc = _make(1, 33, 27, 90, 2, 64, torch.float32, seed=5)
    base_out, base_lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=0.125, num_splits=1)
    for splits in (2, 7, (1, 3), (4, 2), (2, 1)):
        out, lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=0.125, num_splits=splits)
        torch.testing.assert_close(out, base_out, atol=2e-6, rtol=2e-6)
        torch.testing.assert_close(lse, base_lse, atol=2e-6, rtol=2e-6)
    # the last split of every query tile merges and re-zeroes its ticket: none left over
    assert int(_common.zeroed_tickets(q.device, 1).count_nonzero()) == 0


@pytest.mark.parametrize("num_splits", [1, 3, (1, 4)])
def test_every_output_written(monkeypatch, num_splits):
    # Outputs and split workspaces start as NaN: any element the kernels skip shows up.
    real_empty = torch.empty

    def poisoned_empty(*size, dtype=None, device=None, **kw):
        t = real_empty(*size, dtype=dtype, device=device, **kw)
        return t.fill_(float("nan")) if t.is_floating_point() else t

    monkeypatch.setattr(torch, "empty", poisoned_empty)
    q, k, v, kc, vc = _make(2, 35, 19, 26, 2, 32, torch.float16, seed=6)
    _check(q, k, v, kc, vc, num_splits=num_splits)
    _check(q, k, v, kc, vc, causal=True, num_splits=num_splits)


def test_split_heuristic():
    choose = tuning.choose_splits
    assert kattn.choose_splits is choose  # still importable from attention
    kw = dict(num_sms=132, block_m=128, block_n=64, head_dim=64)
    # Many waves of work: never split.
    assert choose(64, 64, 128, 8192, **kw) == (1, 1)
    # Short KV: nothing to split.
    assert choose(1, 16, 3, 100, **kw) == (1, 1)
    # StreamVGGT frame (Sq = 1041 = 8*128 + 17, 16 heads) over a long memory: the
    # mostly-padding last query tile is split, and splits grow with little KV work per item.
    s_main, s_tail = choose(9, 16, 190, 1041, **kw)
    assert s_tail > 1 and s_tail >= s_main
    # Decode-like: one query tile per head, a long memory: split to fill the SMs.
    s_main, s_tail = choose(1, 16, 1564, 16, **kw)
    assert 16 * s_tail <= 132 * 2 and s_tail >= 4
    # Two CTAs per SM: the 8 full query tiles x 16 heads split in two fill the 264 slots.
    s_main, s_tail = choose(9, 16, 1596, 1041, **kw, ctas_per_sm=2)
    assert s_main == 2 and s_tail >= 8
    assert choose(9, 16, 1596, 1041, **kw) != (s_main, s_tail)


def test_long_memory_tiles(monkeypatch):
    monkeypatch.setattr(tuning, "interpreting", lambda: False)
    monkeypatch.setattr(tuning, "num_sms", lambda device: 132)
    tuning.attention_plan.cache_clear()  # plans made under the patches stay out of other tests
    monkeypatch.setattr(tuning, "attention_plan", tuning.attention_plan.__wrapped__)
    cuda, bf16 = torch.device("cuda"), torch.bfloat16
    # a StreamVGGT frame's short grid: 64-row tiles over a short context, 128-row ones over a long memory
    assert tuning.attention_tiles(1, 1041, 16, 64, 2082, bf16, cuda) == tuning.CONFIG_SHORT_GRID
    assert tuning.attention_tiles(1, 1041, 16, 64, tuning.LONG_MEMORY_MIN_KEYS, bf16, cuda) == tuning.CONFIG_LONG_MEMORY
    assert tuning.attention_tiles(1, 16, 16, 64, 131072, bf16, cuda) == tuning.CONFIG_SHORT_GRID  # a few queries
    assert tuning.attention_tiles(1, 1041, 16, 128, 102072, bf16, cuda) == tuning.CONFIGS_16BIT[128]
    assert tuning.attention_tiles(4, 8192, 16, 64, 102072, bf16, cuda) == tuning.CONFIGS_16BIT[64]  # many waves
    assert tuning.attention_tiles(1, 1041, 16, 64, 102072, torch.float32, cuda) == tuning.CONFIGS_FP32[64]
    plan = tuning.attention_plan(1, 1041, 16, 64, 1041, 101031, bf16, cuda)
    assert plan[:4] == tuning.CONFIG_LONG_MEMORY and plan.splits_main == 2


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("L", [0, 1041, 11031, 31031])  # 11031 on: the long-memory tiles
def test_streamvggt_shapes_gpu(L):
    # Production block sizes and the automatic split choice on the real shapes.
    q, k, v, kc, vc = _make(1, 1041, 1041, L, 16, 64, torch.bfloat16, seed=7)
    _check(q, k, v, kc, vc)
    _check(q, k, v, kc, vc, causal=True)
