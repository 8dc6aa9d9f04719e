"""``regulated_attention``: one regulated global-attention step (kernel 1 + kernel 2)."""

from __future__ import annotations

import functools
from typing import Optional

import torch

from ..ops import checks
from ..ops.attention import attend
from ..ops.dispatch import call_features, calls_backend_directly, select_backend
from ..ops.plans import NativeReplay, PlanCache, call_key
from ..ops.reference import default_scale
from .arena import KVArena, _triton_regulate


def regulated_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    arena: KVArena,
    saliency_queries=None,
    topk: int = 10,
    softmax_scale: Optional[float] = None,
    head_specific: bool = True,
    backend: Optional[str] = None,
    return_chosen: bool = False,
):
    """Attend the current frame to ``[arena ; frame]``, then admit its top-k tokens.

    The first frame (empty arena) attends to itself and is appended whole: the
    anchor. Every later frame attends to the memory plus itself, and the
    ``topk`` keys per head with the largest saliency (from that attention's
    LSE) are appended to the arena. Inputs are checked and the backend chosen
    once for both kernels (once per call signature).

    Args:
        q: (B, S, H, D), k, v: (B, S, Hk, D) current frame, already normed and rotated; Hk divides H.
        arena: this layer's memory; grows by S (first frame) or ``topk`` tokens.
        saliency_queries: rows of q that score the keys (default: all rows),
            e.g. ``grid_query_index(h, w)``.
        return_chosen: also return the kept token indices (B, Hk, topk), ascending (None for the anchor).
    Returns:
        out (B, S, H, D), or ``(out, chosen)``; the arena (Hk heads) grows by ``topk`` rows per K/V head.
    """
    if not isinstance(arena, KVArena):
        raise TypeError(f"arena must be a KVArena, got {type(arena).__name__}")
    key = arena._plan_key(q, k, v, topk, softmax_scale, head_specific, backend)
    plan = _PLANS.get(key)
    if plan is None:  # a lookup that builds: its closure is made on a miss only
        plan = _PLANS.lookup(key, lambda: _plan_step(q, k, v, arena, topk, softmax_scale, head_specific, backend))
    out, chosen = plan(arena, q, k, v, saliency_queries)
    return (out, chosen) if return_chosen else out


# a step's key -> its plan: (arena, q, k, v, queries) -> (out, chosen or None)
_PLANS = PlanCache()


def _plan_step(q, k, v, arena, topk, softmax_scale, head_specific, backend):
    """Every argument check of ``regulated_attention`` -> the plan that runs such steps."""
    checks.check_qkv(q, k, v)
    arena.check_fits(k, v)
    impl = select_backend(q.device, q.dtype, backend, headdim=q.shape[-1],
                          features=call_features(False, q.shape[2] != k.shape[2])).name
    scale = default_scale(q.shape[-1], softmax_scale)
    seqlen_q, device, head_specific = q.shape[1], q.device, bool(head_specific)
    direct = calls_backend_directly(q, k, v)
    # (one query per frame takes kernel 1's decode launch, whose splits the step's key leaves open)
    native = impl == "triton" and head_specific and device.type == "cuda" and direct and seqlen_q > 1
    # by (kernel 1's tiles and splits, arena storage, query index): the capacity sets the strides, the
    # index's size and layout kernel 2's launch. The memory length is no part of it: the programs take
    # it, and the KV tiles per split it gives, as integer arguments, so a stream's steps share one.
    replays = PlanCache(limit=64)
    if native:
        from ..kernels.attention import launch_plan

    def run(arena, q, k, v, queries):
        if len(arena) == 0:  # the anchor: attends to itself, appended whole
            out, _ = attend(impl, q, k, v, None, None, scale, False, direct=direct)
            arena._append(k, v)
            return out, None
        checks.check_topk(topk, k.shape[1])
        index = arena._query_rows(queries, seqlen_q, device)
        if not native:
            out, lse = attend(impl, q, k, v, arena.k, arena.v, scale, False, direct=direct)
            return out, arena._regulate(impl, q, k, v, lse, index, topk, scale, head_specific)
        length = arena._length
        arena._make_room(topk)
        launch = launch_plan(q, k, length)
        replay = replays.lookup(
            call_key(*launch[:5], launch.splits_tail, arena._k, arena._v, index),
            lambda: NativeReplay(functools.partial(_triton_step, topk, scale), num_inputs=6, integers=_STEP_INTEGERS))
        out, _, chosen = replay.run(q, k, v, index, arena._k, arena._v, length, launch.tiles_main, launch.tiles_tail)
        arena._length += topk
        return out, chosen

    run.replays = replays  # for tests and benchmarks: whether the plan runs natively
    return run


# the kernel parameters a step's program takes per call: the memory length (kernel 1's L, kernel 2's
# first row), then kernel 1's KV tiles per split of the full query tiles and of the last one
_STEP_INTEGERS = (("L", "start"), "tiles_main", "tiles_tail")


def _triton_step(topk: int, scale: float, q, k, v, index, arena_k, arena_v, length: int, *tiles_per_split):
    """A step's GPU work on the Triton backend (replayed natively, ``NativeReplay``) -> (out, lse, chosen):
    kernel 1 over [arena rows [0, length) ; frame], kernel 2 into rows [length, length + topk).
    ``tiles_per_split`` (kernel 1's, for the program's integer arguments) follow from the length."""
    from ..kernels.attention import attention_with_lse

    out, lse = attention_with_lse(q, k, v, arena_k[:, :, :length], arena_v[:, :, :length], softmax_scale=scale)
    (chosen,) = _triton_regulate(topk, scale, q, k, v, lse, index, arena_k, arena_v, length)
    return out, lse, chosen
