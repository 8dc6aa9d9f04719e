"""Evict3R against the fork's golden outputs; RegulatedEvict3R against RegVGGT's schedule; both on synthetic frames."""

import math

import pytest
import torch

import regvggt
from regvggt.memory import Evict3R, FrameInfo, FullCache, RegulatedEvict3R
from regvggt.memory.baselines import evict3r as evict3r_module
from regvggt.model import StreamVGGT, StreamVGGTConfig

from helpers import GOLDEN_OUTPUTS as OUTPUTS, assert_matches_golden, golden_model, load_golden

pytestmark = pytest.mark.usefixtures("one_thread")


class Recorded:
    """Wraps a policy's end_frame: per frame, each layer's origins and eviction score before eviction,
    the layer variances and the rows each layer was told to keep."""

    def __init__(self, policy):
        self.policy, self.frames = policy, []
        inner_end, inner_keep = policy.end_frame, policy.layer_keep

        def end_frame(memory, camera_memory, frame):
            pending = memory[0].shared.get("evict3r_variance")
            self.frames.append({
                "origins": [m.origins().clone() for m in memory],
                "score": [m.rows["score"] / (m.rows["exposure"].float() + 1e-6) for m in memory],
                "variance": None if pending is None else torch.stack([pending[i] for i in range(len(memory))]),
                "caps": [len(m) for m in memory],
            })
            inner_end(memory, camera_memory, frame)

        def layer_keep(memory, alphas, frame):
            keep = inner_keep(memory, alphas, frame)
            self.frames[-1].update(alphas=alphas.tolist(), keep=keep)
            return keep

        policy.end_frame, policy.layer_keep = end_frame, layer_keep


# ----------------------------------------------------------------------------- golden fixture


@pytest.fixture(scope="module")
def fixture():
    return load_golden("evict3r_tiny_s0.pt", "baselines_tiny_s0_model.pt")


@pytest.fixture(scope="module")
def streamed(fixture):
    """Per frame: predictions, memory report; and the recorder of the policy's internals."""
    p = fixture["params"]
    rec = Recorded(Evict3R(p["P"], p["temp"], p["len_frames"], score_dtype=getattr(torch, p["score_dtype"])))
    session = golden_model(fixture).stream(policy=rec.policy, dtype=torch.float64)
    frames = []
    for img in fixture["images"]:
        pred = session.step(img, return_tokens=True)
        rep = session.memory()
        frames.append((pred, rep, rep.origins, rep.camera_origins))
    return frames, rec


def test_fixture_is_this_rule(fixture):
    assert fixture["upstream"].startswith("soroush-mim/evict3r")
    assert evict3r_module.UPSTREAM.split("@")[1] in fixture["upstream"]
    p = fixture["params"]
    assert set(p) == {"eviction", "P", "temp", "len_frames", "merge_tokens", "score_dtype"}
    assert p["eviction"] is True and p["merge_tokens"] is False
    assert p["len_frames"] == fixture["images"].shape[0]


@pytest.mark.parametrize("name", OUTPUTS)
def test_outputs_match_upstream(fixture, streamed, name):
    frames, _ = streamed
    assert len(frames) == len(fixture["outputs"]) == fixture["images"].shape[0]
    for t, ((pred, *_), ref) in enumerate(zip(frames, fixture["outputs"])):
        assert_matches_golden(pred, ref, name, t)


def test_cache_rows_match_upstream(fixture, streamed):
    frames, _ = streamed
    n = fixture["tokens_per_frame"]
    for t, (_, rep, origins, _) in enumerate(frames):
        assert rep.tokens_per_layer == fixture["cache_len"][t].tolist(), f"frame {t}"
        for layer, (ours, theirs) in enumerate(zip(origins, fixture["kept"][t])):
            # upstream compacts in place: rows stay in stream order, every head the same rows
            assert torch.equal(ours[0].expand_as(theirs), theirs), f"frame {t} layer {layer}"
            assert bool((ours[0] == ours[0, :1]).all()), f"frame {t} layer {layer}: heads differ"
    # the fixture does evict: fewer rows than tokens seen from frame 4 on, none at the last frame
    lengths = fixture["cache_len"]
    assert bool((lengths[4:-1] < n * torch.arange(5, lengths.shape[0])[:, None]).all())
    assert torch.equal(lengths[-1], lengths[-2] + n)


