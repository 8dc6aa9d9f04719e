"""Observation 1 as a tool: the reference frame's token saliency through later frames, and Spearman's rho."""

import csv

import numpy as np
import pytest
import torch

import regvggt
from regvggt.app.cli.main import main
from regvggt.app.cli.parser import build_parser
from regvggt.app.evaluation.saliency_trace import PAPER_OFFSETS, rankdata, saliency_trace, spearman
from regvggt.memory.policy import regulated_layers_for
from regvggt.model.config import StreamVGGTConfig

stats = pytest.importorskip("scipy.stats")


@pytest.mark.parametrize("seed", range(4))
def test_spearman_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal(200)
    b = a + rng.standard_normal(200)
    assert spearman(a, b) == pytest.approx(stats.spearmanr(a, b).statistic, abs=1e-12)
    ties_a, ties_b = rng.integers(0, 6, 300), rng.integers(0, 4, 300)  # many ties: average ranks
    assert spearman(ties_a, ties_b) == pytest.approx(stats.spearmanr(ties_a, ties_b).statistic, abs=1e-12)
    np.testing.assert_array_equal(rankdata(ties_a), stats.rankdata(ties_a))


def test_spearman_edge_cases():
    assert spearman([1, 2, 3], [10, 20, 30]) == pytest.approx(1.0)
    assert spearman([1, 2, 3], [3, 2, 1]) == pytest.approx(-1.0)
    assert np.isnan(spearman([1, 1, 1], [1, 2, 3]))
    with pytest.raises(ValueError):
        spearman([1, 2], [1, 2, 3])


@pytest.fixture(scope="module")
def model(one_thread):
    torch.manual_seed(0)
    return regvggt.StreamVGGT.from_config(StreamVGGTConfig.tiny())


@pytest.fixture(scope="module")
def frames():
    g = torch.Generator().manual_seed(1)
    return [torch.rand(3, 42, 56, generator=g) for _ in range(6)]


def test_reference_row_is_regvggts_saliency(model, frames):
    # In the regulated layer RegVGGT keeps, per head, the top-k of exactly this saliency at the frame's arrival:
    # its sampled queries of stride 2.
    layer, head, ref = 2, 1, 3
    session = model.stream(policy=regvggt.RegVGGT(retention=0.2, regulated_layers=[layer]))
    trace = saliency_trace(session, frames, layer, head, reference_frame=ref, query_stride=2, offsets=None)
    assert trace.frames.tolist() == [3, 4, 5, 6] and trace.saliency.shape == (4, 1, 1, 17)
    assert trace.spearman[0, 0, 0] == pytest.approx(1.0)
    origins = session.memory_layers[layer].origins()  # (B, G, len, 2): (frame, token) of each row
    o = origins[0, head if origins.shape[1] > 1 else 0]
    kept = sorted(o[o[:, 0] == ref - 1, 1].tolist())
    k = regvggt.memory.retained_per_frame(0.2, 17)
    top = sorted(np.argsort(-trace.saliency[0, 0, 0], kind="stable")[:k].tolist())
    assert kept == top
    # each sampled query's attention sums to 1 over its whole context, of which these keys are a part
    n_queries = len(regvggt.grid_query_index(3, 4, stride=2, offset=5))
    assert n_queries == 4 and (trace.saliency > 0).all() and (trace.saliency.sum(axis=-1) <= n_queries + 1e-6).all()


@pytest.mark.parametrize("stride", [None, 2])
def test_later_rows_by_hand(model, frames, stride):
    # frame t's score of frame r's keys: exp(q_i.k_j*s - LSE_i) over frame t's queries (all N, or the sampled
    # grid), LSE over its context; with FullCache the context is every earlier frame plus itself
    captured = {}
    from regvggt.memory.policy import FullCache

    class Capture(FullCache):
        def attend(self, mem, q, k, v, frame):
            if mem.layer == 1:
                captured[frame.index] = (q[:, :, 2].clone(), k[:, :, 2].clone())
            return super().attend(mem, q, k, v, frame)

    trace = saliency_trace(model.stream(policy=Capture()), frames[:5], layers=1, heads=2, reference_frame=2,
                           query_stride=stride, offsets=[1, 3])
    assert trace.frames.tolist() == [2, 3, 5] and trace.offsets.tolist() == [0, 1, 3]
    idx = torch.arange(17) if stride is None else regvggt.grid_query_index(3, 4, stride=2, offset=5)
    for row, t in enumerate((1, 2, 4)):
        q, _ = captured[t]
        keys = torch.cat([captured[i][1] for i in range(t + 1)], dim=1)[0].double()  # (L, D)
        qs = q[0, idx].double()
        scale = q.shape[-1] ** -0.5
        logits = qs @ keys.T * scale
        lse = torch.logsumexp(logits, dim=-1, keepdim=True)
        ref_keys = captured[1][1][0].double()
        expect = torch.exp(qs @ ref_keys.T * scale - lse).sum(0)
        np.testing.assert_allclose(trace.saliency[row, 0, 0], expect.numpy(), rtol=1e-4, atol=1e-6)
        assert trace.spearman[row, 0, 0] == pytest.approx(spearman(trace.saliency[0, 0, 0], expect.numpy()), abs=1e-9)


