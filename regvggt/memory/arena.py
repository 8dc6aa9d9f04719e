"""``KVArena``: one layer's preallocated, growable K/V memory.

Storage is ``(B, H, capacity, D)`` for K and for V; the first ``len(arena)``
rows are valid. Appends write in place; when capacity runs out the storage
grows by half (amortized O(1) appends, allocated/used <= 1.5 after any
growth: a 10,000-frame stream's memory is mostly arenas). The
anchor tokens appended first stay first: rows are never reordered or evicted.
"""

from __future__ import annotations

import functools
from typing import Optional

import torch

from .. import settings
from ..ops import checks
from ..ops.dispatch import call_features, calls_backend_directly, select_backend
from ..ops.plans import NativeReplay, PlanCache, call_key
from ..ops.reference import default_scale
from ..ops.regulate import regulate_into


# a regulate call's key -> its plan
_REGULATE_PLANS = PlanCache()
_ALL_ROWS: dict = {}


GROWTH_DIVISOR = 32


class KVArena:
    """Growable K/V memory of one attention layer, laid out (B, H, capacity, D).

    Args:
        batch, nheads, headdim: sizes of the K/V rows it holds (nheads: K/V heads, nheads_k under GQA).
        dtype, device: of the storage (must equal those of the appended K/V).
        capacity: rows to preallocate (grows on demand).
    """

    def __init__(
        self,
        batch: int,
        nheads: int,
        headdim: int,
        dtype: torch.dtype = torch.float32,
        device=None,
        capacity: int = 0,
    ):
        self.batch = checks.check_positive_int("batch", batch)
        self.nheads = checks.check_positive_int("nheads", nheads)
        self.headdim = checks.check_positive_int("headdim", headdim)
        checks.check_positive_int("capacity", capacity, minimum=0)
        if not isinstance(dtype, torch.dtype):
            raise TypeError(f"dtype must be a torch.dtype, got {type(dtype).__name__}")
        self.dtype = dtype
        # canonical form ("cuda" -> "cuda:0") so it compares equal to tensors' devices
        self.device = torch.empty(0, device=device).device
        self._length = 0
        self._k, self._v = self._empty(capacity), self._empty(capacity)

    # -- storage -----------------------------------------------------------------

    def _empty(self, capacity: int) -> torch.Tensor:
        return torch.empty((self.batch, self.nheads, capacity, self.headdim), dtype=self.dtype, device=self.device)

    def _resize(self, capacity: int) -> None:
        # Both new buffers exist before either is swapped in: an OOM on the second leaves the arena
        # exactly as it was (same buffers, capacity and rows), at the price of a peak of two old and two new.
        k, v = self._empty(capacity), self._empty(capacity)
        k[:, :, : self._length] = self._k[:, :, : self._length]
        v[:, :, : self._length] = self._v[:, :, : self._length]
        self._k, self._v = k, v

    def reserve(self, capacity: int) -> None:
        """Preallocate room for ``capacity`` rows in total (no-op if already there)."""
        checks.check_positive_int("capacity", capacity, minimum=0)
        if capacity > self.capacity:
            self._resize(capacity)

    def _make_room(self, extra: int) -> None:
        needed = self._length + extra
        if needed <= self.capacity:
            return
        # Geometric growth by 1/32: amortized O(1) copies per row, and at most ~3% of a large arena unused,
        # where doubling would leave up to half of it;
        # while small, room for 4 more appends of this size. A first allocation is exact (an anchor-only
        # layer never grows).
        cap = self.capacity
        grown = needed if cap == 0 else max(needed, cap + cap // GROWTH_DIVISOR, cap + 4 * extra)
        try:
            self._resize(grown)
        except torch.OutOfMemoryError:
            if grown == needed:
                raise
            self._resize(needed)  # the growth did not fit; the exact size may

    # -- views and accounting -------------------------------------------------------

    @property
    def k(self) -> torch.Tensor:
        """(B, H, len, D) view of the valid keys."""
        return self._k[:, :, : self._length]

    @property
    def v(self) -> torch.Tensor:
        """(B, H, len, D) view of the valid values."""
        return self._v[:, :, : self._length]

    def __len__(self) -> int:
        return self._length

    @property
    def capacity(self) -> int:
        return min(self._k.shape[2], self._v.shape[2])

    @property
    def _row_bytes(self) -> int:
        # one row = one token of every batch element and head, for K and V
        return 2 * self.batch * self.nheads * self.headdim * self._k.element_size()

    @property
    def nbytes(self) -> int:
        """Bytes allocated for K and V."""
        return self.capacity * self._row_bytes

    @property
    def used_bytes(self) -> int:
        """Bytes of valid K and V rows."""
        return self._length * self._row_bytes

    def clear(self) -> None:
        """Forget every row (storage is kept)."""
        self._length = 0

    def truncate(self, length: int) -> None:
        """Forget the rows past ``length`` (storage is kept): undoes appends made since it was that long."""
        if not 0 <= length <= self._length:
            raise ValueError(f"cannot truncate an arena of {self._length} rows to {length}")
        self._length = length

    def __repr__(self) -> str:
        return (
            f"KVArena(batch={self.batch}, nheads={self.nheads}, headdim={self.headdim}, dtype={self.dtype}, "
            f"device={self.device}, len={self._length}, capacity={self.capacity})"
        )

    # -- writes ----------------------------------------------------------------------

    def check_fits(self, k, v) -> None:
        """k/v (B,S,H,D) must fit this arena: its batch, heads, head dim, dtype and device."""
        for name, t in (("k", k), ("v", v)):
            checks.check_tensor(name, t)
            if t.dim() != 4 or (t.shape[0], t.shape[2], t.shape[3]) != (self.batch, self.nheads, self.headdim):
                raise ValueError(
                    f"{name} must be (batch={self.batch}, seqlen, nheads={self.nheads}, headdim={self.headdim}) "
                    f"for this arena, got {checks.describe(t)}"
                )
            if t.dtype != self.dtype:
                raise TypeError(f"{name} has dtype {t.dtype} but the arena holds {self.dtype}")
            if t.device != self.device:
                raise ValueError(f"{name} is on {t.device} but the arena is on {self.device}")
        if k.shape != v.shape:
            raise ValueError(f"k and v must have one shape, got k {tuple(k.shape)} and v {tuple(v.shape)}")

    def append(self, k: torch.Tensor, v: torch.Tensor) -> None:
        """Append every token: k, v (B, S, H, D) -> rows [len, len+S)."""
        self.check_fits(k, v)
        self._append(k, v)

    def _append(self, k: torch.Tensor, v: torch.Tensor) -> None:
        s = k.shape[1]
        self._make_room(s)
        self._k[:, :, self._length : self._length + s] = k.transpose(1, 2)
        self._v[:, :, self._length : self._length + s] = v.transpose(1, 2)
        self._length += s

    def regulate(
        self,
        q: torch.Tensor,
        k: torch.Tensor,
        v: torch.Tensor,
        lse: torch.Tensor,
        saliency_queries=None,
        topk: int = 10,
        softmax_scale: Optional[float] = None,
        head_specific: bool = True,
        backend: Optional[str] = None,
    ) -> torch.Tensor:
        """Append the ``topk`` most salient current tokens of each head (kernel 2).

        Args:
            q: (B, Sq, H, D) queries of the current frame.
            k, v: (B, Sk, Hk, D) keys/values of the current frame; Hk (the arena's heads) divides H.
            lse: (B, H, Sq) float32 log-sum-exp of q over [memory ; current frame].
            saliency_queries: rows of q summed into the saliency (default: all rows).
            topk: tokens kept per head, 1 <= topk <= Sk.
            head_specific: each K/V head keeps its own tokens (False: head-averaged saliency).
                With GQA a K/V head ranks the saliency summed over its query heads.

        Returns:
            (B, Hk, topk) int64 token indices, ascending, now at rows [len-topk, len).
        """
        key = self._plan_key(q, k, v, lse, topk, softmax_scale, head_specific, backend)
        plan = _REGULATE_PLANS.get(key)
        if plan is None:  # a lookup that builds: its closure is made on a miss only
            plan = _REGULATE_PLANS.lookup(
                key, lambda: self._plan_regulate(q, k, v, lse, topk, softmax_scale, head_specific, backend))
        return plan(self, q, k, v, lse, saliency_queries)

    def _plan_key(self, *values):
        """A call's plan key: ``call_key`` of ``values`` (its tensors and options), this arena's layout and the
        backend setting; None under torch.compile or for a value ``call_key`` does not take (no plan stored)."""
        if torch.compiler.is_compiling():
            return None
        try:
            return call_key(*values, self.batch, self.nheads, self.headdim, self.dtype, self.device, settings.backend)
        except TypeError:
            return None

    def _plan_regulate(self, q, k, v, lse, topk, softmax_scale, head_specific, backend):
        """Every argument check of ``regulate`` -> the plan: (arena, q, k, v, lse, queries) -> chosen (B,Hk,topk)."""
        checks.check_qkv(q, k, v)
        self.check_fits(k, v)
        checks.check_lse(lse, q)
        checks.check_topk(topk, k.shape[1])
        impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1],
                              features=call_features(False, q.shape[2] != k.shape[2])).name
        scale = default_scale(q.shape[-1], softmax_scale)
        seqlen_q, device, head_specific = q.shape[1], q.device, bool(head_specific)
        if not (impl == "triton" and head_specific and device.type == "cuda" and calls_backend_directly(q, k, v, lse)):
            def run(arena, q, k, v, lse, queries):
                index = arena._query_rows(queries, seqlen_q, device)
                return arena._regulate(impl, q, k, v, lse, index, topk, scale, head_specific)

            return run
        # by arena storage (its capacity sets the strides) and the query index's size and layout
        replays = PlanCache(limit=64)

        def run(arena, q, k, v, lse, queries):
            index = arena._query_rows(queries, seqlen_q, device)
            arena._make_room(topk)
            replay = replays.lookup(call_key(arena._k, arena._v, index), lambda: NativeReplay(
                functools.partial(_triton_regulate, topk, scale), num_inputs=7, integers=("start",)))
            (chosen,) = replay.run(q, k, v, lse, index, arena._k, arena._v, arena._length)
            arena._length += topk
            return chosen

        run.replays = replays  # for tests and benchmarks: whether the plan runs natively
        return run

    def _query_rows(self, queries, seqlen_q: int, device) -> torch.Tensor:
        """The checked int64 saliency rows: ``queries``, or every row of q by default (an arange
        made here, valid by construction: nothing to check)."""
        if queries is None:
            return self._all_rows(seqlen_q, device)
        return checks.check_query_index(queries, seqlen_q, device)

    @staticmethod
    def _all_rows(n: int, device) -> torch.Tensor:
        """arange(n) on device, made once per (n, device): the default saliency queries."""
        key = (n, device)
        rows = _ALL_ROWS.get(key)
        if rows is None:
            rows = _ALL_ROWS[key] = torch.arange(n, device=device)
        return rows

    def _regulate(self, impl: str, q, k, v, lse, index, topk: int, scale: float, head_specific) -> torch.Tensor:
        """``regulate`` on checked inputs with a chosen backend."""
        self._make_room(topk)
        chosen = regulate_into(impl, q, k, v, lse, index, topk, self._k, self._v, self._length, scale,
                               bool(head_specific))
        self._length += topk
        return chosen


def _triton_regulate(topk: int, scale: float, q, k, v, lse, index, arena_k, arena_v, start):
    """A regulate plan's GPU work on the Triton backend (replayed natively, ``NativeReplay``) -> (chosen,)."""
    from ..kernels.regulate import regulate

    return (regulate(q, k, v, lse, index, topk, arena_k, arena_v, start, softmax_scale=scale),)