def test_camera_cache_matches_upstream(fixture, streamed):
    frames, _ = streamed
    for t, (_, rep, _, camera_origins) in enumerate(frames):
        assert rep.camera_tokens_per_layer == fixture["camera_cache_len"][t].tolist(), f"frame {t}"
        for block, (ours, theirs) in enumerate(zip(camera_origins, fixture["camera_kept"][t])):
            assert torch.equal(ours[0].expand_as(theirs), theirs), f"frame {t} block {block}"


def test_scores_and_variances_match_upstream_trace(fixture, streamed):
    """The fork's float16 running sums / exposure (as float32) bit for bit, and the evicted rows."""
    _, rec = streamed
    trace = fixture["trace"]
    for j, theirs in enumerate(trace["layer_variance"]):  # frames 1 .. T-2
        ours = rec.frames[j + 1]["variance"]
        torch.testing.assert_close(ours, theirs, rtol=1e-12, atol=0)
    evicted = [t for t in range(1, len(rec.frames)) if rec.frames[t].get("keep")
               and any(k < c for k, c in zip(rec.frames[t]["keep"], rec.frames[t]["caps"]))]
    assert evicted == list(trace["evict_frame"])
    for e, t in enumerate(trace["evict_frame"]):
        before, after = rec.frames[t], rec.frames[t + 1]["origins"]  # after: the kept rows, then frame t + 1
        for layer, removed in enumerate(trace["removed"][e]):
            assert torch.equal(before["score"][layer][0, 0], trace["scores"][e][layer]), f"frame {t} layer {layer}"
            rows = before["origins"][layer][0, 0]
            keep = torch.ones(rows.shape[0], dtype=torch.bool)
            keep[removed] = False
            assert before["keep"][layer] == int(keep.sum()), f"frame {t} layer {layer}"
            assert torch.equal(after[layer][0, 0, : before["keep"][layer]], rows[keep]), f"frame {t} layer {layer}"


# ----------------------------------------------------------------------------- synthetic frames

B, H, D = 2, 2, 16
PH, PW = 4, 5
SPECIAL = 5
N = SPECIAL + PH * PW  # 25


def frame_info(t: int, layers: int) -> FrameInfo:
    return FrameInfo(index=t, num_tokens=N, patch_hw=(PH, PW), patch_start_idx=SPECIAL, num_layers=layers)


def frames(count: int, seed: int, b: int = B):
    g = torch.Generator().manual_seed(seed)
    return [tuple(torch.randn(b, N, H, D, generator=g, dtype=torch.float64) for _ in range(3)) for _ in range(count)]


def run(policy, data, layers):
    """Every frame through every layer, then end_frame; -> memories, per-frame (origins, score, exposure)
    of every layer before end_frame."""
    mems = policy.new_memory(layers)
    before = []
    for t, (q, k, v) in enumerate(data):
        for mem in mems:
            policy.attend(mem, q, k, v, frame_info(t, layers))
        before.append([(m.origins().clone(), m.rows["score"].clone(), m.rows["exposure"].clone()) for m in mems])
        policy.end_frame(mems, [], frame_info(t, layers))
        yield t, mems, before[-1]


