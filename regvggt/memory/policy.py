"""Memory policies: which K/V of each global attention layer stay in memory.

A policy is a small class that overrides one decision of ``MemoryPolicy``
(in the spirit of kvpress presses): the attention itself always runs through
``flash_attn_with_saliency`` over ``[arena ; current frame]`` (``arena_attention``: its plans keyed
without the arena's length) and memory lives in one ``KVArena`` per layer.

* ``FullCache()`` -- StreamVGGT: every token of every frame, in every layer.
* ``RegVGGT(...)`` -- regulated memory: frame 1 whole (the anchor), then
  ``floor(retention * N)`` LSE-salient tokens per head and frame in the
  regulated layers, nothing more elsewhere.

The fixed-budget baselines are in ``baselines.py``. A policy object holds
only its settings; everything a stream accumulates lives in the
``LayerMemory`` list that ``new_memory`` returns, so one policy can serve
several streams.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from decimal import ROUND_CEILING, Context, Decimal
from fractions import Fraction
from typing import Iterable, Optional, Union

import torch

from ..ops.query_index import grid_query_index
from .arena import KVArena
from .attention import arena_attention
from .regulated import regulated_attention

# L_qs of the paper: 0-based global layers 10..16 of the 24-layer model
DEFAULT_REGULATED_LAYERS = range(10, 17)

__all__ = [
    "DEFAULT_REGULATED_LAYERS",
    "FrameInfo",
    "LayerMemory",
    "MemoryPolicy",
    "StepCheckpoint",
    "StreamState",
    "FullCache",
    "RegVGGT",
    "regulated_layers_for",
    "least_retention",
    "regvggt_budget",
    "retained_per_frame",
]


# ----------------------------------------------------------------------------- helpers


def retained_per_frame(retention: float, num_tokens: int) -> int:
    """``floor(retention * num_tokens)``, exact for decimal retentions (0.29 * 100 -> 29, not 28)."""
    return math.floor(Fraction(str(float(retention))) * int(num_tokens))


def least_retention(num_tokens: int) -> float:
    """The smallest retention of 4 significant digits that keeps a token of ``num_tokens`` per frame:
    1/N rounded up (1/17 = 0.0588235... -> 0.05883; rounded to nearest, 0.05882 keeps none)."""
    return float(Context(prec=4, rounding=ROUND_CEILING).divide(Decimal(1), Decimal(int(num_tokens))))


def regvggt_budget(num_tokens: int, num_frames: int, retention: float = 0.01) -> int:
    """Tokens per head a RegVGGT regulated layer holds after ``num_frames`` frames: N + (T-1)*floor(retention*N)."""
    for name, value in (("num_tokens", num_tokens), ("num_frames", num_frames)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    _check_retention(retention)
    return num_tokens + (num_frames - 1) * retained_per_frame(retention, num_tokens)


def regulated_layers_for(depth: int) -> list[int]:
    """The paper's regulated layers for a model of ``depth`` global layers.

    10..16 (0-based) of the official 24; otherwise the same fraction of the
    depth, 10/24 to 17/24, at least one layer.
    """
    if depth == 24:
        return list(DEFAULT_REGULATED_LAYERS)
    lo = min(depth - 1, round(10 * depth / 24))
    hi = max(lo + 1, round(17 * depth / 24))
    return list(range(lo, min(hi, depth)))


def _check_retention(retention) -> float:
    if isinstance(retention, bool) or not isinstance(retention, (int, float)) or not 0.0 <= retention <= 1.0:
        raise ValueError(f"retention must be a number in [0, 1], got {retention!r}")
    return float(retention)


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
        return grid_query_index(h, w, stride=stride, offset=self.patch_start_idx, device=device)


class LayerMemory:
    """One global layer's (or camera trunk block's) memory in one stream.

    ``arena`` holds the K/V rows (allocated on the first frame, with the
    K/V's batch, heads, head dim, dtype and device). ``rows`` holds per-row
    bookkeeping tensors ``(B, G, len)`` (G = heads, or 1 when shared by
    heads) that a policy wants to keep aligned with the arena (running
    scores, say). The origin of every row, ``(frame, token)`` of the stream,
    is noted by ``record`` as rows are appended and read by ``origins``.
    ``shared`` is one dict common to every layer of the stream.
    """

    def __init__(self, layer: int, shared: dict):
        self.layer = layer
        self.shared = shared
        self.arena: Optional[KVArena] = None
        self.rows: dict[str, torch.Tensor] = {}
        self._records: list[tuple[int, Union[range, torch.Tensor], int]] = []  # (frame, tokens, rows)
        self.expected_rows: Optional[int] = None  # rows held at the stream's expected end, if known
        self._frames: Optional[torch.Tensor] = None  # (B|1, G|1, len) int32 frame of each merged row
        self._tokens: Optional[torch.Tensor] = None  # (B|1, G|1, len) token within its frame
        self._saved: Optional[tuple] = None  # the state at ``begin``
        self._undo: Optional[list] = None  # what each ``keep`` since ``begin`` dropped (None: one under way)

    def arena_for(self, k: torch.Tensor, capacity: Optional[int] = None) -> KVArena:
        """The arena, allocated on first use from k (B, S, H, D): room for ``expected_rows`` when the stream
        said how long it is and the policy how much it keeps, else for ``capacity`` rows (default S)."""
        if self.arena is None:
            b, s, h, d = k.shape
            guess = s if capacity is None else capacity
            if self.expected_rows is not None:
                try:
                    self.arena = KVArena(b, h, d, dtype=k.dtype, device=k.device, capacity=self.expected_rows)
                except torch.OutOfMemoryError:  # the whole stream does not fit up front: grow as rows come
                    self.expected_rows = None
            if self.arena is None:
                self.arena = KVArena(b, h, d, dtype=k.dtype, device=k.device, capacity=guess)
            _warm_merges(k.device)
        return self.arena

    def __len__(self) -> int:
        return 0 if self.arena is None else len(self.arena)

    def append_rows(self, **values: torch.Tensor) -> None:
        """Extend each bookkeeping tensor (B, G, n) at the end."""
        for name, t in values.items():
            self.rows[name] = t if name not in self.rows else torch.cat((self.rows[name], t), dim=-1)

    def record(self, frame_index: int, tokens: Union[range, torch.Tensor]) -> None:
        """Note the origin of rows just appended: tokens ``tokens`` of frame ``frame_index``.

        tokens: a ``range`` (the same tokens in every head) or (B, G, n) int
        token indices (G = heads, or 1). Notes are merged into compact int32
        tables every ``_MERGE_EVERY`` of them (frames once per row, tokens per
        head), so a long stream keeps ~4 bytes per row and head, not one small
        tensor per frame.
        """
        self._records.append((frame_index, tokens, len(tokens) if isinstance(tokens, range) else tokens.shape[-1]))
        if len(self._records) >= _MERGE_EVERY:
            self._merge()

    def _merge(self) -> None:
        """Append the pending records to the frame (B|1, 1|G, len) and token (B|1, 1|G', len) tables.

        A stream's records are regular: ``n`` rows of every frame in turn (a regulated layer's picks, a camera
        block's iterations, whole frames), and ranges that repeat one run of tokens. Such tables are computed
        on the device from an ``arange`` (two or three launches, no host data); index records are concatenated
        before their one cast. Only irregular records go through the host, copied at once (pinned, no sync).
        A merge's host time is what the GPU waits for in that frame, so a merge costs a few launches whatever
        the number of records.
        """
        if not self._records:
            return
        b, device = self.arena.batch, self.arena.device
        records = self._records
        frames = _frame_rows([f for f, _, _ in records], [n for *_, n in records], device)
        tokens, run = [], []  # consecutive records of one kind (ranges, index tensors) make one part
        for i, (_, t, _) in enumerate(records):
            run.append(t)
            if i + 1 == len(records) or isinstance(records[i + 1][1], range) != isinstance(t, range):
                tokens.append(_range_rows(run, device) if isinstance(t, range) else
                              _cat_rows(run, b).to(_TOKEN_DTYPE))  # one dtype in a cat: no copy launch per input
                run = []
        old_frames = [] if self._frames is None else [self._frames]
        old_tokens = [] if self._tokens is None else [self._tokens]
        self._frames = _cat_rows([*old_frames, frames], b)
        self._tokens = _cat_rows([*old_tokens, *tokens], b)
        self._records = []

    def origins(self) -> torch.Tensor:
        """(B, G, len, 2) int64: (frame, token) of the stream each row came from; G = 1 while every head
        holds the same tokens, else the arena's heads."""
        self._merge()
        if self._tokens is None:
            return torch.zeros(0, 1, 0, 2, dtype=torch.int64)
        g = max(self._frames.shape[1], self._tokens.shape[1])
        shape = (self.arena.batch, g, self._tokens.shape[2])
        return torch.stack((self._frames.expand(shape).long(), self._tokens.expand(shape).long()), dim=-1)

    def keep(self, index: torch.Tensor) -> None:
        """Keep only rows ``index`` (B, G, n) ascending, G = 1 (same rows in every head) or heads."""
        self._merge()
        arena = self.arena
        b, h, _, d = arena.k.shape
        full = index.expand(b, h, -1)
        undo = _dropped_rows(arena, index) if self._undo is not None else None
        gather = full[..., None].expand(-1, -1, -1, d)
        k = arena.k.gather(2, gather)
        v = arena.v.gather(2, gather)
        if undo is not None:
            self._undo.append(None)  # the rows are being rewritten: not undoable until done
        arena.clear()  # storage is reused; the gathered copies are written back in order
        arena.append(k.transpose(1, 2), v.transpose(1, 2))
        if undo is not None:
            self._undo[-1] = (full, *undo)
        for name, t in self.rows.items():
            self.rows[name] = t.gather(-1, index if t.shape[1] == index.shape[1] else full)
        if self._tokens is not None:
            self._frames, self._tokens = (_gather_rows(t, index) for t in (self._frames, self._tokens))

    # -- undoing a failed frame ------------------------------------------------------

    def begin(self) -> None:
        """Note the state now, for ``rollback``. Cheap: lengths and references, no copy of the rows.

        Between ``begin`` and ``commit`` the arena only grows at its end, except in ``keep``,
        which saves the rows it drops (what undoing it needs). Bookkeeping tensors and origin
        tables are replaced, never written in place, so the old ones stay valid as they are.
        """
        arena = self.arena
        self._saved = (arena, len(self), self._records, len(self._records),
                       self._frames, self._tokens, dict(self.rows) if self.rows else None, self.expected_rows)
        self._undo = []

    def commit(self) -> None:
        """Keep what changed since ``begin``."""
        self._saved = self._undo = None

    def rollback(self) -> None:
        """Put back the state at ``begin``; RuntimeError if a ``keep`` was cut off while rewriting the rows."""
        arena, length, records, count, frames, tokens, rows, expected = self._saved
        if arena is not None:  # an arena made since is dropped whole
            if any(entry is None for entry in self._undo):
                raise RuntimeError(f"layer {self.layer}: an eviction was interrupted while it rewrote the memory")
            for entry in reversed(self._undo):
                _unkeep(arena, *entry)
            arena.truncate(length)
        self.arena = arena
        del records[count:]  # ``record`` appends to this list; ``_merge`` only replaces it
        self._records, self._frames, self._tokens, self.expected_rows = records, frames, tokens, expected
        self.rows = rows or {}
        self.commit()


def _dropped_rows(arena: KVArena, index: torch.Tensor):
    """The rows ``keep(index)`` drops: (B, H, m) their indices, (B, H, m, D) their keys and values."""
    b, h, length, d = arena.k.shape
    dropped = torch.ones((*index.shape[:-1], length), dtype=torch.int8, device=index.device).scatter_(-1, index, 0)
    # stable: the kept rows (0) first, then the dropped ones (1) in ascending order
    rows = torch.sort(dropped, dim=-1, stable=True).indices[..., index.shape[-1] :].expand(b, h, -1)
    gather = rows[..., None].expand(-1, -1, -1, d)
    return rows, arena.k.gather(2, gather), arena.v.gather(2, gather)


def _unkeep(arena: KVArena, kept: torch.Tensor, rows: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> None:
    """Undo a ``keep``: kept (B, H, n) rows it kept, now first; rows, k, v: what it dropped."""
    arena.truncate(kept.shape[-1])  # rows appended since that keep go first
    b, h, n, d = arena.k.shape
    whole = []
    for now, gone in ((arena.k, k), (arena.v, v)):
        t = now.new_empty((b, h, n + rows.shape[-1], d))
        t.scatter_(2, kept[..., None].expand(-1, -1, -1, d), now)
        t.scatter_(2, rows[..., None].expand(-1, -1, -1, d), gone)
        whole.append(t.transpose(1, 2))
    arena.clear()
    arena.append(*whole)


class StreamState:
    """Per-stream policy state kept in ``LayerMemory.shared`` and changed in place during a frame:
    ``copy`` returns an independent copy, which a failed frame puts back in its place."""

    def copy(self) -> "StreamState":
        raise NotImplementedError


class StepCheckpoint:
    """A stream's memories as they are before a frame: ``restore`` puts them back after a failure,
    ``release`` keeps the frame's changes. Costs a few references per layer, no copy of the rows.

    Every ``shared`` dict is copied shallowly (``StreamState`` values deeply, with their ``copy``).
    """

    def __init__(self, memories: Iterable[LayerMemory]):
        self.memories = list(memories)
        shared = {id(m.shared): m.shared for m in self.memories}.values()
        self.shared = [(d, {k: v.copy() if isinstance(v, StreamState) else v for k, v in d.items()}) for d in shared]
        for mem in self.memories:
            mem.begin()

    def restore(self) -> None:
        for mem in self.memories:
            mem.rollback()
        for d, saved in self.shared:
            d.clear()
            d.update(saved)

    def release(self) -> None:
        for mem in self.memories:
            mem.commit()


_MERGE_EVERY = 64
_TOKEN_DTYPE = torch.int32  # int16 would overflow past 32767 tokens a frame
_REGULAR_RUNS = 4  # records of more runs of one length are merged on the host


def _cat_rows(parts: list[torch.Tensor], batch: int) -> torch.Tensor:
    """Concatenate (B|1, G|1, n) parts along rows, broadcasting batch and heads to the widest part."""
    batch_heads = parts[0].shape[:2]
    if len(parts) > 1 and all(p.shape[:2] == batch_heads for p in parts):  # a layer's records: one (batch, heads)
        return torch.cat(parts, dim=-1)
    g = max(p.shape[1] for p in parts)
    b = batch if any(p.shape[0] > 1 for p in parts) else 1
    parts = [p if p.shape[0] == b and p.shape[1] == g else p.expand(b, g, -1) for p in parts]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)  # tables are replaced, never written into


def _rows_per_frame(frames: list[int], lengths: list[int]) -> Optional[int]:
    """``n`` when records of frames ``frames`` with ``lengths`` rows are ``n`` rows of each of the consecutive
    frames frames[0] .. frames[-1] in turn (then row j came from frame frames[0] + j // n), else None."""
    first, total = frames[0], sum(lengths)
    span = frames[-1] - first + 1
    if span <= 0 or total % span or not total:
        return None
    per, row = total // span, 0
    for frame, n in zip(frames, lengths):  # each record's rows inside its frame's window of the table
        low = (frame - first) * per
        if not low <= row <= row + n <= low + per:
            return None
        row += n
    return per


def _frame_rows(frames: list[int], lengths: list[int], device) -> torch.Tensor:
    """(1, 1, sum(lengths)) int32: the frame of each row of records of frames ``frames`` with ``lengths`` rows.
    Records of one length in a row are a run; a few regular runs (the anchor's frame, then the picks of the
    frames after it) are aranges on the device."""
    bounds = [0] + [i for i in range(1, len(lengths)) if lengths[i] != lengths[i - 1]] + [len(lengths)]
    runs = [(frames[lo:hi], lengths[lo:hi]) for lo, hi in zip(bounds, bounds[1:])]
    per_run = [_rows_per_frame(*run) for run in runs] if len(runs) <= _REGULAR_RUNS else [None]
    if None in per_run:
        host = torch.tensor(frames, dtype=_TOKEN_DTYPE).repeat_interleave(torch.tensor(lengths))
        return _to_device(host, device).view(1, 1, -1)
    parts = []  # one per run (each holds rows: _rows_per_frame takes no empty run)
    for (run_frames, run_lengths), per in zip(runs, per_run):
        first, total = run_frames[0] * per, sum(run_lengths)  # row j counts from the run's first frame's first row
        wide = torch.int64 if first + total > torch.iinfo(_TOKEN_DTYPE).max else _TOKEN_DTYPE
        rows = torch.arange(first, first + total, dtype=wide, device=device).div_(per, rounding_mode="floor")
        parts.append(rows.to(_TOKEN_DTYPE).view(1, 1, -1))
    return _cat_rows(parts, 1)


def _range_rows(ranges: list[range], device) -> torch.Tensor:
    """(1, 1, n) int32: the tokens of consecutive ranges; an arange on the device when they are one run of
    tokens or repeat one (a camera block's iterations, whole frames), else built on the host and copied."""
    pattern = _range_pattern([r for r in ranges if len(r)])
    if pattern is None:
        return _to_device(torch.tensor([t for r in ranges for t in r], dtype=_TOKEN_DTYPE), device).view(1, 1, -1)
    start, period = pattern
    total = sum(len(r) for r in ranges)
    if period is None:
        return torch.arange(start, start + total, dtype=_TOKEN_DTYPE, device=device).view(1, 1, -1)
    rows = torch.arange(total, dtype=_TOKEN_DTYPE, device=device).remainder_(period)
    return (rows.add_(start) if start else rows).view(1, 1, -1)


def _range_pattern(ranges: list[range]) -> Optional[tuple[int, Optional[int]]]:
    """(start, period) when the non-empty ranges' tokens, in order, are start + j % period (period None:
    start + j), else None."""
    start = ranges[0].start if ranges else 0
    position, period = start, None
    for r in ranges:
        if r.step != 1 and len(r) > 1:
            return None
        if r.start != position:  # a new run: from the start again, after a whole one
            if r.start != start or (period is not None and position - start != period):
                return None
            period = position - start
        position = r.start + len(r)
        if period is not None and position - start > period:
            return None
    return start, period


_WARM_DEVICES: set = set()


def _warm_merges(device: torch.device) -> None:
    """Merge records of each kind once on a CUDA device, in a stream's first frame: a kernel's first launch in
    a process loads its module (CUDA's lazy loading), tens of milliseconds that the GPU would otherwise wait
    for in the frame of the stream's first merge."""
    if device.type == "cuda" and device not in _WARM_DEVICES:
        _WARM_DEVICES.add(device)
        _merge_each_kind(device)


def _merge_each_kind(device: torch.device) -> LayerMemory:
    """A throwaway memory on ``device`` whose merges take every path: the anchor's range then index records,
    repeating ranges, irregular ones (through the host)."""
    mem = LayerMemory(0, {})
    mem.arena = KVArena(1, 1, 1, dtype=torch.float32, device=device)
    picks = torch.zeros(1, 2, 1, dtype=torch.int64, device=device)  # a regulated layer's (B, H, topk)
    camera = [(frame, range(i, i + 1)) for frame in (3, 4) for i in range(2)]  # 2 iterations a frame
    for records in ([(0, range(3)), (1, picks), (2, picks)], camera, [(5, range(1, 2)), (7, range(0, 1))]):
        for frame, tokens in records:
            mem.record(frame, tokens)
        mem._merge()
    return mem


def _to_device(host: torch.Tensor, device) -> torch.Tensor:
    """A host tensor on ``device``, without a sync (through pinned memory)."""
    if torch.device(device).type == "cuda":
        host = host.pin_memory()
    return host.to(device, non_blocking=True)


def _gather_rows(table: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """table (B|1, G|1, len) at rows index (B, G', n) -> (B|.., max(G, G'), n)."""
    g = max(table.shape[1], index.shape[1])
    b = max(table.shape[0], index.shape[0])
    return table.expand(b, g, -1).gather(-1, index.expand(b, g, -1))


def _query_index(mem: LayerMemory, frame: FrameInfo, stride: int, device) -> torch.Tensor:
    """The frame's sampled query rows, built once per stream: one tensor for every layer and frame,
    so the kernel API validates it once instead of syncing the device on every call."""
    key = ("query_index", frame.patch_hw, frame.patch_start_idx, stride, str(device))
    if key not in mem.shared:
        mem.shared[key] = frame.query_index(stride, device)
    return mem.shared[key]


def _attention(q, k, v, arena: KVArena, return_lse: bool):
    """Kernel-API attention of the frame over [arena ; frame] -> (out, lse or None)."""
    if return_lse:
        return arena_attention(q, k, v, arena, return_lse=True)
    return arena_attention(q, k, v, arena), None


# ----------------------------------------------------------------------------- base


class MemoryPolicy:
    """Base class: attention over [memory ; current frame], then ``update`` decides what the memory keeps.

    Subclasses override ``update`` (after attention); a policy that prunes
    before attention overrides ``before_attention``; ``needs_lse`` asks the
    kernel for the log-sum-exp when ``update`` uses it.

    A frame that fails part-way is undone (``StepCheckpoint``) when the policy changes the
    memory only through ``KVArena.append`` / ``regulate``, ``LayerMemory.record`` / ``keep``,
    by replacing (not writing into) ``rows`` tensors and ``shared`` entries, or through
    ``StreamState`` entries of ``shared``.
    """

    def new_memory(self, num_layers: int) -> list[LayerMemory]:
        """Fresh per-layer memories for a stream through ``num_layers`` global layers."""
        shared: dict = {}
        return [LayerMemory(i, shared) for i in range(num_layers)]

    def new_camera_memory(self, num_blocks: int) -> list[LayerMemory]:
        """Fresh memories of the camera trunk's ``num_blocks`` blocks (their ``shared`` dict is their own)."""
        shared: dict = {}
        return [LayerMemory(i, shared) for i in range(num_blocks)]

    def needs_lse(self, mem: LayerMemory, frame: FrameInfo) -> bool:
        return False

    def rows_after(self, layer: int, frame: FrameInfo, num_frames: int) -> Optional[int]:
        """Rows per head global layer ``layer`` holds after ``num_frames`` frames like ``frame``, when the rule
        knows it ahead (its arena is then allocated once, exactly); None: it grows as rows come."""
        return None

    def camera_rows_after(self, num_frames: int, iterations: int) -> Optional[int]:
        """The same for each camera trunk block: ``camera_attend`` keeps every refinement iteration."""
        return num_frames * iterations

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

    def camera_attend(self, mem: LayerMemory, q, k, v, frame: FrameInfo, iteration: int) -> torch.Tensor:
        """A camera trunk block: q/k/v (B, 1, H, D) of refinement ``iteration`` attend to [memory ; themselves],
        then k/v enter the memory (the official stream keeps every iteration of every frame).

        One query over 4 entries per past frame (40,000 at frame 10,000): the
        kernel API's split-KV path spreads that over the whole GPU, where a
        plain SDPA call would give each head one program.
        """
        arena = mem.arena_for(k, capacity=64)
        out = arena_attention(q, k, v, arena)
        arena.append(k, v)
        mem.record(frame.index, range(iteration, iteration + 1))
        return out

    def end_frame(self, memory: list[LayerMemory], camera_memory: list[LayerMemory], frame: FrameInfo) -> None:
        """Hook once a frame is done, every layer attended (default: nothing)."""

    def __repr__(self) -> str:
        fields = ", ".join(f"{k}={v!r}" for k, v in vars(self).items() if not k.startswith("_"))
        return f"{type(self).__name__}({fields})"


class FullCache(MemoryPolicy):
    """Official StreamVGGT: every token of every frame stays, in every global layer."""

    def rows_after(self, layer, frame, num_frames):
        return num_frames * frame.num_tokens

    def update(self, mem, q, k, v, lse, frame):
        mem.arena.append(k, v)
        mem.record(frame.index, range(k.shape[1]))


# ----------------------------------------------------------------------------- RegVGGT


class RegVGGT(MemoryPolicy):
    """Regulated memory: the anchor frame in every layer, top-k salient tokens per frame in the regulated ones.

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

    def rows_after(self, layer, frame, num_frames):
        anchor = frame.num_tokens if self.anchor else 0
        regulated_frames = num_frames - 1 if self.anchor else num_frames
        return anchor + (regulated_frames * self.topk(frame) if self.is_regulated(layer) else 0)

    def needs_lse(self, mem, frame):
        regulating = frame.index > 0 or not self.anchor
        if frame.index == 1 and self.topk(frame) == 0 and "warned_topk_zero" not in mem.shared:
            mem.shared["warned_topk_zero"] = True  # once per stream
            warnings.warn(
                f"RegVGGT: floor(retention * N) = floor({self.retention} * {frame.num_tokens}) = 0, so the memory "
                f"keeps no token of any frame after the first; a retention of at least "
                f"{least_retention(frame.num_tokens)} keeps one per frame",
                stacklevel=2,
            )
        return regulating and self.is_regulated(mem.layer) and self.topk(frame) > 0

    def attend(self, mem, q, k, v, frame):
        arena = mem.arena_for(k)
        if len(arena) and self.needs_lse(mem, frame):  # a regulated layer after the anchor: one call, one plan
            out, chosen = regulated_attention(
                q, k, v, arena, saliency_queries=_query_index(mem, frame, self.query_stride, q.device),
                topk=self.topk(frame), head_specific=self.head_specific, return_chosen=True,
            )
            mem.record(frame.index, chosen)
            return out
        return super().attend(mem, q, k, v, frame)

    def update(self, mem, q, k, v, lse, frame):
        """What ``attend`` does after an attention computed elsewhere (e.g. merged over shards)."""
        if frame.index == 0 and self.anchor:
            mem.arena.append(k, v)
            mem.record(0, range(k.shape[1]))
        elif lse is not None:
            chosen = mem.arena.regulate(
                q, k, v, lse,
                saliency_queries=_query_index(mem, frame, self.query_stride, q.device),
                topk=self.topk(frame),
                head_specific=self.head_specific,
            )
            mem.record(frame.index, chosen)
