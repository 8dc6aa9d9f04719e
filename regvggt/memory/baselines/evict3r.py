"""Evict3R and RegulatedEvict3R."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..policy import FrameInfo, LayerMemory, _check_retention, _check_stride, regvggt_budget
from .budget_policy import BudgetPolicy

__all__ = ["Evict3R", "RegulatedEvict3R"]


def _column_attention(q: torch.Tensor, keys: torch.Tensor, lse: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """Attention each key receives from the queries, head-averaged: q (B,N,H,D), keys (B,H,L,D), lse (B,H,N) -> (B,1,L).

    Mean over queries of softmax probabilities exp(q.k*scale - lse), computed
    in float32 chunks of keys so that (N x L) probabilities never coexist.
    """
    scale = 1.0 / math.sqrt(q.shape[-1])
    qh = q.transpose(1, 2).float()  # (B,H,N,D)
    out = []
    for start in range(0, keys.shape[2], chunk):
        kc = keys[:, :, start : start + chunk].float()
        p = torch.exp((qh @ kc.transpose(-1, -2)) * scale - lse.float()[..., None])  # (B,H,N,c)
        out.append(p.mean(dim=2).mean(dim=1, keepdim=True))
    return torch.cat(out, dim=-1)


class Evict3R(BudgetPolicy):
    """Evict3R-like eviction by cumulative attention received.

    After attention every row's head-averaged attention received from the
    current frame's queries is added to its total; the score is that total
    over the number of frames it has been exposed to. The first frame and the
    special (camera/register) tokens are never evicted (while they fit the
    layer budget). Layer budgets: the total ``budget * num_layers`` is spread
    over layers in proportion to the variance of their scores at the previous
    frame (uniform on the first two frames), each layer keeping at least N;
    the per-layer average never exceeds ``budget``.
    """

    def min_budget(self, num_tokens):
        return num_tokens

    def total_budget(self, frame: FrameInfo) -> int:
        """Per-layer average budget at this frame (fixed here)."""
        return self.budget

    def _check(self, frame):
        need = self.min_budget(frame.num_tokens)
        if self.total_budget(frame) < need:
            raise ValueError(
                f"budget={self.total_budget(frame)} is too small for {type(self).__name__} with N={frame.num_tokens} "
                f"tokens per frame: the first frame alone needs {need}"
            )

    def needs_lse(self, mem, frame):
        return True

    def tiers(self, mem, frame):
        # 2: first frame, 1: special tokens of later frames, 0: the rest
        first = mem.rows["frame"] == 0
        special = mem.rows["token"] < frame.patch_start_idx
        return first.to(torch.int8) * 2 + (special & ~first).to(torch.int8)

    def layer_budget(self, mem, frame):
        shared = mem.shared
        if shared.get("alloc_frame") != frame.index:
            shared["alloc"] = self._allocate(shared.get("variance", {}), frame)
            shared["alloc_frame"] = frame.index
        return shared["alloc"][mem.layer]

    def _allocate(self, variance: dict, frame: FrameInfo) -> list[int]:
        layers, n = frame.num_layers, frame.num_tokens
        total = self.total_budget(frame) * layers
        free = total - n * layers
        weights = [max(float(variance.get(i, 0.0)), 0.0) for i in range(layers)]
        if len(variance) < layers or sum(weights) <= 0.0 or not math.isfinite(sum(weights)):
            weights = [1.0] * layers
        shares = [free * w / sum(weights) for w in weights]
        extra = [math.floor(s) for s in shares]
        # hand the rounding remainder to the largest fractional parts, lower layer first on ties
        for i in sorted(range(layers), key=lambda i: (-(shares[i] - extra[i]), i))[: free - sum(extra)]:
            extra[i] += 1
        return [n + e for e in extra]

    def update(self, mem, q, k, v, lse, frame):
        old = len(mem)
        self._append_current(mem, k, v, frame)
        received = _column_attention(q, mem.arena.k, lse)  # (B,1,L)
        b, n = k.shape[0], k.shape[1]
        if old:
            mem.rows["total"] = torch.cat((mem.rows["total"] + received[..., :old], received[..., old:]), dim=-1)
            mem.rows["exposure"] = torch.cat(
                (mem.rows["exposure"] + 1, torch.ones(b, 1, n, device=k.device)), dim=-1
            )
        else:
            mem.rows["total"] = received
            mem.rows["exposure"] = torch.ones(b, 1, n, device=k.device)
        self._prune(mem, self.layer_budget(mem, frame), q, k, v, lse, frame)
        evictable = self.tiers(mem, frame) == 0
        score = mem.rows["total"] / mem.rows["exposure"]
        if evictable.any():
            mem.shared.setdefault("variance", {})[mem.layer] = float(score[evictable].var(unbiased=False))

    def score(self, mem, q, k, v, lse, frame):
        return mem.rows["total"] / mem.rows["exposure"]


class RegulatedEvict3R(Evict3R):
    """Evict3R's scoring under RegVGGT's growing budget instead of a fixed one.

    At frame t the per-layer average budget is ``N + (t-1) * floor(retention
    * N)`` (what RegVGGT's regulated layers hold), spread over layers by score
    variance as in ``Evict3R``.
    """

    def __init__(self, retention: float = 0.01):
        self.retention = _check_retention(retention)
        self.budget = None  # set per frame by the schedule

    def total_budget(self, frame):
        return regvggt_budget(frame.num_tokens, frame.index + 1, self.retention)