def dense_scores(data):
    """Upstream's running float16 sums without eviction, from dense float64 attention
    -> per frame: sums (B, L), variance of the attention received (mean over the batch) or None."""
    sums, out = None, []
    keys = []
    for t, (q, k, _) in enumerate(data):
        keys.append(k)
        b = k.shape[0]
        variance = None
        if t == 0:
            sums = torch.full((b, N), math.inf, dtype=torch.float16)
        else:
            ctx = torch.cat(keys, dim=1).transpose(1, 2)  # (B,H,L,D)
            p = torch.softmax(q.transpose(1, 2) @ ctx.transpose(-1, -2) / math.sqrt(D), dim=-1)  # (B,H,N,L)
            got = p.mean(dim=1).sum(dim=1)  # (B,L): mean over heads, sum over queries
            variance = got.var(dim=-1, unbiased=False).mean()
            fresh = (got * ctx.shape[2]).to(torch.float16)
            fresh[:, :-N] += sums
            fresh[:, -N : -N + SPECIAL] = math.inf
            sums = fresh
        out.append((sums, variance))
    return out


def test_running_scores_are_upstreams_float16_sums():
    data = frames(5, seed=21)
    want = dense_scores(data)
    rec = Recorded(Evict3R(P=50.0, num_frames=5))  # a budget nothing exceeds
    for t, mems, before in run(rec.policy, data, layers=2):
        assert len(mems[0]) == (t + 1) * N
        sums, variance = want[t]
        for _, score, exposure in before:
            assert score.dtype == torch.float16
            assert torch.equal(score[:, 0], sums)
            frame_of_row = torch.arange(t + 1).repeat_interleave(N)
            assert torch.equal(exposure[:, 0], (t + 1 - frame_of_row).int().expand(B, -1))
        if t:
            torch.testing.assert_close(rec.frames[t]["variance"], variance.expand(2), rtol=1e-12, atol=0)


def test_each_sample_drops_its_lowest_scores():
    layers, T = 3, 6
    data = frames(T, seed=22)
    policy = Evict3R(P=0.45, temp=0.1, num_frames=T)
    evicted = differs = 0
    for t, mems, before in run(policy, data, layers):
        for mem, (origins, score, exposure) in zip(mems, before):
            ranking = score[:, 0] / (exposure[:, 0].float() + 1e-6)
            kept = mem.origins()  # (B,1,n,2)
            for s in range(B):
                listed = [tuple(r) for r in origins.expand(B, -1, -1, -1)[s, 0].tolist()]
                index = {r: i for i, r in enumerate(listed)}
                rows = set(listed)
                keep = {tuple(r) for r in kept[s, 0].tolist()}
                assert keep <= rows
                dropped = [index[r] for r in rows - keep]
                kept_i = [index[r] for r in keep]
                if dropped:
                    evicted += 1
                    assert ranking[s, dropped].max() <= ranking[s, kept_i].min()
                assert sum(f == 0 for f, _ in keep) == N  # the first frame stays
                assert sum(tok < SPECIAL for f, tok in keep if f > 0) == SPECIAL * t  # the special tokens stay
            assert torch.equal(kept[..., 0], kept[..., 0].sort(dim=-1).values)  # stream order kept
            differs += not torch.equal(kept[0], kept[1])
    assert evicted > 0 and differs > 0


def test_budget_below_the_protected_rows_keeps_the_first_frame_and_the_newest_specials():
    layers, T = 2, 6
    data = frames(T + 2, seed=23, b=1)
    policy = Evict3R(P=1.15 / T, num_frames=T)  # about 1.15 N rows per layer
    prev = []  # each layer's rows after the frame before
    for t, mems, _ in run(policy, data, layers):
        for mem in mems:
            kept = [tuple(r) for r in mem.origins()[0, 0].tolist()]
            if t == T - 1:  # the last frame of the T: not evicted
                assert len(kept) == len(prev[mem.layer]) + N
                assert kept[: len(prev[mem.layer])] == prev[mem.layer]
                continue
            if t == 0:
                continue
            assert N <= len(kept) < N + SPECIAL * t
            specials = [(f, tok) for f in range(1, t + 1) for tok in range(SPECIAL)]
            assert kept == [(0, tok) for tok in range(N)] + specials[len(specials) - (len(kept) - N):]
        prev = [[tuple(r) for r in m.origins()[0, 0].tolist()] for m in mems]