def test_several_layers_and_heads_are_each_alone(model, frames):
    both = saliency_trace(model, frames, layers=[1, 3], heads=[0, 2], reference_frame=2, offsets=[2, 4])
    assert both.saliency.shape == (3, 2, 2, 17) and both.spearman.shape == (3, 2, 2)
    for a, layer in enumerate((1, 3)):
        for b, head in enumerate((0, 2)):
            one = saliency_trace(model, frames, layer, head, reference_frame=2, offsets=[2, 4])
            np.testing.assert_allclose(both.saliency[:, a, b], one.saliency[:, 0, 0], rtol=1e-6)
    assert [r["paper_layer"] for r in both.rows()][:4] == [2, 2, 4, 4]  # the paper's 1-based numbering
    np.testing.assert_allclose(both.mean_spearman(), both.spearman.reshape(3, -1).mean(axis=1))


def test_defaults_are_the_papers_table(model):
    # L_qs (the same fraction of the tiny model's 4 layers: layer 2), every head, every query, frame 10 against
    # frames 20 ... 100; the stream stops after frame 100
    assert PAPER_OFFSETS == (10, 20, 30, 40, 50, 60, 70, 80, 90)
    assert regulated_layers_for(24) == list(range(10, 17))  # the paper's layers 11-17
    taken = []

    def endless():
        g = torch.Generator().manual_seed(2)
        while True:
            taken.append(1)
            yield torch.rand(3, 28, 28, generator=g)

    trace = saliency_trace(model, endless())
    assert len(taken) == trace.streamed == 100
    assert trace.frames.tolist() == list(range(10, 101, 10)) and trace.layers == [2] and trace.heads == [0, 1, 2, 3]
    assert trace.query_stride is None and trace.saliency.shape == (10, 1, 4, 9)  # 4 patches + 5 special tokens


def test_bad_arguments(model, frames):
    with pytest.raises(ValueError, match="layer"):
        saliency_trace(model, frames, layers=4, heads=0)
    with pytest.raises(ValueError, match="head"):
        saliency_trace(model, frames, layers=0, heads=[1, 1])
    with pytest.raises(ValueError, match="before reference frame 10"):
        saliency_trace(model, frames, layers=0, heads=0)
    with pytest.raises(ValueError, match="offsets"):
        saliency_trace(model, frames, reference_frame=2, offsets=[0])
    with pytest.raises(ValueError, match="query_stride"):
        saliency_trace(model, frames, reference_frame=2, query_stride=0)


def test_cli_defaults_are_the_papers():
    args = build_parser().parse_args(["eval", "saliency-rank", "in", "--checkpoint", "random", "--out", "o"])
    assert args.layers is None and args.heads is None and args.reference_frame == 10
    assert args.offsets == "10,20,30,40,50,60,70,80,90" and args.query_stride == "all"
    args = build_parser().parse_args(["eval", "saliency-rank", "in", "--checkpoint", "random", "--out", "o",
                                      "--layer", "12", "--head", "3"])  # the single-index spellings still work
    assert (args.layers, args.heads) == ("12", "3")


def test_cli_saliency_rank(tmp_path, capsys):
    Image = pytest.importorskip("PIL.Image")
    (tmp_path / "imgs").mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        Image.fromarray(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)).save(tmp_path / "imgs" / f"{i:03d}.png")
    out = tmp_path / "out"
    code = main(["eval", "saliency-rank", str(tmp_path / "imgs"), "--checkpoint", "random", "--layers", "1-2",
                 "--heads", "0,3", "--reference-frame", "2", "--offsets", "1,3,9", "--out", str(out),
                 "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert "ends at frame 5, before frame 2 +9" in err  # an offset past the input is named, not an error
    with open(out / "saliency_rank.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["frame"], r["layer"], r["paper_layer"], r["head"], r["paper_head"]) for r in rows[:4]] == [
        ("2", "1", "2", "0", "1"), ("2", "1", "2", "3", "4"), ("2", "2", "3", "0", "1"), ("2", "2", "3", "3", "4")]
    assert sorted({r["offset"] for r in rows}) == ["0", "1", "3"] and float(rows[0]["spearman"]) == pytest.approx(1.0)
    assert np.load(out / "saliency.npy").shape == (3, 2, 2, 17)  # (frames, layers, heads, tokens)
    md = (out / "saliency_rank.md").read_text()
    assert "| paper layer (0-based) | +1 | +3 |" in md and "| 2 (1) |" in md and "| mean |" in md
    assert "every query of the frame" in md and "layer i is the paper's layer i+1" in md
    assert (out / "saliency_rank.png").is_file()
    for flags, flag in ((["--layers", "9"], "--layers"), (["--heads", "x"], "--heads"),
                        (["--query-stride", "0"], "--query-stride"), (["--offsets", "0"], "--offsets"),
                        (["--reference-frame", "5"], "--offsets")):
        code = main(["eval", "saliency-rank", str(tmp_path / "imgs"), "--checkpoint", "random", "--out", str(out),
                     "--device", "cpu"] + flags)
        err = capsys.readouterr().err
        assert code == 2 and flag in err and "Traceback" not in err, (flags, err)
