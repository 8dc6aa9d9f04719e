"""InfiniteVGGT."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..policy import FrameInfo, LayerMemory, _check_retention, _check_stride, regvggt_budget
from .budget_policy import BudgetPolicy

__all__ = ["InfiniteVGGT"]


class InfiniteVGGT(BudgetPolicy):
    """InfiniteVGGT-like: keep the anchor (first frame) and each head's most diverse keys.

    Pruned before attention: when memory plus the incoming frame would exceed
    the budget, each head keeps the anchor and the memory keys with the
    lowest cosine similarity to that head's mean normalized key, leaving room
    for the current frame, which is then attended and appended whole. Needs
    ``budget >= 2N``.
    """

    prune_before_attention = True
    shared_heads = False

    def min_budget(self, num_tokens):
        return 2 * num_tokens

    def score(self, mem, q, k, v, lse, frame):
        keys = F.normalize(mem.arena.k.float(), dim=-1)  # (B, H, L, D)
        candidate = (mem.rows["frame"] != 0).to(keys.dtype)[..., None]  # anchor rows do not set the mean
        mean = (keys * candidate).sum(dim=2) / candidate.sum(dim=2).clamp(min=1.0)  # (B, H, D)
        cosine = (keys @ F.normalize(mean, dim=-1)[..., None]).squeeze(-1)  # (B, H, L)
        return -cosine