def test_layer_budgets_follow_the_inverse_variance_softmax():
    layers, T = 3, 6
    data = frames(T, seed=24, b=1)
    P, temp = 0.5, 0.05
    rec = Recorded(Evict3R(P=P, temp=temp, num_frames=T))
    for t, mems, _ in run(rec.policy, data, layers):
        info = rec.frames[-1]
        if t == 0:
            assert info["variance"] is None and "keep" not in info
            continue
        alphas = torch.softmax(-info["variance"] / temp, dim=0)
        assert info["alphas"] == alphas.tolist()
        if t == T - 1:
            assert info["keep"] is None
            continue
        for l, mem in enumerate(mems):
            # upstream: remove int(N(t+1) - P T L N alpha_l) of the N(t+1) rows seen, what is left of them at most
            removed = int(N * (t + 1) - T * layers * N * P * float(alphas[l]))
            assert len(mem) == min(info["caps"][l], N * (t + 1) - removed)


# ----------------------------------------------------------------------------- RegulatedEvict3R


def _spread(total, weights, caps):
    return evict3r_module._spread(total, weights, caps)


def test_spread_is_exact_capped_and_proportional():
    assert _spread(10, [0.5, 0.3, 0.2], [100] * 3) == [5, 3, 2]
    assert _spread(10, [0.7, 0.2, 0.1], [3, 100, 100]) == [3, 5, 2]  # 7 left: 4.67, 2.33
    assert _spread(7, [1 / 3] * 3, [10] * 3) == [3, 2, 2]  # ties: lower layer first
    assert _spread(12, [1.0, 0.0, 0.0], [5, 4, 6]) == [5, 4, 3]  # zero weights share what the capped cannot
    g = torch.Generator().manual_seed(3)
    for _ in range(50):
        w = torch.softmax(torch.randn(6, generator=g) * 3, 0).tolist()
        caps = torch.randint(1, 40, (6,), generator=g).tolist()
        total = int(torch.randint(0, sum(caps) + 1, (1,), generator=g))
        out = _spread(total, w, caps)
        assert sum(out) == total and all(0 <= o <= c for o, c in zip(out, caps))
        free = [i for i in range(6) if out[i] < caps[i]]
        if len(free) == 6:
            assert all(abs(o - total * wi) < 1 for o, wi in zip(out, w))


def _tiny_model(depth=6):
    torch.manual_seed(0)
    return StreamVGGT.from_config(StreamVGGTConfig.tiny(depth=depth, trunk_depth=1)).eval()


