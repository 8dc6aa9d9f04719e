"""InfiniteVGGT: the fork's own golden outputs at a tiny size, and the rule against a plain re-statement of it."""

import pytest
import torch
import torch.nn.functional as F

import regvggt
from regvggt.memory import FrameInfo, InfiniteVGGT

from helpers import GOLDEN_OUTPUTS as OUTPUTS, assert_matches_golden, golden_model, load_golden

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- golden fixture


@pytest.fixture(scope="module")
def fixture():
    return load_golden("infinitevggt_tiny_s0.pt", "baselines_tiny_s0_model.pt")


@pytest.fixture(scope="module")
def streamed(fixture):
    """Per frame: predictions, memory report, the policy's budgets and layer scores after the frame."""
    session = golden_model(fixture).stream(policy=InfiniteVGGT(**fixture["params"]), dtype=torch.float64)
    frames = []
    for img in fixture["images"]:
        pred = session.step(img, return_tokens=True)
        rep = session.memory()
        state = session.memory_layers[0].shared["infinitevggt"]
        scores = None if state.scores is None else state.scores.clone()
        frames.append((pred, rep, rep.origins, rep.camera_origins, list(state.budgets), scores))
    return frames


def test_fixture_is_this_rule(fixture):
    assert fixture["upstream"] == regvggt.memory.baselines.infinitevggt.UPSTREAM
    assert set(fixture["params"]) == {"total_budget"}


@pytest.mark.parametrize("name", OUTPUTS)
def test_outputs_match_upstream(fixture, streamed, name):
    assert len(streamed) == len(fixture["outputs"]) == fixture["images"].shape[0]
    for t, ((pred, *_), ref) in enumerate(zip(streamed, fixture["outputs"])):
        assert_matches_golden(pred, ref, name, t)


def test_cache_rows_match_upstream(fixture, streamed):
    evicted = False
    for t, (_, rep, origins, _, _, _) in enumerate(streamed):
        assert rep.tokens_per_layer == fixture["cache_len"][t].tolist(), f"frame {t}"
        for layer, (ours, theirs) in enumerate(zip(origins, fixture["kept"][t])):
            # upstream keeps [anchor ; kept candidates in stream order]: the order itself is compared
            assert torch.equal(ours[0], theirs), f"frame {t} layer {layer}"
            # some head holds fewer than N tokens of the frame just attended: evicted before attention
            if t > 0:
                evicted |= bool(((theirs[..., 0] == t).sum(-1) < fixture["tokens_per_frame"]).any())
    assert evicted


def test_camera_cache_matches_upstream(fixture, streamed):
    for t, (_, rep, _, camera, _, _) in enumerate(streamed):
        assert rep.camera_tokens_per_layer == fixture["camera_cache_len"][t].tolist(), f"frame {t}"
        for block, (ours, theirs) in enumerate(zip(camera, fixture["camera_kept"][t])):
            assert torch.equal(ours[0], theirs), f"frame {t} block {block}"


def test_budgets_and_scores_match_upstream(fixture, streamed):
    trace = fixture["trace"]
    avg = {(t, layer): s for t, layer, s in trace["avg_scores"]}
    for t, (*_, budgets, scores) in enumerate(streamed):
        assert budgets == trace["budgets"][t].tolist(), f"frame {t}"
        if scores is None:
            assert not trace["layer_scores"][t].any(), f"frame {t}"
            continue
        assert torch.equal(scores.float(), trace["layer_scores"][t]), f"frame {t}"
        for layer in range(scores.shape[0]):
            if (t, layer) in avg:
                assert scores[layer].item() == pytest.approx(avg[t, layer], rel=1e-12, abs=0), (t, layer)
    assert trace["budgets"][-1].tolist() != trace["budgets"][0].tolist()  # the split did move


# ----------------------------------------------------------------------------- the rule on synthetic q/k/v

B, H, D = 2, 3, 8
PH, PW, SPECIAL = 3, 4, 5
N = SPECIAL + PH * PW  # 17


def frame_info(t: int, layers: int) -> FrameInfo:
    return FrameInfo(index=t, num_tokens=N, patch_hw=(PH, PW), patch_start_idx=SPECIAL, num_layers=layers)


