"""The paper's Observation 1 as a tool: how a frame's token saliency ranking holds up in later frames.

At the reference frame r (frame 10 in the paper) the saliency of its N keys
is RegVGGT's: ``S_j = Σ_i exp(q_i·k_j·s − LSE_i)`` over the frame's queries
i, ``LSE_i`` over ``[memory ; frame]`` of that layer. At later frames t
(r + 10, ..., r + 90 in the paper's table) the same N keys of frame r are
scored the same way by frame t's queries, ``LSE_i`` over frame t's own
context. The Spearman rank correlation of frame t's scores with frame r's
says whether the tokens salient when they arrive stay salient: what lets
RegVGGT choose its tokens once, on arrival.

The queries are every token of the frame, as in the paper's table, or the
sampled patch grid RegVGGT itself scores with (``query_stride=2``).
Layers and heads are 0-based; the paper's are 1-based (layer i is its i + 1,
its L_qs = layers 11-17 of 24 are 10..16 here).

The stream runs with ``FullCache`` unless told otherwise, so the context is
StreamVGGT's own; with another policy the context is whatever that policy
holds when the frame arrives.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np
import torch

from ...memory.policy import FullCache, MemoryPolicy, regulated_layers_for
from ...ops.attention import flash_attn_with_saliency
from ...ops.query_index import grid_query_index
from ...ops.reference import saliency_reference

__all__ = ["PAPER_OFFSETS", "PAPER_REFERENCE_FRAME", "SaliencyTrace", "saliency_trace", "spearman", "rankdata"]


def rankdata(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of ``x`` (1-D), ties sharing their average rank (``scipy.stats.rankdata``'s default)."""
    x = np.asarray(x, dtype=np.float64)
    order = np.argsort(x, kind="mergesort")
    sorted_x = x[order]
    ranks = np.empty(len(x))
    start = 0
    for end in range(1, len(x) + 1):
        if end == len(x) or sorted_x[end] != sorted_x[start]:
            ranks[order[start:end]] = (start + end + 1) / 2.0  # mean of ranks start+1 .. end
            start = end
    return ranks


def spearman(a, b) -> float:
    """Spearman's rank correlation of two equal-length 1-D arrays (NaN when either is constant)."""
    a, b = np.asarray(a, dtype=np.float64).ravel(), np.asarray(b, dtype=np.float64).ravel()
    if a.shape != b.shape or a.size < 2:
        raise ValueError(f"spearman: need two arrays of the same length >= 2, got {a.shape} and {b.shape}")
    ra, rb = rankdata(a) - (a.size + 1) / 2.0, rankdata(b) - (b.size + 1) / 2.0
    denom = np.sqrt(np.sum(ra * ra) * np.sum(rb * rb))
    return float(np.sum(ra * rb) / denom) if denom > 0 else float("nan")


# The paper's Spearman table: frame 10's ranking against frames 10 + 10, 10 + 20, ..., 10 + 90.
PAPER_REFERENCE_FRAME = 10
PAPER_OFFSETS = tuple(range(10, 100, 10))


