"""NaN and Inf, scalar arguments, threads and interrupted launches, edited index tensors.

Every backend against the reference on fresh random inputs, on the GPU where there is one;
on a CPU-only machine the Triton backend runs in the interpreter (the thread and interrupt
tests are the interpreter's).
"""

import threading

import pytest
import torch

import regvggt
from regvggt.ops import reference
from regvggt.ops.dispatch import BACKENDS

NAN = float("nan")
DEVICE = torch.device("cuda" if torch.cuda.is_available() else "cpu")
BACKENDS_HERE = [n for n, b in BACKENDS.items() if not b.not_supported_reasons(DEVICE, torch.float32)]


def _qkv(b=1, sq=9, sk=11, h=2, d=16):
    return (torch.randn(b, sq, h, d, device=DEVICE), torch.randn(b, sk, h, d, device=DEVICE),
            torch.randn(b, sk, h, d, device=DEVICE))


def _attend(backend, q, k, v, **kw):
    out, lse, _ = regvggt.flash_attn_with_saliency(q, k, v, return_attn_probs=True, backend=backend, **kw)
    return out, lse


def _check_against_reference(out, lse, q, k, v, **kw):
    want_out, want_lse = reference.attention_reference(q, k, v, **kw)
    assert torch.equal(out.isnan(), want_out.isnan()) and torch.equal(lse.isnan(), want_lse.isnan())
    torch.testing.assert_close(out, want_out, equal_nan=True, atol=2e-5, rtol=2e-5)
    torch.testing.assert_close(lse, want_lse, equal_nan=True, atol=2e-5, rtol=2e-5)


# --------------------------------------------------------------------------- NaN in, NaN out


@pytest.mark.parametrize("backend", BACKENDS_HERE)
def test_nan_in_a_query_row_makes_that_row_nan(backend):
    q, k, v = _qkv()
    q[0, 3, 1, 5] = NAN
    out, lse = _attend(backend, q, k, v)
    assert bool(out[0, 3, 1].isnan().all()) and bool(lse[0, 1, 3].isnan())
    assert int(out.isnan().sum()) == 16 and int(lse.isnan().sum()) == 1  # nothing else
    _check_against_reference(out, lse, q, k, v)


@pytest.mark.parametrize("backend", BACKENDS_HERE)
@pytest.mark.parametrize("causal", [False, True])
def test_nan_in_a_key_makes_every_row_that_sees_it_nan(backend, causal):
    q, k, v = _qkv(sq=11, sk=11)
    k[0, 6, 0, 2] = NAN
    out, lse = _attend(backend, q, k, v, causal=causal)
    sees = torch.arange(11, device=DEVICE) >= 6  # query i sees keys <= i
    if not causal:
        sees[:] = True
    assert torch.equal(lse[0, 0].isnan(), sees) and not bool(lse[0, 1].isnan().any())
    assert torch.equal(out[0, :, 0].isnan().all(-1), sees) and not bool(out[0, :, 1].isnan().any())
    _check_against_reference(out, lse, q, k, v, causal=causal)


@pytest.mark.parametrize("backend", BACKENDS_HERE)
def test_nan_with_one_query_row(backend):
    """One query per head (the Triton decode kernel), with a memory."""
    q, k, v = _qkv(sq=1, sk=7)
    kc, vc = torch.randn(1, 2, 20, 16, device=DEVICE), torch.randn(1, 2, 20, 16, device=DEVICE)
    q[0, 0, 1, 3] = NAN
    kc[0, 0, 13, 2] = NAN
    out, lse = _attend(backend, q, k, v, k_cache=kc, v_cache=vc)
    assert bool(out.isnan().all()) and bool(lse.isnan().all())
    _check_against_reference(out, lse, q, k, v, k_cache=kc, v_cache=vc)
    kc[0, 0, 13, 2] = 1.0
    out, lse = _attend(backend, q, k, v, k_cache=kc, v_cache=vc)
    assert torch.equal(out[0, 0].isnan().all(-1), torch.tensor([False, True], device=DEVICE))
    _check_against_reference(out, lse, q, k, v, k_cache=kc, v_cache=vc)


