"""KVArena: growth, reserve, anchor order, OOM safety, byte accounting."""

import pytest
import torch

import regvggt


def _kv(s, b=1, h=2, d=16, dtype=torch.float32):
    return torch.randn(b, s, h, d, dtype=dtype), torch.randn(b, s, h, d, dtype=dtype)


def test_append_grows_geometrically_and_keeps_order():
    arena = regvggt.KVArena(1, 2, 16)
    assert len(arena) == 0 and arena.capacity == 0 and arena.nbytes == 0
    chunks, resizes, last_cap = [], 0, 0
    for s in [7, 3, 1, 1, 5, 2, 9, 1, 1, 1, 4]:
        k, v = _kv(s)
        arena.append(k, v)
        chunks.append((k, v))
        resizes += arena.capacity != last_cap
        last_cap = arena.capacity
        assert arena.capacity <= len(arena) + max(len(arena) // 32, 4 * 9)  # room for 4 of the largest appends
    total = sum(c[0].shape[1] for c in chunks)
    assert len(arena) == total and resizes <= 6  # geometric: O(log n) resizes
    torch.testing.assert_close(arena.k, torch.cat([c[0] for c in chunks], 1).transpose(1, 2))
    torch.testing.assert_close(arena.v, torch.cat([c[1] for c in chunks], 1).transpose(1, 2))
    assert arena.k.shape == (1, 2, total, 16)


def test_reserve_preallocates_without_moving_rows():
    arena = regvggt.KVArena(2, 3, 32, dtype=torch.float16)
    k, v = _kv(5, 2, 3, 32, torch.float16)
    arena.append(k, v)
    arena.reserve(100)
    assert arena.capacity == 100 and len(arena) == 5
    storage = arena._k.data_ptr()
    for _ in range(95):
        arena.append(*_kv(1, 2, 3, 32, torch.float16))
    assert arena._k.data_ptr() == storage  # no reallocation within the reservation
    torch.testing.assert_close(arena.k[:, :, :5], k.transpose(1, 2))
    arena.reserve(10)  # smaller than the capacity: no-op
    assert arena.capacity == 100


def test_byte_accounting():
    arena = regvggt.KVArena(2, 4, 64, dtype=torch.bfloat16, capacity=10)
    arena.append(*_kv(3, 2, 4, 64, torch.bfloat16))
    row = 2 * 2 * 4 * 64 * 2  # K and V, batch 2, 4 heads, 64 dims, 2 bytes
    assert arena.nbytes == 10 * row and arena.used_bytes == 3 * row


def test_oom_leaves_the_arena_intact(monkeypatch):
    arena = regvggt.KVArena(1, 2, 16, capacity=4)
    k, v = _kv(4)
    arena.append(k, v)

    def fail(capacity):
        raise torch.OutOfMemoryError(f"simulated: no room for {capacity} rows")

    monkeypatch.setattr(arena, "_empty", fail)
    with pytest.raises(torch.OutOfMemoryError):
        arena.append(*_kv(3))
    assert len(arena) == 4 and arena.capacity == 4
    torch.testing.assert_close(arena.k, k.transpose(1, 2))
    monkeypatch.undo()
    arena.append(*_kv(3))  # still usable afterwards
    assert len(arena) == 7


@pytest.mark.parametrize("grow", ["append", "reserve", "regulate"])
def test_oom_on_the_second_buffer_leaves_the_arena_exactly_as_before(monkeypatch, grow):
    """K's new buffer is allocated, V's fails: neither may be swapped in (k, v, capacity, len, contents)."""
    arena = regvggt.KVArena(1, 2, 16, capacity=5)
    arena.append(*_kv(5))
    before = (arena._k, arena._v, arena.capacity, len(arena), arena.k.clone(), arena.v.clone())
    real, calls = arena._empty, []

    def second_fails(capacity):
        calls.append(capacity)
        if len(calls) % 2 == 0:
            raise torch.OutOfMemoryError(f"simulated: no room for {capacity} rows")
        return real(capacity)

    monkeypatch.setattr(arena, "_empty", second_fails)
    with pytest.raises(torch.OutOfMemoryError):
        if grow == "append":
            arena.append(*_kv(3))
        elif grow == "reserve":
            arena.reserve(40)
        else:
            q, k, v = torch.randn(1, 6, 2, 16), *_kv(6)
            arena.regulate(q, k, v, torch.zeros(1, 2, 6), topk=2, backend="reference")
    assert calls  # a resize was tried
    assert arena._k is before[0] and arena._v is before[1]
    assert (arena.capacity, len(arena)) == before[2:4]
    assert torch.equal(arena.k, before[4]) and torch.equal(arena.v, before[5])
    monkeypatch.undo()
    k, v = _kv(3)
    arena.append(k, v)  # and it goes on as if nothing happened
    assert torch.equal(arena.k[:, :, :5], before[4]) and torch.equal(arena.v[:, :, 5:], v.transpose(1, 2))


def test_single_row_appends_resize_logarithmically():
    arena, resizes = regvggt.KVArena(1, 1, 16, capacity=1), 0
    for _ in range(4000):
        cap = arena.capacity
        arena.append(*_kv(1, h=1))
        resizes += arena.capacity != cap
        # little unused room: 1/32 of the arena, or 4 appends while it is small
        assert arena.capacity <= len(arena) + max(cap // 32, 4)
    assert len(arena) == 4000 and resizes <= 150


def test_oom_on_growth_falls_back_to_the_exact_size(monkeypatch):
    arena = regvggt.KVArena(1, 2, 16, capacity=8)
    arena.append(*_kv(8))
    real = arena._empty

    def tight(capacity):
        if capacity > 9:
            raise torch.OutOfMemoryError("simulated")
        return real(capacity)

    monkeypatch.setattr(arena, "_empty", tight)
    arena.append(*_kv(1))
    assert arena.capacity == 9 and len(arena) == 9


def test_clear_keeps_storage():
    arena = regvggt.KVArena(1, 2, 16)
    arena.append(*_kv(6))
    cap = arena.capacity
    arena.clear()
    assert len(arena) == 0 and arena.capacity == cap and arena.used_bytes == 0
    assert "len=0" in repr(arena)


@pytest.mark.parametrize("head_specific", [True, False])
def test_gqa_regulation_ranks_each_kv_heads_summed_saliency(head_specific):
    """4 query heads over 2 K/V heads: each K/V head keeps the top-k of its group's summed saliency."""
    from regvggt.ops import reference

    q = torch.randn(2, 9, 4, 16)
    k, v = torch.randn(2, 9, 2, 16), torch.randn(2, 9, 2, 16)
    anchor_k, anchor_v = torch.randn(2, 9, 2, 16), torch.randn(2, 9, 2, 16)
    idx = torch.tensor([0, 2, 4, 6, 8])
    for backend in ("reference", "cuda"):
        arena = regvggt.KVArena(2, 2, 16)
        arena.append(anchor_k, anchor_v)
        out = regvggt.regulated_attention(q, k, v, arena, saliency_queries=idx, topk=3, head_specific=head_specific,
                                          backend=backend)
        want_out, lse = reference.attention_reference(q, k, v, anchor_k.transpose(1, 2), anchor_v.transpose(1, 2))
        torch.testing.assert_close(out, want_out)
        sal = reference.saliency_reference(q, k, lse, idx)
        assert sal.shape == (2, 2, 9)
        chosen = reference.select_reference(sal, 3, head_specific)
        gathered = k.transpose(1, 2).gather(2, chosen[..., None].expand(-1, -1, -1, 16))
        torch.testing.assert_close(arena.k[:, :, 9:], gathered)
        assert len(arena) == 12


def test_truncate_forgets_the_last_rows():
    arena = regvggt.KVArena(1, 2, 8, dtype=torch.float64, device="cpu")
    k, v = torch.randn(1, 5, 2, 8, dtype=torch.float64), torch.randn(1, 5, 2, 8, dtype=torch.float64)
    arena.append(k, v)
    arena.truncate(3)
    assert len(arena) == 3 and torch.equal(arena.k, k[:, :3].transpose(1, 2))
    for bad in (-1, 4):
        with pytest.raises(ValueError, match="cannot truncate"):
            arena.truncate(bad)
    assert len(arena) == 3
