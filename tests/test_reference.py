"""The reference against first principles (float64, explicit softmax)."""

import math

import torch

from regvggt.ops import reference


def test_attention_reference_matches_explicit_softmax():
    q, k, v = (torch.randn(2, 7, 3, 16, dtype=torch.float64) for _ in range(3))
    kc, vc = (torch.randn(2, 3, 5, 16, dtype=torch.float64) for _ in range(2))
    out, lse = reference.attention_reference(q, k, v, kc, vc)
    keys = torch.cat([kc, k.transpose(1, 2)], 2)
    vals = torch.cat([vc, v.transpose(1, 2)], 2)
    for b in range(2):
        for h in range(3):
            s = q[b, :, h] @ keys[b, h].T / math.sqrt(16)
            p = torch.softmax(s, -1)
            torch.testing.assert_close(out[b, :, h], p @ vals[b, h])
            torch.testing.assert_close(lse[b, h], torch.log(torch.exp(s).sum(-1)))


def test_causal_is_bottom_right_aligned():
    q, k, v = (torch.randn(1, 3, 1, 16, dtype=torch.float64) for _ in range(3))
    kc, vc = (torch.randn(1, 1, 4, 16, dtype=torch.float64) for _ in range(2))
    out, lse = reference.attention_reference(q, k, v, kc, vc, causal=True)
    # the last query sees all 7 keys, the first sees the 4 cached + 1 current
    full, _ = reference.attention_reference(q[:, 2:], k, v, kc, vc)
    torch.testing.assert_close(out[:, 2:], full)
    first, _ = reference.attention_reference(q[:, :1], k[:, :1], v[:, :1], kc, vc)
    torch.testing.assert_close(out[:, :1], first)


def test_saliency_is_a_column_sum_of_normalized_attention():
    q, k = torch.randn(1, 9, 2, 32, dtype=torch.float64), torch.randn(1, 9, 2, 32, dtype=torch.float64)
    _, lse = reference.attention_reference(q, k, k)
    idx = torch.tensor([0, 3, 8])
    sal = reference.saliency_reference(q, k, lse, idx)
    probs = torch.softmax(q.transpose(1, 2) @ k.transpose(1, 2).transpose(-1, -2) / math.sqrt(32), -1)
    torch.testing.assert_close(sal, probs[:, :, idx].sum(2))
    # over all queries of a frame attending to itself, the column sums add up to Sq
    torch.testing.assert_close(reference.saliency_reference(q, k, lse, torch.arange(9)).sum(-1),
                               torch.full((1, 2), 9.0, dtype=torch.float64))


def test_topk_ties_break_low_and_come_back_ascending():
    sal = torch.tensor([[[1.0, 3.0, 3.0, 0.5, 3.0, 2.0]]])
    assert reference.topk_reference(sal, 2).tolist() == [[[1, 2]]]
    assert reference.topk_reference(sal, 4).tolist() == [[[1, 2, 4, 5]]]


def test_gather_append_writes_only_its_rows():
    k, v = torch.randn(2, 6, 3, 16), torch.randn(2, 6, 3, 16)
    ak, av = torch.full((2, 3, 8, 16), float("nan")), torch.full((2, 3, 8, 16), float("nan"))
    idx = torch.stack([torch.randperm(6)[:2].sort().values for _ in range(6)]).view(2, 3, 2)
    reference.gather_append_reference(k, v, idx, ak, av, 5)
    for b in range(2):
        for h in range(3):
            torch.testing.assert_close(ak[b, h, 5:7], k[b, idx[b, h], h])
            torch.testing.assert_close(av[b, h, 5:7], v[b, idx[b, h], h])
    assert torch.isnan(ak[:, :, :5]).all() and torch.isnan(ak[:, :, 7:]).all()