@pytest.mark.parametrize("backend", BACKENDS_HERE)
def test_nan_in_a_value_makes_that_channel_nan(backend):
    q, k, v = _qkv()
    v[0, 4, 1, 7] = NAN
    out, lse = _attend(backend, q, k, v)
    want = torch.zeros_like(out, dtype=torch.bool)
    want[0, :, 1, 7] = True
    assert torch.equal(out.isnan(), want) and not bool(lse.isnan().any())
    _check_against_reference(out, lse, q, k, v)


@pytest.mark.parametrize("backend", BACKENDS_HERE)
def test_rows_that_see_no_key_stay_zero_whatever_the_nans(backend):
    """Causal with Sq > Sk: the first Sq - Sk rows see no key. They are out 0, lse -inf (flash-attn's
    convention) even with NaN in their own query and in a value every other row sees."""
    q, k, v = _qkv(sq=12, sk=5)
    q[0, 2, 0, 0] = NAN  # row 2 sees no key
    v[0, 0, 1, 3] = NAN  # key 0: seen by every row that sees a key
    out, lse = _attend(backend, q, k, v, causal=True)
    blind = torch.arange(12, device=DEVICE) < 7
    assert bool((out[0, blind] == 0).all()) and bool(torch.isneginf(lse[0][:, blind]).all())
    assert bool(out[0, ~blind, 1, 3].isnan().all()) and int(out.isnan().sum()) == 5
    _check_against_reference(out, lse, q, k, v, causal=True)


def test_triton_split_merge_keeps_nan_and_blind_rows():
    """The split path (partials merged by the last split) under the same rules."""
    attention, _ = _triton_kernels()
    attention_with_lse = attention.attention_with_lse
    q, k, v = _qkv(sq=20, sk=7)
    kc, vc = torch.randn(1, 2, 30, 16, device=DEVICE), torch.randn(1, 2, 30, 16, device=DEVICE)
    q[0, 15, 0, 1] = NAN
    vc[0, 1, 0, 2] = NAN
    out, lse = attention_with_lse(q, k, v, kc, vc, softmax_scale=0.25, causal=True, num_splits=3)
    _check_against_reference(out, lse, q, k, v, k_cache=kc, v_cache=vc, softmax_scale=0.25, causal=True)
    assert bool(out[0, 15, 0].isnan().all()) and bool(out[0, :, 1, 2].isnan().all())


# --------------------------------------------------------------------------- scalar arguments


@pytest.mark.parametrize("value", [float("inf"), -float("inf"), NAN])
def test_non_finite_softmax_scale_is_rejected(value):
    q, k, v = _qkv()
    with pytest.raises(ValueError, match=r"softmax_scale must be finite, got"):
        regvggt.flash_attn_with_saliency(q, k, v, softmax_scale=value)
    with pytest.raises(ValueError, match=r"softmax_scale must be finite"):
        reference.attention_reference(q, k, v, softmax_scale=value)
    arena = regvggt.KVArena(1, 2, 16, device=DEVICE)
    arena.append(k, v)
    with pytest.raises(ValueError, match=r"softmax_scale must be finite"):
        arena.regulate(q, k, v, torch.zeros(1, 2, 9, device=DEVICE), topk=2, softmax_scale=value)
    with pytest.raises(ValueError, match=r"softmax_scale must be finite"):
        regvggt.regulated_attention(q, k, v, arena, topk=2, softmax_scale=value)


@pytest.mark.parametrize("value", [float("inf"), NAN])
def test_non_finite_softcap_is_rejected(value):
    q, k, v = _qkv()
    with pytest.raises(ValueError, match=r"softcap must be finite, got"):
        regvggt.flash_attn_with_saliency(q, k, v, softcap=value)
    with pytest.raises(ValueError, match=r"softcap must be finite"):
        reference.attention_reference(q, k, v, softcap=value)