def test_regulated_evict3r_totals_follow_regvggt_schedule():
    model = _tiny_model()
    regulated, retention = [1, 2, 4], 0.2
    rec = Recorded(RegulatedEvict3R(retention=retention, regulated_layers=regulated, temp=0.01))
    session = model.stream(policy=rec.policy, dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    n = 5 + 2 * 3
    k = math.floor(retention * n)  # 2
    split = {True: 0, False: 0}  # frames where some layer's share exceeded its rows / none did
    for t in range(1, 8):
        session.step(torch.rand(3, 28, 42, generator=g, dtype=torch.float64))
        rep = session.memory()
        assert sum(rep.tokens_per_layer) == 6 * n + len(regulated) * (t - 1) * k, f"frame {t}"
        assert rep.camera_tokens_per_layer == [4 * t]  # the camera trunk is not evicted
        info = rec.frames[-1]
        if t == 1:
            continue
        total = sum(info["keep"])
        capped = any(total * a >= c for a, c in zip(info["alphas"], info["caps"]))
        split[capped] += 1
        for keep, cap, alpha in zip(info["keep"], info["caps"], info["alphas"]):
            assert keep <= cap
            if not capped:
                assert abs(keep - total * alpha) < 1  # softmax(-var / temp) shares, rounded
        assert rep.tokens_per_layer == info["keep"]
        # protected rows go last, the first frame's after the special tokens
        for before, after, rows in zip(info["origins"], rep.origins, rep.tokens_per_layer):
            first = [int((o[0, 0, :, 0] == 0).sum()) for o in (before, after)]
            special = [int(((o[0, 0, :, 0] > 0) & (o[0, 0, :, 1] < 5)).sum()) for o in (before, after)]
            assert first[1] == min(first[0], rows)
            assert special[1] == min(special[0], rows - first[1])
    assert split[True] and split[False]


@pytest.mark.parametrize("policy", [
    RegulatedEvict3R(retention=1.0, regulated_layers="all"),
    Evict3R(P=1.0e3, num_frames=4),
], ids=["regulated", "evict3r"])
def test_a_budget_over_everything_equals_full_cache(policy):
    model = _tiny_model(depth=4)
    g = torch.Generator().manual_seed(6)
    images = [torch.rand(3, 28, 42, generator=g, dtype=torch.float64) for _ in range(4)]
    full = model.stream(policy=FullCache(), dtype=torch.float64)
    ours = model.stream(policy=policy, dtype=torch.float64)
    for t, img in enumerate(images):
        want, got = full.step(img, return_tokens=True), ours.step(img, return_tokens=True)
        for name in OUTPUTS:
            torch.testing.assert_close(got[name], want[name], rtol=1e-12, atol=0, msg=f"frame {t} {name}")
        assert ours.memory().tokens_per_layer == [11 * (t + 1)] * 4


def test_regulated_evict3r_default_layers_on_a_reduced_model():
    with pytest.warns(UserWarning, match="default regulated layers"):
        RegulatedEvict3R().new_memory(6)
    with pytest.raises(ValueError, match=r"regulated_layers \[7\] do not exist"):
        RegulatedEvict3R(regulated_layers=[1, 7]).new_memory(6)
    info = FrameInfo(index=3, num_tokens=1041, patch_hw=(28, 37), patch_start_idx=5, num_layers=24)
    assert RegulatedEvict3R().total(info) == 24 * 1041 + 7 * 3 * 10


# ----------------------------------------------------------------------------- arguments


def test_arguments():
    assert Evict3R(0.4, num_frames=12).temp == 0.5  # upstream's default
    e = Evict3R(0.4, 0.1, 12, score_dtype="float32")
    assert (e.P, e.temp, e.num_frames, e.score_dtype) == (0.4, 0.1, 12, torch.float32)
    assert "Evict3R(P=0.4, temp=0.1, num_frames=12" in repr(e)
    for bad in (0, -0.5, math.nan, math.inf, True, "0.4"):
        with pytest.raises(ValueError, match=f"P must be a positive finite number, got {bad!r}"):
            Evict3R(bad, num_frames=12)
    with pytest.raises(ValueError, match="temp must be a positive finite number, got 0"):
        Evict3R(0.4, 0, 12)
    with pytest.raises(TypeError, match="Evict3R needs num_frames"):
        Evict3R(0.4)
    for bad in (0, 2.5, True):
        with pytest.raises(ValueError, match=f"num_frames must be a positive int, got {bad!r}"):
            Evict3R(0.4, num_frames=bad)
    for bad in (torch.int8, "half", 16):
        with pytest.raises(TypeError, match="score_dtype must be one of"):
            Evict3R(0.4, num_frames=12, score_dtype=bad)
    r = RegulatedEvict3R(0.05, temp=0.3, score_dtype=torch.float32)
    assert (r.retention, r.temp, r.score_dtype) == (0.05, 0.3, torch.float32)
    with pytest.raises(ValueError, match="retention must be a number in \\[0, 1\\], got 1.5"):
        RegulatedEvict3R(1.5)
    with pytest.raises(ValueError, match="temp must be a positive finite number, got -1"):
        RegulatedEvict3R(temp=-1)
    with pytest.raises(ValueError, match="regulated_layers must be 'all'"):
        RegulatedEvict3R(regulated_layers="some")
    assert isinstance(regvggt.Evict3R(0.4, num_frames=3), regvggt.memory.MemoryPolicy)
