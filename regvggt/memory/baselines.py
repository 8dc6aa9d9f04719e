"""The paper's fixed-budget baselines as memory policies, each a small rule over ``BudgetPolicy``.

``XStreamVGGT(budget)``, ``InfiniteVGGT(budget)``, ``Evict3R(budget)`` and
``RegulatedEvict3R(retention)`` (Evict3R's scoring under RegVGGT's growing
budget). Budgets count tokens per head in one layer's memory, after a frame
is done; ``regvggt_budget(N, T)`` is the budget RegVGGT reaches after T frames.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .policy import FrameInfo, LayerMemory, MemoryPolicy, _check_retention, _check_stride, regvggt_budget

__all__ = ["BudgetPolicy", "XStreamVGGT", "InfiniteVGGT", "Evict3R", "RegulatedEvict3R"]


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
