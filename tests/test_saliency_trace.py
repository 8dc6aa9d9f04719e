"""Observation 1 as a tool: the reference frame's token saliency through later frames, and Spearman's rho."""

import csv

import numpy as np
import pytest
import torch

import regvggt
from regvggt.app.cli.main import main
from regvggt.app.evaluation.saliency_trace import rankdata, saliency_trace, spearman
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
    # In the regulated layer RegVGGT keeps, per head, the top-k of exactly this saliency at the frame's arrival.
    layer, head, ref = 2, 1, 3
    session = model.stream(policy=regvggt.RegVGGT(retention=0.2, regulated_layers=[layer]))
    trace = saliency_trace(session, frames, layer, head, reference_frame=ref)
    assert trace.frames.tolist() == [3, 4, 5, 6] and trace.saliency.shape == (4, 17)
    assert trace.spearman[0] == pytest.approx(1.0)
    origins = session.memory_layers[layer].origins()  # (B, G, len, 2): (frame, token) of each row
    o = origins[0, head if origins.shape[1] > 1 else 0]
    kept = sorted(o[o[:, 0] == ref - 1, 1].tolist())
    k = regvggt.memory.retained_per_frame(0.2, 17)
    top = sorted(np.argsort(-trace.saliency[0], kind="stable")[:k].tolist())
    assert kept == top
    # each sampled query's attention sums to 1 over its whole context, of which these keys are a part
    n_queries = len(regvggt.grid_query_index(3, 4, stride=2, offset=5))
    assert n_queries == 4 and (trace.saliency > 0).all() and (trace.saliency.sum(axis=1) <= n_queries + 1e-6).all()


def test_later_rows_by_hand(model, frames):
    # frame t's score of frame r's keys: exp(q_i.k_j*s - LSE_i) over frame t's sampled queries, LSE over its
    # context; with FullCache the context is every earlier frame plus itself
    captured = {}
    from regvggt.memory.policy import FullCache

    class Capture(FullCache):
        def attend(self, mem, q, k, v, frame):
            if mem.layer == 1:
                captured[frame.index] = (q[:, :, 0].clone(), k[:, :, 0].clone())
            return super().attend(mem, q, k, v, frame)

    trace = saliency_trace(model.stream(policy=Capture()), frames[:4], layer=1, head=0, reference_frame=2)
    idx = regvggt.grid_query_index(3, 4, stride=2, offset=5)
    for row, t in enumerate(range(1, 4)):
        q, _ = captured[t]
        keys = torch.cat([captured[i][1] for i in range(t + 1)], dim=1)[0].double()  # (L, D)
        qs = q[0, idx].double()
        scale = q.shape[-1] ** -0.5
        logits = qs @ keys.T * scale
        lse = torch.logsumexp(logits, dim=-1, keepdim=True)
        ref_keys = captured[1][1][0].double()
        expect = torch.exp(qs @ ref_keys.T * scale - lse).sum(0)
        np.testing.assert_allclose(trace.saliency[row], expect.numpy(), rtol=1e-4, atol=1e-6)


def test_bad_arguments(model, frames):
    with pytest.raises(ValueError, match="layer"):
        saliency_trace(model, frames, layer=4, head=0)
    with pytest.raises(ValueError, match="head"):
        saliency_trace(model, frames, layer=0, head=4)
    with pytest.raises(ValueError, match="before reference frame 10"):
        saliency_trace(model, frames, layer=0, head=0)


def test_cli_saliency_rank(tmp_path, capsys):
    Image = pytest.importorskip("PIL.Image")
    (tmp_path / "imgs").mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        Image.fromarray(rng.integers(0, 255, (56, 70, 3), dtype=np.uint8)).save(tmp_path / "imgs" / f"{i:03d}.png")
    out = tmp_path / "out"
    code = main(["eval", "saliency-rank", str(tmp_path / "imgs"), "--checkpoint", "random", "--layer", "2",
                 "--head", "0", "--reference-frame", "2", "--out", str(out), "--device", "cpu"])
    assert code == 0, capsys.readouterr().err
    with open(out / "saliency_rank.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["frame"] for r in rows] == ["2", "3", "4", "5"] and float(rows[0]["spearman"]) == pytest.approx(1.0)
    assert np.load(out / "saliency.npy").shape == (4, 17)
    assert "| Spearman |" in (out / "saliency_rank.md").read_text() and (out / "saliency_rank.png").is_file()
    code = main(["eval", "saliency-rank", str(tmp_path / "imgs"), "--checkpoint", "random", "--layer", "9",
                 "--head", "0", "--out", str(out), "--device", "cpu"])
    assert code == 2 and "--layer" in capsys.readouterr().err
