"""Evict3R: eviction by cumulative attention received, layer budgets by attention variance; and RegulatedEvict3R."""

from __future__ import annotations

import math
from typing import Iterable, Optional, Union

import torch

from ...ops.dispatch import select_backend
from ...ops.reference import default_scale
from ...ops.saliency import saliency_of
from ..policy import DEFAULT_REGULATED_LAYERS, FrameInfo, LayerMemory, MemoryPolicy, RegVGGT, retained_per_frame

__all__ = ["Evict3R", "RegulatedEvict3R"]

UPSTREAM = "soroush-mim/evict3r@164fac4a14180fabc2e77bd06fb5e0aa51128556"  # models/streamvggt.py (rule, budgets)

DEFAULT_TEMP = 0.5  # StreamVGGT.inference(temp=0.5) upstream
_SCORE_DTYPES = {"float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32,
                 "float64": torch.float64}


def _check_positive(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _check_score_dtype(score_dtype) -> torch.dtype:
    dtype = _SCORE_DTYPES.get(score_dtype) if isinstance(score_dtype, str) else score_dtype
    if dtype not in _SCORE_DTYPES.values():
        raise TypeError(
            f"score_dtype must be one of torch.float16, torch.bfloat16, torch.float32, torch.float64 (or its name), "
            f"got {score_dtype!r}"
        )
    return dtype


def attention_received(q: torch.Tensor, keys: torch.Tensor, lse: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Attention each key receives from the frame: summed over queries, averaged over query heads.

    q (B,N,H,D), keys (B,Hk,L,D) (the whole context, the frame's keys last),
    lse (B,H,N) over that context, queries: all rows of q -> (B,L), float32
    (float64 for float64 inputs). The probabilities come from q, k and the LSE
    (the saliency kernel over every key), never as an (N x L) matrix in memory.
    """
    backend = select_backend(q.device, q.dtype, headdim=q.shape[-1]).name
    sal = saliency_of(backend, q, keys.transpose(1, 2), lse, queries, default_scale(q.shape[-1], None))
    return sal.sum(dim=1) / q.shape[2]


def _all_queries(mem: LayerMemory, n: int, device) -> torch.Tensor:
    key = ("evict3r_queries", n, str(device))
    if key not in mem.shared:
        mem.shared[key] = torch.arange(n, device=device)
    return mem.shared[key]


class _CumulativeAttention(MemoryPolicy):
    """Evict3R's scoring and eviction; subclasses say how many rows each layer keeps after a frame.

    Per layer, rows ``score`` (B,1,L) in ``score_dtype`` (the running sum of
    attention received times the context length; inf for protected rows) and
    ``exposure`` (B,1,L) int32 (frames that have attended to the row, its own
    included). ``shared["evict3r_variance"]`` holds each layer's variance of
    this frame's attention received until ``end_frame`` reads it.
    """

    temp: float
    score_dtype: torch.dtype

    def needs_lse(self, mem, frame):
        return frame.index > 0

    def update(self, mem, q, k, v, lse, frame):
        arena = mem.arena
        old = len(arena)
        arena.append(k, v)
        mem.record(frame.index, range(k.shape[1]))
        b, n = k.shape[:2]
        if frame.index == 0:  # the first frame is never evicted (inf) and scored by no later frame
            mem.rows["score"] = torch.full((b, 1, n), math.inf, dtype=self.score_dtype, device=k.device)
            mem.rows["exposure"] = torch.ones((b, 1, n), dtype=torch.int32, device=k.device)
            return
        received = attention_received(q, arena.k, lse, _all_queries(mem, n, q.device))  # (B, L)
        mem.shared.setdefault("evict3r_variance", {})[mem.layer] = received.var(dim=-1, unbiased=False).mean()
        # rounded to score_dtype once, then summed in it, as upstream's float16 running sum
        fresh = (received * float(old + n)).to(self.score_dtype)[:, None]
        fresh[..., old : old + frame.patch_start_idx] = math.inf  # the frame's special tokens stay
        mem.rows["score"] = torch.cat((fresh[..., :old] + mem.rows["score"], fresh[..., old:]), dim=-1)
        mem.rows["exposure"] = torch.cat(
            (mem.rows["exposure"] + 1, torch.ones((b, 1, n), dtype=torch.int32, device=k.device)), dim=-1
        )

    def layer_keep(self, memory: list[LayerMemory], alphas: torch.Tensor, frame: FrameInfo) -> Optional[list[int]]:
        """Rows each layer keeps after ``frame`` (None: no eviction); alphas (L,) = softmax(-var / temp)."""
        raise NotImplementedError

    def end_frame(self, memory, camera_memory, frame):
        pending = memory[0].shared.pop("evict3r_variance", None) if memory else None
        if pending is None or len(pending) != len(memory):
            return
        variance = torch.stack([pending[i] for i in range(len(memory))])
        keep = self.layer_keep(memory, torch.softmax(-variance / self.temp, dim=0), frame)
        if keep is not None:
            for mem, rows in zip(memory, keep):
                _evict(mem, len(mem) - rows, frame)


def _evict(mem: LayerMemory, count: int, frame: FrameInfo) -> None:
    """Drop the ``count`` rows of lowest ``score / (exposure + 1e-6)``, the same rows in every head.

    Equal scores (upstream's topk leaves their order open) go older row
    first, except that the first frame's rows go last: with a budget below
    the protected (inf) rows, later frames' special tokens are dropped first.
    """
    if count <= 0:
        return
    count = min(count, len(mem))
    exposure = mem.rows["exposure"][:, 0]
    score = mem.rows["score"][:, 0] / (exposure.to(torch.float32) + 1e-6)  # float32 (float64 scores: float64)
    first = exposure == frame.index + 1  # rows exposed to every frame so far: the first frame's
    order = torch.sort(first.to(torch.int8), dim=-1, stable=True).indices
    ranked = order.gather(-1, torch.sort(score.gather(-1, order), dim=-1, stable=True).indices)
    mem.keep(torch.sort(ranked[:, count:], dim=-1).values[:, None])


class Evict3R(_CumulativeAttention):
    """Evict3R (``soroush-mim/evict3r@164fac4``, ``StreamVGGT.inference(eviction=True)``).

    Every global layer caches all K/V and scores each row by the attention it
    receives: at every frame after the first, the frame's attention to the
    layer's context ``[cache ; frame]``, averaged over heads and summed over
    the N queries, times the context length, is rounded to ``score_dtype``
    and added to the row's running sum. The first frame's rows and every
    frame's special tokens score inf (never evicted while anything else is
    left). After frame t (0-based, t >= 1, except the last of ``num_frames``)
    layer l keeps ``N(t+1) - int(N(t+1) - P·T·L·N·alpha_l)`` rows (int
    truncates toward zero; a layer holding fewer keeps all), where
    ``alpha = softmax(-var / temp)`` over layers and ``var_l`` is the variance
    of layer l's attention received at this frame over its context (lower
    variance, more budget). It drops the rows of lowest
    ``sum / (exposure + 1e-6)`` (exposure: frames that attended to the row),
    the same rows in every head; the rest stay in stream order. A stream
    longer than ``num_frames`` goes on evicting to the same budgets. The
    camera trunk's cache is not evicted. With B > 1 each sample ranks its
    own rows and the variance is averaged over the batch.

    Args:
        P: the fraction of the full cache ``T·L·N`` the layers keep in total.
        temp: softmax temperature of the layer split (upstream default 0.5).
        num_frames: T, the sequence length the budget is computed from.
        score_dtype: dtype of the running sums (upstream: float16, which
            saturates to inf on long sequences; float32 avoids it).
    """

    def __init__(self, P: float, temp: float = DEFAULT_TEMP, num_frames: Optional[int] = None,
                 score_dtype=torch.float16):
        self.P = _check_positive("P", P)
        self.temp = _check_positive("temp", temp)
        if num_frames is None:
            raise TypeError("Evict3R needs num_frames, the sequence length its budget P * T * L * N is computed from")
        if isinstance(num_frames, bool) or not isinstance(num_frames, int) or num_frames < 1:
            raise ValueError(f"num_frames must be a positive int, got {num_frames!r}")
        self.num_frames = num_frames
        self.score_dtype = _check_score_dtype(score_dtype)

    def layer_keep(self, memory, alphas, frame):
        if frame.index == self.num_frames - 1:  # upstream's last frame: nothing attends to the cache after it
            return None
        seen = frame.num_tokens * (frame.index + 1)
        total = self.num_frames * frame.num_layers * frame.num_tokens
        remove = (seen - total * self.P * alphas).int().tolist()  # rows evicted since the start, per layer
        return [min(len(mem), max(0, seen - r)) for mem, r in zip(memory, remove)]


class RegulatedEvict3R(_CumulativeAttention):
    """Evict3R's scoring under RegVGGT's per-frame regulation instead of a fixed budget.

    Rows are scored and evicted as in ``Evict3R`` (``soroush-mim/evict3r@164fac4``), after every frame. After
    the t-th frame (t = 1, 2, ...) the layers keep ``L·N + R·(t-1)·floor(retention·N)``
    rows in total, what RegVGGT with the same ``retention`` and
    ``regulated_layers`` (R of the L layers) holds; the total is split by
    ``softmax(-var / temp)`` as in Evict3R, integers by the largest
    remainders, no layer above the rows it has (the excess goes to the
    others in proportion).

    Args:
        retention: RegVGGT's gamma.
        regulated_layers: RegVGGT's regulated layers (default 10..16, or ``"all"``).
        temp: softmax temperature of the layer split.
        score_dtype: dtype of the running sums.
    """

    def __init__(self, retention: float = 0.01,
                 regulated_layers: Union[str, Iterable[int]] = DEFAULT_REGULATED_LAYERS,
                 temp: float = DEFAULT_TEMP, score_dtype=torch.float16):
        self._schedule = RegVGGT(retention=retention, regulated_layers=regulated_layers)
        self.retention = self._schedule.retention
        self.regulated_layers = self._schedule.regulated_layers
        self.temp = _check_positive("temp", temp)
        self.score_dtype = _check_score_dtype(score_dtype)

    def new_memory(self, num_layers):
        self._schedule.new_memory(num_layers)  # RegVGGT's check of the layers against the model
        return super().new_memory(num_layers)

    def total(self, frame: FrameInfo) -> int:
        """Rows summed over layers after ``frame``: L·N + R·index·floor(retention·N) (index 0-based)."""
        regulated = sum(self._schedule.is_regulated(i) for i in range(frame.num_layers))
        per_frame = retained_per_frame(self.retention, frame.num_tokens)
        return frame.num_layers * frame.num_tokens + regulated * frame.index * per_frame

    def layer_keep(self, memory, alphas, frame):
        return _spread(self.total(frame), alphas.tolist(), [len(m) for m in memory])


def _spread(total: int, weights: list[float], caps: list[int]) -> list[int]:
    """``total`` split in proportion to ``weights``, none above its cap (the excess re-split), integers by
    the largest remainders (lower index first on ties); sum(caps) >= total."""
    share = [0.0] * len(weights)
    free = list(range(len(weights)))
    left = total
    while free:
        weight = sum(weights[i] for i in free)
        part = {i: left * (weights[i] / weight if weight > 0 else 1 / len(free)) for i in free}
        over = [i for i in free if part[i] >= caps[i]]
        if not over:
            share = [part.get(i, s) for i, s in enumerate(share)]
            break
        for i in over:
            share[i] = caps[i]
            left -= caps[i]
        free = [i for i in free if i not in over]
    out = [min(caps[i], math.floor(s)) for i, s in enumerate(share)]
    for i in sorted(free, key=lambda i: (out[i] - share[i], i))[: max(0, total - sum(out))]:
        out[i] += 1
    return out
