"""A stream's memory sharded over the ranks of a process group equals the unsharded stream.

The merge of partial attentions is tested directly; the model end to end under ``torchrun`` with gloo
on 2 and 3 CPU ranks: outputs to float64 rounding, and the union of the ranks' rows is exactly the
unsharded stream's rows, each held by one rank (the first frame's by every rank).
"""

from pathlib import Path

import pytest
import torch

from regvggt.memory import Evict3R
from regvggt.memory.sharded import ShardedMemory, merge_partials

from helpers import torchrun

WORKER = Path(__file__).resolve().parent / "sharded_worker.py"


@pytest.mark.parametrize("parts", [1, 2, 3])
def test_merge_partials_equals_attention_over_the_union(parts):
    b, s, h, d, length = 2, 7, 3, 16, 29
    q, k, v = (torch.randn(b, n, h, d, dtype=torch.float64) for n in (s, length, length))
    cuts = torch.linspace(0, length, parts + 1).round().long().tolist()
    outs, lses = [], []
    for lo, hi in zip(cuts, cuts[1:]):
        scores = torch.einsum("bshd,blhd->bhsl", q, k[:, lo:hi]) / d**0.5
        lse = torch.logsumexp(scores, dim=-1)
        outs.append(torch.einsum("bhsl,blhd->bshd", torch.exp(scores - lse[..., None]), v[:, lo:hi]))
        lses.append(lse)
    out, lse = merge_partials(torch.stack(outs), torch.stack(lses))
    scores = torch.einsum("bshd,blhd->bhsl", q, k) / d**0.5
    full_lse = torch.logsumexp(scores, dim=-1)
    full_out = torch.einsum("bhsl,blhd->bshd", torch.softmax(scores, dim=-1), v)
    torch.testing.assert_close(lse, full_lse, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(out, full_out, rtol=1e-12, atol=1e-12)


def test_merge_partials_empty_parts_and_nan():
    out = torch.randn(1, 1, 4, 2, 8)
    lse = torch.randn(1, 1, 2, 4)
    empty_out, empty_lse = torch.zeros_like(out), torch.full_like(lse, float("-inf"))
    merged, merged_lse = merge_partials(torch.cat((out, empty_out)), torch.cat((lse, empty_lse)))
    torch.testing.assert_close(merged, out[0])
    torch.testing.assert_close(merged_lse, lse[0])
    both_empty, both_lse = merge_partials(torch.cat((empty_out, empty_out)), torch.cat((empty_lse, empty_lse)))
    assert bool((both_empty == 0).all()) and bool(torch.isneginf(both_lse).all())
    lse_nan = lse.clone()
    lse_nan[0, 0, 1, 2] = float("nan")
    merged, merged_lse = merge_partials(torch.cat((out, out)), torch.cat((lse_nan, lse)))
    assert merged_lse[0, 1, 2].isnan() and merged[0, 2, 1].isnan().all()
    assert int(merged_lse.isnan().sum()) == 1 and int(merged.isnan().sum()) == 8  # that row only


def test_evicting_policy_is_refused():
    with pytest.raises(ValueError, match="append-only"):
        ShardedMemory(Evict3R(P=0.5, temp=1.0, num_frames=4))


def _torchrun(tmp_path, ranks, policy, frames):
    torchrun(ranks, WORKER, tmp_path, policy, frames)
    return [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in range(ranks)]


def _per_head(origins: list[torch.Tensor]) -> list[list[list[tuple[int, int]]]]:
    """Each part's (B, G, L, 2) origins (G = 1 when every head holds the same rows) -> per part, per
    (batch, head), its rows as (frame, token) pairs."""
    heads = max(o.shape[1] for o in origins)
    return [[list(map(tuple, o.expand(-1, heads, -1, -1)[b, h].tolist())) for b in range(o.shape[0]) for h in range(heads)]
            for o in origins]


@pytest.mark.parametrize("ranks,policy", [(2, "regvggt"), (3, "regvggt"), (2, "full")])
def test_sharded_stream_equals_one_process(tmp_path, ranks, policy):
    results = _torchrun(tmp_path, ranks, policy, frames=5)
    for r, res in enumerate(results):
        for name, err in res["worst"].items():
            assert err < 1e-12, f"rank {r} {name}: relative error {err:.3e}"
    for part, what in ((0, "global layer"), (1, "camera block")):
        for layer, single in enumerate(results[0]["single"][part]):
            want, *held = _per_head([single] + [res["sharded"][part][layer] for res in results])
            for i, rows in enumerate(want):
                if part == 0:  # the first frame is on every rank, every later row on exactly one
                    for rank_rows in held:
                        assert [x for x in rank_rows[i] if x[0] == 0] == [x for x in rows if x[0] == 0], (what, layer)
                    later = sorted(x for rank_rows in held for x in rank_rows[i] if x[0] > 0)
                    assert later == sorted(x for x in rows if x[0] > 0), (what, layer)
                else:
                    assert sorted(x for rank_rows in held for x in rank_rows[i]) == sorted(rows), (what, layer)
