"""XStreamVGGT: the fork's own golden outputs on the tiny model, and its pruning rule on synthetic q/k/v."""

import pytest
import torch

from regvggt.memory import FrameInfo, XStreamVGGT
from regvggt.memory.baselines.xstreamvggt import UPSTREAM
from regvggt.ops.reference import attention_reference

from helpers import GOLDEN_OUTPUTS as OUTPUTS, assert_matches_golden, golden_model, load_golden

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- golden fixture


@pytest.fixture(scope="module")
def fixture():
    return load_golden("xstreamvggt_tiny_s0.pt", "baselines_tiny_s0_model.pt")


@pytest.fixture(scope="module")
def streamed(fixture):
    """Every frame's predictions and memory report of the tiny model under the fixture's knobs."""
    params = fixture["params"]
    policy = XStreamVGGT(params["KV_CACHE_SIZE"], pool_size=params["KV_POOL_SIZE"])
    session = golden_model(fixture).stream(policy=policy, dtype=torch.float64)
    out = []
    for img in fixture["images"]:
        pred = session.step(img, return_tokens=True)
        rep = session.memory()
        out.append((pred, rep.tokens_per_layer, rep.origins, rep.camera_tokens_per_layer, rep.camera_origins))
    return out


def test_fixture_is_this_rule(fixture):
    assert fixture["upstream"] == UPSTREAM
    assert fixture["params"]["KV_PRUNE_MODE"] == "XStreamVGGT"


@pytest.mark.parametrize("name", OUTPUTS)
def test_outputs_match_upstream_every_frame(fixture, streamed, name):
    assert len(streamed) == len(fixture["outputs"])
    for t, ((pred, *_), ref) in enumerate(zip(streamed, fixture["outputs"])):
        assert_matches_golden(pred, ref, name, t)


def test_global_cache_matches_upstream_every_frame(fixture, streamed):
    for t, (_, lengths, origins, _, _) in enumerate(streamed):
        assert lengths == fixture["cache_len"][t].tolist(), f"frame {t}"
        for layer, want in enumerate(fixture["kept"][t]):
            # the fork gathers its kept rows in ascending cache position, i.e. stream order: compared as is
            got = origins[layer][0]
            assert torch.equal(got, want), f"frame {t} layer {layer}: kept rows differ"


def test_camera_cache_matches_upstream_every_frame(fixture, streamed):
    for t, (_, _, _, lengths, origins) in enumerate(streamed):
        assert lengths == fixture["camera_cache_len"][t].tolist(), f"frame {t}"
        for block, want in enumerate(fixture["camera_kept"][t]):
            assert torch.equal(origins[block][0], want), f"frame {t} trunk block {block}: kept rows differ"


# ----------------------------------------------------------------------------- the rule on synthetic q/k/v

B, H, D = 2, 3, 8
SPECIAL, PH, PW = 5, 3, 4
N = SPECIAL + PH * PW  # 17


def prune_reference(k, v, q, cap, pool, specials):
    """The rule in the fork's layout: cache k/v (B,H,T,D) with the frame's q (B,H,n,D) last -> pruned k, v, rows."""
    b, h, total, d = k.shape
    n = q.shape[2]
    rows = torch.arange(total).expand(b, total)
    if total <= cap or total - 2 * n <= 0:
        return k, v, rows
    queries = [q[:, :, :specials]]
    patches = q[:, :, specials:]
    for start in range(0, patches.shape[2], pool):  # per head, runs of `pool` patch queries in stream order
        queries.append(patches[:, :, start : start + pool].mean(2, keepdim=True))
    qs = torch.cat(queries, dim=2).mean(1)  # (B, Q, D)
    ks = k[:, :, n : total - n].mean(1)  # (B, P, D)
    score = torch.einsum("bqd,bpd->bqp", qs, ks).mean(1)
    keep = []
    for i in range(b):
        order = sorted(range(score.shape[1]), key=lambda j: -score[i, j].item())[: max(0, cap - 2 * n)]
        keep.append(list(range(n)) + sorted(j + n for j in order) + list(range(total - n, total)))
    idx = torch.tensor(keep)
    gather = idx[:, None, :, None].expand(-1, h, -1, d)
    return k.gather(2, gather), v.gather(2, gather), idx


def frame_info(t):
    return FrameInfo(index=t, num_tokens=N, patch_hw=(PH, PW), patch_start_idx=SPECIAL, num_layers=1)


