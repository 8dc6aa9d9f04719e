"""Memory policies on synthetic q/k/v: what each rule keeps, and that budgets hold."""

import pytest
import torch

import regvggt
from regvggt.model import StreamVGGTConfig
from regvggt.memory import (
    FrameInfo,
    FullCache,
    RegVGGT,
    regvggt_budget,
    retained_per_frame,
)
from regvggt.ops.reference import attention_reference, saliency_reference, topk_reference

B, H, D = 2, 2, 16
PH, PW = 4, 5
SPECIAL = 5
N = SPECIAL + PH * PW  # 25


pytestmark = pytest.mark.usefixtures("one_thread")



def frame_info(t: int, layers: int = 1) -> FrameInfo:
    return FrameInfo(index=t, num_tokens=N, patch_hw=(PH, PW), patch_start_idx=SPECIAL, num_layers=layers)


def frames(count: int, seed: int = 0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return [tuple(torch.randn(B, N, H, D, generator=g, dtype=dtype) for _ in range(3)) for _ in range(count)]


def stream(policy, data, layers: int = 1):
    """Feed every frame to every layer; -> memories, outputs of layer 0."""
    mems = policy.new_memory(layers)
    outs = []
    for t, (q, k, v) in enumerate(data):
        for mem in mems:
            out = policy.attend(mem, q, k, v, frame_info(t, layers))
        outs.append(out)
    return mems, outs


# ----------------------------------------------------------------------------- helpers


def test_retained_per_frame_is_exact_for_decimals():
    assert retained_per_frame(0.29, 100) == 29  # 0.29 * 100 == 28.999999999999996 in binary
    assert retained_per_frame(0.01, 1041) == 10
    assert retained_per_frame(1.0, 1041) == 1041
    assert retained_per_frame(0.0, 1041) == 0


def test_regvggt_budget():
    assert regvggt_budget(1041, 1) == 1041
    assert regvggt_budget(1041, 1000) == 1041 + 999 * 10
    assert regvggt_budget(25, 4, retention=0.2) == 25 + 3 * 5
    with pytest.raises(ValueError, match="num_frames must be a positive int"):
        regvggt_budget(1041, 0)
    with pytest.raises(ValueError, match=r"retention must be a number in \[0, 1\]"):
        regvggt_budget(1041, 3, retention=1.5)


# ----------------------------------------------------------------------------- FullCache


def test_fullcache_attends_to_everything_and_keeps_it():
    data = frames(3)
    mems, outs = stream(FullCache(), data)
    ks = torch.cat([k for _, k, _ in data], dim=1).transpose(1, 2)
    vs = torch.cat([v for _, _, v in data], dim=1).transpose(1, 2)
    assert len(mems[0]) == 3 * N
    torch.testing.assert_close(mems[0].arena.k, ks)
    q, k, v = data[2]
    ref, _ = attention_reference(q, k, v, ks[:, :, : 2 * N], vs[:, :, : 2 * N])
    torch.testing.assert_close(outs[2], ref)


# ----------------------------------------------------------------------------- RegVGGT


def _expected_regulation(data, retention, stride, head_specific):
    """Rows a regulated layer must hold after frame 1 and 2, from the reference ops."""
    topk = retained_per_frame(retention, N)
    idx = regvggt.grid_query_index(PH, PW, stride=stride, offset=SPECIAL)
    kc = data[0][1].transpose(1, 2)
    vc = data[0][2].transpose(1, 2)
    for q, k, v in data[1:]:
        _, lse = attention_reference(q, k, v, kc, vc)
        sal = saliency_reference(q, k, lse, idx)
        if not head_specific:
            sal = sal.mean(dim=1, keepdim=True).expand_as(sal)
        chosen = topk_reference(sal, topk)  # (B,H,topk)
        g = chosen[..., None].expand(-1, -1, -1, D)
        kc = torch.cat((kc, k.transpose(1, 2).gather(2, g)), dim=2)
        vc = torch.cat((vc, v.transpose(1, 2).gather(2, g)), dim=2)
    return kc, vc


@pytest.mark.parametrize("stride", [1, 2, 3, 4])
@pytest.mark.parametrize("head_specific", [True, False])
def test_regvggt_keeps_lse_salient_tokens(stride, head_specific):
    data = frames(3, seed=stride)
    policy = RegVGGT(retention=0.2, regulated_layers=[0], query_stride=stride, head_specific=head_specific)
    mems, _ = stream(policy, data)
    kc, vc = _expected_regulation(data, 0.2, stride, head_specific)
    assert len(mems[0]) == N + 2 * 5
    torch.testing.assert_close(mems[0].arena.k, kc)
    torch.testing.assert_close(mems[0].arena.v, vc)


def test_head_averaged_keeps_same_tokens_in_every_head():
    data = frames(2, seed=7)
    mems, _ = stream(RegVGGT(retention=0.2, regulated_layers="all", head_specific=False), data)
    new = mems[0].arena.k[:, :, N:]  # (B,H,5,D) rows admitted at frame 2
    k = data[1][1].transpose(1, 2)  # (B,H,N,D)
    for b in range(B):
        rows = [[int((k[b, h] == new[b, h, i]).all(-1).nonzero()) for i in range(5)] for h in range(H)]
        assert rows[0] == rows[1]


def test_regvggt_memory_sizes_and_anchor_only_layers():
    data = frames(4)
    layers = 4
    policy = RegVGGT(retention=0.2, regulated_layers=[1, 2])
    mems = policy.new_memory(layers)
    for t, (q, k, v) in enumerate(data):
        for mem in mems:
            policy.attend(mem, q, k, v, frame_info(t, layers))
        assert [len(m) for m in mems] == [N, N + t * 5, N + t * 5, N]
    # anchor-only layers hold exactly frame 1
    torch.testing.assert_close(mems[0].arena.k, data[0][1].transpose(1, 2))


def test_regvggt_full_retention_is_full_cache():
    data = frames(3, seed=3)
    mems_r, outs_r = stream(RegVGGT(retention=1.0, regulated_layers="all"), data)
    mems_f, outs_f = stream(FullCache(), data)
    torch.testing.assert_close(mems_r[0].arena.k, mems_f[0].arena.k, rtol=0, atol=0)
    for a, b in zip(outs_r, outs_f):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_regvggt_zero_retention_is_anchor_only():
    data = frames(3)
    mems, _ = stream(RegVGGT(retention=0.0, regulated_layers="all"), data)
    assert len(mems[0]) == N


def test_regvggt_without_anchor():
    data = frames(3, seed=5)
    layers = 2
    policy = RegVGGT(retention=0.2, regulated_layers=[0], anchor=False)
    mems = policy.new_memory(layers)
    outs = []
    for t, (q, k, v) in enumerate(data):
        outs.append([policy.attend(m, q, k, v, frame_info(t, layers)) for m in mems])
        assert [len(m) for m in mems] == [(t + 1) * 5, 0]
    # the unregulated layer attends within the frame only
    q, k, v = data[2]
    torch.testing.assert_close(outs[2][1], attention_reference(q, k, v)[0])
    # frame 1 itself is regulated: its top-5 by self-attention saliency
    q, k, v = data[0]
    _, lse = attention_reference(q, k, v)
    chosen = topk_reference(saliency_reference(q, k, lse, regvggt.grid_query_index(PH, PW)), 5)
    first = k.transpose(1, 2).gather(2, chosen[..., None].expand(-1, -1, -1, D))
    torch.testing.assert_close(mems[0].arena.k[:, :, :5], first)


def test_regvggt_argument_errors():
    with pytest.raises(ValueError, match=r"retention must be a number in \[0, 1\], got -0.1"):
        RegVGGT(retention=-0.1)
    with pytest.raises(ValueError, match="regulated_layers must be 'all'"):
        RegVGGT(regulated_layers="some")
    with pytest.raises(ValueError, match=r"non-negative ints .*\[-1\]"):
        RegVGGT(regulated_layers=[-1, 3])
    with pytest.raises(TypeError, match="regulated_layers must be 'all' or an iterable of ints, got int"):
        RegVGGT(regulated_layers=5)
    with pytest.raises(ValueError, match="query_stride must be a positive int, got 0"):
        RegVGGT(query_stride=0)
    with pytest.raises(ValueError, match=r"regulated_layers \[10, 11, 12\] do not exist .* 4 global"):
        RegVGGT(regulated_layers=[1, 10, 11, 12]).new_memory(4)
    with pytest.warns(UserWarning, match="model has 4 global layers; of the default regulated layers 10..16 only none"):
        RegVGGT().new_memory(4)
    with pytest.warns(UserWarning, match="only \\[10, 11\\] exist"):
        RegVGGT().new_memory(12)


def test_default_regvggt_on_a_reduced_model_keeps_the_anchor():
    """The paper's layers 10..16 do not exist in a 4-layer model: every layer keeps frame 1 only."""
    cfg = StreamVGGTConfig.tiny(trunk_depth=1)
    model = regvggt.StreamVGGT.from_config(cfg).eval()
    with pytest.warns(UserWarning, match="default regulated layers"):
        session = model.stream(policy=regvggt.RegVGGT(retention=0.2))
    for _ in range(3):
        session.step(torch.rand(3, 28, 42))
    n = 5 + 2 * 3
    assert session.memory().tokens_per_layer == [n] * 4


def random_picks(g, n: int, b: int, h: int) -> torch.Tensor:
    """(b, h, 2) ascending token indices below n: a few tokens chosen per head."""
    return torch.stack([torch.stack([torch.randperm(n, generator=g)[:2].sort().values for _ in range(h)])
                        for _ in range(b)])


def note_rows(mem, want, frame: int, tokens, headdim: int) -> None:
    """Append rows for ``tokens`` of ``frame`` to mem's arena, record them, and extend want[b][h] with their
    (frame, token) origins."""
    b, h = len(want), len(want[0])
    per_head = [[list(tokens)] * h] * b if isinstance(tokens, range) else tokens.tolist()
    count = len(per_head[0][0])
    rows = torch.zeros(b, count, h, headdim)
    mem.arena_for(torch.zeros(b, 1, h, headdim)).append(rows, rows)
    mem.record(frame, tokens)
    for i in range(b):
        for j in range(h):
            want[i][j] += [(frame, tok) for tok in per_head[i][j]]


def test_layer_memory_origins_survive_merges_and_keeps():
    from regvggt.memory.policy import LayerMemory

    g = torch.Generator().manual_seed(0)
    b, h, d, n = 2, 3, 8, 6
    mem, want = LayerMemory(0, {}), [[[] for _ in range(h)] for _ in range(b)]  # want[b][h] = [(frame, token)]
    for frame in range(150):  # more than one merge of the pending records
        if frame % 3 == 0:  # a whole frame, the same tokens in every head
            tokens = range(n)
        else:  # a few tokens chosen per head
            tokens = random_picks(g, n, b, h)
        note_rows(mem, want, frame, tokens, d)
        if frame % 40 == 39:  # a policy evicts: each head keeps its own rows
            keep = torch.stack([torch.stack([torch.randperm(len(mem), generator=g)[: len(mem) // 2].sort().values
                                             for _ in range(h)]) for _ in range(b)])
            mem.keep(keep)
            want = [[[want[i][j][r] for r in keep[i, j].tolist()] for j in range(h)] for i in range(b)]
    origins = mem.origins()
    assert origins.dtype == torch.int64 and origins.shape == (b, h, len(mem), 2)
    assert [[[tuple(r) for r in origins[i, j].tolist()] for j in range(h)] for i in range(b)] == want


@pytest.mark.parametrize("kind", ["camera", "whole frames", "anchor then picks", "irregular"])
def test_layer_memory_merges_regular_records_on_the_device(kind, monkeypatch):
    """A stream's regular records (a camera block's iterations, whole frames, the anchor then a regulated
    layer's picks) merge without a host tensor; any records give the origins they noted."""
    from regvggt.memory import policy as policy_module
    from regvggt.memory.policy import LayerMemory

    g = torch.Generator().manual_seed(1)
    b, h, d, n = 2, 3, 8, 7
    if kind != "irregular":
        monkeypatch.setattr(policy_module, "_to_device", lambda *a: pytest.fail("a regular merge built host data"))
    mem, want = LayerMemory(0, {}), [[[] for _ in range(h)] for _ in range(b)]
    for frame in range(70):  # more than one merge of 64 records
        if kind == "camera":
            notes = [range(i, i + 1) for i in range(4)]
        elif kind == "whole frames" or (kind == "anchor then picks" and frame == 0):
            notes = [range(n)]
        elif kind == "anchor then picks":
            notes = [random_picks(g, n, b, h)]
        else:  # frames skipped, runs of other lengths, a range with a step
            notes = [range(frame % 3, 3)] if frame % 5 else [range(0, 6, 2), range(5, 6)]
            if frame % 7 == 0:
                continue
        for tokens in notes:
            note_rows(mem, want, frame, tokens, d)
    origins = mem.origins()
    assert origins.dtype == torch.int64 and origins.shape[2] == len(mem)
    got = origins.expand(b, h, -1, 2)
    assert [[[tuple(r) for r in got[i, j].tolist()] for j in range(h)] for i in range(b)] == want


def test_the_merge_warm_up_takes_every_path(monkeypatch):
    from regvggt.memory import policy as policy_module

    hosted = []
    real = policy_module._to_device
    monkeypatch.setattr(policy_module, "_to_device", lambda host, device: hosted.append(1) or real(host, device))
    mem = policy_module._merge_each_kind(torch.device("cpu"))
    assert len(hosted) == 2  # the irregular records' frames and tokens, and nothing else
    want = [(0, 0), (0, 1), (0, 2), (1, 0), (2, 0), (3, 0), (3, 1), (4, 0), (4, 1), (5, 1), (7, 0)]
    assert [tuple(r) for r in mem.origins()[0, 0].tolist()] == want
    monkeypatch.setattr(policy_module, "_merge_each_kind", lambda device: pytest.fail("warmed off CUDA"))
    policy_module._warm_merges(torch.device("cpu"))


def test_regular_record_patterns():
    from regvggt.memory.policy import _range_pattern, _rows_per_frame

    assert _rows_per_frame([3, 3, 3, 3, 4, 4, 4, 4], [1] * 8) == 4  # a camera block: 4 iterations a frame
    assert _rows_per_frame([0, 1, 2], [10, 10, 10]) == 10
    assert _rows_per_frame([0, 1, 2], [10, 9, 11]) is None  # the rows of frame 1 would run into frame 2's
    assert _rows_per_frame([0, 2], [5, 5]) is None  # frame 1 has none
    assert _rows_per_frame([1, 0], [5, 5]) is None
    assert _range_pattern([range(4)]) == (0, None)
    assert _range_pattern([range(2, 3), range(3, 5)]) == (2, None)
    assert _range_pattern([range(i, i + 1) for i in range(4)] * 3) == (0, 4)
    assert _range_pattern([range(5), range(5), range(3)]) == (0, 5)  # the last run may stop short
    assert _range_pattern([range(5), range(3), range(5)]) is None
    assert _range_pattern([range(1, 3), range(0, 2)]) is None
    assert _range_pattern([range(0, 6, 2)]) is None


def test_regulated_layers_run_through_regulated_attention(monkeypatch):
    """A regulated layer after the anchor is one ``regulated_attention`` call (one plan for both kernels),
    and it keeps what the kernel-level composition (attention with LSE, then ``arena.regulate``) keeps."""
    from regvggt.memory import policy as policy_module

    calls = []
    real = policy_module.regulated_attention
    monkeypatch.setattr(policy_module, "regulated_attention", lambda *a, **kw: calls.append(1) or real(*a, **kw))
    policy = RegVGGT(retention=0.2, regulated_layers=[1])
    data = frames(4)
    mems, outs = stream(policy, data, layers=3)
    assert len(calls) == 3  # layer 1 only, frames 2..4
    # the same memory built from the two kernels called one by one
    arena = regvggt.KVArena(B, H, D, dtype=torch.float64, device="cpu")
    idx = frame_info(0).query_index(2, "cpu")
    for t, (q, k, v) in enumerate(data):
        if t == 0:
            arena.append(k, v)
            continue
        res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=arena.k, v_cache=arena.v, return_lse=True)
        arena.regulate(q, k, v, res.lse, saliency_queries=idx, topk=retained_per_frame(0.2, N))
    assert torch.equal(mems[1].arena.k, arena.k) and torch.equal(mems[1].arena.v, arena.v)
