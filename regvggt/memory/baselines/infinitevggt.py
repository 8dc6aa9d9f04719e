"""InfiniteVGGT: one token budget split over the layers by key diversity, evicted before attention."""

from __future__ import annotations

import copy
import warnings
from typing import Optional

import torch
import torch.nn.functional as F

from ...ops.attention import flash_attn_with_saliency
from ..policy import FrameInfo, LayerMemory, MemoryPolicy, StreamState

__all__ = ["InfiniteVGGT"]

UPSTREAM = "AutoLab-SAI-SJTU/InfiniteVGGT@7f9a5a26c2e2f9603151d1dcc61fd402ef3f6a27"

_STATE = "infinitevggt"
_TEMPERATURE = 0.5  # of the softmax that splits the budget


class _StreamBudgets(StreamState):
    """Per-stream state shared by the layers: each layer's last mean score and this frame's budgets.

    scores: (L,) on the K/V device (float64), the mean eviction score of each
    layer's last eviction, 0 before its first; budgets: the rows per head each
    layer may hold during ``frame``.
    """

    def __init__(self, policy: "InfiniteVGGT", num_layers: int):
        self.num_layers = num_layers
        self.scores: Optional[torch.Tensor] = None
        self.frame = 0
        self.budgets = policy.layer_budgets(torch.zeros(num_layers))
        self.warned = False

    def copy(self) -> "_StreamBudgets":
        other = copy.copy(self)
        if self.scores is not None:  # the layers write their scores into it in place
            other.scores = self.scores.clone()
        return other

    def begin(self, policy: "InfiniteVGGT", frame: int) -> None:
        """Budgets of ``frame`` from the scores the layers left at the frame before (one host sync)."""
        if self.scores is not None:
            self.budgets = policy.layer_budgets(self.scores.to("cpu"))
        self.frame = frame


