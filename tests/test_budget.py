"""The equal-budget protocol: RegVGGT's total and each policy's knob (regvggt.memory.budget)."""

import inspect
import math

import pytest
import torch

import regvggt
from regvggt.memory import Evict3R, FullCache, InfiniteVGGT, RegVGGT, XStreamVGGT
from regvggt.memory.budget import (
    budget_caveat,
    budget_shortfall,
    equal_budget,
    policy_at_equal_budget,
    policy_total,
    retention_for_topk,
)
from regvggt.model.config import StreamVGGTConfig


def test_official_total_hand_computed():
    b = equal_budget(1041, 1000)  # N = 1041 (518x392), T = 1000, gamma = 0.01 -> 10 per frame
    assert b.regulated_layers == tuple(range(10, 17))
    assert b.total == 24 * 1041 + 7 * 999 * 10 == 94_914
    assert b.per_layer == b.xstream_cache_size == 94_914 // 24 == 3954
    assert b.infinite_total_budget == 94_914
    assert math.isclose(b.evict3r_P, 94_914 / (1000 * 24 * 1041))
    assert b.topk == 10


@pytest.mark.parametrize(
    "n, t, gamma, layers, regulated, total",
    [
        (1041, 1, 0.01, 24, None, 24 * 1041),  # only the anchor
        (1041, 50, 0.01, 24, None, 24 * 1041 + 7 * 49 * 10),
        (1041, 300, 0.02, 24, None, 24 * 1041 + 7 * 299 * 20),
        (100, 10, 0.29, 24, None, 2400 + 7 * 9 * 29),  # 0.29 * 100 is 28.999... in floats: exact floor is 29
        (17, 8, 0.6, 4, [2], 4 * 17 + 1 * 7 * 10),
        (17, 8, 0.6, 4, "all", 4 * 17 + 4 * 7 * 10),
        (17, 5, 0.01, 4, [1, 2], 4 * 17),  # floor(0.17) = 0: nothing regulated is kept
    ],
)
def test_total_hand_computed(n, t, gamma, layers, regulated, total):
    assert equal_budget(n, t, gamma, num_layers=layers, regulated_layers=regulated).total == total


def test_total_agrees_with_regvggt_budget():
    # every regulated layer holds regvggt_budget(N, T); the others the anchor N
    b = equal_budget(257, 40, 0.05)
    assert b.total == 17 * 257 + 7 * regvggt.regvggt_budget(257, 40, 0.05)


@pytest.mark.parametrize("bad", [dict(num_tokens=0), dict(num_frames=0), dict(retention=1.5),
                                 dict(regulated_layers=[24]), dict(regulated_layers="some"), dict(num_tokens=2.0)])
def test_bad_arguments(bad):
    kw = dict(num_tokens=17, num_frames=3, retention=0.1, num_layers=24, **{})
    kw.update(bad)
    with pytest.raises(ValueError):
        equal_budget(**kw)


def test_knobs_of_the_built_policies():
    b = equal_budget(1041, 1000)
    x = policy_at_equal_budget("xstream", b)
    assert isinstance(x, XStreamVGGT) and x.cache_size == 3954 and x.pool_size == 16
    assert policy_at_equal_budget("xstream", b, pool_size=5).pool_size == 5
    i = policy_at_equal_budget("infinite", b)
    assert isinstance(i, InfiniteVGGT) and i.total_budget == 94_914
    r = policy_at_equal_budget("regvggt", b)
    assert isinstance(r, RegVGGT) and r.retention == 0.01 and r.regulated_layers == frozenset(range(10, 17))
    assert isinstance(policy_at_equal_budget("full", b), FullCache)
    re3 = policy_at_equal_budget("regulated_evict3r", equal_budget(17, 8, 0.6, num_layers=4))
    assert re3.retention == 0.6 and re3.regulated_layers == frozenset({2})
    with pytest.raises(ValueError, match="unknown policy"):
        policy_at_equal_budget("streamvggt", b)
    with pytest.raises(TypeError, match="EqualBudget"):
        policy_at_equal_budget("regvggt", 94_914)


def _has_new_evict3r():
    return "P" in inspect.signature(Evict3R.__init__).parameters


