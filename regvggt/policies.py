"""Memory policies: which K/V of each global attention layer stay in memory.

A policy is a small class that overrides one decision of ``MemoryPolicy``
(in the spirit of kvpress presses): the attention itself always runs through
the kernel API (``regvggt.flash_attn_with_saliency`` over ``[arena ;
current frame]``) and memory lives in one ``regvggt.KVArena`` per layer.

* ``FullCache()`` -- StreamVGGT: every token of every frame, in every layer.
* ``RegVGGT(...)`` -- regulated memory (DESIGN.md section 2): frame 1 whole
  (the anchor), then ``floor(retention * N)`` LSE-salient tokens per head and
  frame in the regulated layers, nothing more elsewhere.
* Fixed-budget baselines, each from its rule: ``XStreamVGGT(budget)``,
  ``InfiniteVGGT(budget)``, ``Evict3R(budget)``, and
  ``RegulatedEvict3R(retention)`` (Evict3R's scoring under RegVGGT's growing
  budget). ``regvggt_budget(N, T)`` is the budget RegVGGT reaches after T
  frames, for equal-budget comparisons.

Budgets count tokens per head in one layer's memory, after a frame is done.
A policy object holds only its settings; everything a stream accumulates
lives in the ``LayerMemory`` list that ``new_memory`` returns, so one policy
can serve several streams.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from fractions import Fraction
from typing import Iterable, Optional, Union

import torch
import torch.nn.functional as F

import regvggt
from regvggt.arena import KVArena

# L_qs of the paper: 0-based global layers 10..16 of the 24-layer model
DEFAULT_REGULATED_LAYERS = range(10, 17)

__all__ = [
    "FrameInfo",
    "LayerMemory",
    "MemoryPolicy",
    "FullCache",
    "RegVGGT",
    "BudgetPolicy",
    "XStreamVGGT",
    "InfiniteVGGT",
    "Evict3R",
    "RegulatedEvict3R",
    "regvggt_budget",
    "retained_per_frame",
]


# ----------------------------------------------------------------------------- helpers


def retained_per_frame(retention: float, num_tokens: int) -> int:
    """``floor(retention * num_tokens)``, exact for decimal retentions (0.29 * 100 -> 29, not 28)."""
    return math.floor(Fraction(str(float(retention))) * int(num_tokens))


def regvggt_budget(num_tokens: int, num_frames: int, retention: float = 0.01) -> int:
    """Tokens per head a RegVGGT regulated layer holds after ``num_frames`` frames: N + (T-1)*floor(retention*N)."""
    for name, value in (("num_tokens", num_tokens), ("num_frames", num_frames)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    _check_retention(retention)
    return num_tokens + (num_frames - 1) * retained_per_frame(retention, num_tokens)


def _check_retention(retention) -> float:
    if isinstance(retention, bool) or not isinstance(retention, (int, float)) or not 0.0 <= retention <= 1.0:
        raise ValueError(f"retention must be a number in [0, 1], got {retention!r}")
    return float(retention)


def _check_budget(budget) -> int:
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"budget must be a positive int (tokens per head per layer), got {budget!r}")
    return budget


def _check_stride(query_stride) -> int:
    if isinstance(query_stride, bool) or not isinstance(query_stride, int) or query_stride < 1:
        raise ValueError(f"query_stride must be a positive int, got {query_stride!r}")
    return query_stride


@dataclass(frozen=True)
class FrameInfo:
    """What a policy knows about the frame being attended.

    index: 0-based position of the frame in the stream; num_tokens: N;
    patch_hw: (h, w) patch grid; patch_start_idx: special tokens before the
    patches; num_layers: global layers of the model.
    """

    index: int
    num_tokens: int
    patch_hw: tuple[int, int]
    patch_start_idx: int
    num_layers: int

    def query_index(self, stride: int, device) -> torch.Tensor:
        """Sampled query rows: top-left patch of every stride x stride window."""
        h, w = self.patch_hw
        return regvggt.grid_query_index(h, w, stride=stride, offset=self.patch_start_idx, device=device)


class LayerMemory:
    """One global layer's memory in one stream.

    ``arena`` holds the K/V rows (allocated on the first frame, with the
    K/V's batch, heads, head dim, dtype and device). ``rows`` holds per-row
    bookkeeping tensors ``(B, G, len)`` (G = heads, or 1 when shared by
    heads) that a policy wants to keep aligned with the arena: ``frame``
    (0-based frame of origin) and ``token`` (index within its frame) are kept
    by the budget policies. ``shared`` is one dict common to every layer of
    the stream.
    """

    def __init__(self, layer: int, shared: dict):
        self.layer = layer
        self.shared = shared
        self.arena: Optional[KVArena] = None
        self.rows: dict[str, torch.Tensor] = {}

    def arena_for(self, k: torch.Tensor) -> KVArena:
        if self.arena is None:
            b, s, h, d = k.shape
            self.arena = KVArena(b, h, d, dtype=k.dtype, device=k.device, capacity=s)
        return self.arena

    def __len__(self) -> int:
        return 0 if self.arena is None else len(self.arena)

    def append_rows(self, **values: torch.Tensor) -> None:
        """Extend each bookkeeping tensor (B, G, n) at the end."""
        for name, t in values.items():
            self.rows[name] = t if name not in self.rows else torch.cat((self.rows[name], t), dim=-1)

    def keep(self, index: torch.Tensor) -> None:
        """Keep only rows ``index`` (B, G, n) ascending, G = 1 (same rows in every head) or heads."""
        arena = self.arena
        b, h, _, d = arena.k.shape
        full = index.expand(b, h, -1)
        gather = full[..., None].expand(-1, -1, -1, d)
        k = arena.k.gather(2, gather)
        v = arena.v.gather(2, gather)
        arena.clear()  # storage is reused; the gathered copies are written back in order
        arena.append(k.transpose(1, 2), v.transpose(1, 2))
        for name, t in self.rows.items():
            self.rows[name] = t.gather(-1, index if t.shape[1] == index.shape[1] else full)


def _query_index(mem: LayerMemory, frame: FrameInfo, stride: int, device) -> torch.Tensor:
    """The frame's sampled query rows, built once per stream: one tensor for every layer and frame,
    so the kernel API validates it once instead of syncing the device on every call."""
    key = ("query_index", frame.patch_hw, frame.patch_start_idx, stride, str(device))
    if key not in mem.shared:
        mem.shared[key] = frame.query_index(stride, device)
    return mem.shared[key]


def _attention(q, k, v, arena: KVArena, return_lse: bool):
    """Kernel-API attention of the frame over [arena ; frame] -> (out, lse or None)."""
    res = regvggt.flash_attn_with_saliency(q, k, v, k_cache=arena.k, v_cache=arena.v, return_lse=return_lse)
    return (res.out, res.lse) if return_lse else (res, None)


# ----------------------------------------------------------------------------- base


class MemoryPolicy:
    """Base class: attention over [memory ; current frame], then ``update`` decides what the memory keeps.

    Subclasses override ``update`` (after attention); a policy that prunes
    before attention overrides ``before_attention``; ``needs_lse`` asks the
    kernel for the log-sum-exp when ``update`` uses it.
    """

    def new_memory(self, num_layers: int) -> list[LayerMemory]:
        """Fresh per-layer memories for a stream through ``num_layers`` global layers."""
        shared: dict = {}
        return [LayerMemory(i, shared) for i in range(num_layers)]

    def needs_lse(self, mem: LayerMemory, frame: FrameInfo) -> bool:
        return False

    def before_attention(self, mem: LayerMemory, q, k, v, frame: FrameInfo) -> None:
        """Hook to prune ``mem`` before the frame attends to it (default: nothing)."""

    def update(self, mem: LayerMemory, q, k, v, lse, frame: FrameInfo) -> None:
        """Decide what of the current frame (q/k/v (B,N,H,D), lse (B,H,N) or None) enters ``mem``."""
        raise NotImplementedError

    def attend(self, mem: LayerMemory, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, frame: FrameInfo):
        """q/k/v (B, N, H, D) of the current frame, normed and rotated -> attention output (B, N, H, D)."""
        arena = mem.arena_for(k)
        self.before_attention(mem, q, k, v, frame)
        out, lse = _attention(q, k, v, arena, self.needs_lse(mem, frame))
        self.update(mem, q, k, v, lse, frame)
        return out

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({fields})"


class FullCache(MemoryPolicy):
    """Official StreamVGGT: every token of every frame stays, in every global layer."""

    def update(self, mem, q, k, v, lse, frame):
        mem.arena.append(k, v)


# ----------------------------------------------------------------------------- RegVGGT


class RegVGGT(MemoryPolicy):
    """Regulated memory (DESIGN.md section 2).

    Args:
        retention: gamma; a regulated layer keeps ``floor(gamma * N)`` tokens
            per head of every frame after the first.
        regulated_layers: 0-based global layers that are regulated (default
            10..16, the paper's L_qs), or ``"all"``. The other layers keep the
            anchor only.
        query_stride: sampled queries are the top-left patch of every
            ``stride x stride`` window (1, 2, 3, 4 in the paper's ablation).
        head_specific: each head keeps its own tokens; False averages the
            saliency over heads and keeps the same tokens in every head.
        anchor: keep all N tokens of frame 1 in every layer. With
            ``anchor=False`` frame 1 is treated like any later frame: a
            regulated layer admits its ``floor(gamma * N)`` most salient
            tokens (saliency from its attention to itself), and the other
            layers keep nothing, so they attend within the current frame only.

    Memory per head: ``N + (t-1) * floor(gamma * N)`` in regulated layers and
    ``N`` elsewhere (``t * floor(gamma * N)`` and 0 with ``anchor=False``).
    """

    def __init__(
        self,
        retention: float = 0.01,
        regulated_layers: Union[str, Iterable[int]] = DEFAULT_REGULATED_LAYERS,
        query_stride: int = 2,
        head_specific: bool = True,
        anchor: bool = True,
    ):
        self.retention = _check_retention(retention)
        self._default_layers = regulated_layers is DEFAULT_REGULATED_LAYERS
        if isinstance(regulated_layers, str):
            if regulated_layers != "all":
                raise ValueError(f"regulated_layers must be 'all' or an iterable of layer indices, got {regulated_layers!r}")
            self.regulated_layers: Union[str, frozenset] = "all"
        else:
            try:
                layers = list(regulated_layers)
            except TypeError:
                raise TypeError(
                    f"regulated_layers must be 'all' or an iterable of ints, got {type(regulated_layers).__name__}"
                ) from None
            bad = [i for i in layers if isinstance(i, bool) or not isinstance(i, int) or i < 0]
            if bad:
                raise ValueError(f"regulated_layers must hold non-negative ints (0-based layers), got {bad}")
            self.regulated_layers = frozenset(layers)
        self.query_stride = _check_stride(query_stride)
        self.head_specific = bool(head_specific)
        self.anchor = bool(anchor)

    def new_memory(self, num_layers):
        if self.regulated_layers != "all":
            out_of_range = sorted(i for i in self.regulated_layers if i >= num_layers)
            if out_of_range and self._default_layers:
                # a reduced model: the paper's middle layers are not there, so only those that exist are regulated
                warnings.warn(
                    f"RegVGGT: the model has {num_layers} global layers; of the default regulated layers 10..16 "
                    f"only {sorted(set(self.regulated_layers) - set(out_of_range)) or 'none'} exist "
                    "(pass regulated_layers to choose others)",
                    stacklevel=3,
                )
            elif out_of_range:
                raise ValueError(
                    f"regulated_layers {out_of_range} do not exist in a model with {num_layers} global layers "
                    f"(valid: 0..{num_layers - 1}); pass regulated_layers explicitly or 'all'"
                )
        return super().new_memory(num_layers)

    def is_regulated(self, layer: int) -> bool:
        return self.regulated_layers == "all" or layer in self.regulated_layers

    def topk(self, frame: FrameInfo) -> int:
        return retained_per_frame(self.retention, frame.num_tokens)

    def needs_lse(self, mem, frame):
        regulating = frame.index > 0 or not self.anchor
        return regulating and self.is_regulated(mem.layer) and self.topk(frame) > 0

    def update(self, mem, q, k, v, lse, frame):
        if frame.index == 0 and self.anchor:
            mem.arena.append(k, v)
        elif lse is not None:
            mem.arena.regulate(
                q, k, v, lse,
                saliency_queries=_query_index(mem, frame, self.query_stride, q.device),
                topk=self.topk(frame),
                head_specific=self.head_specific,
            )


# ----------------------------------------------------------------------------- fixed-budget baselines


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