def reference_stream(data, total_budget: int, layers: int):
    """The rule as upstream states it, head by head: caches (B,H,L,D) of every layer after each frame,
    with the outputs (B,N,H,D) of each layer's attention and the budgets of each frame."""
    caches = [None] * layers
    last = torch.zeros(layers)  # float32, as upstream keeps it
    origin = [None] * layers
    history = []
    for t, frame in enumerate(data):
        budgets = (torch.softmax((1.0 - last) / 0.5, dim=0) * total_budget).int().tolist()
        new_last = last.clone()
        outs = []
        for layer, (q, k, v) in enumerate(frame):
            q, k, v = (x.transpose(1, 2) for x in (q, k, v))
            tag = torch.stack((torch.full((N,), t), torch.arange(N)), -1).expand(B, H, N, 2)
            if caches[layer] is None:
                ck, cv, co = k, v, tag
            else:
                ck, cv = torch.cat((caches[layer][0], k), 2), torch.cat((caches[layer][1], v), 2)
                co = torch.cat((origin[layer], tag), 2)
            if ck.shape[2] > budgets[layer]:
                keep = budgets[layer] - N
                rows_k, rows_v, rows_o, means = [], [], [], []
                for b in range(B):
                    kb, vb, ob = [], [], []
                    for h in range(H):
                        cand = F.normalize(ck[b, h, N:], dim=-1)
                        score = cand @ cand.mean(0)
                        means.append(score)
                        pick = torch.argsort(score)[:keep].sort().values + N
                        idx = torch.cat((torch.arange(N), pick))
                        kb.append(ck[b, h, idx]), vb.append(cv[b, h, idx]), ob.append(co[b, h, idx])
                    rows_k.append(torch.stack(kb)), rows_v.append(torch.stack(vb)), rows_o.append(torch.stack(ob))
                ck, cv, co = torch.stack(rows_k), torch.stack(rows_v), torch.stack(rows_o)
                new_last[layer] = torch.cat(means).mean().item()
            caches[layer], origin[layer] = (ck, cv), co
            outs.append(F.scaled_dot_product_attention(q, ck, cv).transpose(1, 2))
        last = new_last
        history.append((budgets, [c[0].clone() for c in caches], [o.clone() for o in origin], outs))
    return history


def synthetic(frames: int, layers: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    return [
        [tuple(torch.randn(B, N, H, D, generator=g, dtype=torch.float64) for _ in range(3)) for _ in range(layers)]
        for _ in range(frames)
    ]


@pytest.mark.parametrize("total_budget", [3 * 2 * N + 7, 3 * 3 * N])
def test_rule_matches_plain_statement(total_budget):
    layers = 3
    data = synthetic(6, layers, seed=11)
    policy = InfiniteVGGT(total_budget)
    mems = policy.new_memory(layers)
    state = mems[0].shared["infinitevggt"]
    for t, (frame, (budgets, caches, origins, outs)) in enumerate(zip(data, reference_stream(data, total_budget, layers))):
        for mem, (q, k, v), out in zip(mems, frame, outs):
            torch.testing.assert_close(policy.attend(mem, q, k, v, frame_info(t, layers)), out, rtol=1e-10, atol=1e-12)
        assert state.budgets == budgets, f"frame {t}"
        for mem, cache, origin in zip(mems, caches, origins):
            assert torch.equal(mem.origins().expand(B, H, -1, 2), origin), f"frame {t} layer {mem.layer}"
            torch.testing.assert_close(mem.arena.k, cache, rtol=0, atol=0)


def test_budget_below_the_anchor_keeps_the_anchor():
    """Upstream fails here; ours keeps the first frame only and warns once."""
    layers = 2
    data = synthetic(3, layers, seed=12)
    policy = InfiniteVGGT(2 * N + 1)  # N per layer at first: frame 2 evicts down to the anchor
    mems = policy.new_memory(layers)
    for mem, (q, k, v) in zip(mems, data[0]):
        policy.attend(mem, q, k, v, frame_info(0, layers))
    state = mems[0].shared["infinitevggt"]
    state.budgets = [N - 3, N]  # as a skewed split would give
    state.frame = 1
    with pytest.warns(UserWarning, match="keeps the anchor only"):
        for mem, (q, k, v) in zip(mems, data[1]):
            out = policy.attend(mem, q, k, v, frame_info(1, layers))
    q, _, _ = data[1][1]
    anchor_k, anchor_v = data[0][1][1], data[0][1][2]
    torch.testing.assert_close(out, F.scaled_dot_product_attention(
        *(x.transpose(1, 2) for x in (q, anchor_k, anchor_v))).transpose(1, 2), rtol=1e-10, atol=1e-12)
    assert [len(m) for m in mems] == [N, N]
    assert bool((mems[0].origins()[..., 0] == 0).all())


def test_first_split_must_hold_the_first_frame():
    q, k, v = synthetic(1, 1, seed=13)[0][0]
    policy = InfiniteVGGT(3 * N - 1)
    mem = policy.new_memory(3)[0]
    with pytest.raises(ValueError, match=rf"total_budget={3 * N - 1} is too small .* N={N} .* {N - 1} rows"):
        policy.attend(mem, q, k, v, frame_info(0, 3))


@pytest.mark.parametrize("bad", [0, -5, 2.5, True, "306", None])
def test_total_budget_argument(bad):
    with pytest.raises(ValueError, match=rf"total_budget must be a positive int .* got {bad!r}"):
        InfiniteVGGT(bad)


def test_repr_names_the_knob():
    assert repr(InfiniteVGGT(306)) == "InfiniteVGGT(total_budget=306)"