@pytest.mark.skipif(not _has_new_evict3r(), reason="Evict3R(P, temp, num_frames, ...) has not landed yet")
def test_evict3r_knob():
    b = equal_budget(1041, 1000)
    e = policy_at_equal_budget("evict3r", b)
    assert math.isclose(e.P * 1000 * 24 * 1041, b.total)


@pytest.mark.parametrize(
    "kw",
    [dict(anchor=False), dict(regulated_layers="all"), dict(regulated_layers=range(0, 10)),
     dict(regulated_layers=[20, 21, 22, 23]), dict(head_specific=False), dict(query_stride=3)],
)
def test_ablations_at_the_same_total(kw):
    b = equal_budget(1041, 300)
    p = policy_at_equal_budget("regvggt", b, **dict(kw))
    layers = 24 if p.regulated_layers == "all" else len(p.regulated_layers)
    k = regvggt.memory.retained_per_frame(p.retention, 1041)
    total = (layers * 300 * k) if not p.anchor else 24 * 1041 + layers * 299 * k
    assert total == policy_total("regvggt", b, p)
    # the largest per-frame k that stays within the total: one more would exceed it
    over = (layers * 300 * (k + 1)) if not p.anchor else 24 * 1041 + layers * 299 * (k + 1)
    assert total <= b.total < over
    for name in ("head_specific", "query_stride", "anchor"):
        if name in kw:
            assert getattr(p, name) == kw[name]


def test_retention_for_topk_is_exact():
    for n in (17, 100, 1041, 1369):
        for k in range(0, n + 1, max(1, n // 37)):
            assert regvggt.memory.retained_per_frame(retention_for_topk(k, n), n) == k


def test_shortfall_and_caveat():
    # InfiniteVGGT's uniform first split must hold the anchor in every layer: 4 * 17 = 68 rows at least
    assert budget_shortfall("infinite", equal_budget(17, 2, 0.01, num_layers=4)) is None  # exactly 17 each
    tight = equal_budget(17, 1, 0.01, num_layers=4)
    object.__setattr__(tight, "total", 67)
    assert "fewer than the first frame" in budget_shortfall("infinite", tight)
    # XStreamVGGT keeps the first and current frame: 2N per layer beats a smaller cap
    assert "2N = 2082" in budget_caveat("xstream", equal_budget(1041, 50))
    assert budget_caveat("xstream", equal_budget(1041, 1000)) is None


# --------------------------------------------------------------------------- #
# Streaming through a tiny model with the knob keeps within the total
# --------------------------------------------------------------------------- #

N_TINY, T_TINY, GAMMA = 17, 8, 0.6  # 70x56 -> 56x42 frames; total = 4*17 + 7*10 = 138, 34 per layer (= 2N)


@pytest.fixture(scope="module")
def tiny_stream(one_thread):
    torch.manual_seed(0)
    model = regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())
    frames = [torch.rand(3, 42, 56) for _ in range(T_TINY)]

    def run(policy):
        session = model.stream(policy=policy)
        totals = []
        for f in frames:
            session.step(f)
            totals.append(sum(session.memory().tokens_per_layer))
        return totals

    return run


def _budget():
    return equal_budget(N_TINY, T_TINY, GAMMA, num_layers=4)


@pytest.mark.parametrize("name", ["regvggt", "xstream", "infinite", "regulated_evict3r"])
def test_stream_keeps_within_total(tiny_stream, name):
    b = _budget()
    assert b.total == 138 and b.xstream_cache_size == 34 and b.regulated_layers == (2,)
    totals = tiny_stream(policy_at_equal_budget(name, b))
    assert totals[-1] <= b.total
    assert max(totals) <= b.total  # the rule caps every frame, not only the last
    if name == "regvggt":
        assert totals[-1] == b.total  # RegVGGT fills its total exactly


@pytest.mark.skipif(not _has_new_evict3r(), reason="Evict3R(P, temp, num_frames, ...) has not landed yet")
def test_stream_evict3r_within_total(tiny_stream):
    b = _budget()
    totals = tiny_stream(policy_at_equal_budget("evict3r", b))
    # Evict3R evicts after frames 2..T-1 (none after the last); its per-layer removal counts are truncated
    # to ints, which can leave up to one row per layer above P*T*L*N
    assert totals[-2] <= b.total + b.num_layers
