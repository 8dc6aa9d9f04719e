"""A forward as attention steps: run_steps (eager) and PieceGraphs (CUDA graphs, Beside work on a second stream)."""

import pytest
import torch

from regvggt.model.graphs import PieceGraphs
from regvggt.model.layers import Beside, run_steps

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")


def slow_dense(x: torch.Tensor, w: torch.Tensor, repeats: int = 1):
    """Work for the second stream, (N, C) -> (N, C): long enough on a GPU that a missing wait shows."""
    for _ in range(repeats):
        x = torch.tanh(x @ w)
    return x, x.sum(dim=-1)


def forward(x: torch.Tensor, w: torch.Tensor, repeats: int = 1):
    """Two attention requests around a Beside request whose result only the end reads."""
    q = x * 2
    a = yield ("first", q, x, x)
    dense = yield Beside(slow_dense, (a + 1, w, repeats))
    b = yield ("second", a.sin(), a, x)
    y, total = dense
    return {"out": b + y, "total": total * 3, "a": a}


def attend(tag, q, k, v):
    return torch.softmax(q @ k.transpose(-1, -2), dim=-1) @ v


def test_run_steps_answers_a_beside_request_with_its_call():
    x, w = torch.randn(16, 8), torch.randn(8, 8)
    tags = []

    def logged(tag, q, k, v):
        tags.append(tag)
        return attend(tag, q, k, v)

    got = run_steps(forward(x, w), logged)
    a = attend(None, x * 2, x, x)
    y, total = slow_dense(a + 1, w)
    assert tags == ["first", "second"]
    torch.testing.assert_close(got["out"], attend(None, a.sin(), a, x) + y)
    torch.testing.assert_close(got["total"], total * 3)


@needs_cuda
@pytest.mark.parametrize("beside", [True, False], ids=["second-stream", "in-line"])
def test_piece_graphs_give_the_eager_results_with_beside_work(beside, monkeypatch):
    monkeypatch.setattr(PieceGraphs, "beside", beside)
    w = torch.randn(512, 512, device="cuda") / 512**0.5
    make = lambda x: forward(x, w, repeats=200)  # noqa: E731
    run_steps(make(torch.randn(512, 512, device="cuda")), attend)  # eager first, as a stream's first frame
    graphs = PieceGraphs(make, [torch.randn(512, 512, device="cuda")])
    assert (graphs._side is not None) == beside
    for _ in range(3):  # fresh inputs each run: the side graph reads this run's values, not the last run's
        x = torch.randn(512, 512, device="cuda")
        want = run_steps(make(x), attend)
        got = {k: v.clone() for k, v in graphs.run([x], attend).items()}
        for name in want:
            torch.testing.assert_close(got[name], want[name], rtol=1e-5, atol=1e-5, msg=name)


@needs_cuda
def test_a_run_cut_short_waits_for_its_beside_work():
    w = torch.randn(512, 512, device="cuda") / 512**0.5
    make = lambda x: forward(x, w, repeats=200)  # noqa: E731
    run_steps(make(torch.randn(512, 512, device="cuda")), attend)  # eager first, as a stream's first frame
    graphs = PieceGraphs(make, [torch.randn(512, 512, device="cuda")])

    def fails_second(tag, q, k, v):
        if tag == "second":
            raise RuntimeError("attention failed")
        return attend(tag, q, k, v)

    with pytest.raises(RuntimeError, match="attention failed"):
        graphs.run([torch.randn(512, 512, device="cuda")], fails_second)
    torch.cuda.current_stream().synchronize()  # the first stream waited for the side work: it has ended too
    assert graphs._side.query()
    x = torch.randn(512, 512, device="cuda")
    want = run_steps(make(x), attend)
    got = graphs.run([x], attend)
    torch.testing.assert_close(got["out"], want["out"], rtol=1e-5, atol=1e-5)
