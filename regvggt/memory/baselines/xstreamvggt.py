"""XStreamVGGT: a capped KV cache per layer, the first and current frames kept, the rest by query-key score."""

from __future__ import annotations

import torch

from ..attention import arena_attention
from ..policy import FrameInfo, LayerMemory, MemoryPolicy

__all__ = ["XStreamVGGT"]

UPSTREAM = "ywh187/XStreamVGGT@3ec1d8d6dcac6f031f8657a5c9394a01b1d2cd6f"


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return value


def _tokens(mem: LayerMemory, start: int, stop: int, device) -> torch.Tensor:
    """(1, 1, stop - start) token indices for ``mem.record``, built once per stream: no host copy per layer and frame."""
    key = ("xstreamvggt_tokens", start, stop, str(device))
    if key not in mem.shared:
        mem.shared[key] = torch.arange(start, stop, device=device)[None, None]
    return mem.shared[key]


def _ends(mem: LayerMemory, n: int, total: int, device) -> torch.Tensor:
    """(1, 2n) rows [0, n) and [total - n, total) of a ``total``-row memory, built once per stream and shape."""
    key = ("xstreamvggt_ends", n, total, str(device))
    if key not in mem.shared:
        rows = torch.arange(total, device=device)
        mem.shared[key] = torch.cat((rows[:n], rows[total - n :]))[None]
    return mem.shared[key]


class XStreamVGGT(MemoryPolicy):
    """XStreamVGGT's KV cache pruning (``KV_PRUNE_MODE=XStreamVGGT``), as ``ywh187/XStreamVGGT@3ec1d8d``.

    In every global layer the frame's N queries attend to ``[cache ; frame]``;
    the frame's keys are appended, and once the cache holds ``T > cache_size``
    and ``T > 2N`` rows it keeps the first N rows (the first frame), the last
    N (the current frame) and the ``max(0, cache_size - 2N)`` best-scored rows
    between them, in stream order; every head keeps the same rows. Score of a
    middle row: its key averaged over heads, dotted with each scoring query
    averaged over heads, mean over those queries (no scale, no softmax). The
    scoring queries are the special tokens plus the patch tokens mean-pooled
    over runs of ``pool_size`` consecutive tokens in stream order, a shorter
    last run being one more query. Queries and keys are taken after q/k norm
    and RoPE, as attention sees them.

    The camera trunk's cache is capped by the same rule, N = 1 (one entry per
    refinement iteration, its query the only scoring query): above the cap a
    block keeps its oldest entry, its newest and the best ``cache_size - 2``
    in between.

    Args:
        cache_size: ``KV_CACHE_SIZE``, rows per head each layer's (and trunk
            block's) cache is capped at; a cap below 2N keeps 2N rows.
        pool_size: ``KV_POOL_SIZE``, patch queries pooled into one.
    """

    def __init__(self, cache_size: int, pool_size: int = 16):
        self.cache_size = _positive_int("cache_size", cache_size)
        self.pool_size = _positive_int("pool_size", pool_size)

    # -- hooks ---------------------------------------------------------------------

    def camera_rows_after(self, num_frames, iterations):
        return None  # capped: ``_append`` sizes the arena for the cap

    def update(self, mem: LayerMemory, q, k, v, lse, frame: FrameInfo) -> None:
        self._append(mem, k, v)
        mem.record(frame.index, _tokens(mem, 0, k.shape[1], k.device))
        self._prune(mem, q, specials=frame.patch_start_idx)

    def camera_attend(self, mem: LayerMemory, q, k, v, frame: FrameInfo, iteration: int) -> torch.Tensor:
        arena = mem.arena_for(k, capacity=min(64, self.cache_size + 1))
        out = arena_attention(q, k, v, arena)
        self._append(mem, k, v)
        mem.record(frame.index, _tokens(mem, iteration, iteration + 1, k.device))
        self._prune(mem, q, specials=q.shape[1])
        return out

    # -- the rule ------------------------------------------------------------------

    def _append(self, mem: LayerMemory, k: torch.Tensor, v: torch.Tensor) -> None:
        """Append k/v (B, n, H, D), doubling the arena's room but never past the most the rule lets it hold."""
        arena = mem.arena
        n = k.shape[1]
        needed = len(arena) + n
        if needed > arena.capacity:
            most = max(self.cache_size, 2 * n) + n  # the rule leaves at most max(cap, 2n) rows, then n arrive
            arena.reserve(max(needed, min(most, 2 * arena.capacity)))
        arena.append(k, v)

    def scoring_queries(self, q: torch.Tensor, specials: int) -> torch.Tensor:
        """q (B, n, H, D) -> (B, specials + ceil((n - specials) / pool_size), D), averaged over heads."""
        # head mean first: it commutes with the pooling and costs one pass over q
        work = torch.promote_types(q.dtype, torch.float32)
        q = q.mean(dim=2, dtype=work)
        b, n, d = q.shape
        patches = q[:, specials:]
        runs = (n - specials) // self.pool_size
        parts = [q[:, :specials], patches[:, : runs * self.pool_size].reshape(b, runs, self.pool_size, d).mean(2)]
        if runs * self.pool_size < n - specials:
            parts.append(patches[:, runs * self.pool_size :].mean(1, keepdim=True))
        return torch.cat(parts, dim=1)

    def scores(self, queries: torch.Tensor, keys: torch.Tensor) -> torch.Tensor:
        """queries (B, Q, D) head-averaged, keys (B, H, P, D) -> (B, P): mean over queries of q . mean_h(k)."""
        keys = keys.mean(dim=1, dtype=queries.dtype)
        return (queries @ keys.transpose(1, 2)).mean(dim=1)

    def _prune(self, mem: LayerMemory, q: torch.Tensor, specials: int) -> None:
        """Cap ``mem`` (its newest n rows the current frame's, q (B, n, H, D)) at ``cache_size`` rows."""
        n = q.shape[1]
        total = len(mem)
        if total <= self.cache_size or total <= 2 * n:
            return
        ends = _ends(mem, n, total, q.device)
        middle = self.cache_size - 2 * n
        if middle <= 0:
            index = ends.expand(q.shape[0], -1)
        else:
            s = self.scores(self.scoring_queries(q, specials), mem.arena.k[:, :, n : total - n])
            top = torch.topk(s, middle, dim=-1).indices.sort(dim=-1).values + n
            first, last = ends.expand(q.shape[0], -1).split(n, dim=-1)
            index = torch.cat((first, top, last), dim=-1)
        mem.keep(index[:, None])