def _nanmean(x: np.ndarray) -> np.ndarray:
    """Mean over the last axis without the NaNs; NaN where all are, without numpy's warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(x, axis=-1)


@dataclass
class SaliencyTrace:
    """The reference frame's token saliency through the stream, in some global layers and heads.

    layers, heads: 0-based (the paper numbers both from 1: layer i here is
    the paper's layer i + 1). frames: (F,) 1-based frame numbers, the
    reference frame first; saliency: (F, L, H, N) float64 scores of the
    reference frame's N tokens (special tokens first, then the patch grid
    row-major) at each of those frames, in each layer and head; spearman:
    (F, L, H) rank correlation of each with the reference frame's own.
    query_stride: None when every query of a frame scores, else the stride
    of the sampled patch grid. streamed: frames the stream took (it stops
    after the last offset asked for).
    """

    layers: list[int]
    heads: list[int]
    reference_frame: int
    query_stride: Optional[int]
    frames: np.ndarray
    saliency: np.ndarray
    spearman: np.ndarray
    streamed: int

    @property
    def offsets(self) -> np.ndarray:
        return self.frames - self.reference_frame

    def mean_spearman(self) -> np.ndarray:
        """(F,) the correlation averaged over layers and heads (a constant ranking's NaN left out)."""
        return _nanmean(self.spearman.reshape(len(self.frames), -1))

    def layer_spearman(self) -> np.ndarray:
        """(F, L) each layer's correlation averaged over the heads."""
        return _nanmean(self.spearman)

    def rows(self) -> list[dict]:
        return [{"frame": int(f), "offset": int(f) - self.reference_frame, "layer": layer, "paper_layer": layer + 1,
                 "head": head, "paper_head": head + 1, "spearman": float(self.spearman[i, a, b])}
                for i, f in enumerate(self.frames) for a, layer in enumerate(self.layers)
                for b, head in enumerate(self.heads)]


class _Tracer(MemoryPolicy):
    """Wraps the stream's policy: before a traced layer attends, scores the reference frame's keys."""

    def __init__(self, inner: MemoryPolicy, layers, heads, reference: int, wanted, stride: Optional[int]):
        self.inner, self.layers, self.reference, self.wanted = inner, set(layers), reference, wanted
        self.stride = stride
        contiguous = heads == list(range(heads[0], heads[-1] + 1))
        self.heads = slice(heads[0], heads[-1] + 1) if contiguous else list(heads)  # a slice reads the cache in place
        self.ref_keys: dict[int, torch.Tensor] = {}
        self.scores: dict[int, dict[int, np.ndarray]] = {}  # frame index -> layer -> (H, N)

    def new_memory(self, num_layers):
        return self.inner.new_memory(num_layers)

    def new_camera_memory(self, num_blocks):
        return self.inner.new_camera_memory(num_blocks)

    def camera_attend(self, *args):
        return self.inner.camera_attend(*args)

    def end_frame(self, *args):
        return self.inner.end_frame(*args)

    def attend(self, mem, q, k, v, frame):
        if mem.layer in self.layers and self.wanted(frame.index):
            self._observe(mem, q, k, v, frame)
        return self.inner.attend(mem, q, k, v, frame)

    @torch.no_grad()
    def _observe(self, mem, q, k, v, frame) -> None:
        hs = self.heads
        kh, vh = k[:, :, hs].contiguous(), v[:, :, hs].contiguous()  # (B, N, H, D)
        if frame.index == self.reference:
            self.ref_keys[mem.layer] = kh.clone()
        if self.stride is None:
            qs = q[:, :, hs].contiguous()
        else:
            rows, cols = frame.patch_hw
            idx = grid_query_index(rows, cols, stride=self.stride, offset=frame.patch_start_idx, device=q.device)
            qs = q[:, idx][:, :, hs].contiguous()  # (B, Nq, H, D)
        kw = {}
        if mem.arena is not None and len(mem.arena):
            kw = dict(k_cache=mem.arena.k[:, hs], v_cache=mem.arena.v[:, hs])
        res = flash_attn_with_saliency(qs, kh, vh, return_lse=True, **kw)
        sal = saliency_reference(qs, self.ref_keys[mem.layer], res.lse, torch.arange(qs.shape[1], device=q.device))
        self.scores.setdefault(frame.index, {})[mem.layer] = sal[0].double().cpu().numpy()

    def __repr__(self) -> str:
        return repr(self.inner)


def _indices(value, what: str, count: int, default: list[int]) -> list[int]:
    if value is None:
        return list(default)
    values = [value] if isinstance(value, int) else list(value)
    bad = [x for x in values if isinstance(x, bool) or not isinstance(x, int) or not 0 <= x < count]
    if not values or bad or len(set(values)) != len(values):
        raise ValueError(f"{what} must be distinct 0-based indices 0..{count - 1}, got {value!r}")
    return sorted(values)


def saliency_trace(
    session_or_model,
    frames: Iterable[torch.Tensor],
    layers=None,
    heads=None,
    reference_frame: int = PAPER_REFERENCE_FRAME,
    query_stride: Optional[int] = None,
    policy: Optional[MemoryPolicy] = None,
    device=None,
    dtype: Optional[torch.dtype] = None,
    offsets: Optional[Iterable[int]] = PAPER_OFFSETS,
) -> SaliencyTrace:
    """Stream ``frames`` ((3, H, W) in [0, 1]) and trace the reference frame's token saliency.

    The defaults are the paper's Spearman table: layers L_qs, every head,
    every query, frame 10 against frames 20, 30, ..., 100.

    Args:
        session_or_model: a ``StreamVGGT`` (a stream is opened with ``policy``,
            default ``FullCache()``) or a fresh ``StreamSession``.
        layers, heads: 0-based global layers and heads, one int or several;
            default the paper's L_qs (``regulated_layers_for``: 10..16 of 24,
            the paper's layers 11-17) and every head.
        reference_frame: 1-based frame whose tokens are traced (the paper: 10).
        query_stride: None (default) for every query of a frame, its N
            tokens; an int samples the patch grid as RegVGGT does (its 2).
        offsets: frames after the reference to score at (the stream stops
            after the last); None for every later frame.
    """
    from ...model.streamvggt import StreamSession

    if isinstance(session_or_model, StreamSession):
        session = session_or_model
        if session.frames:
            raise ValueError(f"saliency_trace needs a fresh session, this one has streamed {session.frames} frames")
    else:
        session = session_or_model.stream(policy=policy or FullCache(), device=device, dtype=dtype,
                                          outputs_to_cpu=True)
    cfg = session.model.config
    layers = _indices(layers, "layers (global layers)", cfg.depth, regulated_layers_for(cfg.depth))
    heads = _indices(heads, "heads", cfg.num_heads, range(cfg.num_heads))
    if isinstance(reference_frame, bool) or not isinstance(reference_frame, int) or reference_frame < 1:
        raise ValueError(f"reference_frame must be a positive int (1-based), got {reference_frame!r}")
    if query_stride is not None and (isinstance(query_stride, bool) or not isinstance(query_stride, int)
                                     or query_stride < 1):
        raise ValueError(f"query_stride must be None (every query) or a positive int, got {query_stride!r}")
    ref = reference_frame - 1
    if offsets is None:
        wanted, last = (lambda i: i >= ref), None
    else:
        offsets = list(offsets)
        if not offsets or any(isinstance(o, bool) or not isinstance(o, int) or o < 1 for o in offsets):
            raise ValueError(f"offsets must be positive ints (frames after the reference), got {offsets!r}")
        at = {ref} | {ref + o for o in offsets}
        wanted, last = at.__contains__, ref + max(offsets) + 1
    tracer = _Tracer(session.policy, layers, heads, ref, wanted, query_stride)
    session.policy = tracer
    try:
        for image in frames:
            session.step(image)
            if last is not None and session.frames >= last:
                break
    finally:
        session.policy = tracer.inner
    if ref not in tracer.scores:
        raise ValueError(f"the stream ended after {session.frames} frames, before reference frame {reference_frame}")
    order = sorted(tracer.scores)
    sal = np.stack([np.stack([tracer.scores[i][layer] for layer in layers]) for i in order])  # (F, L, H, N)
    rho = np.array([[[spearman(sal[0, a, b], s[a, b]) for b in range(len(heads))] for a in range(len(layers))]
                    for s in sal])
    return SaliencyTrace(layers, heads, reference_frame, query_stride, np.array(order) + 1, sal, rho,
                         session.frames)