@pytest.mark.parametrize("value", ["0.25", b"1", [0.25], True])
def test_softmax_scale_must_be_a_number(value):
    q, k, v = _qkv()
    with pytest.raises(TypeError, match=r"softmax_scale must be a real number, got"):
        regvggt.flash_attn_with_saliency(q, k, v, softmax_scale=value)
    with pytest.raises(TypeError, match=r"softcap must be a real number, got str"):
        regvggt.flash_attn_with_saliency(q, k, v, softcap="1.0")


def test_numpy_and_int_scales_are_accepted():
    np = pytest.importorskip("numpy")
    q, k, v = _qkv()
    want = reference.attention_reference(q, k, v, softmax_scale=0.5)[0]
    torch.testing.assert_close(regvggt.flash_attn_with_saliency(q, k, v, softmax_scale=np.float32(0.5)), want)
    torch.testing.assert_close(regvggt.flash_attn_with_saliency(q, k, v, softmax_scale=1),
                               reference.attention_reference(q, k, v, softmax_scale=1.0)[0])


def test_head_dim_zero_is_a_value_error():
    q, k, v = (torch.randn(1, 6, 2, 0, device=DEVICE) for _ in range(3))
    with pytest.raises(ValueError, match=r"q must have headdim >= 1, got shape \(1, 6, 2, 0\)"):
        regvggt.flash_attn_with_saliency(q, k, v)
    with pytest.raises(ValueError, match=r"headdim must be >= 1, got 0"):
        reference.attention_reference(q, k, v)


# --------------------------------------------------------------------------- NaN saliency


def _regulate(backend, q, k, v, lse, idx, topk, head_specific=True):
    arena = regvggt.KVArena(q.shape[0], k.shape[2], q.shape[3], device=DEVICE)
    chosen = arena.regulate(q, k, v, lse, saliency_queries=idx, topk=topk, head_specific=head_specific,
                            backend=backend)
    return chosen, arena


