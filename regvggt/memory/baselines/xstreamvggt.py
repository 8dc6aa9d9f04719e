"""XStreamVGGT."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..policy import FrameInfo, LayerMemory, _check_retention, _check_stride, regvggt_budget
from .budget_policy import BudgetPolicy

__all__ = ["XStreamVGGT"]


class XStreamVGGT(BudgetPolicy):
    """XStreamVGGT-like: keep the first frame, the current frame, and the best-scored middle tokens.

    Pruned after attention. Score of a memory row = mean over pooled queries
    of the current frame (patch queries average-pooled over ``query_stride``
    windows) of the head-averaged scaled q.k; the rows kept are shared by
    all heads. Needs ``budget >= N``; the current frame is kept whole when
    ``budget >= 2N``.
    """

    def __init__(self, budget: int, query_stride: int = 2):
        super().__init__(budget)
        self.query_stride = _check_stride(query_stride)

    def tiers(self, mem, frame):
        # 2: first frame, 1: current frame, 0: middle
        first = mem.rows["frame"] == 0
        current = mem.rows["frame"] == frame.index
        return first.to(torch.int8) * 2 + (current & ~first).to(torch.int8)

    def score(self, mem, q, k, v, lse, frame):
        b, n, h, d = q.shape
        ph, pw = frame.patch_hw
        patches = q[:, frame.patch_start_idx :].float()  # (B, h*w, H, D)
        grid = patches.permute(0, 2, 3, 1).reshape(b * h, d, ph, pw)
        s = self.query_stride
        pooled = F.avg_pool2d(grid, s, s, ceil_mode=True).reshape(b, h, d, -1)  # (B, H, D, Q)
        # mean_i q_i.k_j = (mean_i q_i).k_j: one matvec instead of Q of them
        mean_query = pooled.mean(dim=-1)  # (B, H, D)
        keys = mem.arena.k.float()  # (B, H, L, D)
        scores = (keys @ mean_query[..., None]).squeeze(-1) / math.sqrt(d)  # (B, H, L)
        return scores.mean(dim=1, keepdim=True)