@pytest.mark.parametrize(
    "cap, pool",
    [(42, 5), (2 * N + 1, 4), (3 * N + 3, 16), (2 * N, 1), (N - 4, 5), (200, 3)],
    ids=["cap42-pool5", "one-middle-row", "pool-over-all-patches", "cap-2N", "cap-below-N", "never-full"],
)
def test_global_layer_follows_reference(cap, pool):
    g = torch.Generator().manual_seed(cap * 31 + pool)
    policy = XStreamVGGT(cap, pool_size=pool)
    mem = policy.new_memory(1)[0]
    ref_k = ref_v = None
    origin = torch.zeros(B, 0, 2, dtype=torch.int64)  # (frame, token) of each reference row
    for t in range(7):
        q, k, v = (torch.randn(B, N, H, D, generator=g, dtype=torch.float64) for _ in range(3))
        out = policy.attend(mem, q, k, v, frame_info(t))
        want, _ = attention_reference(q, k, v, ref_k, ref_v)
        torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
        kh, vh = k.transpose(1, 2), v.transpose(1, 2)
        ref_k = kh if ref_k is None else torch.cat((ref_k, kh), 2)
        ref_v = vh if ref_v is None else torch.cat((ref_v, vh), 2)
        new = torch.stack((torch.full((N,), t), torch.arange(N)), -1).expand(B, N, 2)
        origin = torch.cat((origin, new), 1)
        ref_k, ref_v, rows = prune_reference(ref_k, ref_v, q.transpose(1, 2), cap, pool, SPECIAL)
        origin = origin.gather(1, rows[..., None].expand(-1, -1, 2))
        assert len(mem) == ref_k.shape[2] == ((t + 1) * N if (t + 1) * N <= max(cap, 2 * N) else max(cap, 2 * N))
        torch.testing.assert_close(mem.arena.k, ref_k, rtol=0, atol=0)
        torch.testing.assert_close(mem.arena.v, ref_v, rtol=0, atol=0)
        assert torch.equal(mem.origins().expand(B, H, -1, 2), origin[:, None].expand(B, H, -1, 2))
        assert mem.arena.capacity <= max(cap, 2 * N) + N  # room never grows past what the rule can hold


@pytest.mark.parametrize("cap", [6, 2, 1])
def test_camera_trunk_follows_reference(cap):
    g = torch.Generator().manual_seed(cap)
    policy = XStreamVGGT(cap, pool_size=16)
    mem = policy.new_camera_memory(1)[0]
    ref_k = ref_v = None
    origin = torch.zeros(B, 0, 2, dtype=torch.int64)
    for t in range(4):
        for it in range(4):
            q, k, v = (torch.randn(B, 1, H, D, generator=g, dtype=torch.float64) for _ in range(3))
            out = policy.camera_attend(mem, q, k, v, frame_info(t), it)
            want, _ = attention_reference(q, k, v, ref_k, ref_v)
            torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
            kh, vh = k.transpose(1, 2), v.transpose(1, 2)
            ref_k = kh if ref_k is None else torch.cat((ref_k, kh), 2)
            ref_v = vh if ref_v is None else torch.cat((ref_v, vh), 2)
            origin = torch.cat((origin, torch.tensor([t, it]).expand(B, 1, 2)), 1)
            # N = 1: the one query is the scoring query (it stands where the fork's special tokens do)
            ref_k, ref_v, rows = prune_reference(ref_k, ref_v, q.transpose(1, 2), cap, 16, specials=5)
            origin = origin.gather(1, rows[..., None].expand(-1, -1, 2))
            assert len(mem) == min(4 * t + it + 1, max(cap, 2))
            torch.testing.assert_close(mem.arena.k, ref_k, rtol=0, atol=0)
            assert torch.equal(mem.origins().expand(B, H, -1, 2), origin[:, None].expand(B, H, -1, 2))


def test_scoring_queries_pool_runs_in_stream_order():
    policy = XStreamVGGT(100, pool_size=5)
    q = torch.arange(2 * 17 * 1 * 1, dtype=torch.float64).reshape(2, 17, 1, 1)  # one head, D = 1: q = token index
    got = policy.scoring_queries(q, specials=5)[0, :, 0]
    # tokens 0..4 as they are, then runs 5..9, 10..14 and the short run 15..16
    assert got.tolist() == [0, 1, 2, 3, 4, 7, 12, 15.5]


# ----------------------------------------------------------------------------- arguments


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "42"])
def test_cache_size_argument(bad):
    with pytest.raises(ValueError, match=r"cache_size must be a positive int, got"):
        XStreamVGGT(bad)


@pytest.mark.parametrize("bad", [0, -1, 1.5, False, None])
def test_pool_size_argument(bad):
    with pytest.raises(ValueError, match=r"pool_size must be a positive int, got"):
        XStreamVGGT(42, pool_size=bad)


def test_defaults_and_repr():
    policy = XStreamVGGT(2048)
    assert (policy.cache_size, policy.pool_size) == (2048, 16)
    assert repr(policy) == "XStreamVGGT(cache_size=2048, pool_size=16)"