@pytest.mark.parametrize("backend", BACKENDS_HERE)
@pytest.mark.parametrize("head_specific", [True, False])
def test_nan_saliency_ranks_first_then_lower_index(backend, head_specific):
    """NaN saliency (either sign bit) ranks above every number, as torch.sort and torch.topk rank it;
    NaNs tie toward the lower index. Every backend picks what the reference picks."""
    q, k, v = _qkv(sq=9, sk=21)
    lse = reference.attention_reference(q, k, v)[1]  # finite: the NaN enters the saliency only
    k[0, 13, 0, 4] = NAN
    k[0, 5, 0, 4] = -NAN
    k[0, 17, 1, :] = -NAN
    idx = torch.tensor([0, 2, 4, 6, 8], device=DEVICE)
    sal = reference.saliency_reference(q, k, lse, idx)
    want = reference.select_reference(sal, 4, head_specific)
    if head_specific:
        assert {5, 13} <= set(want[0, 0].tolist()) and 17 in want[0, 1].tolist()
    else:  # the head average is NaN where either head's is
        assert all({5, 13, 17} <= set(row.tolist()) for row in want[0])
    chosen, arena = _regulate(backend, q, k, v, lse, idx, 4, head_specific)
    assert torch.equal(chosen, want)
    gathered = k.transpose(1, 2).gather(2, want[..., None].expand(-1, -1, -1, 16))
    torch.testing.assert_close(arena.k, gathered, equal_nan=True)
    res = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=idx, return_lse=True, backend=backend)
    want_sal = reference.saliency_reference(q, k, res.lse, idx)  # every row saw a NaN key: all NaN
    assert bool(res.saliency.isnan().all()) and bool(want_sal.isnan().all())
    torch.testing.assert_close(res.saliency, want_sal, equal_nan=True, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("config", [{}, {"max_picks": 0}, {"tail_block": 16}],
                         ids=["picks_in_registers", "cumsum_rank", "streamed_tail"])
def test_triton_selection_paths_rank_nan_first(config):
    """Each way the fused kernel selects (picks in registers, a cumsum rank, a tail streamed from L2)."""
    _, regulate = _triton_kernels()
    q, k, v = _qkv(sq=8, sk=37)
    lse = reference.attention_reference(q, k, v)[1]
    k[0, 30, 0, 1], k[0, 3, 0, 1], k[0, 22, 1, 0] = NAN, -NAN, -NAN
    idx = torch.arange(0, 8, 2, device=DEVICE)
    ak, av = torch.zeros(1, 2, 6, 16, device=DEVICE), torch.zeros(1, 2, 6, 16, device=DEVICE)
    chosen = regulate.regulate(q, k, v, lse, idx, 5, ak, av, 1, softmax_scale=0.25, _config=config)
    want = reference.select_reference(reference.saliency_reference(q, k, lse, idx, 0.25), 5)
    assert {3, 30} <= set(want[0, 0].tolist()) and 22 in want[0, 1].tolist()
    assert torch.equal(chosen, want)
    torch.testing.assert_close(ak[:, :, 1:], k.transpose(1, 2).gather(2, want[..., None].expand(-1, -1, -1, 16)),
                               equal_nan=True)


@pytest.mark.parametrize("backend", BACKENDS_HERE)
def test_all_nan_saliency_picks_the_first_rows(backend):
    q, k, v = _qkv(sq=9, sk=12)
    lse = reference.attention_reference(q, k, v)[1]
    lse[0, 1, 4] = NAN  # a sampled row of query head 1: every key of that head
    chosen, _ = _regulate(backend, q, k, v, lse, torch.tensor([0, 4, 8], device=DEVICE), 3)
    assert chosen[0, 1].tolist() == [0, 1, 2]
    sal = reference.saliency_reference(q, k, lse, torch.tensor([0, 4, 8], device=DEVICE))
    assert torch.equal(chosen, reference.select_reference(sal, 3))


# --------------------------------------------------------------------------- edited index tensors


@pytest.mark.parametrize("backend", BACKENDS_HERE)
@pytest.mark.parametrize("bad", [9, 12, -1])
def test_index_edited_through_data_is_never_read(backend, bad):
    """An index checked once, then edited in place without a version bump: the out-of-range row is
    left out of the saliency (no error, no read past q)."""
    q, k, v = _qkv(sq=9, sk=10)
    idx = torch.tensor([0, 2, 4, 6, 8], device=DEVICE)
    regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=idx, backend=backend)  # checked, remembered
    idx.data[1] = bad
    res = regvggt.flash_attn_with_saliency(q, k, v, saliency_queries=idx, return_lse=True, backend=backend)
    want = reference.saliency_reference(q, k, res.lse, torch.tensor([0, 4, 6, 8], device=DEVICE))
    torch.testing.assert_close(res.saliency, want, atol=1e-6, rtol=1e-4)
    arena = regvggt.KVArena(1, 2, 16, device=DEVICE)  # the same index through kernel 2 (saliency, top-k, gather)
    chosen = arena.regulate(q, k, v, res.lse, saliency_queries=idx, topk=3, backend=backend)
    assert torch.equal(chosen, reference.select_reference(want, 3))


def test_reference_saliency_leaves_out_of_range_rows_out():
    q, k, _ = _qkv(sq=9, sk=10)
    lse = torch.randn(1, 2, 9, device=DEVICE)
    torch.testing.assert_close(reference.saliency_reference(q, k, lse, torch.tensor([1, 9, -3, 5, 100], device=DEVICE)),
                               reference.saliency_reference(q, k, lse, torch.tensor([1, 5], device=DEVICE)))


# --------------------------------------------------------------------------- threads, interrupted launches


def _triton_kernels():
    pytest.importorskip("triton")
    if "triton" not in BACKENDS_HERE:
        pytest.skip("triton backend unavailable")
    from regvggt.kernels import attention, regulate

    return attention, regulate


# The interpreter runs CPU tensors only; on CUDA streams keep launches apart, and an enqueued
# kernel always runs to its end (``_common.interpreted_launch``).
interpreter_only = pytest.mark.skipif(DEVICE.type == "cuda", reason="the Triton interpreter's (CPU tensors)")


