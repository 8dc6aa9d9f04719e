"""``BudgetPolicy``: a token budget per layer filled by a score, the base of the budget baselines."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..policy import FrameInfo, LayerMemory, MemoryPolicy, _check_retention, _check_stride, regvggt_budget

__all__ = ["BudgetPolicy"]


def _check_budget(budget) -> int:
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int (tokens per head per layer), got {budget!r}")
    return budget



def _select(tiers: torch.Tensor, scores: torch.Tensor, budget: int) -> torch.Tensor:
    """Rows to keep: all of the highest tiers first, then by score; ties to the lower row.

    tiers (B,G,L) int, scores (B,G,L) float -> (B,G,min(budget,L)) ascending.
    """
    order = torch.sort(scores, dim=-1, descending=True, stable=True).indices
    by_tier = torch.sort(tiers.gather(-1, order), dim=-1, descending=True, stable=True).indices
    return order.gather(-1, by_tier)[..., :budget].sort(dim=-1).values


class BudgetPolicy(MemoryPolicy):
    """A fixed token budget per layer, filled by a score (base of the baselines).

    Subclasses override ``score``. The rows each rule must keep are given
    by ``tiers``: higher tiers are kept before any lower one, and only
    within a tier does the score decide. ``min_budget`` says how many of a
    frame's N tokens the rule needs room for.
    """

    prune_before_attention = False
    shared_heads = True  # one score per row for all heads (False: each head ranks its own rows)

    def __init__(self, budget: int):
        self.budget = _check_budget(budget)

    # what each rule defines
    def score(self, mem: LayerMemory, q, k, v, lse, frame: FrameInfo) -> torch.Tensor:
        """Score of every row in ``mem`` (B, G, len); higher stays."""
        raise NotImplementedError

    def tiers(self, mem: LayerMemory, frame: FrameInfo) -> torch.Tensor:
        """(B, G, len) int: the first frame is kept before anything else."""
        return (mem.rows["frame"] == 0).to(torch.int8)

    def min_budget(self, num_tokens: int) -> int:
        return num_tokens

    def layer_budget(self, mem: LayerMemory, frame: FrameInfo) -> int:
        return self.budget

    # mechanics
    def _check(self, frame: FrameInfo) -> None:
        need = self.min_budget(frame.num_tokens)
        if self.budget < need:
            raise ValueError(
                f"budget={self.budget} is too small for {type(self).__name__} with N={frame.num_tokens} tokens per "
                f"frame: its rule needs at least {need}"
            )

    def _append_current(self, mem: LayerMemory, k, v, frame: FrameInfo) -> None:
        b, n, h, _ = k.shape
        g = 1 if self.shared_heads else h
        mem.arena.append(k, v)
        mem.record(frame.index, range(n))
        mem.append_rows(
            frame=torch.full((b, g, n), frame.index, dtype=torch.int32, device=k.device),
            token=torch.arange(n, dtype=torch.int32, device=k.device).expand(b, g, n).clone(),
        )

    def _prune(self, mem: LayerMemory, budget: int, q, k, v, lse, frame: FrameInfo) -> None:
        if len(mem) <= budget:
            return
        scores = self.score(mem, q, k, v, lse, frame)
        mem.keep(_select(self.tiers(mem, frame), scores, budget))

    def before_attention(self, mem, q, k, v, frame):
        if frame.index == 0:
            self._check(frame)
        if self.prune_before_attention and len(mem):
            # room for the whole current frame, which is appended after attention
            self._prune(mem, self.layer_budget(mem, frame) - frame.num_tokens, q, k, v, None, frame)

    def update(self, mem, q, k, v, lse, frame):
        self._append_current(mem, k, v, frame)
        if not self.prune_before_attention:
            self._prune(mem, self.layer_budget(mem, frame), q, k, v, lse, frame)