class InfiniteVGGT(MemoryPolicy):
    """InfiniteVGGT's cache eviction, as ``AutoLab-SAI-SJTU/InfiniteVGGT@7f9a5a2``.

    In every global layer the frame's keys join the cache first; if the cache
    ``[memory ; frame]`` then holds more than the layer's budget B_l rows, it
    keeps the first frame's N rows (the anchor, which counts in B_l) and,
    per head, the ``B_l - N`` other rows ("candidates", the current frame's
    included) whose L2-normalized key has the lowest dot product with the
    mean of the normalized candidate keys, in stream order. The frame's
    queries then attend over the kept rows only (an evicted current token
    is not seen even by its own frame). Keys are taken after k-norm and
    RoPE, as upstream caches them.

    Budgets: at each frame ``B_l = int(softmax((1 - s) / 0.5)_l * total_budget)``
    in float32, ``s_l`` the mean score (over batch, heads and candidates) of
    layer l's last eviction, 0 before it first evicts. The camera trunk's
    cache is not evicted (every refinement iteration appends).

    Beyond upstream (which fails there): a budget below N keeps the anchor
    only, with a warning; a ``total_budget`` whose first split cannot hold
    the first frame raises ValueError. Scores of float16/bfloat16 keys are
    computed in float32.

    Args:
        total_budget: rows per head summed over all global layers
            (upstream's ``total_budget``, default there 1,200,000).
    """

    def __init__(self, total_budget: int):
        if isinstance(total_budget, bool) or not isinstance(total_budget, int) or total_budget < 1:
            raise ValueError(
                f"total_budget must be a positive int (rows per head summed over the global layers), "
                f"got {total_budget!r}"
            )
        self.total_budget = total_budget

    def layer_budgets(self, scores: torch.Tensor) -> list[int]:
        """(L,) last mean scores -> rows per head of each layer, split as upstream (float32, truncated)."""
        diversity = 1.0 - scores.to(torch.float32)
        share = torch.softmax(diversity / _TEMPERATURE, dim=0)
        return (share * self.total_budget).int().tolist()

    # -- hooks ---------------------------------------------------------------------

    def new_memory(self, num_layers):
        memory = super().new_memory(num_layers)
        if memory:
            memory[0].shared[_STATE] = _StreamBudgets(self, num_layers)
        return memory

    def attend(self, mem: LayerMemory, q, k, v, frame: FrameInfo):
        state = self._state(mem, frame)
        budget = state.budgets[mem.layer]
        anchor = frame.num_tokens  # every frame of a stream has the first frame's N tokens
        if frame.index == 0 and budget < anchor:
            raise ValueError(
                f"total_budget={self.total_budget} is too small for InfiniteVGGT with N={anchor} tokens per frame "
                f"and {state.num_layers} global layers: the first split gives layer {mem.layer} {budget} rows, "
                f"fewer than the first frame's {anchor} (at least {state.num_layers * anchor} in all)"
            )
        arena = mem.arena_for(k, capacity=max(budget, anchor) + anchor)
        arena.append(k, v)
        mem.record(frame.index, self._tokens(mem, k.shape[0], k.shape[1], k.device))
        if len(arena) > budget and len(arena) > anchor:
            if budget < anchor and not state.warned:
                state.warned = True
                warnings.warn(
                    f"InfiniteVGGT: layer {mem.layer}'s budget fell to {budget} rows, fewer than the anchor's "
                    f"{anchor}; it keeps the anchor only (total_budget={self.total_budget} is tight)",
                    stacklevel=2,
                )
            self._evict(mem, state, anchor, max(budget - anchor, 0))
        # the kept rows as the context (B, L, H, D): they are no longer [memory ; frame] in two parts
        return flash_attn_with_saliency(q, arena.k.transpose(1, 2), arena.v.transpose(1, 2))

    # -- the rule ------------------------------------------------------------------

    def _state(self, mem: LayerMemory, frame: FrameInfo) -> _StreamBudgets:
        state = mem.shared.get(_STATE)
        if state is None:  # memories made without new_memory
            state = mem.shared[_STATE] = _StreamBudgets(self, frame.num_layers)
        if state.frame != frame.index:
            state.begin(self, frame.index)
        return state

    @staticmethod
    def _tokens(mem: LayerMemory, batch: int, n: int, device) -> torch.Tensor:
        """(B, 1, n) int64 0..n-1 on ``device``, made once per stream: recording a ``range`` would copy
        it to the device in every layer and frame, a host sync each time."""
        key = (_STATE, "tokens", batch, n, str(device))
        if key not in mem.shared:
            mem.shared[key] = torch.arange(n, device=device).expand(batch, 1, n)
        return mem.shared[key]

    @staticmethod
    def scores(keys: torch.Tensor) -> torch.Tensor:
        """Candidate keys (B, H, C, D) -> (B, H, C): each normalized key dotted with its head's mean normalized key."""
        if keys.dtype in (torch.float16, torch.bfloat16):
            keys = keys.float()
        unit = F.normalize(keys, p=2, dim=-1)
        return (unit * unit.mean(dim=2, keepdim=True)).sum(dim=-1)

    def _evict(self, mem: LayerMemory, state: _StreamBudgets, anchor: int, keep: int) -> None:
        """Keep the anchor and, per head, the ``keep`` candidates of lowest score, in stream order."""
        arena = mem.arena
        scores = self.scores(arena.k[:, :, anchor:])
        if state.scores is None:
            state.scores = torch.zeros(state.num_layers, dtype=torch.float64, device=arena.device)
        state.scores[mem.layer] = scores.mean()
        b, h = scores.shape[:2]
        rows = self._tokens(mem, b, anchor, arena.device).expand(b, h, anchor)
        if keep:
            chosen = torch.topk(scores.neg(), keep, dim=-1).indices.sort(dim=-1).values
            rows = torch.cat((rows, chosen + anchor), dim=-1)
        mem.keep(rows)