@interpreter_only
def test_concurrent_interpreted_launches_match_the_reference():
    attention, regulate = _triton_kernels()
    errors, results = [], {}

    def work(seed):
        try:
            g = torch.Generator().manual_seed(seed)
            sq, sk = 16 + seed, 24 + 3 * seed
            q, k, v = (torch.randn(1, n, 2, 16, generator=g) for n in (sq, sk, sk))
            out, lse = attention.attention_with_lse(q, k, v, softmax_scale=0.25, num_splits=2)
            idx = torch.arange(0, sq, 2)
            ak, av = torch.zeros(1, 2, 4, 16), torch.zeros(1, 2, 4, 16)
            chosen = regulate.regulate(q, k, v, lse, idx, 3, ak, av, 1, softmax_scale=0.25)
            results[seed] = (q, k, v, out, lse, idx, chosen, ak)
        except BaseException as exc:  # reported in the main thread
            errors.append(exc)

    threads = [threading.Thread(target=work, args=(s,)) for s in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for q, k, v, out, lse, idx, chosen, ak in results.values():
        want_out, want_lse = reference.attention_reference(q, k, v, softmax_scale=0.25)
        torch.testing.assert_close(out, want_out, atol=2e-5, rtol=2e-5)
        torch.testing.assert_close(lse, want_lse, atol=2e-5, rtol=2e-5)
        want = reference.select_reference(reference.saliency_reference(q, k, lse, idx, 0.25), 3)
        assert torch.equal(chosen, want)
        torch.testing.assert_close(ak[:, :, 1:], k.transpose(1, 2).gather(2, want[..., None].expand(-1, -1, -1, 16)))


def _interrupt_first_atomic(monkeypatch):
    """The first atomic of the next launch lands, then Ctrl-C: its ticket is left set."""
    from triton.runtime import interpreter

    builder = interpreter.interpreter_builder
    original = builder.create_atomic_rmw

    def interrupted(*args, **kwargs):
        original(*args, **kwargs)
        monkeypatch.setattr(builder, "create_atomic_rmw", original)
        raise KeyboardInterrupt

    monkeypatch.setattr(builder, "create_atomic_rmw", interrupted)


@interpreter_only
def test_interrupted_split_launch_leaves_no_ticket_set(monkeypatch):
    attention, _ = _triton_kernels()
    q, k, v = _qkv(sq=16, sk=40)
    _interrupt_first_atomic(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        attention.attention_with_lse(q, k, v, softmax_scale=0.25, num_splits=2)
    q, k, v = _qkv(sq=16, sk=40)  # the next launch of that kind is exact
    out, lse = attention.attention_with_lse(q, k, v, softmax_scale=0.25, num_splits=2)
    want_out, want_lse = reference.attention_reference(q, k, v, softmax_scale=0.25)
    torch.testing.assert_close(out, want_out, atol=2e-5, rtol=2e-5)
    torch.testing.assert_close(lse, want_lse, atol=2e-5, rtol=2e-5)


@interpreter_only
def test_interrupted_regulate_launch_leaves_no_ticket_set(monkeypatch):
    _, regulate = _triton_kernels()
    q, k, v = _qkv(sq=8, sk=40)
    lse = reference.attention_reference(q, k, v)[1]
    idx = torch.arange(8)
    ak, av = torch.zeros(1, 2, 5, 16), torch.zeros(1, 2, 5, 16)
    _interrupt_first_atomic(monkeypatch)
    with pytest.raises(KeyboardInterrupt):
        regulate.regulate(q, k, v, lse, idx, 5, ak, av, 0, softmax_scale=0.25, _config={"block_n": 16})
    q, k, v = _qkv(sq=8, sk=40)
    lse = reference.attention_reference(q, k, v)[1]
    chosen = regulate.regulate(q, k, v, lse, idx, 5, ak, av, 0, softmax_scale=0.25, _config={"block_n": 16})
    want = reference.select_reference(reference.saliency_reference(q, k, lse, idx, 0.25), 5)
    assert torch.equal(chosen, want)
