"""The paper's Observation 1 as a tool: how a frame's token saliency ranking holds up in later frames.

At the reference frame r (frame 10 in the paper) the saliency of its N keys
is RegVGGT's: ``S_j = Σ_i exp(q_i·k_j·s − LSE_i)`` over the frame's sampled
queries i (2x2 grid), ``LSE_i`` over ``[memory ; frame]`` of that layer.
At every later frame t the same N keys of frame r are scored the same way
by frame t's sampled queries, ``LSE_i`` over frame t's own context. The
Spearman rank correlation of frame t's scores with frame r's says whether
the tokens salient when they arrive stay salient: what lets RegVGGT choose
its tokens once, on arrival.

The stream runs with ``FullCache`` unless told otherwise, so the context is
StreamVGGT's own; with another policy the context is whatever that policy
holds when the frame arrives.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Optional

import numpy as np
import torch

from ...memory.policy import FullCache, MemoryPolicy
from ...ops.attention import flash_attn_with_saliency
from ...ops.query_index import grid_query_index
from ...ops.reference import saliency_reference

__all__ = ["SaliencyTrace", "saliency_trace", "spearman", "rankdata"]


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


@dataclass
class SaliencyTrace:
    """The reference frame's token saliency through the stream, in one global layer and head.

    frames: (F,) 1-based frame numbers, the reference frame first; saliency:
    (F, N) float64 scores of the reference frame's N tokens (special tokens
    first, then the patch grid row-major) at each of those frames;
    spearman: (F,) rank correlation of each row with the first.
    """

    layer: int
    head: int
    reference_frame: int
    query_stride: int
    frames: np.ndarray
    saliency: np.ndarray
    spearman: np.ndarray

    def rows(self) -> list[dict]:
        return [{"frame": int(f), "spearman": float(r)} for f, r in zip(self.frames, self.spearman)]


class _Tracer(MemoryPolicy):
    """Wraps the stream's policy: before the traced layer attends, scores the reference frame's keys."""

    def __init__(self, inner: MemoryPolicy, layer: int, head: int, reference: int, stride: int):
        self.inner, self.layer, self.head, self.reference, self.stride = inner, layer, head, reference, stride
        self.ref_keys: Optional[torch.Tensor] = None
        self.scores: list[np.ndarray] = []
        self.frames: list[int] = []

    def new_memory(self, num_layers):
        return self.inner.new_memory(num_layers)

    def new_camera_memory(self, num_blocks):
        return self.inner.new_camera_memory(num_blocks)

    def camera_attend(self, *args):
        return self.inner.camera_attend(*args)

    def end_frame(self, *args):
        return self.inner.end_frame(*args)

    def attend(self, mem, q, k, v, frame):
        if mem.layer == self.layer and frame.index >= self.reference:
            self._observe(mem, q, k, frame)
        return self.inner.attend(mem, q, k, v, frame)

    @torch.no_grad()
    def _observe(self, mem, q, k, frame) -> None:
        h = self.head
        kh = k[:, :, h: h + 1].contiguous()  # (B, N, 1, D)
        if frame.index == self.reference:
            self.ref_keys = kh.clone()
        rows, cols = frame.patch_hw
        idx = grid_query_index(rows, cols, stride=self.stride, offset=frame.patch_start_idx, device=q.device)
        qs = q[:, idx, h: h + 1].contiguous()  # (B, Nq, 1, D)
        kw = {}
        if mem.arena is not None and len(mem.arena):
            kw = dict(k_cache=mem.arena.k[:, h: h + 1], v_cache=mem.arena.v[:, h: h + 1])
        res = flash_attn_with_saliency(qs, kh, k[:, :, h: h + 1].contiguous(), return_lse=True, **kw)
        sal = saliency_reference(qs, self.ref_keys, res.lse, torch.arange(qs.shape[1], device=q.device))
        self.scores.append(sal[0, 0].double().cpu().numpy())
        self.frames.append(frame.index + 1)

    def __repr__(self) -> str:
        return repr(self.inner)


def saliency_trace(
    session_or_model,
    frames: Iterable[torch.Tensor],
    layer: int,
    head: int,
    reference_frame: int = 10,
    query_stride: int = 2,
    policy: Optional[MemoryPolicy] = None,
    device=None,
    dtype: Optional[torch.dtype] = None,
) -> SaliencyTrace:
    """Stream ``frames`` ((3, H, W) in [0, 1]) and trace the reference frame's token saliency.

    Args:
        session_or_model: a ``StreamVGGT`` (a stream is opened with ``policy``,
            default ``FullCache()``) or a fresh ``StreamSession``.
        layer, head: 0-based global layer and head.
        reference_frame: 1-based frame whose tokens are traced (the paper: 10).
        query_stride: the sampled-query grid (RegVGGT's 2).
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
    if not 0 <= layer < cfg.depth:
        raise ValueError(f"layer must be a global layer 0..{cfg.depth - 1}, got {layer}")
    if not 0 <= head < cfg.num_heads:
        raise ValueError(f"head must be 0..{cfg.num_heads - 1}, got {head}")
    if isinstance(reference_frame, bool) or not isinstance(reference_frame, int) or reference_frame < 1:
        raise ValueError(f"reference_frame must be a positive int (1-based), got {reference_frame!r}")
    tracer = _Tracer(session.policy, layer, head, reference_frame - 1, query_stride)
    session.policy = tracer
    try:
        for image in frames:
            session.step(image)
    finally:
        session.policy = tracer.inner
    if not tracer.scores:
        raise ValueError(f"the stream ended after {session.frames} frames, before reference frame {reference_frame}")
    sal = np.stack(tracer.scores)
    rho = np.array([spearman(sal[0], s) for s in sal])
    return SaliencyTrace(layer, head, reference_frame, query_stride, np.array(tracer.frames), sal, rho)
